//! No caller can starve the others: each test puts an abusive caller beside
//! a well-behaved tenant on one shared resource (metric labels, the audit
//! trail's inputs, event-stream places, session slots, credentials) and
//! checks that the abuse is bounded and the other tenant is still served.

mod http_common;

use cylindtrack::service::auth::{Exposure, IdentityLimits, KeyEntry, Role, hash_key};
use cylindtrack::service::{self, Server, config::ServiceConfig};
use http_common::{SseClient, request_with};
use std::time::Duration;

fn key(name: &str, tenant: &str, role: Role, limits: IdentityLimits) -> KeyEntry {
    KeyEntry { name: name.into(), sha256: hash_key(&format!("key-{name}")), tenant: tenant.into(), role, limits }
}

fn bearer(name: &str) -> String {
    format!("authorization: Bearer key-{name}")
}

fn config() -> ServiceConfig {
    let mut c =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    let none = IdentityLimits::default;
    c.auth.keys = vec![
        key("writer-a", "a", Role::Writer, IdentityLimits { max_sessions: Some(3), max_fps: None }),
        key("reader-a1", "a", Role::Reader, none()),
        key("reader-a2", "a", Role::Reader, none()),
        key("reader-a3", "a", Role::Reader, none()),
        key("writer-b", "b", Role::Writer, none()),
        key("reader-b", "b", Role::Reader, none()),
        key("writer-c", "c", Role::Writer, none()),
        key("writer-d", "d", Role::Writer, none()),
        key("ops", "ops", Role::Admin, none()),
    ];
    c
}

async fn http(server: &Server, method: &str, path: &str, headers: &[&str], body: &str) -> (u16, String, String) {
    let mut all = vec!["content-type: application/json"];
    all.extend_from_slice(headers);
    request_with(server.http_addr, method, path, &all, body).await
}

async fn metrics_text(server: &Server) -> String {
    let admin = bearer("ops");
    let (status, _, body) = http(server, "GET", "/metrics", &[&admin], "").await;
    assert_eq!(status, 200, "{body}");
    body
}

/// Every `method` label value of the request counters.
fn method_labels(metrics: &str) -> Vec<String> {
    metrics
        .lines()
        .filter(|l| l.starts_with("cylindtrack_requests_total{"))
        .filter_map(|l| l.split("method=\"").nth(1).and_then(|rest| rest.split('"').next()).map(str::to_string))
        .collect()
}

