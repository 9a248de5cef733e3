//! What no input may do to the service: put a non-finite number into a
//! session's state, make a session id unusable, end a stream with OK while
//! frames go unanswered, or get an error that speaks Rust or protobuf
//! instead of the API. Each test here failed before its fix.

mod http_common;

use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, Server, config::ServiceConfig};
use http_common::json as http;
use prost::Message;
use std::path::Path;
use tokio_stream::StreamExt;
use tonic::Code;
use tonic::transport::Channel;

fn memory_config() -> ServiceConfig {
    ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() }
}

fn sqlite_config(dir: &Path) -> ServiceConfig {
    let mut config = memory_config();
    config.store.url = format!("sqlite://{}", dir.join("store.db").display());
    config.store.checkpoint_every = 1;
    config
}

async fn grpc(server: &Server) -> TrackingServiceClient<Channel> {
    TrackingServiceClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap()
        .max_decoding_message_size(1 << 26)
}

fn open(id: &str, width: u32, fps: f64) -> pb::SessionOpen {
    pb::SessionOpen { session_id: id.into(), width, height: 1024, fps, ..Default::default() }
}

fn detection(x: f64, y: f64, w: f64, h: f64, depth: Option<f64>) -> pb::Detection {
    pb::Detection { r#box: Some(pb::Box { x, y, w, h }), score: 0.9, depth, ..Default::default() }
}

fn frame(index: u64, detections: Vec<pb::Detection>) -> pb::Frame {
    pb::Frame {
        frame_index: index,
        input: Some(pb::frame::Input::Detections(pb::Detections { items: detections })),
        ..Default::default()
    }
}

/// Every number a track answers with, over JSON (where a NaN would be `null`).
fn assert_finite_tracks(v: &serde_json::Value) {
    let tracks = v["tracks"].as_array().unwrap_or_else(|| panic!("no tracks in {v}"));
    for t in tracks {
        for key in ["theta", "theta_velocity", "y_center", "aspect", "height", "score"] {
            assert!(t[key].as_f64().is_some_and(f64::is_finite), "{key} of {t}");
        }
        for key in ["x", "y", "w", "h"] {
            assert!(t["box"][key].as_f64().is_some_and(f64::is_finite), "box.{key} of {t}");
        }
        for key in ["depth", "depth_velocity", "ground_x", "ground_z"] {
            assert!(t[key].is_null() == t["observed_depth"].is_null(), "{key} of {t}");
            assert!(t[key].is_null() || t[key].as_f64().is_some_and(f64::is_finite), "{key} of {t}");
        }
    }
}

/// Values beyond what the geometry allows are refused at the edge with the
/// field named, on both doors; values at the bounds are accepted, keep the
/// state finite, checkpoint, and resume after a restart.
#[tokio::test]
async fn no_accepted_input_makes_the_state_non_finite() {
    let dir = tempfile::tempdir().unwrap();
    let server = service::start(sqlite_config(dir.path())).await.unwrap();
    let mut c = grpc(&server).await;
    c.create_session(pb::CreateSessionRequest { open: Some(open("edge", 2048, 0.0)) }).await.unwrap();
    // With a store too, a non-finite fps is the caller's error (and writes nothing).
    for fps in [f64::NAN, f64::INFINITY] {
        let e = c.create_session(pb::CreateSessionRequest { open: Some(open("nan", 2048, fps)) }).await.unwrap_err();
        assert!(e.code() == Code::InvalidArgument && e.message().contains("fps"), "{fps}: {e:?}");
    }
    assert_eq!(http(&server, "GET", "/v1/sessions/nan", "").await.0, 404);
    let refused = [
        (detection(10.0, 10.0, 40.0, 1e308, None), "detections[0].h"),
        (detection(10.0, 10.0, 40.0, 100.0, Some(1e308)), "detections[0].depth"),
        (detection(10.0, 10.0, 40.0, 100.0, Some(-1e308)), "detections[0].depth"),
        (detection(10.0, 10.0, 40.0, 100.0, Some(-1.0)), "detections[0].depth"),
        (detection(1e308, 10.0, 40.0, 100.0, None), "detections[0].x"),
        (detection(10.0, -1e308, 40.0, 100.0, None), "detections[0].y"),
        (detection(10.0, 10.0, 4096.0, 100.0, None), "detections[0].w"),
    ];
    for (d, field) in refused {
        let e = c
            .track_frame(pb::TrackFrameRequest { session_id: "edge".into(), frame: Some(frame(1, vec![d])) })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(e.message().contains(field), "{field}: {}", e.message());
    }
    let mut yawing = frame(1, vec![]);
    yawing.ego_yaw = Some(1e308);
    let e = c.track_frame(pb::TrackFrameRequest { session_id: "edge".into(), frame: Some(yawing) }).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("ego_yaw"), "{e:?}");
    let e = c
        .track_frame(pb::TrackFrameRequest { session_id: "edge".into(), frame: Some(frame(1 << 63, vec![])) })
        .await
        .unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("frame_index"), "{e:?}");
    // The same over HTTP.
    let body = r#"{"frame_index":1,"detections":[{"box":{"x":1,"y":1,"w":40,"h":1e308},"score":0.9}]}"#;
    let (status, v) = http(&server, "POST", "/v1/sessions/edge/frames", body).await;
    assert_eq!((status, v["code"].as_str()), (400, Some("INVALID_ARGUMENT")), "{v}");
    assert!(v["message"].as_str().unwrap().contains("detections[0].h"), "{v}");

    // At the bounds, with gaps up to the top of the index range: accepted,
    // finite, stored.
    let at_bounds = || {
        vec![
            detection(-2048.0, -1024.0, 2048.0, 2048.0, Some(1e7)),
            detection(4096.0, 2048.0, 1e-3, 1e-3, Some(0.0)),
            detection(2000.0, 500.0, 100.0, 200.0, Some(3.0)),
        ]
    };
    let top = i64::MAX as u64;
    for index in [0, 1, 2, 1 << 40, (1 << 62) + 7, top - 1, top] {
        let mut f = frame(index, at_bounds());
        f.ego_yaw = Some(if index % 2 == 0 { std::f64::consts::TAU } else { -std::f64::consts::TAU });
        c.track_frame(pb::TrackFrameRequest { session_id: "edge".into(), frame: Some(f) }).await.unwrap();
        let (status, v) =
            http(&server, "POST", "/v1/sessions/edge/frames", &format!(r#"{{"frame_index":{index}}}"#)).await;
        assert_eq!(status, 200, "the last frame again is a replay: {v}");
        assert_finite_tracks(&v);
    }
    // The top index is stored like any other (the writer commits in the
    // background: wait for it).
    let mut stored: Vec<u64> = Vec::new();
    for _ in 0..100 {
        let path = format!("/v1/sessions/edge/tracks?from_frame={}", top - 1);
        let (status, history) = http(&server, "GET", &path, "").await;
        assert_eq!(status, 200, "{history}");
        stored = history["frames"].as_array().unwrap().iter().map(|f| f["frame_index"].as_u64().unwrap()).collect();
        if stored.len() == 2 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert_eq!(stored, [top - 1, top]);
    server.shutdown().await.unwrap();

    // Resumed from its checkpoint at the top index, it answers a replay.
    let server = service::start(sqlite_config(dir.path())).await.unwrap();
    let (status, v) = http(&server, "POST", "/v1/sessions", r#"{"session_id":"edge","width":0,"height":0}"#).await;
    assert_eq!((status, v["last_frame"].as_u64()), (200, Some(top)), "{v}");
    let (status, v) = http(&server, "POST", "/v1/sessions/edge/frames", &format!(r#"{{"frame_index":{top}}}"#)).await;
    assert_eq!((status, v["replayed"].as_bool()), (200, Some(true)), "{v}");
    assert_finite_tracks(&v);
    let (status, v) = http(&server, "DELETE", "/v1/sessions/edge?purge=true", "").await;
    assert_eq!(status, 204, "{v}");
    server.shutdown().await.unwrap();
}

/// A session whose stored checkpoint cannot be read (written by a build
/// that stored a NaN as `null`) stays visible and deletable, and its attach
/// says how to get the id back.
#[tokio::test]
async fn an_unreadable_checkpoint_does_not_kill_the_id() {
    let dir = tempfile::tempdir().unwrap();
    let server = service::start(sqlite_config(dir.path())).await.unwrap();
    assert_eq!(
        http(&server, "POST", "/v1/sessions", r#"{"session_id":"dead","width":2048,"height":1024}"#).await.0,
        200
    );
    let body = r#"{"frame_index":3,"detections":[{"box":{"x":10,"y":10,"w":40,"h":100},"score":0.9,"depth":2}]}"#;
    assert_eq!(http(&server, "POST", "/v1/sessions/dead/frames", body).await.0, 200);
    server.shutdown().await.unwrap();
    {
        use sqlx::ConnectOptions;
        let url = format!("sqlite://{}", dir.path().join("store.db").display());
        let mut conn = url.parse::<sqlx::sqlite::SqliteConnectOptions>().unwrap().connect().await.unwrap();
        let changed = sqlx::query("UPDATE checkpoints SET state = replace(state, '\"fps\":30.0', '\"fps\":null')")
            .execute(&mut conn)
            .await
            .unwrap()
            .rows_affected();
        assert!(changed >= 1, "a checkpoint to damage");
    }
    let server = service::start(sqlite_config(dir.path())).await.unwrap();
    let (status, v) = http(&server, "GET", "/v1/sessions/dead", "").await;
    assert_eq!((status, v["status"].as_str()), (200, Some("stored")), "{v}");
    let mut c = grpc(&server).await;
    let got = c.get_session(pb::GetSessionRequest { session_id: "dead".into() }).await.unwrap().into_inner();
    assert_eq!(got.last_frame, Some(3));
    let e = c.create_session(pb::CreateSessionRequest { open: Some(open("dead", 0, 0.0)) }).await.unwrap_err();
    assert!(e.message().contains("unreadable") && e.message().contains("purge"), "says the way out: {e:?}");
    c.close_session(pb::CloseSessionRequest { session_id: "dead".into(), purge: true }).await.unwrap();
    assert_eq!(http(&server, "GET", "/v1/sessions/dead", "").await.0, 404);
    let (status, v) =
        http(&server, "POST", "/v1/sessions", r#"{"session_id":"dead","width":2048,"height":1024}"#).await;
    assert_eq!((status, v["status"].as_str(), v["last_frame"].as_u64()), (200, Some("active"), None), "{v}");
    server.shutdown().await.unwrap();
}

/// A codec that sends raw bytes as messages and reads `TrackResponse`s, so a
/// test can put an undecodable message into a stream or a unary call.
#[derive(Clone, Default)]
struct RawCodec;

struct RawEncoder;
struct ResponseDecoder;

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        use bytes::BufMut;
        dst.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for ResponseDecoder {
    type Item = pb::TrackResponse;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<pb::TrackResponse>, tonic::Status> {
        pb::TrackResponse::decode(src).map(Some).map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = pb::TrackResponse;
    type Encoder = RawEncoder;
    type Decoder = ResponseDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> ResponseDecoder {
        ResponseDecoder
    }
}

fn encoded(kind: track_request::Kind) -> Vec<u8> {
    pb::TrackRequest { kind: Some(kind) }.encode_to_vec()
}

/// Bytes that are no `TrackRequest`: field 2 (`frame`) as a length-delimited
/// message whose inner field 1 (`frame_index`, a varint) has the wire type
/// of a fixed64.
fn undecodable() -> Vec<u8> {
    vec![0x12, 0x02, 0x09, 0x01]
}

fn assert_speaks_the_api(message: &str) {
    for word in ["Protobuf", "prost", "TrackRequest.kind", "Frame.", "f64", "u64", "struct "] {
        assert!(!message.contains(word), "{word:?} in {message:?}");
    }
}

/// An undecodable message in the middle of a stream ends it with
/// INVALID_ARGUMENT after the good frames' answers, never with OK.
#[tokio::test]
async fn an_undecodable_message_ends_the_stream_with_invalid_argument() {
    let server = service::start(memory_config()).await.unwrap();
    let channel = Channel::from_shared(format!("http://{}", server.grpc_addr)).unwrap().connect().await.unwrap();
    let mut client = tonic::client::Grpc::new(channel);
    client.ready().await.unwrap();
    let messages = vec![
        encoded(track_request::Kind::Open(open("s", 2048, 0.0))),
        encoded(track_request::Kind::Frame(frame(1, vec![detection(10.0, 10.0, 40.0, 100.0, None)]))),
        encoded(track_request::Kind::Frame(frame(2, vec![detection(12.0, 10.0, 40.0, 100.0, None)]))),
        undecodable(),
        encoded(track_request::Kind::Frame(frame(3, vec![detection(14.0, 10.0, 40.0, 100.0, None)]))),
    ];
    let path = http::uri::PathAndQuery::from_static("/cylindtrack.v1.TrackingService/Track");
    let response = client.streaming(tonic::Request::new(tokio_stream::iter(messages)), path, RawCodec).await.unwrap();
    let mut inbound = response.into_inner();
    let mut answered = Vec::new();
    let end = loop {
        match inbound.next().await {
            Some(Ok(r)) => answered.push(r.frame_index),
            Some(Err(status)) => break status,
            None => panic!("the stream ended with OK after frames {answered:?}"),
        }
    };
    assert_eq!(answered, [1, 2]);
    assert_eq!(end.code(), Code::InvalidArgument, "{end:?}");
    assert!(end.message().contains("after frame_index 2") && end.message().contains("invalid wire type"), "{end:?}");
    assert_speaks_the_api(end.message());

    // The unary call says the same, and over the size limit names the limit.
    let mut c = grpc(&server).await;
    c.create_session(pb::CreateSessionRequest { open: Some(open("u", 2048, 0.0)) }).await.unwrap();
    let channel = Channel::from_shared(format!("http://{}", server.grpc_addr)).unwrap().connect().await.unwrap();
    let mut raw = tonic::client::Grpc::new(channel);
    raw.ready().await.unwrap();
    let path = http::uri::PathAndQuery::from_static("/cylindtrack.v1.TrackingService/TrackFrame");
    // TrackFrameRequest field 2 (`frame`) holding the same bad bytes.
    let bad = vec![0x12, 0x02, 0x08, 0x80];
    let e = raw.unary(tonic::Request::new(bad), path, RawCodec).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert_speaks_the_api(e.message());
    let limit = memory_config().limits.max_message_bytes;
    let big = pb::TrackFrameRequest {
        session_id: "u".into(),
        frame: Some(frame(
            1,
            vec![pb::Detection { embedding: vec![0.5; limit / 4 + 16], ..detection(1.0, 1.0, 4.0, 4.0, None) }],
        )),
    };
    let e = c.track_frame(big).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("limits.max_message_bytes"), "{e:?}");
    server.shutdown().await.unwrap();
}

/// Errors speak the API and stay small whatever the input: a 1 MB setting
/// value, a NaN or infinite fps, a JSON value of the wrong type.
#[tokio::test]
async fn errors_are_bounded_and_in_the_apis_words() {
    let server = service::start(memory_config()).await.unwrap();
    let mut c = grpc(&server).await;
    let mut huge = open("s", 2048, 0.0);
    huge.settings.insert("lambda_z".into(), "x".repeat(1 << 20));
    let e = c.create_session(pb::CreateSessionRequest { open: Some(huge) }).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{}", &e.message()[..200.min(e.message().len())]);
    assert!(e.message().len() < 600 && e.message().contains("lambda_z"), "{}", e.message());
    assert!(e.message().contains("expected a number"), "{}", e.message());
    assert_speaks_the_api(e.message());
    let mut huge = open("s", 2048, 0.0);
    huge.settings.insert("y".repeat(1 << 20), "1".into());
    let e = c.create_session(pb::CreateSessionRequest { open: Some(huge) }).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().len() < 2048, "{}", e.message().len());
    let e = c
        .create_session(pb::CreateSessionRequest {
            open: Some(pb::SessionOpen { preset: "p".repeat(1 << 20), ..open("s", 2048, 0.0) }),
        })
        .await
        .unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().len() < 600, "{}", e.message().len());
    for fps in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -3.0, 1e12] {
        let e = c.create_session(pb::CreateSessionRequest { open: Some(open("f", 2048, fps)) }).await.unwrap_err();
        assert!(e.code() == Code::InvalidArgument && e.message().contains("fps"), "{fps}: {e:?}");
    }
    let e = c.create_session(pb::CreateSessionRequest { open: Some(open("w", 1 << 20, 0.0)) }).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("width"), "{e:?}");

    let (status, v) = http(&server, "POST", "/v1/sessions", r#"{"session_id":"j","width":"wide","height":480}"#).await;
    assert_eq!(status, 400, "{v}");
    let message = v["message"].as_str().unwrap();
    assert!(message.contains("width") && message.contains("a non-negative integer"), "{v}");
    assert_speaks_the_api(message);
    let long = format!(r#"{{"session_id":"j","width":2048,"height":480,"preset":{}}}"#, "[1,".repeat(100_000));
    let (status, v) = http(&server, "POST", "/v1/sessions", &long).await;
    assert!(status == 400 && v.to_string().len() < 1024, "{status} {}", v.to_string().len());
    server.shutdown().await.unwrap();
}

/// Attaching with another preset, other settings or another fps is refused
/// like another geometry; leaving them out attaches.
#[tokio::test]
async fn a_reattach_may_not_change_the_tracker() {
    let server = service::start(memory_config()).await.unwrap();
    let mut c = grpc(&server).await;
    let mut first = open("t", 2048, 10.0);
    first.preset = "bytetrack".into();
    first.settings.insert("tau_match".into(), "0.7".into());
    c.create_session(pb::CreateSessionRequest { open: Some(first.clone()) }).await.unwrap();
    c.create_session(pb::CreateSessionRequest { open: Some(first.clone()) }).await.unwrap();
    c.create_session(pb::CreateSessionRequest { open: Some(open("t", 0, 0.0)) }).await.unwrap();
    let other_preset = pb::SessionOpen { preset: "cylindtrack".into(), ..first.clone() };
    let mut other_settings = first.clone();
    other_settings.settings.insert("tau_match".into(), "0.9".into());
    let other_fps = pb::SessionOpen { fps: 30.0, ..first.clone() };
    for (request, what) in [(other_preset, "preset"), (other_settings, "settings"), (other_fps, "fps")] {
        let e = c.create_session(pb::CreateSessionRequest { open: Some(request) }).await.unwrap_err();
        assert!(e.code() == Code::FailedPrecondition && e.message().contains(what), "{what}: {e:?}");
    }
    let (status, v) =
        http(&server, "POST", "/v1/sessions", r#"{"session_id":"t","width":2048,"height":1024,"preset":"deptr"}"#)
            .await;
    assert_eq!((status, v["code"].as_str()), (409, Some("FAILED_PRECONDITION")), "{v}");
    let (_, v) = http(&server, "GET", "/v1/sessions/t", "").await;
    assert_eq!((v["preset"].as_str(), v["fps"].as_f64()), (Some("bytetrack"), Some(10.0)), "unchanged: {v}");
    server.shutdown().await.unwrap();
}
