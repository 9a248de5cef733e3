//! The service as clients see it: a real server on 127.0.0.1:0, real gRPC
//! and HTTP clients.

mod http_common;

use cylindtrack::geometry::{BBox, ErpFrame};
use cylindtrack::service::config::ServiceConfig;
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, Server};
use cylindtrack::tracker::{Detection, Preset, Tracker};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use tonic::transport::Channel;

fn test_config() -> ServiceConfig {
    ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() }
}

async fn client(server: &Server) -> TrackingServiceClient<Channel> {
    TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap()
}

fn open(id: &str) -> pb::TrackRequest {
    pb::TrackRequest {
        kind: Some(track_request::Kind::Open(pb::SessionOpen {
            session_id: id.into(),
            width: 2048,
            height: 480,
            fps: 30.0,
            ..Default::default()
        })),
    }
}

fn scene(frame: u64) -> Vec<(f64, f64, f64, f64, f64)> {
    (0..5).map(|k| (100.0 + 300.0 * k as f64 + 4.0 * frame as f64, 100.0 + 20.0 * k as f64, 40.0, 100.0, 0.9)).collect()
}

fn frame_msg(frame: u64) -> pb::Frame {
    let items = scene(frame)
        .into_iter()
        .map(|(x, y, w, h, s)| pb::Detection {
            r#box: Some(pb::Box { x, y, w, h }),
            score: s,
            depth: Some(3.0),
            ..Default::default()
        })
        .collect();
    pb::Frame {
        frame_index: frame,
        input: Some(pb::frame::Input::Detections(pb::Detections { items })),
        ..Default::default()
    }
}

fn frame_req(frame: u64) -> pb::TrackRequest {
    pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame_msg(frame))) }
}

/// A stream whose requests the test feeds one by one.
struct Stream {
    tx: mpsc::Sender<pb::TrackRequest>,
    rx: tonic::Streaming<pb::TrackResponse>,
}

impl Stream {
    async fn open(c: &mut TrackingServiceClient<Channel>, first: pb::TrackRequest) -> Result<Stream, tonic::Status> {
        let (tx, rx) = mpsc::channel(16);
        tx.send(first).await.unwrap();
        let rx = c.track(ReceiverStream::new(rx)).await?.into_inner();
        Ok(Stream { tx, rx })
    }

    async fn call(&mut self, req: pb::TrackRequest) -> Result<pb::TrackResponse, tonic::Status> {
        self.tx.send(req).await.unwrap();
        self.rx.message().await.map(|m| m.expect("a response per frame"))
    }
}

async fn http_get(server: &Server, method: &str, path: &str, body: Option<&str>) -> (u16, String) {
    let (status, _, body) =
        http_common::request(server.http_addr, method, path, Some("application/json"), body.unwrap_or("")).await;
    (status, body)
}

