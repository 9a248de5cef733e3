//! The events on NATS JetStream, against the NATS server on 127.0.0.1:4222
//! (`.ci/run` starts it): every answered frame once per frame index, the
//! session changes, the documented subjects and de-duplication key, and a
//! bus that is down never holding a frame back.

#[macro_use]
mod tiers;

mod http_common;

use async_nats::jetstream::{self, consumer};
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, config::ServiceConfig};
use futures_util::StreamExt;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

const NATS: &str = "nats://127.0.0.1:4222";

/// Fails naming NATS and what to do when no server with JetStream answers:
/// without this check the first test's failure is a count that never says
/// why nothing arrived.
fn require_jetstream() {
    use std::io::BufRead;
    let addr: std::net::SocketAddr = NATS.trim_start_matches("nats://").parse().unwrap();
    let help = "start it (`nats-server -a 127.0.0.1 -p 4222 -js`; `.ci/run` does) or run `make doctor`";
    let stream = std::net::TcpStream::connect_timeout(&addr, Duration::from_secs(2))
        .unwrap_or_else(|e| panic!("NATS with JetStream is not answering on {addr} ({e}): {help}"));
    stream.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    // The server's first line is INFO {...}, with "jetstream":true when it is on.
    let mut info = String::new();
    let _ = std::io::BufReader::new(stream).read_line(&mut info);
    assert!(
        info.contains("\"jetstream\":true"),
        "NATS on {addr} answers without JetStream (its first line: {}): {help}",
        info.trim()
    );
}

fn unique(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos();
    format!("{prefix}{}{nanos}", std::process::id())
}

fn config(prefix: &str, stream: &str) -> ServiceConfig {
    let mut c =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    c.nats.url = NATS.into();
    c.nats.subject_prefix = prefix.into();
    c.nats.stream = stream.into();
    c
}

fn frame(k: u64) -> pb::TrackRequest {
    let items = (0..3)
        .map(|i| pb::Detection {
            r#box: Some(pb::Box { x: 100.0 + 600.0 * i as f64 + 2.0 * k as f64, y: 120.0, w: 30.0, h: 90.0 }),
            score: 0.9,
            depth: Some(3.0),
            ..Default::default()
        })
        .collect();
    pb::TrackRequest {
        kind: Some(track_request::Kind::Frame(pb::Frame {
            frame_index: k,
            pose: Some(pb::Pose { x: 1.0, y: 2.0, yaw: 0.1 }),
            input: Some(pb::frame::Input::Detections(pb::Detections { items })),
            ..Default::default()
        })),
    }
}

async fn feed(server: &service::Server, id: &str, frames: u64) -> Vec<pb::TrackResponse> {
    let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let (tx, rx) = mpsc::channel(8);
    let open = pb::SessionOpen { session_id: id.into(), width: 2048, height: 480, ..Default::default() };
    tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await.unwrap();
    let mut answers = client.track(ReceiverStream::new(rx)).await.unwrap().into_inner();
    let mut out = Vec::new();
    for k in 1..=frames {
        tx.send(frame(k)).await.unwrap();
        let r = answers.message().await.unwrap().unwrap();
        assert!(r.error.is_none(), "{:?}", r.error);
        out.push(r);
    }
    out
}