fn session_body(id: &str) -> String {
    serde_json::json!({ "session_id": id, "width": 2048, "height": 480 }).to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_methods_and_oversized_request_heads_add_no_metric_series_and_are_refused_early() {
    let server = service::start(config()).await.unwrap();
    // A well-behaved tenant's traffic, so that its series exist.
    let writer = bearer("writer-b");
    assert_eq!(http(&server, "POST", "/v1/sessions", &[&writer], &session_body("cam")).await.0, 200);
    let before = metrics_text(&server).await;

    // A scanner without a key: random methods, a long one, unknown routes.
    for i in 0..300 {
        let (status, head, body) = http(&server, &format!("ZZMETHOD{i}"), "/v1/sessions", &[], "").await;
        assert_eq!(status, 501, "{head}\n{body}");
        assert!(body.contains("UNIMPLEMENTED"), "{body}");
    }
    let long_method = "Z".repeat(8000);
    assert_eq!(http(&server, &long_method, "/v1/sessions", &[], "").await.0, 501);
    for i in 0..100 {
        assert_eq!(http(&server, "GET", &format!("/v1/nothing-{i}"), &[], "").await.0, 401);
    }
    // A request line past the head bound is answered 414 or 431 (hyper) before
    // anything reads it as a request.
    let long_path = format!("/v1/sessions/{}", "x".repeat(70_000));
    let (status, _, _) = http(&server, "GET", &long_path, &[], "").await;
    assert!(status == 414 || status == 431, "{status}");

    let after = metrics_text(&server).await;
    let labels = method_labels(&after);
    let known = ["GET ", "HEAD ", "POST ", "PUT ", "DELETE ", "PATCH ", "OPTIONS "];
    for label in &labels {
        assert!(
            label == "other" || label.starts_with('/') || known.iter().any(|k| label.starts_with(k)),
            "a label outside the fixed set: {label:?}"
        );
        assert!(!label.contains("ZZ") && !label.contains("nothing-"), "{label}");
    }
    // 400 requests of the scanner made two label values, whatever it sent:
    // `other` and `GET unmatched` (and the scrape itself, `GET /metrics`).
    let distinct = |labels: Vec<String>| labels.into_iter().collect::<std::collections::BTreeSet<_>>();
    let mut expected = distinct(method_labels(&before));
    expected.extend(["other", "GET unmatched", "GET /metrics"].map(String::from));
    assert_eq!(distinct(labels), expected);
    assert!(after.len() < before.len() + 16 * 1024, "/metrics grew from {} to {} bytes", before.len(), after.len());

    // The well-behaved tenant is served as before.
    assert_eq!(http(&server, "GET", "/v1/sessions/cam", &[&writer], "").await.0, 200);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicated_or_conflicting_credentials_are_refused_naming_the_header() {
    let server = service::start(config()).await.unwrap();
    let a = bearer("writer-b");
    let refused = [
        (vec![a.clone(), bearer("writer-a")], 401, "authorization"),
        (vec![a.clone(), "x-api-key: key-writer-a".into()], 401, "x-api-key"),
        (vec!["x-api-key: key-writer-b".into(), "x-api-key: key-writer-b".into()], 401, "x-api-key"),
        (
            vec![bearer("ops"), "x-cylindtrack-tenant: b".into(), "x-cylindtrack-tenant: a".into()],
            400,
            "x-cylindtrack-tenant",
        ),
        (vec![bearer("ops"), format!("x-cylindtrack-tenant: {}", "t".repeat(5000))], 400, "x-cylindtrack-tenant"),
        (vec![bearer("ops"), "x-cylindtrack-tenant: a\u{202e}b".into()], 400, "x-cylindtrack-tenant"),
    ];
    for (headers, want, named) in refused {
        let headers: Vec<&str> = headers.iter().map(String::as_str).collect();
        let (status, _, body) = http(&server, "GET", "/v1/sessions", &headers, "").await;
        assert_eq!(status, want, "{headers:?}: {body}");
        assert!(body.contains(named), "{headers:?}: {body}");
    }
    // The same key under both headers is one credential.
    let same = ["authorization: Bearer key-writer-b", "x-api-key: key-writer-b"];
    assert_eq!(http(&server, "GET", "/v1/sessions", &same, "").await.0, 200);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ids_with_hidden_characters_are_refused_naming_the_id_and_headers_protect_the_page() {
    let server = service::start(config()).await.unwrap();
    let writer = bearer("writer-b");
    for id in ["cam\u{202e}0", "cam\u{2028}0", "cam\u{200b}", "cam\u{7}"] {
        let (status, _, body) = http(&server, "POST", "/v1/sessions", &[&writer], &session_body(id)).await;
        assert_eq!(status, 400, "{id:?}: {body}");
        assert!(body.contains("session_id") && body.contains("U+"), "{id:?}: {body}");
    }
    // Spaces and `=` are fine in an id; the text log quotes them.
    let forged = "x identity=adm tenant=ops";
    assert_eq!(http(&server, "POST", "/v1/sessions", &[&writer], &session_body(forged)).await.0, 200);

    for (path, headers) in [("/ui", vec![]), ("/v1/sessions", vec![writer.as_str()]), ("/v1/sessions", vec![])] {
        let (_, head, _) = http(&server, "GET", path, &headers, "").await;
        for needed in [
            "content-security-policy: default-src 'none'",
            "frame-ancestors 'none'",
            "x-frame-options: deny",
            "x-content-type-options: nosniff",
            "referrer-policy: no-referrer",
        ] {
            assert!(head.contains(needed), "{path} {headers:?} lacks {needed}:\n{head}");
        }
    }
    // The service's figures are an admin's.
    let reader = bearer("reader-b");
    let (status, _, body) = http(&server, "GET", "/metrics", &[&reader], "").await;
    assert_eq!(status, 403, "{body}");
    assert!(body.contains("auth.metrics"), "{body}");
    server.shutdown().await.unwrap();
}

/// `n` tenant event streams of one credential, each admitted.
async fn subscribe_all(server: &Server, credential: &str, n: usize) -> Vec<SseClient> {
    let mut held = Vec::new();
    for _ in 0..n {
        let s = SseClient::connect(server.http_addr, "/v1/events", &[credential], false).await;
        assert_eq!(s.status, 200);
        held.push(s);
    }
    held
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_tenants_readers_cannot_lock_the_others_out_of_event_streams() {
    let mut c = config();
    c.events.max_subscribers = 50;
    c.events.max_subscribers_per_tenant = 20;
    c.events.max_subscribers_per_identity = 10;
    c.auth.metrics = Exposure::Open;
    let server = service::start(c).await.unwrap();
    let (a1, a2, a3, b) = (bearer("reader-a1"), bearer("reader-a2"), bearer("reader-a3"), bearer("reader-b"));
    let held = subscribe_all(&server, &a1, 10).await;
    let over = SseClient::connect(server.http_addr, "/v1/events", &[&a1], false).await;
    assert_eq!(over.status, 429);
    assert!(over.rest().await.contains("max_subscribers_per_identity"));
    let second = subscribe_all(&server, &a2, 10).await;
    let tenant_full = SseClient::connect(server.http_addr, "/v1/events", &[&a3], false).await;
    assert_eq!(tenant_full.status, 429);
    assert!(tenant_full.rest().await.contains("max_subscribers_per_tenant"));

    // Tenant b still subscribes, and hears its own writer.
    let mut b_stream = SseClient::connect(server.http_addr, "/v1/events", &[&b], false).await;
    assert_eq!(b_stream.status, 200);
    let writer = bearer("writer-b");
    assert_eq!(http(&server, "POST", "/v1/sessions", &[&writer], &session_body("cam")).await.0, 200);
    let event = b_stream.next_within(5).await.expect("tenant b's session event");
    assert_eq!(event.event, "session");
    assert_eq!(event.json()["kind"], "opened");

    // Places come back when their streams end.
    drop(held);
    let mut freed = None;
    for _ in 0..100 {
        let s = SseClient::connect(server.http_addr, "/v1/events", &[&a3], false).await;
        if s.status == 200 {
            freed = Some(s);
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(freed.is_some(), "a place freed by a closed stream is taken again");
    drop((second, b_stream, freed));
    server.shutdown().await.unwrap();
}

async fn create_many(server: &Server, who: &str, prefix: &str, n: usize) -> (usize, Vec<String>) {
    let tasks: Vec<_> = (0..n)
        .map(|i| {
            let addr = server.http_addr;
            let auth = bearer(who);
            let body = session_body(&format!("{prefix}-{i}"));
            tokio::spawn(async move {
                request_with(addr, "POST", "/v1/sessions", &["content-type: application/json", &auth], &body).await
            })
        })
        .collect();
    let (mut created, mut refusals) = (0, Vec::new());
    for t in tasks {
        let (status, _, body) = t.await.unwrap();
        match status {
            200 => created += 1,
            429 => refusals.push(body),
            other => panic!("{other}: {body}"),
        }
    }
    (created, refusals)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_creates_hold_identity_tenant_and_service_quotas_on_the_sqlite_store() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = config();
    c.store.url = format!("sqlite://{}", dir.path().join("store.db").display());
    c.limits.max_sessions = 12;
    c.limits.max_sessions_per_tenant = Some(5);
    c.limits.tenant_max_sessions.insert("c".into(), 2);
    let server = service::start(c).await.unwrap();

    let (created, refusals) = create_many(&server, "writer-a", "a", 25).await;
    assert_eq!(created, 3, "writer-a's max_sessions");
    assert!(refusals.iter().all(|r| r.contains("max_sessions is 3")), "{refusals:?}");
    let (created, refusals) = create_many(&server, "writer-b", "b", 25).await;
    assert_eq!(created, 5, "the tenant's share");
    assert!(refusals.iter().all(|r| r.contains("max_sessions_per_tenant")), "{refusals:?}");
    let (created, _) = create_many(&server, "writer-c", "c", 25).await;
    assert_eq!(created, 2, "tenant c's override");
    // 10 held of 12: tenant d gets what is left of the service's limit.
    let (created, refusals) = create_many(&server, "writer-d", "d", 5).await;
    assert_eq!(created, 2);
    assert!(refusals.iter().all(|r| r.contains("limits.max_sessions (12)")), "{refusals:?}");
    // Refused creates claimed nothing: a session closed frees its place.
    // Which five of the 25 concurrent creates won is the scheduler's
    // choice, so the one closed is taken from the listing.
    let writer = bearer("writer-b");
    let active = |listed: &str| -> Vec<String> {
        serde_json::from_str::<serde_json::Value>(listed)
            .unwrap()
            .as_array()
            .unwrap()
            .iter()
            .filter(|s| s["status"] == "active")
            .map(|s| s["session_id"].as_str().unwrap().to_string())
            .collect()
    };
    let held = active(&http(&server, "GET", "/v1/sessions", &[&writer], "").await.2);
    assert_eq!(held.len(), 5, "{held:?}");
    let path = format!("/v1/sessions/{}", held[0]);
    assert_eq!(http(&server, "DELETE", &path, &[&writer], "").await.0, 204, "one of b's");
    let listed = http(&server, "GET", "/v1/sessions", &[&writer], "").await.2;
    assert_eq!(active(&listed).len(), 4, "{listed}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_key_ends_its_event_stream_and_a_broken_keys_file_is_reported_once() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys.toml");
    let entry = |name: &str, tenant: &str, role: &str| {
        format!(
            "[[keys]]\nname = \"{name}\"\nsha256 = \"{}\"\ntenant = \"{tenant}\"\nrole = \"{role}\"\n",
            hash_key(&format!("key-{name}"))
        )
    };
    let kept_keys = entry("reader-b", "b", "reader") + &entry("writer-b", "b", "writer");
    std::fs::write(&keys, entry("reader-a1", "a", "reader") + &kept_keys).unwrap();
    let mut c = config();
    c.auth.keys.clear();
    c.auth.keys_file = Some(keys.clone());
    c.auth.metrics = Exposure::Open;
    let server = service::start(c).await.unwrap();
    let mut revoked =
        SseClient::connect(server.http_addr, "/v1/events?frames=true", &[&bearer("reader-a1")], false).await;
    let mut kept = SseClient::connect(server.http_addr, "/v1/events", &[&bearer("reader-b")], false).await;
    assert_eq!((revoked.status, kept.status), (200, 200));
    // Modification times have a one-second grain on some file systems.
    tokio::time::sleep(Duration::from_millis(1100)).await;
    std::fs::write(&keys, &kept_keys).unwrap();
    let last = loop {
        let event = revoked.next_within(5).await.expect("an error event within the reload interval");
        if event.event != "session" {
            break event;
        }
    };
    assert_eq!(last.event, "error");
    assert_eq!(last.json()["code"], "UNAUTHENTICATED");
    assert!(revoked.next_within(2).await.is_none(), "the stream ends after its error");
    // The other key's stream goes on: it hears its tenant's next session.
    let writer = bearer("writer-b");
    assert_eq!(http(&server, "POST", "/v1/sessions", &[&writer], &session_body("cam")).await.0, 200);
    let heard = kept.next_within(5).await.expect("the kept stream is open");
    assert_eq!((heard.event.as_str(), heard.json()["kind"].as_str()), ("session", Some("opened")));

    // A second entry with the same hash refuses the reload, once.
    let metric = |text: &str, name: &str| -> f64 {
        text.lines().find_map(|l| l.strip_prefix(name).and_then(|v| v.trim().parse().ok())).unwrap_or(-1.0)
    };
    tokio::time::sleep(Duration::from_millis(1100)).await;
    std::fs::write(&keys, kept_keys.clone() + &entry("reader-b", "a", "admin")).unwrap();
    let mut text = String::new();
    for _ in 0..100 {
        text = http(&server, "GET", "/metrics", &[], "").await.2;
        if metric(&text, "cylindtrack_auth_keys_stale ") == 1.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(metric(&text, "cylindtrack_auth_keys_stale "), 1.0, "{text}");
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let text = http(&server, "GET", "/metrics", &[], "").await.2;
    assert_eq!(metric(&text, "cylindtrack_auth_reload_failures_total "), 1.0, "reported once, not at every poll");
    let (status, _, _) = http(&server, "GET", "/v1/sessions", &[&bearer("reader-b")], "").await;
    assert_eq!(status, 200, "the keys in force stay");
    drop(kept);
    server.shutdown().await.unwrap();
}
