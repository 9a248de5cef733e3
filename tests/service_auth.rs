//! Access control on real servers on 127.0.0.1 with real clients: every RPC
//! and every HTTP route against every kind of caller, from one table that
//! must name every route the server has; tenants that share session ids and
//! never see each other, across a restart; keys revoked and added while
//! streams run; the refusal to listen open on a non-loopback address.

#[path = "store_common/mod.rs"]
mod store_common;

use cylindtrack::service::auth::hash_key;
use cylindtrack::service::config::ServiceConfig;
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, Server};
use std::collections::BTreeSet;
use std::path::Path;
use std::time::Duration;
use store_common::{assert_same, eventually, frame_msg, open_msg, reference};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

/// The callers of the matrix, in its column order.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Cred {
    None,
    Malformed,
    Unknown,
    Revoked,
    OtherTenantWriter,
    Reader,
    Writer,
    Admin,
}

const CREDS: [Cred; 8] = [
    Cred::None,
    Cred::Malformed,
    Cred::Unknown,
    Cred::Revoked,
    Cred::OtherTenantWriter,
    Cred::Reader,
    Cred::Writer,
    Cred::Admin,
];

impl Cred {
    /// The headers (gRPC metadata and HTTP alike) this caller sends.
    fn headers(self) -> Vec<(&'static str, &'static str)> {
        match self {
            Cred::None => vec![],
            Cred::Malformed => vec![("authorization", "Basic d3JpdGVyLWE6")],
            Cred::Unknown => vec![("x-api-key", "not-a-key-anyone-has")],
            Cred::Revoked => vec![("authorization", "Bearer key-revoked")],
            Cred::OtherTenantWriter => vec![("authorization", "Bearer key-writer-b")],
            Cred::Reader => vec![("x-api-key", "key-reader-a")],
            Cred::Writer => vec![("authorization", "Bearer key-writer-a")],
            // An admin acts in tenant a by naming it.
            Cred::Admin => vec![("authorization", "Bearer key-admin"), ("x-cylindtrack-tenant", "a")],
        }
    }
}

fn key_entry(name: &str, key: &str, tenant: &str, role: &str) -> String {
    format!("[[keys]]\nname = \"{name}\"\nsha256 = \"{}\"\ntenant = \"{tenant}\"\nrole = \"{role}\"\n", hash_key(key))
}

fn keys_file(revoked_too: bool) -> String {
    let mut text = key_entry("writer-a", "key-writer-a", "a", "writer")
        + &key_entry("reader-a", "key-reader-a", "a", "reader")
        + &key_entry("writer-b", "key-writer-b", "b", "writer")
        + &key_entry("ops", "key-admin", "ops", "admin");
    if revoked_too {
        text += &key_entry("old", "key-revoked", "a", "writer");
    }
    text
}

fn config(dir: &Path) -> ServiceConfig {
    let mut c =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    c.store.url = format!("sqlite://{}", dir.join("store.db").display());
    c.store.checkpoint_every = 4;
    c.auth.keys_file = Some(dir.join("keys.toml"));
    // On, so that the fleet routes answer rather than refuse.
    c.fleet.enabled = true;
    c
}

fn request<T>(message: T, cred: Cred) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    for (k, v) in cred.headers() {
        r.metadata_mut().insert(k, v.parse().unwrap());
    }
    r
}

fn code<T>(result: Result<T, tonic::Status>) -> String {
    match result {
        Ok(_) => "OK".into(),
        Err(s) => cylindtrack::error::code_name(s.code()).into(),
    }
}

/// The status of a GET that may answer an event stream (which never ends):
/// only the head is read.
async fn stream_status(addr: std::net::SocketAddr, path: &str, cred: Cred) -> String {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let headers: String = cred.headers().iter().map(|(k, v)| format!("{k}: {v}\r\n")).collect();
    s.write_all(format!("GET {path} HTTP/1.1\r\nhost: t\r\n{headers}\r\n").as_bytes()).await.unwrap();
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") && s.read(&mut byte).await.unwrap() == 1 {
        head.push(byte[0]);
    }
    String::from_utf8_lossy(&head[9..12]).to_string()
}