async fn metric(server: &service::Server, name: &str) -> f64 {
    server
        .manager
        .metrics()
        .render()
        .lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no metric {name}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_frame_and_session_change_reaches_jetstream_once_under_the_documented_subjects() {
    needs!("events_nats", Nats);
    require_jetstream();
    let (prefix, stream_name) = (unique("cttest"), unique("CTTEST"));
    let server = service::start(config(&prefix, &stream_name)).await.unwrap();
    let answers = feed(&server, "robot-7/cam.0", 40).await;
    let created = r#"{"session_id":"other","width":2048,"height":480}"#;
    assert_eq!(http(&server, "POST", "/v1/sessions", created).await, 200);
    assert_eq!(http(&server, "DELETE", "/v1/sessions/other", "").await, 204);
    for _ in 0..200 {
        if metric(&server, "cylindtrack_nats_published_total").await >= 43.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(metric(&server, "cylindtrack_nats_published_total").await, 43.0, "40 frames and 3 changes");
    assert_eq!(metric(&server, "cylindtrack_nats_dropped_total{reason=\"queue_full\"}").await, 0.0);

    let client = async_nats::connect(NATS).await.unwrap();
    let js = jetstream::new(client);
    let stream = js.get_stream(&stream_name).await.unwrap();
    let consumer = stream
        .create_consumer(consumer::pull::Config { deliver_policy: consumer::DeliverPolicy::All, ..Default::default() })
        .await
        .unwrap();
    let mut messages = consumer.fetch().max_messages(100).expires(Duration::from_secs(2)).messages().await.unwrap();
    let (mut frames, mut changes) = (Vec::new(), Vec::new());
    while let Some(Ok(m)) = messages.next().await {
        let id = m.headers.as_ref().and_then(|h| h.get("Nats-Msg-Id")).map(|v| v.to_string()).unwrap_or_default();
        let v: serde_json::Value = serde_json::from_slice(&m.payload).unwrap();
        if m.subject.ends_with(".frames") {
            // `.` and `/` are not token characters: percent-encoded.
            assert_eq!(m.subject.as_str(), format!("{prefix}.default.robot-7%2Fcam%2E0.frames"));
            assert!(
                // Ids escaped as subject tokens are: a `/` inside an id
                // cannot make two events' ids equal.
                id.starts_with("default/robot-7%2Fcam%2E0/") && id.ends_with(&format!("/{}", v["frame_index"])),
                "{id}"
            );
            frames.push(v);
        } else {
            assert_eq!(m.subject.as_str(), format!("{prefix}.default.sessions"));
            changes.push(format!("{}:{}", v["kind"].as_str().unwrap(), v["session_id"].as_str().unwrap()));
        }
        m.ack().await.unwrap();
    }
    assert_eq!(changes, ["opened:robot-7/cam.0", "opened:other", "closed:other"]);
    assert_eq!(frames.len(), answers.len());
    for (v, r) in frames.iter().zip(&answers) {
        assert_eq!(v["frame_index"].as_u64(), Some(r.frame_index));
        let ids: Vec<u64> = v["tracks"].as_array().unwrap().iter().map(|t| t["id"].as_u64().unwrap()).collect();
        assert_eq!(ids, r.tracks.iter().map(|t| t.id).collect::<Vec<_>>());
        let placed = v["tracks"].as_array().unwrap().iter().all(|t| t["map"]["x"].is_f64());
        assert!(placed || r.tracks.is_empty(), "frames with a pose carry map positions: {v}");
        assert_eq!(v["pose"]["yaw"].as_f64(), Some(0.1));
    }
    // A copy sent again under the same id is dropped by JetStream: what
    // makes a re-send after a lost ack harmless.
    let first = frames[0]["frame_index"].as_u64().unwrap();
    let mut headers = async_nats::HeaderMap::new();
    // Sequence 1 is the session's opening; 2 its first frame.
    let stored = stream.get_raw_message(2).await.unwrap();
    let original_id = stored.headers.get("Nats-Msg-Id").unwrap().to_string();
    assert!(original_id.ends_with(&format!("/{first}")), "{original_id}");
    headers.insert("Nats-Msg-Id", original_id.as_str());
    let ack =
        js.publish_with_headers(stored.subject.clone(), headers, stored.payload.clone()).await.unwrap().await.unwrap();
    assert!(ack.duplicate, "a re-sent frame is recognised as a duplicate");
    server.shutdown().await.unwrap();
    js.delete_stream(&stream_name).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bus_that_is_down_never_holds_a_frame_back() {
    // Nothing listens on port 9: every frame is answered, events queue up
    // to the bound and the rest are counted as dropped.
    let mut c = config(&unique("cttest"), &unique("CTTEST"));
    c.nats.url = "nats://127.0.0.1:9".into();
    c.nats.queue = 16;
    let server = service::start(c).await.unwrap();
    let answers = feed(&server, "offline", 60).await;
    assert_eq!(answers.len(), 60);
    assert_eq!(metric(&server, "cylindtrack_nats_published_total").await, 0.0);
    let queued = metric(&server, "cylindtrack_nats_queue_depth").await;
    let dropped = metric(&server, "cylindtrack_nats_dropped_total{reason=\"queue_full\"}").await;
    assert_eq!(queued, 16.0, "the queue holds its bound");
    assert_eq!(queued + dropped, 61.0, "60 frames and the session's opening, queued or counted");
    let (status, ready) = http_common::json(&server, "GET", "/readyz", "").await;
    assert_eq!(status, 200, "a bus outage keeps the replica in rotation: {ready}");
    assert_eq!(ready["degraded"], true, "{ready}");
    assert!(ready["components"]["bus"].as_str().unwrap().contains("not connected"), "{ready}");
    tokio::time::timeout(Duration::from_secs(60), server.shutdown()).await.expect("shutdown ends").unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bus_that_is_down_holds_at_most_queue_bytes_of_events() {
    // The count bound alone let a few frames of thousands of tracks hold a
    // gigabyte while the bus was away; the byte bound holds too.
    let mut c = config(&unique("cttest"), &unique("CTTEST"));
    c.nats.url = "nats://127.0.0.1:9".into();
    c.nats.queue = 65_536;
    c.nats.queue_bytes = 4096;
    let server = service::start(c).await.unwrap();
    let answers = feed(&server, "offline-bytes", 60).await;
    assert_eq!(answers.len(), 60);
    let queued = metric(&server, "cylindtrack_nats_queue_depth").await;
    let dropped = metric(&server, "cylindtrack_nats_dropped_total{reason=\"queue_full\"}").await;
    // Every event is estimated at 256 bytes or more.
    assert!((1.0..=16.0).contains(&queued), "queued {queued}");
    assert_eq!(queued + dropped, 61.0, "60 frames and the session's opening, queued or counted");
    tokio::time::timeout(Duration::from_secs(60), server.shutdown()).await.expect("shutdown ends").unwrap();
}

async fn http(server: &service::Server, method: &str, path: &str, body: &str) -> u16 {
    http_common::request_with(server.http_addr, method, path, &["content-type: application/json"], body).await.0
}

/// One frame whose event is over the server's `max_payload` (1 MiB by
/// default): 4 096 people side by side in a 65536x4096 panorama. Before,
/// the publisher sent it again forever and no other event was published.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_event_over_the_bus_limit_is_capped_and_every_other_event_still_publishes() {
    needs!("events_nats", Nats);
    require_jetstream();
    let (prefix, stream_name) = (unique("cttest"), unique("CTTEST"));
    let server = service::start(config(&prefix, &stream_name)).await.unwrap();
    let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let open = pb::SessionOpen { session_id: "wide".into(), width: 65536, height: 4096, ..Default::default() };
    client.create_session(pb::CreateSessionRequest { open: Some(open) }).await.unwrap();
    let items = (0..4096)
        .map(|i| pb::Detection {
            r#box: Some(pb::Box { x: 16.0 * i as f64, y: 1000.0, w: 10.0, h: 100.0 }),
            score: 0.9,
            ..Default::default()
        })
        .collect();
    let wide = pb::Frame {
        frame_index: 1,
        input: Some(pb::frame::Input::Detections(pb::Detections { items })),
        ..Default::default()
    };
    let answer = client
        .track_frame(pb::TrackFrameRequest { session_id: "wide".into(), frame: Some(wide) })
        .await
        .unwrap()
        .into_inner();
    let tracks = answer.tracks.len();
    assert!(tracks > 3000, "{tracks} tracks");
    // Then a well-behaved session: its frames must all reach the bus.
    feed(&server, "small", 20).await;
    let want = 1.0 + 1.0 + 1.0 + 20.0;
    for _ in 0..200 {
        if metric(&server, "cylindtrack_nats_published_total").await >= want {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(metric(&server, "cylindtrack_nats_published_total").await, want, "2 openings, 21 frames");
    assert_eq!(metric(&server, "cylindtrack_nats_retries_total").await, 0.0, "nothing was sent again");
    assert_eq!(
        metric(&server, "cylindtrack_nats_dropped_total{reason=\"too_large\"}").await,
        0.0,
        "capped, not dropped"
    );
    let (_, ready) = http_common::json(&server, "GET", "/readyz", "").await;
    assert_eq!((ready["degraded"].as_bool(), ready["components"]["bus"].as_str()), (Some(false), Some("connected")));

    let js = jetstream::new(async_nats::connect(NATS).await.unwrap());
    let stream = js.get_stream(&stream_name).await.unwrap();
    let subject = format!("{prefix}.default.wide.frames");
    let stored = stream.get_last_raw_message_by_subject(&subject).await.unwrap();
    assert!(stored.payload.len() <= 1024 * 1024, "{} bytes", stored.payload.len());
    let v: serde_json::Value = serde_json::from_slice(&stored.payload).unwrap();
    assert_eq!(v["tracks_total"].as_u64(), Some(tracks as u64));
    let sent = v["tracks"].as_array().unwrap();
    assert!(!sent.is_empty() && sent.len() < tracks, "{} of {tracks}", sent.len());
    // The first tracks, as answered.
    assert_eq!(sent[0]["id"].as_u64(), Some(answer.tracks[0].id));
    server.shutdown().await.unwrap();
    js.delete_stream(&stream_name).await.unwrap();
}