#[tokio::test]
async fn stream_returns_exactly_what_the_library_tracker_computes() {
    let server = service::start(test_config()).await.unwrap();
    let mut c = client(&server).await;
    let mut stream = Stream::open(&mut c, open("robot-17/cam-0")).await.unwrap();
    let mut reference = Tracker::new(Preset::DEFAULT.config(), ErpFrame::new(2048.0, 480.0).unwrap(), 30.0).unwrap();
    for f in 1..=40 {
        let r = stream.call(frame_req(f)).await.unwrap();
        assert!(r.error.is_none(), "{:?}", r.error);
        assert_eq!(r.frame_index, f);
        let dets: Vec<Detection> = scene(f)
            .into_iter()
            .map(|(x, y, w, h, s)| Detection::new(BBox::new(x, y, w, h), s).with_depth(3.0))
            .collect();
        let expected = reference.step(f, &dets, None).unwrap();
        assert_eq!(r.tracks.len(), expected.tracks.len());
        for (got, want) in r.tracks.iter().zip(&expected.tracks) {
            assert_eq!(got.id, want.id);
            let b = got.r#box.unwrap();
            assert_eq!((b.x, b.y, b.w, b.h), (want.bbox.x, want.bbox.y, want.bbox.w, want.bbox.h));
            assert_eq!(got.theta, want.theta);
            assert_eq!(got.depth, want.depth);
        }
        assert!(r.timings.unwrap().server_us >= r.timings.unwrap().tracker_us);
    }
    drop(stream);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn session_rules_replay_gaps_lower_indices_and_in_band_errors() {
    let server = service::start(test_config()).await.unwrap();
    let mut c = client(&server).await;
    let mut s = Stream::open(&mut c, open("rules")).await.unwrap();
    let first = s.call(frame_req(1)).await.unwrap();
    let second = s.call(frame_req(2)).await.unwrap();
    // the same index again replays the cached answer
    let replay = s.call(frame_req(2)).await.unwrap();
    assert!(replay.replayed && replay.error.is_none());
    assert_eq!(replay.tracks, second.tracks);
    // a lower index is refused in-band, naming both indices
    let lower = s.call(frame_req(1)).await.unwrap();
    let e = lower.error.unwrap();
    assert_eq!(e.code, "FAILED_PRECONDITION");
    assert!(e.message.contains("frame_index 1") && e.message.contains("last frame 2"), "{}", e.message);
    // an invalid detection is answered in-band naming the field; the stream goes on
    let mut bad = frame_msg(3);
    if let Some(pb::frame::Input::Detections(d)) = &mut bad.input {
        d.items[2].score = 1.5;
    }
    let r = s.call(pb::TrackRequest { kind: Some(track_request::Kind::Frame(bad)) }).await.unwrap();
    let e = r.error.unwrap();
    assert_eq!(e.code, "INVALID_ARGUMENT");
    assert!(e.message.contains("detections[2].score"), "{}", e.message);
    // an image before a detector exists
    let image = pb::Frame {
        frame_index: 3,
        input: Some(pb::frame::Input::Image(pb::Image { format: 1, data: vec![0xff, 0xd8], width: 0, height: 0 })),
        ..Default::default()
    };
    let r = s.call(pb::TrackRequest { kind: Some(track_request::Kind::Frame(image)) }).await.unwrap();
    assert_eq!(r.error.unwrap().code, "FAILED_PRECONDITION");
    // a gap is predicted across; identities continue
    let gap = s.call(frame_req(6)).await.unwrap();
    assert!(gap.error.is_none());
    assert_eq!(
        gap.tracks.iter().map(|t| t.id).collect::<Vec<_>>(),
        first.tracks.iter().map(|t| t.id).collect::<Vec<_>>()
    );
    // a second stream attaches to the live session and continues it
    drop(s);
    let mut again = Stream::open(&mut c, open("rules")).await.unwrap();
    let cont = again.call(frame_req(7)).await.unwrap();
    assert!(cont.error.is_none());
    assert_eq!(
        cont.tracks.iter().map(|t| t.id).collect::<Vec<_>>(),
        first.tracks.iter().map(|t| t.id).collect::<Vec<_>>()
    );
    // a protocol violation ends the stream with a status
    let other = pb::TrackRequest {
        kind: Some(track_request::Kind::Open(pb::SessionOpen { session_id: "other".into(), ..Default::default() })),
    };
    let err = again.call(other).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    // the first message must be `open`
    let err = match Stream::open(&mut c, frame_req(1)).await {
        Err(e) => e,
        Ok(mut s) => s.rx.message().await.unwrap_err(),
    };
    assert_eq!(err.code(), Code::InvalidArgument);
    // attaching with another geometry is refused
    let mut wrong = open("rules");
    if let Some(track_request::Kind::Open(o)) = &mut wrong.kind {
        o.width = 1000;
    }
    let err = match Stream::open(&mut c, wrong).await {
        Err(e) => e,
        Ok(mut s) => s.rx.message().await.unwrap_err(),
    };
    assert_eq!(err.code(), Code::FailedPrecondition);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn half_close_delivers_every_outstanding_response_then_ends() {
    let server = service::start(test_config()).await.unwrap();
    let mut c = client(&server).await;
    let mut requests = vec![open("halfclose")];
    requests.extend((1..=25).map(frame_req));
    let mut rx = c.track(tokio_stream::iter(requests)).await.unwrap().into_inner();
    let mut got = Vec::new();
    while let Some(r) = rx.message().await.unwrap() {
        got.push(r.frame_index);
    }
    assert_eq!(got, (1..=25).collect::<Vec<_>>());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn unary_calls_return_statuses_and_manage_sessions() {
    let server = service::start(test_config()).await.unwrap();
    let mut c = client(&server).await;
    let missing = c.track_frame(pb::TrackFrameRequest { session_id: "nope".into(), frame: Some(frame_msg(1)) }).await;
    assert_eq!(missing.unwrap_err().code(), Code::NotFound);
    let open_msg = match open("unary").kind {
        Some(track_request::Kind::Open(o)) => o,
        _ => unreachable!(),
    };
    let created =
        c.create_session(pb::CreateSessionRequest { open: Some(open_msg.clone()) }).await.unwrap().into_inner();
    assert_eq!((created.width, created.preset.as_str()), (2048, "gated"), "no preset is the default preset");
    let r =
        c.track_frame(pb::TrackFrameRequest { session_id: "unary".into(), frame: Some(frame_msg(1)) }).await.unwrap();
    assert_eq!(r.into_inner().tracks.len(), 5);
    let mut bad = frame_msg(2);
    if let Some(pb::frame::Input::Detections(d)) = &mut bad.input {
        d.items[0].r#box = Some(pb::Box { x: 0.0, y: 0.0, w: -1.0, h: 10.0 });
    }
    let err = c.track_frame(pb::TrackFrameRequest { session_id: "unary".into(), frame: Some(bad) }).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("detections[0].w"));
    let got = c.get_session(pb::GetSessionRequest { session_id: "unary".into() }).await.unwrap().into_inner();
    assert_eq!((got.last_frame, got.frames), (Some(1), 1));
    let list = c.list_sessions(pb::ListSessionsRequest {}).await.unwrap().into_inner();
    assert_eq!(list.sessions.len(), 1);
    let bad_preset = pb::SessionOpen { session_id: "x".into(), preset: "nope".into(), ..open_msg.clone() };
    let err = c.create_session(pb::CreateSessionRequest { open: Some(bad_preset) }).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    let no_size = pb::SessionOpen { session_id: "y".into(), width: 0, ..open_msg };
    let err = c.create_session(pb::CreateSessionRequest { open: Some(no_size) }).await.unwrap_err();
    assert!(err.message().contains("width"));
    c.close_session(pb::CloseSessionRequest { session_id: "unary".into(), purge: false }).await.unwrap();
    let err = c.get_session(pb::GetSessionRequest { session_id: "unary".into() }).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn limits_answer_resource_exhausted_naming_the_limit() {
    let mut config = test_config();
    config.limits.max_sessions = 2;
    config.limits.max_detections_per_frame = 3;
    let server = service::start(config).await.unwrap();
    let mut c = client(&server).await;
    let mut a = Stream::open(&mut c, open("a")).await.unwrap();
    let _b = Stream::open(&mut c, open("b")).await.unwrap();
    let err = match Stream::open(&mut c, open("c")).await {
        Err(e) => e,
        Ok(mut s) => s.rx.message().await.unwrap_err(),
    };
    assert_eq!(err.code(), Code::ResourceExhausted);
    assert!(err.message().contains("limits.max_sessions"));
    let r = a.call(frame_req(1)).await.unwrap();
    let e = r.error.unwrap();
    assert_eq!(e.code, "RESOURCE_EXHAUSTED");
    assert!(e.message.contains("limits.max_detections_per_frame"));
    let (status, body) = http_get(&server, "GET", "/metrics", None).await;
    assert_eq!(status, 200);
    // The refused stream is a request's outcome, the refused frame a frame's.
    assert!(body.contains("cylindtrack_frame_errors_total{code=\"RESOURCE_EXHAUSTED\"} 1"), "{body}");
    let refused_stream = r#"cylindtrack_requests_total{code="RESOURCE_EXHAUSTED",door="grpc",method="/cylindtrack.v1.TrackingService/Track"} 1"#;
    assert!(body.contains(refused_stream), "{body}");
    drop((a, _b));
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn an_oversized_stream_message_is_resource_exhausted_naming_the_limit() {
    let mut config = test_config();
    config.limits.max_message_bytes = 4096;
    let server = service::start(config).await.unwrap();
    let mut c = client(&server).await;
    let mut s = Stream::open(&mut c, open("big")).await.unwrap();
    assert!(s.call(frame_req(1)).await.unwrap().error.is_none(), "a small frame passes");
    let image = pb::Image { format: pb::ImageFormat::Png as i32, data: vec![7; 64 * 1024], width: 0, height: 0 };
    let big = pb::TrackRequest {
        kind: Some(track_request::Kind::Frame(pb::Frame {
            frame_index: 2,
            input: Some(pb::frame::Input::Image(image)),
            ..Default::default()
        })),
    };
    let err = s.call(big).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    assert!(err.message().contains("limits.max_message_bytes (4096 bytes)"), "{}", err.message());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn health_and_reflection_answer_the_standard_way() {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus};
    let server = service::start(test_config()).await.unwrap();
    let channel = Channel::from_shared(format!("http://{}", server.grpc_addr)).unwrap().connect().await.unwrap();
    let mut health = HealthClient::new(channel.clone());
    for name in ["", "cylindtrack.v1.TrackingService"] {
        let r = health.check(HealthCheckRequest { service: name.into() }).await.unwrap().into_inner();
        assert_eq!(r.status, ServingStatus::Serving as i32, "{name:?}");
    }
    {
        use tonic_reflection::pb::v1::ServerReflectionRequest;
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
        let mut refl = ServerReflectionClient::new(channel.clone());
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut resp = refl.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
        let msg = resp.message().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else { panic!("list") };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        assert!(names.contains(&"cylindtrack.v1.TrackingService".to_string()), "{names:?}");
        assert!(names.contains(&"grpc.health.v1.Health".to_string()), "{names:?}");
    }
    {
        use tonic_reflection::pb::v1alpha::ServerReflectionRequest;
        use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
        let mut refl = ServerReflectionClient::new(channel);
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::FileContainingSymbol("cylindtrack.v1.TrackingService".into())),
        };
        let mut resp = refl.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
        assert!(resp.message().await.unwrap().unwrap().message_response.is_some());
    }
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn http_endpoints_follow_the_same_rules() {
    let server = service::start(test_config()).await.unwrap();
    assert_eq!(http_get(&server, "GET", "/healthz", None).await.0, 200);
    let (status, body) = http_get(&server, "GET", "/readyz", None).await;
    assert_eq!(status, 200, "{body}");
    assert!(body.contains("\"grpc\""));
    let create = r#"{"session_id":"robot-1/cam-0","width":2048,"height":480}"#;
    let (status, body) = http_get(&server, "POST", "/v1/sessions", Some(create)).await;
    assert_eq!(status, 200, "{body}");
    let frame = |f: u64| {
        let dets: Vec<String> = scene(f)
            .into_iter()
            .map(|(x, y, w, h, s)| format!(r#"{{"box":{{"x":{x},"y":{y},"w":{w},"h":{h}}},"score":{s}}}"#))
            .collect();
        format!(r#"{{"frame_index":{f},"detections":[{}]}}"#, dets.join(","))
    };
    let path = "/v1/sessions/robot-1%2Fcam-0/frames";
    let (status, body) = http_get(&server, "POST", path, Some(&frame(1))).await;
    assert_eq!(status, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["tracks"].as_array().unwrap().len(), 5);
    let (status, body) = http_get(&server, "POST", path, Some(&frame(2))).await;
    assert_eq!(status, 200, "{body}");
    let (status, body) = http_get(&server, "POST", path, Some(&frame(1))).await;
    assert_eq!(status, 409);
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["code"], "FAILED_PRECONDITION");
    let bad = r#"{"frame_index":3,"detections":[{"box":{"x":1,"y":1,"w":1,"h":1},"score":2}]}"#;
    let (status, body) = http_get(&server, "POST", path, Some(bad)).await;
    assert_eq!(status, 400);
    assert!(body.contains("detections[0].score"), "{body}");
    let (status, body) = http_get(&server, "GET", "/v1/sessions", None).await;
    assert_eq!(status, 200);
    assert!(body.contains("robot-1/cam-0"));
    let (status, body) = http_get(&server, "GET", "/v1/sessions/robot-1%2Fcam-0", None).await;
    assert_eq!(status, 200);
    assert_eq!(serde_json::from_str::<serde_json::Value>(&body).unwrap()["frames"], 2);
    let (status, body) = http_get(&server, "GET", "/metrics", None).await;
    assert_eq!(status, 200);
    assert!(body.contains("cylindtrack_frames_total 2"), "{body}");
    assert!(body.contains("cylindtrack_active_sessions 1"));
    assert!(body.contains("cylindtrack_tracker_step_seconds_count 2"));
    assert!(body.contains("cylindtrack_frame_errors_total{code=\"INVALID_ARGUMENT\"} 1"));
    let (status, body) = http_get(&server, "GET", "/openapi.json", None).await;
    assert_eq!(status, 200);
    let spec: serde_json::Value = serde_json::from_str(&body).unwrap();
    for p in ["/healthz", "/readyz", "/metrics", "/v1/sessions", "/v1/sessions/{id}", "/v1/sessions/{id}/frames"] {
        assert!(spec["paths"].get(p).is_some(), "openapi lacks {p}");
    }
    assert_eq!(http_get(&server, "DELETE", "/v1/sessions/robot-1%2Fcam-0", None).await.0, 204);
    assert_eq!(http_get(&server, "GET", "/v1/sessions/robot-1%2Fcam-0", None).await.0, 404);
    assert_eq!(http_get(&server, "POST", path, Some(&frame(3))).await.0, 404);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn idle_sessions_are_evicted_but_not_while_a_stream_is_attached() {
    let mut config = test_config();
    config.sessions.idle_timeout_secs = 0.2;
    config.sessions.sweep_interval_secs = 0.05;
    let server = service::start(config).await.unwrap();
    let mut c = client(&server).await;
    let mut attached = Stream::open(&mut c, open("attached")).await.unwrap();
    attached.call(frame_req(1)).await.unwrap();
    let open_msg = match open("idle").kind {
        Some(track_request::Kind::Open(o)) => o,
        _ => unreachable!(),
    };
    c.create_session(pb::CreateSessionRequest { open: Some(open_msg) }).await.unwrap();
    tokio::time::sleep(Duration::from_millis(600)).await;
    let list = c.list_sessions(pb::ListSessionsRequest {}).await.unwrap().into_inner();
    let names: Vec<String> = list.sessions.into_iter().map(|s| s.session_id).collect();
    assert_eq!(names, vec!["attached".to_string()]);
    assert!(attached.call(frame_req(2)).await.unwrap().error.is_none());
    let (_, metrics) = http_get(&server, "GET", "/metrics", None).await;
    assert!(metrics.contains("cylindtrack_sessions_evicted_total 1"), "{metrics}");
    drop(attached);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn shutdown_drains_flips_health_refuses_new_sessions_then_closes_streams_unavailable() {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus};
    let mut config = test_config();
    config.drain_timeout_secs = 1.0;
    let server = service::start(config).await.unwrap();
    let http_addr = server.http_addr;
    let channel = Channel::from_shared(format!("http://{}", server.grpc_addr)).unwrap().connect().await.unwrap();
    let mut c = TrackingServiceClient::new(channel.clone());
    let mut s = Stream::open(&mut c, open("draining")).await.unwrap();
    s.call(frame_req(1)).await.unwrap();
    let shutdown = tokio::spawn(server.shutdown());
    tokio::time::sleep(Duration::from_millis(150)).await;
    // health flips; readiness says so too
    let r = HealthClient::new(channel.clone()).check(HealthCheckRequest { service: String::new() }).await.unwrap();
    assert_eq!(r.into_inner().status, ServingStatus::NotServing as i32);
    let (status, _, body) = http_common::request(http_addr, "GET", "/readyz", None, "").await;
    assert_eq!(status, 503, "{body}");
    // new sessions are refused, the open stream still tracks
    let err = match Stream::open(&mut c, open("late")).await {
        Err(e) => e,
        Ok(mut s) => s.rx.message().await.unwrap_err(),
    };
    assert_eq!(err.code(), Code::Unavailable);
    assert!(s.call(frame_req(2)).await.unwrap().error.is_none());
    // after the drain timeout the stream is closed with UNAVAILABLE
    let end = tokio::time::timeout(Duration::from_secs(5), s.rx.message()).await.unwrap();
    assert_eq!(end.unwrap_err().code(), Code::Unavailable);
    tokio::time::timeout(Duration::from_secs(10), shutdown).await.unwrap().unwrap().unwrap();
}