async fn http(addr: std::net::SocketAddr, method: &str, path: &str, cred: Cred, body: &str) -> (u16, String, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let headers: String = cred.headers().iter().map(|(k, v)| format!("{k}: {v}\r\n")).collect();
    let content_type = if body.is_empty() { "" } else { "content-type: application/json\r\n" };
    let req = format!(
        "{method} {path} HTTP/1.1\r\nhost: t\r\nconnection: close\r\n{headers}{content_type}content-length: {}\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    let (head, body) = out.split_once("\r\n\r\n").unwrap_or((&out, ""));
    (out[9..12].parse().unwrap(), head.to_ascii_lowercase(), body.to_string())
}

/// One Track stream: open, one frame; the code of its first answer.
async fn track(c: &mut TrackingServiceClient<Channel>, cred: Cred, id: &str, frame: u64) -> String {
    let (tx, rx) = mpsc::channel(4);
    tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open_msg(id))) }).await.unwrap();
    tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame_msg(frame))) }).await.unwrap();
    drop(tx);
    let mut stream = match c.track(request(ReceiverStream::new(rx), cred)).await {
        Ok(s) => s.into_inner(),
        Err(s) => return code::<()>(Err(s)),
    };
    match stream.message().await {
        Ok(Some(r)) => r.error.map_or("OK".into(), |e| e.code),
        Ok(None) => "no answer".into(),
        Err(s) => code::<()>(Err(s)),
    }
}

/// Session `cam` of tenant a with frames 1..=3, made afresh by its writer.
async fn fresh_session(c: &mut TrackingServiceClient<Channel>) {
    let close = pb::CloseSessionRequest { session_id: "cam".into(), purge: true };
    let _ = c.close_session(request(close, Cred::Writer)).await;
    c.create_session(request(pb::CreateSessionRequest { open: Some(open_msg("cam")) }, Cred::Writer)).await.unwrap();
    for f in 1..=3 {
        let frame = pb::TrackFrameRequest { session_id: "cam".into(), frame: Some(frame_msg(f)) };
        c.track_frame(request(frame, Cred::Writer)).await.unwrap();
    }
}

const UNAUTH: [&str; 4] = ["UNAUTHENTICATED"; 4];
const H401: [&str; 4] = ["401"; 4];

/// route -> the expected answer per caller (CREDS order), in the order they
/// run. The other tenant's writer sees no `cam` of tenant a: NOT_FOUND
/// exactly as for a session that does not exist, until it makes its own.
fn table() -> Vec<(&'static str, [&'static str; 8])> {
    let row = |bad: [&'static str; 4], rest: [&'static str; 4]| {
        let mut all = [""; 8];
        all[..4].copy_from_slice(&bad);
        all[4..].copy_from_slice(&rest);
        all
    };
    vec![
        ("grpc Health/Check", ["OK"; 8]),
        ("grpc ServerReflection/ServerReflectionInfo", row(UNAUTH, ["OK"; 4])),
        ("grpc GetSession", row(UNAUTH, ["NOT_FOUND", "OK", "OK", "OK"])),
        ("grpc ListSessions", row(UNAUTH, ["OK"; 4])),
        ("grpc GetTrackHistory", row(UNAUTH, ["NOT_FOUND", "OK", "OK", "OK"])),
        ("grpc TrackFrame", row(UNAUTH, ["NOT_FOUND", "PERMISSION_DENIED", "OK", "OK"])),
        // Each tenant's own fleet: the other tenant's writer reads its own.
        ("grpc WatchFleet", row(UNAUTH, ["OK"; 4])),
        ("http GET /healthz", ["200"; 8]),
        ("http GET /readyz", ["200"; 8]),
        ("http GET /openapi.json", ["200"; 8]),
        // The whole service's figures: an admin's (auth.metrics = "admin").
        ("http GET /metrics", row(H401, ["403", "403", "403", "200"])),
        ("http GET /v1/sessions", row(H401, ["200"; 4])),
        ("http GET /v1/sessions/{id}", row(H401, ["404", "200", "200", "200"])),
        ("http GET /v1/sessions/{id}/tracks", row(H401, ["404", "200", "200", "200"])),
        ("http GET /v1/sessions/{id}/events", row(H401, ["404", "200", "200", "200"])),
        ("http GET /v1/events", row(H401, ["200"; 4])),
        ("http GET /v1/fleet/tracks", row(H401, ["200"; 4])),
        ("http GET /v1/fleet/events", row(H401, ["200"; 4])),
        // No image is kept for a session fed detections: found, and empty.
        ("http GET /v1/sessions/{id}/image", row(H401, ["404"; 4])),
        ("http POST /v1/sessions/{id}/frames", row(H401, ["404", "403", "200", "200"])),
        // An authorized image frame without a content type is refused for that.
        ("http POST /v1/sessions/{id}/images", row(H401, ["404", "403", "415", "415"])),
        ("grpc CreateSession", row(UNAUTH, ["OK", "PERMISSION_DENIED", "OK", "OK"])),
        ("grpc Track", row(UNAUTH, ["OK", "PERMISSION_DENIED", "OK", "OK"])),
        ("http POST /v1/sessions", row(H401, ["200", "403", "200", "200"])),
        ("http GET unmatched", row(H401, ["404"; 4])),
        ("http DELETE /v1/sessions/{id}", row(H401, ["204", "403", "204", "204"])),
        ("grpc CloseSession", row(UNAUTH, ["OK", "PERMISSION_DENIED", "OK", "OK"])),
    ]
}

