//! The HTTP door as a new user meets it: every error is the documented JSON
//! through the one error table, the OpenAPI document passes a validator,
//! sessions in the store are visible and closable, a rejected create writes
//! nothing, and the metrics a scraper expects are there.

#[macro_use]
mod tiers;

mod http_common;

use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb};
use cylindtrack::service::{self, config::ServiceConfig};
use http_common::{json, request};
use std::path::Path;
use tonic::Code;

fn memory_config() -> ServiceConfig {
    ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() }
}

fn sqlite_config(dir: &Path) -> ServiceConfig {
    let mut config = memory_config();
    config.store.url = format!("sqlite://{}", dir.join("store.db").display());
    config.store.checkpoint_every = 5;
    config
}

/// Every error of the router itself answers `{code, message}` as JSON with
/// the status the error table gives its code.
#[tokio::test]
async fn every_http_error_is_the_documented_json() {
    let server = service::start(memory_config()).await.unwrap();
    let create = r#"{"session_id":"robot-1/cam-0","width":2048,"height":480}"#;
    assert_eq!(json(&server, "POST", "/v1/sessions", create).await.0, 200);
    let frames = "/v1/sessions/robot-1%2Fcam-0/frames";
    // method, path, content-type, body, status, code, a word the message must hold
    type Case<'a> = (&'a str, &'a str, Option<&'a str>, &'a str, u16, &'a str, &'a str);
    let cases: &[Case] = &[
        ("POST", frames, Some("application/json"), r#"{"detections":[]}"#, 400, "INVALID_ARGUMENT", "frame_index"),
        (
            "POST",
            frames,
            Some("application/json"),
            r#"{"frame_index":1,"detections":[{"score":1}]}"#,
            400,
            "INVALID_ARGUMENT",
            "box",
        ),
        ("POST", frames, Some("application/json"), r#"{"frame_index": 1,"#, 400, "INVALID_ARGUMENT", "body"),
        (
            "POST",
            frames,
            Some("application/json"),
            r#"{"frame_index":1,"detectoins":[]}"#,
            400,
            "INVALID_ARGUMENT",
            "detectoins",
        ),
        ("POST", frames, None, r#"{"frame_index":1}"#, 415, "INVALID_ARGUMENT", "Content-Type"),
        (
            "POST",
            "/v1/sessions/robot-1%2Fcam-0/images?frame_index=x",
            Some("image/jpeg"),
            "",
            400,
            "INVALID_ARGUMENT",
            "frame_index",
        ),
        ("GET", "/v1/sessions/robot-1%2Fcam-0/tracks?from_frame=-1", None, "", 400, "INVALID_ARGUMENT", "from_frame"),
        ("GET", "/v1/nothing-here", None, "", 404, "NOT_FOUND", "/v1/nothing-here"),
        ("PUT", "/v1/sessions", Some("application/json"), "{}", 405, "UNIMPLEMENTED", "PUT"),
        ("DELETE", "/healthz", None, "", 405, "UNIMPLEMENTED", "DELETE"),
        ("GET", "/v1/sessions/nobody", None, "", 404, "NOT_FOUND", "nobody"),
        ("DELETE", "/v1/sessions/robot-1%2Fcam-0?purge=maybe", None, "", 400, "INVALID_ARGUMENT", "purge"),
    ];
    for &(method, path, content_type, body, status, code, word) in cases {
        let (got, head, text) = request(server.http_addr, method, path, content_type, body).await;
        assert_eq!(got, status, "{method} {path}: {text}");
        assert!(head.contains("content-type: application/json"), "{method} {path}: {head}");
        let v: serde_json::Value =
            serde_json::from_str(&text).unwrap_or_else(|e| panic!("{method} {path}: {e}: {text}"));
        assert_eq!(v["code"], code, "{method} {path}: {v}");
        assert!(v["message"].as_str().unwrap().contains(word), "{method} {path}: {v}");
    }
    server.shutdown().await.unwrap();
}

/// `openapi-spec-validator` (PyPI, in the tools environment) accepts the
/// document, and the images route describes binary bodies of all three types.
#[tokio::test]
async fn the_openapi_document_passes_a_validator() {
    needs!("service_http", Pip);
    let server = service::start(memory_config()).await.unwrap();
    let (status, _, spec) = request(server.http_addr, "GET", "/openapi.json", None, "").await;
    assert_eq!(status, 200);
    let doc: serde_json::Value = serde_json::from_str(&spec).unwrap();
    let images = &doc["paths"]["/v1/sessions/{id}/images"]["post"]["requestBody"]["content"];
    for media in ["image/jpeg", "image/png", "application/octet-stream"] {
        let schema = &images[media]["schema"];
        let schema = match schema.get("$ref").and_then(|r| r.as_str()) {
            Some(r) => &doc["components"]["schemas"][r.rsplit('/').next().unwrap()],
            None => schema,
        };
        assert_eq!((schema["type"].as_str(), schema["format"].as_str()), (Some("string"), Some("binary")), "{media}");
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("openapi.json");
    std::fs::write(&path, &spec).unwrap();
    let python = tiers::venv_python();
    let out = std::process::Command::new(&python)
        .args(["-m", "openapi_spec_validator"])
        .arg(&path)
        .output()
        .unwrap_or_else(|e| panic!("{}: {e} (make python-env)", python.display()));
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "openapi-spec-validator: {said}");
    assert!(said.contains("OK"), "{said}");
    server.shutdown().await.unwrap();
}

/// A create that fails validation writes nothing: the id stays usable over
/// both doors and across a restart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rejected_create_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let server = service::start(sqlite_config(dir.path())).await.unwrap();
    let mut c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let open = |preset: &str, width: u32| pb::CreateSessionRequest {
        open: Some(pb::SessionOpen {
            session_id: "robot-9/cam-0".into(),
            width,
            height: 480,
            preset: preset.into(),
            ..Default::default()
        }),
    };
    assert_eq!(c.create_session(open("nope", 2048)).await.unwrap_err().code(), Code::InvalidArgument);
    assert_eq!(c.create_session(open("", 0)).await.unwrap_err().code(), Code::InvalidArgument);
    let (status, v) =
        json(&server, "POST", "/v1/sessions", r#"{"session_id":"robot-9/cam-1","width":0,"height":480}"#).await;
    assert_eq!((status, v["code"].as_str()), (400, Some("INVALID_ARGUMENT")), "{v}");
    let (_, listed) = json(&server, "GET", "/v1/sessions", "").await;
    assert_eq!(listed, serde_json::json!([]), "nothing stored");
    server.shutdown().await.unwrap();

    let server = service::start(sqlite_config(dir.path())).await.unwrap();
    let mut c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let made = c.create_session(open("", 2048)).await.unwrap().into_inner();
    assert_eq!((made.width, made.preset.as_str()), (2048, "gated"), "no preset is the default preset");
    let (status, v) =
        json(&server, "POST", "/v1/sessions", r#"{"session_id":"robot-9/cam-1","width":1024,"height":256}"#).await;
    assert_eq!((status, v["width"].as_u64()), (200, Some(1024)), "{v}");
    server.shutdown().await.unwrap();
}

fn frame_json(f: u64) -> String {
    let dets: Vec<String> = (0..4)
        .map(|k| {
            let x = 100.0 + 400.0 * k as f64 + 3.0 * f as f64;
            format!(r#"{{"box":{{"x":{x},"y":120,"w":40,"h":100}},"score":0.9,"depth":{}}}"#, 2.0 + k as f64)
        })
        .collect();
    format!(r#"{{"frame_index":{f},"detections":[{}]}}"#, dets.join(","))
}

/// Sessions that are only in the store are listed, read and closed; a purge
/// deletes their history; a row whose spec does not parse can still be closed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stored_sessions_are_listed_read_and_closed() {
    let dir = tempfile::tempdir().unwrap();
    let server = service::start(sqlite_config(dir.path())).await.unwrap();
    for id in ["a%2Fcam-0", "b%2Fcam-0"] {
        let name = id.replace("%2F", "/");
        let body = format!(r#"{{"session_id":"{name}","width":2048,"height":480}}"#);
        assert_eq!(json(&server, "POST", "/v1/sessions", &body).await.0, 200);
        for f in 1..=12 {
            let (status, v) = json(&server, "POST", &format!("/v1/sessions/{id}/frames"), &frame_json(f)).await;
            assert_eq!(status, 200, "{v}");
            assert_eq!(v["tracks"][0]["state"], "tracked", "the state, as in the proto: {v}");
            assert!(v["tracks"][0]["box"]["w"].as_f64().is_some() && v["tracks"][0]["y_center"].is_number(), "{v}");
            assert!(v["timings"]["tracker_us"].is_number(), "{v}");
        }
    }
    server.shutdown().await.unwrap();

    let server = service::start(sqlite_config(dir.path())).await.unwrap();
    let (status, listed) = json(&server, "GET", "/v1/sessions", "").await;
    assert_eq!(status, 200);
    let ids: Vec<&str> = listed.as_array().unwrap().iter().map(|s| s["session_id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["a/cam-0", "b/cam-0"], "{listed}");
    assert!(listed.as_array().unwrap().iter().all(|s| s["status"] == "stored" && s["last_frame"] == 12), "{listed}");
    let mut c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let got = c.get_session(pb::GetSessionRequest { session_id: "a/cam-0".into() }).await.unwrap().into_inner();
    assert_eq!((got.width, got.status), (2048, pb::SessionStatus::Stored as i32));
    let listed = c.list_sessions(pb::ListSessionsRequest {}).await.unwrap().into_inner();
    assert_eq!(listed.sessions.len(), 2);

    // Close one without purge (history stays), purge the other.
    assert_eq!(request(server.http_addr, "DELETE", "/v1/sessions/a%2Fcam-0", None, "").await.0, 204);
    let (status, kept) = json(&server, "GET", "/v1/sessions/a%2Fcam-0/tracks", "").await;
    assert_eq!((status, kept["frames"].as_array().map(Vec::len)), (200, Some(12)), "{kept}");
    c.close_session(pb::CloseSessionRequest { session_id: "b/cam-0".into(), purge: true }).await.unwrap();
    assert_eq!(json(&server, "GET", "/v1/sessions/b%2Fcam-0/tracks", "").await.0, 404);
    assert_eq!(json(&server, "GET", "/v1/sessions", "").await.1, serde_json::json!([]));
    assert_eq!(json(&server, "GET", "/v1/sessions/a%2Fcam-0", "").await.0, 404);
    assert_eq!(request(server.http_addr, "DELETE", "/v1/sessions/a%2Fcam-0", None, "").await.0, 404);
    // A live session with a purge: gone from memory and from the store.
    let body = r#"{"session_id":"c","width":2048,"height":480}"#;
    assert_eq!(json(&server, "POST", "/v1/sessions", body).await.0, 200);
    assert_eq!(json(&server, "POST", "/v1/sessions/c/frames", &frame_json(1)).await.0, 200);
    assert_eq!(request(server.http_addr, "DELETE", "/v1/sessions/c?purge=true", None, "").await.0, 204);
    assert_eq!(json(&server, "GET", "/v1/sessions/c/tracks", "").await.0, 404);
    server.shutdown().await.unwrap();

    // A row that an older build wrote with a spec this one cannot read.
    let db = dir.path().join("store.db");
    let url = format!("sqlite://{}", db.display());
    {
        use sqlx::ConnectOptions;
        let mut conn =
            url.parse::<sqlx::sqlite::SqliteConnectOptions>().unwrap().connect().await.expect("open the store file");
        sqlx::query("INSERT INTO sessions (tenant, session_id, spec, created_ms) VALUES ('default', 'old', '{', 0)")
            .execute(&mut conn)
            .await
            .unwrap();
    }
    let server = service::start(sqlite_config(dir.path())).await.unwrap();
    let (_, listed) = json(&server, "GET", "/v1/sessions", "").await;
    assert_eq!(listed[0]["session_id"], "old", "{listed}");
    let (status, v) = json(&server, "POST", "/v1/sessions", r#"{"session_id":"old","width":2048,"height":480}"#).await;
    assert_eq!((status, v["code"].as_str()), (500, Some("INTERNAL")), "{v}");
    assert!(v["message"].as_str().unwrap().contains("close it"), "says how to get out: {v}");
    assert_eq!(request(server.http_addr, "DELETE", "/v1/sessions/old", None, "").await.0, 204);
    let (status, v) = json(&server, "POST", "/v1/sessions", r#"{"session_id":"old","width":2048,"height":480}"#).await;
    assert_eq!((status, v["status"].as_str()), (200, Some("active")), "{v}");
    server.shutdown().await.unwrap();
}

/// What a scraper expects: the process, the build, and each route and RPC
/// counted by code with its latency.
#[tokio::test]
async fn metrics_count_requests_by_route_and_code() {
    let server = service::start(memory_config()).await.unwrap();
    let mut c = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    assert_eq!(
        c.get_session(pb::GetSessionRequest { session_id: "x".into() }).await.unwrap_err().code(),
        Code::NotFound
    );
    c.list_sessions(pb::ListSessionsRequest {}).await.unwrap();
    c.list_sessions(pb::ListSessionsRequest {}).await.unwrap();
    assert_eq!(json(&server, "GET", "/v1/sessions/x", "").await.0, 404);
    assert_eq!(json(&server, "GET", "/v1/no-such-route", "").await.0, 404);
    let (_, _, text) = request(server.http_addr, "GET", "/metrics", None, "").await;
    for line in [
        r#"cylindtrack_requests_total{code="NOT_FOUND",door="grpc",method="/cylindtrack.v1.TrackingService/GetSession"} 1"#,
        r#"cylindtrack_requests_total{code="OK",door="grpc",method="/cylindtrack.v1.TrackingService/ListSessions"} 2"#,
        r#"cylindtrack_requests_total{code="404",door="http",method="GET /v1/sessions/{id}"} 1"#,
        r#"cylindtrack_requests_total{code="404",door="http",method="GET unmatched"} 1"#,
        r#"cylindtrack_request_seconds_count{door="grpc",method="/cylindtrack.v1.TrackingService/ListSessions"} 2"#,
        &format!(r#"cylindtrack_build_info{{version="{}"}} 1"#, env!("CARGO_PKG_VERSION")),
    ] {
        assert!(text.contains(line), "missing {line}\n{text}");
    }
    assert!(text.contains("\nprocess_cpu_seconds_total "), "{text}");
    for name in ["process_resident_memory_bytes ", "process_open_fds "] {
        let value: f64 = text
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .unwrap_or_else(|| panic!("no {name}"))
            .trim()
            .parse()
            .unwrap();
        assert!(value > 0.0, "{name}{value}");
    }
    server.shutdown().await.unwrap();
}