async fn call(server: &Server, c: &mut TrackingServiceClient<Channel>, route: &str, cred: Cred, next: u64) -> String {
    let (g, h) = (server.grpc_addr, server.http_addr);
    if route.contains("CloseSession") || route.contains("DELETE") {
        // Something to close: the session of the caller's tenant, made by
        // that tenant's writer.
        let owner = if cred == Cred::OtherTenantWriter { cred } else { Cred::Writer };
        let open = pb::CreateSessionRequest { open: Some(open_msg("cam")) };
        c.create_session(request(open, owner)).await.unwrap();
    }
    let status = |r: (u16, String, String)| r.0.to_string();
    match route {
        "grpc Health/Check" => {
            let channel = Channel::from_shared(format!("http://{g}")).unwrap().connect().await.unwrap();
            let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
            code(health.check(request(tonic_health::pb::HealthCheckRequest { service: String::new() }, cred)).await)
        }
        "grpc ServerReflection/ServerReflectionInfo" => {
            use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
            use tonic_reflection::pb::v1::{ServerReflectionRequest, server_reflection_request::MessageRequest};
            let channel = Channel::from_shared(format!("http://{g}")).unwrap().connect().await.unwrap();
            let mut refl = ServerReflectionClient::new(channel);
            let ask = ServerReflectionRequest {
                host: String::new(),
                message_request: Some(MessageRequest::ListServices(String::new())),
            };
            match refl.server_reflection_info(request(tokio_stream::iter(vec![ask]), cred)).await {
                Ok(s) => code(s.into_inner().message().await),
                Err(s) => code::<()>(Err(s)),
            }
        }
        "grpc GetSession" => {
            code(c.get_session(request(pb::GetSessionRequest { session_id: "cam".into() }, cred)).await)
        }
        "grpc ListSessions" => code(c.list_sessions(request(pb::ListSessionsRequest {}, cred)).await),
        "grpc GetTrackHistory" => {
            let r = pb::TrackHistoryRequest { session_id: "cam".into(), ..Default::default() };
            code(c.get_track_history(request(r, cred)).await)
        }
        "grpc TrackFrame" => {
            let r = pb::TrackFrameRequest { session_id: "cam".into(), frame: Some(frame_msg(next)) };
            code(c.track_frame(request(r, cred)).await)
        }
        "grpc WatchFleet" => match c.watch_fleet(request(pb::WatchFleetRequest {}, cred)).await {
            Ok(s) => code(s.into_inner().message().await),
            Err(s) => code::<()>(Err(s)),
        },
        "grpc CreateSession" => {
            code(c.create_session(request(pb::CreateSessionRequest { open: Some(open_msg("cam")) }, cred)).await)
        }
        "grpc Track" => track(c, cred, "cam", next).await,
        "grpc CloseSession" => code(
            c.close_session(request(pb::CloseSessionRequest { session_id: "cam".into(), purge: false }, cred)).await,
        ),
        "http GET /healthz" => status(http(h, "GET", "/healthz", cred, "").await),
        "http GET /readyz" => status(http(h, "GET", "/readyz", cred, "").await),
        "http GET /openapi.json" => status(http(h, "GET", "/openapi.json", cred, "").await),
        "http GET /metrics" => status(http(h, "GET", "/metrics", cred, "").await),
        "http GET /v1/sessions" => status(http(h, "GET", "/v1/sessions", cred, "").await),
        "http GET /v1/sessions/{id}" => status(http(h, "GET", "/v1/sessions/cam", cred, "").await),
        "http GET /v1/sessions/{id}/tracks" => status(http(h, "GET", "/v1/sessions/cam/tracks", cred, "").await),
        "http GET /v1/sessions/{id}/events" => stream_status(h, "/v1/sessions/cam/events", cred).await,
        "http GET /v1/events" => stream_status(h, "/v1/events", cred).await,
        "http GET /v1/fleet/tracks" => status(http(h, "GET", "/v1/fleet/tracks", cred, "").await),
        "http GET /v1/fleet/events" => stream_status(h, "/v1/fleet/events", cred).await,
        "http GET /v1/sessions/{id}/image" => status(http(h, "GET", "/v1/sessions/cam/image", cred, "").await),
        "http POST /v1/sessions/{id}/frames" => {
            let body = format!(r#"{{"frame_index":{next},"detections":[]}}"#);
            status(http(h, "POST", "/v1/sessions/cam/frames", cred, &body).await)
        }
        "http POST /v1/sessions/{id}/images" => {
            status(http(h, "POST", &format!("/v1/sessions/cam/images?frame_index={next}"), cred, "").await)
        }
        "http POST /v1/sessions" => {
            status(http(h, "POST", "/v1/sessions", cred, r#"{"session_id":"cam","width":2048,"height":480}"#).await)
        }
        "http GET unmatched" => status(http(h, "GET", "/v1/not-a-route", cred, "").await),
        "http DELETE /v1/sessions/{id}" => status(http(h, "DELETE", "/v1/sessions/cam", cred, "").await),
        other => panic!("the matrix has no call for {other}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_answers_every_caller_as_the_table_says() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("keys.toml"), keys_file(true)).unwrap();
    let server = service::start(config(dir.path())).await.unwrap();
    let mut c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    // The revoked key works, then is taken out of the file: the running
    // server reloads it (it watches the file) and refuses it from then on.
    let probe = |cred| {
        let mut c = c.clone();
        async move { code(c.list_sessions(request(pb::ListSessionsRequest {}, cred)).await) }
    };
    assert_eq!(probe(Cred::Revoked).await, "OK");
    tokio::time::sleep(Duration::from_millis(1100)).await;
    std::fs::write(dir.path().join("keys.toml"), keys_file(false)).unwrap();
    eventually(100, "the revoked key refused", || async { probe(Cred::Revoked).await == "UNAUTHENTICATED" }).await;

    // The table names every route the server has, and nothing else.
    let table = table();
    let named: BTreeSet<&str> = table.iter().map(|(r, _)| *r).collect();
    assert_eq!(named.len(), table.len(), "a route twice in the table");
    let (_, _, spec) = http(server.http_addr, "GET", "/openapi.json", Cred::None, "").await;
    let spec: serde_json::Value = serde_json::from_str(&spec).unwrap();
    let mut served: BTreeSet<String> = BTreeSet::new();
    for (path, ops) in spec["paths"].as_object().unwrap() {
        for method in ops.as_object().unwrap().keys() {
            served.insert(format!("http {} {path}", method.to_ascii_uppercase()));
        }
    }
    served.insert("http GET /openapi.json".into());
    served.insert("http GET unmatched".into());
    let descriptors: prost_types::FileDescriptorSet =
        prost::Message::decode(cylindtrack::service::proto::FILE_DESCRIPTOR_SET).unwrap();
    for file in &descriptors.file {
        for svc in &file.service {
            for m in &svc.method {
                served.insert(format!("grpc {}", m.name()));
            }
        }
    }
    served.insert("grpc Health/Check".into());
    served.insert("grpc ServerReflection/ServerReflectionInfo".into());
    let named: BTreeSet<String> = named.iter().map(|s| s.to_string()).collect();
    assert_eq!(named, served, "every route in the table, every table row a route");

    let mut failures = Vec::new();
    for (column, cred) in CREDS.iter().enumerate() {
        fresh_session(&mut c).await;
        for (k, (route, expected)) in table.iter().enumerate() {
            let got = call(&server, &mut c, route, *cred, 10 + k as u64).await;
            if got != expected[column] {
                failures.push(format!("{route} as {cred:?}: got {got}, want {}", expected[column]));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refusals_say_why_in_each_doors_own_form() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("keys.toml"), keys_file(false)).unwrap();
    let server = service::start(config(dir.path())).await.unwrap();
    let (status, head, body) = http(server.http_addr, "GET", "/v1/sessions", Cred::None, "").await;
    assert_eq!(status, 401);
    assert!(head.contains("www-authenticate: bearer"), "{head}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["code"], "UNAUTHENTICATED");
    let (status, _, body) = http(server.http_addr, "POST", "/v1/sessions", Cred::Reader, "{}").await;
    assert_eq!(status, 403);
    assert!(body.contains("PERMISSION_DENIED") && body.contains("reader"), "{body}");
    // A writer may not pick a tenant; an admin may.
    let mut c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let mut sneaky = request(pb::ListSessionsRequest {}, Cred::Writer);
    sneaky.metadata_mut().insert("x-cylindtrack-tenant", "b".parse().unwrap());
    let e = c.list_sessions(sneaky).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::PermissionDenied);
    assert!(e.message().contains("only an admin"), "{}", e.message());
    let e = c.list_sessions(request(pb::ListSessionsRequest {}, Cred::Unknown)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated);
    // /readyz stays open and says nothing of sessions.
    let (status, _, body) = http(server.http_addr, "GET", "/readyz", Cred::None, "").await;
    assert_eq!(status, 200);
    assert!(!body.contains("sessions"), "{body}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_tenants_share_a_session_id_and_never_see_each_other() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("keys.toml"), keys_file(false)).unwrap();
    let server = service::start(config(dir.path())).await.unwrap();
    let c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let want = reference(12);
    // Tenant a streams frames 1..=12 of the scene; tenant b only 1..=5, into
    // the same id, at the same time.
    let run = |cred: Cred, last: u64| {
        let mut c = c.clone();
        let want = want.clone();
        tokio::spawn(async move {
            let (tx, rx) = mpsc::channel(4);
            tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open_msg("robot-17/cam-0"))) })
                .await
                .unwrap();
            let mut answers = c.track(request(ReceiverStream::new(rx), cred)).await.unwrap().into_inner();
            for f in 1..=last {
                tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame_msg(f))) }).await.unwrap();
                let r = answers.message().await.unwrap().unwrap();
                assert_same(&r, &want[f as usize - 1]);
            }
        })
    };
    let (a, b) = (run(Cred::Writer, 12), run(Cred::OtherTenantWriter, 5));
    a.await.unwrap();
    b.await.unwrap();
    let check = |server_grpc: std::net::SocketAddr| async move {
        let mut c = TrackingServiceClient::connect(format!("http://{server_grpc}")).await.unwrap();
        for (cred, tenant, last) in [(Cred::Reader, "a", 12u64), (Cred::OtherTenantWriter, "b", 5)] {
            let listed = c.list_sessions(request(pb::ListSessionsRequest {}, cred)).await.unwrap().into_inner();
            assert_eq!(listed.sessions.len(), 1, "{tenant}: {listed:?}");
            assert_eq!(
                (listed.sessions[0].tenant.as_str(), listed.sessions[0].session_id.as_str()),
                (tenant, "robot-17/cam-0")
            );
            let history = pb::TrackHistoryRequest { session_id: "robot-17/cam-0".into(), ..Default::default() };
            let frames = c.get_track_history(request(history, cred)).await.unwrap().into_inner().frames;
            assert_eq!(frames.last().map(|f| f.frame_index), Some(last), "{tenant}'s own history");
        }
    };
    // Both tenants' rows are written behind the answers: wait for each.
    eventually(200, "history written", || async {
        let mut done = true;
        for (cred, frames) in [(Cred::Reader, 12), (Cred::OtherTenantWriter, 5)] {
            let mut c = c.clone();
            let r = pb::TrackHistoryRequest { session_id: "robot-17/cam-0".into(), ..Default::default() };
            done &= c.get_track_history(request(r, cred)).await.is_ok_and(|h| h.into_inner().frames.len() == frames);
        }
        done
    })
    .await;
    check(server.grpc_addr).await;
    server.shutdown().await.unwrap();
    // After a restart the store keeps them apart, and each resumes its own.
    let server = service::start(config(dir.path())).await.unwrap();
    check(server.grpc_addr).await;
    let mut c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let back = c
        .create_session(request(
            pb::CreateSessionRequest { open: Some(open_msg("robot-17/cam-0")) },
            Cred::OtherTenantWriter,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((back.tenant.as_str(), back.last_frame), ("b", Some(5)));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_key_revoked_while_streams_run_ends_its_open_streams_and_no_other() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("keys.toml"), keys_file(true)).unwrap();
    let server = service::start(config(dir.path())).await.unwrap();
    let c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let want = reference(20);
    let open = |cred: Cred, id: &'static str| {
        let mut c = c.clone();
        async move {
            let (tx, rx) = mpsc::channel(4);
            tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open_msg(id))) }).await.unwrap();
            let answers = c.track(request(ReceiverStream::new(rx), cred)).await.unwrap().into_inner();
            (tx, answers)
        }
    };
    let (tx_old, mut rx_old) = open(Cred::Revoked, "old-key").await;
    let (tx_b, mut rx_b) = open(Cred::OtherTenantWriter, "other").await;
    let send = |tx: &mpsc::Sender<pb::TrackRequest>, f: u64| {
        let tx = tx.clone();
        async move { tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame_msg(f))) }).await.unwrap() }
    };
    for f in 1..=10 {
        send(&tx_b, f).await;
        assert_same(&rx_b.message().await.unwrap().unwrap(), &want[f as usize - 1]);
        send(&tx_old, f).await;
        assert_same(&rx_old.message().await.unwrap().unwrap(), &want[f as usize - 1]);
    }
    tokio::time::sleep(Duration::from_millis(1100)).await;
    std::fs::write(dir.path().join("keys.toml"), keys_file(false) + &key_entry("new", "key-new", "a", "writer"))
        .unwrap();
    let probe = |cred| {
        let mut c = c.clone();
        async move { code(c.list_sessions(request(pb::ListSessionsRequest {}, cred)).await) }
    };
    eventually(100, "the rotation", || async { probe(Cred::Revoked).await == "UNAUTHENTICATED" }).await;
    let mut added = request(pb::ListSessionsRequest {}, Cred::None);
    added.metadata_mut().insert("x-api-key", "key-new".parse().unwrap());
    let mut c2 = c.clone();
    assert!(c2.list_sessions(added).await.is_ok(), "the added key works at once");
    // The revoked key's open stream ends with UNAUTHENTICATED, although it
    // was opened while the key was good and keeps sending; the other
    // key's stream goes on untouched.
    let ended = tokio::time::timeout(Duration::from_secs(5), async {
        loop {
            match rx_old.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => break "ended with OK".to_string(),
                Err(status) => break format!("{:?}: {}", status.code(), status.message()),
            }
        }
    })
    .await
    .expect("the revoked key's stream ends within the reload interval");
    assert!(ended.starts_with("Unauthenticated") && ended.contains("revoked"), "{ended}");
    for f in 11..=20 {
        send(&tx_b, f).await;
        assert_same(&rx_b.message().await.unwrap().unwrap(), &want[f as usize - 1]);
    }
    assert_eq!(track(&mut c2, Cred::Revoked, "old-key", 12).await, "UNAUTHENTICATED", "a new stream is refused");
    drop((tx_old, tx_b));
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn an_open_service_refuses_a_non_loopback_address_unless_told() {
    let mut c = ServiceConfig { grpc_addr: "0.0.0.0:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    let e = service::start(c.clone()).await.err().expect("refused");
    let message = e.to_string();
    assert!(message.contains("0.0.0.0:0") && message.contains("auth.mode = \"none\""), "{message}");
    assert_eq!(message.lines().count(), 1, "one line: {message}");
    c.auth.mode = cylindtrack::service::auth::AuthMode::None;
    let server = service::start(c.clone()).await.expect("open on purpose");
    server.shutdown().await.unwrap();
    c.auth.mode = Default::default();
    c.auth.keys = vec![cylindtrack::service::auth::KeyEntry {
        name: "k".into(),
        sha256: hash_key("k"),
        tenant: "t".into(),
        role: cylindtrack::service::auth::Role::Writer,
        limits: Default::default(),
    }];
    let server = service::start(c).await.expect("with credentials");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn per_identity_limits_answer_resource_exhausted() {
    let dir = tempfile::tempdir().unwrap();
    let limited = "[[keys]]\nname = \"small\"\nsha256 = \"".to_string()
        + &hash_key("key-small")
        + "\"\ntenant = \"a\"\nrole = \"writer\"\nmax_sessions = 1\nmax_fps = 0.25\n";
    std::fs::write(dir.path().join("keys.toml"), limited).unwrap();
    let server = service::start(config(dir.path())).await.unwrap();
    let mut c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    fn as_small<T>(message: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(message);
        r.metadata_mut().insert("x-api-key", "key-small".parse().unwrap());
        r
    }
    c.create_session(as_small(pb::CreateSessionRequest { open: Some(open_msg("one")) })).await.unwrap();
    let e = c.create_session(as_small(pb::CreateSessionRequest { open: Some(open_msg("two")) })).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted);
    assert!(e.message().contains("max_sessions"), "{}", e.message());
    let mut answered = 0;
    for f in 1..=6 {
        let r = pb::TrackFrameRequest { session_id: "one".into(), frame: Some(frame_msg(f)) };
        match c.track_frame(as_small(r)).await {
            Ok(_) => answered += 1,
            Err(e) => {
                assert_eq!(e.code(), tonic::Code::ResourceExhausted);
                assert!(e.message().contains("max_fps"), "{}", e.message());
            }
        }
    }
    // A full bucket holds one frame at 0.25 frames/s; the next comes in 4 s.
    assert_eq!(answered, 1, "the bucket's one frame, then refusals");
    server.shutdown().await.unwrap();
}

/// The audit trail of a real `serve` process: one JSON line per refusal and
/// per session open and close, with identity and tenant, and never the key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_audit_trail_names_identities_and_never_keys() {
    use std::io::{BufRead, BufReader, Read};
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("keys.toml"), keys_file(false)).unwrap();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
        .args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--store-url", "none"])
        .env("CYLINDTRACK__AUTH__KEYS_FILE", dir.path().join("keys.toml"))
        .env("CYLINDTRACK__LOG__JSON", "true")
        .env("CYLINDTRACK__DETECTOR__MODEL", "")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let grpc = line.split_whitespace().find_map(|w| w.strip_prefix("grpc=")).expect("address line").to_string();
    let mut c = TrackingServiceClient::connect(format!("http://{grpc}")).await.unwrap();
    let mut bad = tonic::Request::new(pb::ListSessionsRequest {});
    bad.metadata_mut().insert("authorization", "Bearer super-secret-guess-4711".parse().unwrap());
    assert_eq!(c.list_sessions(bad).await.unwrap_err().code(), tonic::Code::Unauthenticated);
    c.create_session(request(pb::CreateSessionRequest { open: Some(open_msg("audited")) }, Cred::Writer))
        .await
        .unwrap();
    c.close_session(request(pb::CloseSessionRequest { session_id: "audited".into(), purge: false }, Cred::Writer))
        .await
        .unwrap();
    let _ = std::process::Command::new("kill").arg("-TERM").arg(child.id().to_string()).status();
    let mut log = String::new();
    child.stderr.take().unwrap().read_to_string(&mut log).unwrap();
    assert!(child.wait().unwrap().success());
    assert!(!log.contains("super-secret-guess-4711") && !log.contains("key-writer-a"), "a key in the log:\n{log}");
    let audit: Vec<serde_json::Value> = log
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["target"] == "audit")
        .collect();
    let event = |name: &str| audit.iter().find(|v| v["fields"]["event"] == name).cloned();
    let refused = event("auth_failure").unwrap_or_else(|| panic!("no auth_failure line:\n{log}"));
    assert_eq!(refused["fields"]["code"], "UNAUTHENTICATED");
    assert_eq!(refused["fields"]["credential"], "authorization");
    let opened = event("session_open").unwrap_or_else(|| panic!("no session_open line:\n{log}"));
    assert_eq!(
        (opened["fields"]["identity"].as_str(), opened["fields"]["tenant"].as_str()),
        (Some("writer-a"), Some("a"))
    );
    let closed = event("session_close").unwrap_or_else(|| panic!("no session_close line:\n{log}"));
    assert_eq!(closed["fields"]["session"], "audited");
}
