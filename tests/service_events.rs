//! The event streams as a subscriber meets them: every answered frame of a
//! session, whoever feeds it, in order and equal to the answers; a slow
//! subscriber skips (counted, marked) while the robot's stream and the
//! other subscribers go on; session opens and closes on the tenant stream;
//! the same access control as every other route; streams that end on close
//! and at shutdown.

mod http_common;

use cylindtrack::service::auth::{KeyEntry, Role, hash_key};
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, Server, config::ServiceConfig};
use http_common::{SseClient, json};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

fn config() -> ServiceConfig {
    ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() }
}

fn detections(frame: u64, people: usize) -> Vec<pb::Detection> {
    (0..people)
        .map(|k| pb::Detection {
            r#box: Some(pb::Box {
                x: (60.0 + 2048.0 * k as f64 / people as f64 + 3.0 * frame as f64) % 2048.0,
                y: 100.0 + (k % 4) as f64 * 30.0,
                w: 30.0,
                h: 90.0,
            }),
            score: 0.9,
            depth: Some(2.0 + (k % 5) as f64),
            ..Default::default()
        })
        .collect()
}

fn frame(frame: u64, people: usize) -> pb::Frame {
    pb::Frame {
        frame_index: frame,
        input: Some(pb::frame::Input::Detections(pb::Detections { items: detections(frame, people) })),
        ..Default::default()
    }
}

fn open_request(id: &str) -> pb::TrackRequest {
    pb::TrackRequest {
        kind: Some(track_request::Kind::Open(pb::SessionOpen {
            session_id: id.into(),
            width: 2048,
            height: 480,
            ..Default::default()
        })),
    }
}

/// A gRPC stream fed frame by frame.
struct Feed {
    tx: mpsc::Sender<pb::TrackRequest>,
    rx: tonic::Streaming<pb::TrackResponse>,
}

impl Feed {
    async fn open(server: &Server, id: &str) -> Feed {
        let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
        let (tx, rx) = mpsc::channel(8);
        tx.send(open_request(id)).await.unwrap();
        let rx = client.track(ReceiverStream::new(rx)).await.unwrap().into_inner();
        Feed { tx, rx }
    }

    async fn send(&mut self, f: pb::Frame) -> pb::TrackResponse {
        self.tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(f)) }).await.unwrap();
        let r = self.rx.message().await.unwrap().unwrap();
        assert!(r.error.is_none(), "{:?}", r.error);
        r
    }
}

/// The ids and boxes of an answer, to compare with an event's.
fn answer_tracks(r: &pb::TrackResponse) -> Vec<(u64, [f64; 4])> {
    r.tracks
        .iter()
        .map(|t| {
            let b = t.r#box.unwrap();
            (t.id, [b.x, b.y, b.w, b.h])
        })
        .collect()
}

fn event_tracks(v: &serde_json::Value) -> Vec<(u64, [f64; 4])> {
    v["tracks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            let b = &t["box"];
            (t["id"].as_u64().unwrap(), [0, 1, 2, 3].map(|i| b[["x", "y", "w", "h"][i]].as_f64().unwrap()))
        })
        .collect()
}

async fn metric(server: &Server, name: &str) -> f64 {
    let (_, body) = json(server, "GET", "/metrics", "").await;
    let text = body.as_str().unwrap().to_string();
    text.lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no metric {name}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn subscribers_see_every_frame_whoever_feeds_the_session_in_order_and_equal_to_the_answers() {
    let server = service::start(config()).await.unwrap();
    let path = "/v1/sessions/robot-1%2Fcam-0/events";
    let mut feed = Feed::open(&server, "robot-1/cam-0").await;
    let mut answers = vec![feed.send(frame(1, 6)).await];
    let mut subscribers = Vec::new();
    for _ in 0..3 {
        let s = SseClient::connect(server.http_addr, path, &[], false).await;
        assert_eq!(s.status, 200);
        assert!(s.head.contains("content-type: text/event-stream"), "{}", s.head);
        subscribers.push(s);
    }
    for f in 2..=30 {
        answers.push(feed.send(frame(f, 6)).await);
    }
    // The HTTP door feeds the same session; its subscribers see those too.
    for f in 31..=40u64 {
        let dets: Vec<serde_json::Value> = detections(f, 6)
            .iter()
            .map(|d| {
                let b = d.r#box.unwrap();
                serde_json::json!({"box": {"x": b.x, "y": b.y, "w": b.w, "h": b.h}, "score": d.score, "depth": d.depth})
            })
            .collect();
        let body = serde_json::json!({"frame_index": f, "detections": dets}).to_string();
        let (status, answer) = json(&server, "POST", "/v1/sessions/robot-1%2Fcam-0/frames", &body).await;
        assert_eq!(status, 200, "{answer}");
        let tracks = event_tracks(&answer);
        answers.push(pb::TrackResponse {
            frame_index: f,
            tracks: tracks
                .iter()
                .map(|(id, b)| pb::TrackOut {
                    id: *id,
                    r#box: Some(pb::Box { x: b[0], y: b[1], w: b[2], h: b[3] }),
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        });
    }
    for s in &mut subscribers {
        // Subscribed after frame 1: that frame comes first, as the latest.
        for answer in &answers {
            let e = s.next_within(20).await.expect("a frame event");
            assert_eq!(e.event, "frame");
            assert_eq!(e.id.as_deref(), Some(answer.frame_index.to_string().as_str()));
            let v = e.json();
            assert_eq!(v["frame_index"].as_u64(), Some(answer.frame_index));
            assert_eq!(v["session_id"], "robot-1/cam-0");
            assert_eq!((v["width"].as_u64(), v["height"].as_u64()), (Some(2048), Some(480)));
            assert_eq!(event_tracks(&v), answer_tracks(answer), "frame {}", answer.frame_index);
        }
    }
    assert_eq!(metric(&server, "cylindtrack_event_subscribers").await, 3.0);
    assert_eq!(metric(&server, "cylindtrack_event_frames_skipped_total").await, 0.0);
    drop(subscribers);
    // A subscriber that went is given back (the stream notices on its next write).
    feed.send(frame(41, 6)).await;
    for _ in 0..100 {
        if metric(&server, "cylindtrack_event_subscribers").await == 0.0 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert_eq!(metric(&server, "cylindtrack_event_subscribers").await, 0.0);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_subscriber_skips_frames_counted_and_marked_while_the_stream_and_a_fast_one_go_on() {
    let mut c = config();
    c.events.buffer = 4;
    let server = service::start(c).await.unwrap();
    let path = "/v1/sessions/busy/events";
    let mut feed = Feed::open(&server, "busy").await;
    let mut slow = SseClient::connect(server.http_addr, path, &[], true).await;
    let mut fast = SseClient::connect(server.http_addr, path, &[], false).await;
    // Large events (300 tracks, ~100 kB each) fill the slow one's socket.
    let frames = 120u64;
    let reader = tokio::spawn(async move {
        let mut seen = Vec::new();
        while let Some(e) = fast.next_within(60).await {
            assert_eq!(e.event, "frame", "the fast subscriber skips nothing: {}", e.data);
            let f = e.json()["frame_index"].as_u64().unwrap();
            seen.push(f);
            if f == frames {
                break;
            }
        }
        seen
    });
    for f in 1..=frames {
        let r = feed.send(frame(f, 300)).await;
        assert_eq!(r.frame_index, f);
        // The fast subscriber keeps up; the slow one reads nothing.
        if f % 4 == 0 {
            tokio::time::sleep(std::time::Duration::from_millis(5)).await;
        }
    }
    let fast_seen = reader.await.unwrap();
    assert_eq!(fast_seen, (1..=frames).collect::<Vec<_>>());
    // Now the slow one reads: frames in order, with gaps marked `skipped`
    // whose counts make up exactly what it missed.
    let (mut got, mut skipped, mut last) = (0u64, 0u64, 0u64);
    while last < frames {
        let e = slow.next_within(30).await.expect("the slow subscriber's stream goes on");
        match e.event.as_str() {
            "frame" => {
                let f = e.json()["frame_index"].as_u64().unwrap();
                assert!(f > last, "in order: {f} after {last}");
                last = f;
                got += 1;
            }
            "skipped" => skipped += e.json()["skipped"].as_u64().unwrap(),
            other => panic!("unexpected event {other}"),
        }
    }
    assert!(skipped > 0, "the slow subscriber fell behind a 4-frame buffer");
    assert_eq!(got + skipped, frames, "every frame is either delivered or counted as skipped");
    assert_eq!(metric(&server, "cylindtrack_event_frames_skipped_total").await, skipped as f64);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_tenant_stream_tells_of_opens_and_closes_and_carries_frames_when_asked() {
    let server = service::start(config()).await.unwrap();
    let mut changes = SseClient::connect(server.http_addr, "/v1/events", &[], false).await;
    let mut everything = SseClient::connect(server.http_addr, "/v1/events?frames=true", &[], false).await;
    assert_eq!((changes.status, everything.status), (200, 200));
    let create = |id: &str| format!(r#"{{"session_id":"{id}","width":2048,"height":480}}"#);
    assert_eq!(json(&server, "POST", "/v1/sessions", &create("a")).await.0, 200);
    let mut feed = Feed::open(&server, "b").await;
    feed.send(frame(1, 3)).await;
    feed.send(frame(2, 3)).await;
    assert_eq!(json(&server, "DELETE", "/v1/sessions/a", "").await.0, 204);
    let kinds = |e: &http_common::SseEvent| {
        let v = e.json();
        (v["kind"].as_str().unwrap().to_string(), v["session_id"].as_str().unwrap().to_string())
    };
    for expected in [("opened", "a"), ("opened", "b"), ("closed", "a")] {
        let e = changes.next_within(10).await.unwrap();
        assert_eq!(e.event, "session");
        assert_eq!(kinds(&e), (expected.0.to_string(), expected.1.to_string()));
    }
    let mut seen = Vec::new();
    while seen.len() < 5 {
        let e = everything.next_within(10).await.unwrap();
        seen.push(match e.event.as_str() {
            "session" => format!("{}:{}", kinds(&e).0, kinds(&e).1),
            "frame" => format!("frame:{}:{}", e.json()["session_id"].as_str().unwrap(), e.json()["frame_index"]),
            other => panic!("{other}"),
        });
    }
    assert_eq!(seen, ["opened:a", "opened:b", "frame:b:1", "frame:b:2", "closed:a"]);
    // An unknown query parameter is named.
    let (status, body) = json(&server, "GET", "/v1/events?frame=true", "").await;
    assert!(status == 400 && body["message"].as_str().unwrap().contains("frame"), "{status} {body}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closing_a_session_ends_its_streams_and_shutdown_ends_them_all() {
    let server = service::start(config()).await.unwrap();
    let mut feed = Feed::open(&server, "short").await;
    feed.send(frame(1, 2)).await;
    let mut s = SseClient::connect(server.http_addr, "/v1/sessions/short/events", &[], false).await;
    assert_eq!(s.next_within(10).await.unwrap().event, "frame");
    drop(feed);
    assert_eq!(json(&server, "DELETE", "/v1/sessions/short", "").await.0, 204);
    let closed = s.next_within(10).await.unwrap();
    assert_eq!((closed.event.as_str(), closed.json()["reason"].as_str()), ("closed", Some("closed")));
    assert!(s.next_within(10).await.is_none(), "the stream ends after `closed`");
    // A session that is not here cannot be subscribed to.
    let missing = SseClient::connect(server.http_addr, "/v1/sessions/short/events", &[], false).await;
    assert_eq!(missing.status, 404);
    // Shutdown ends the open tenant stream rather than waiting on it.
    let mut tenant = SseClient::connect(server.http_addr, "/v1/events", &[], false).await;
    let stopping = tokio::spawn(server.shutdown());
    assert!(tenant.next_within(30).await.is_none());
    tokio::time::timeout(std::time::Duration::from_secs(60), stopping).await.expect("shutdown ends").unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn event_streams_go_through_the_same_access_control() {
    let mut c = config();
    let key = |name: &str, tenant: &str, role: Role| KeyEntry {
        name: name.into(),
        sha256: hash_key(&format!("key-{name}")),
        tenant: tenant.into(),
        role,
        limits: Default::default(),
    };
    c.auth.keys = vec![
        key("writer-a", "a", Role::Writer),
        key("reader-a", "a", Role::Reader),
        key("reader-b", "b", Role::Reader),
    ];
    let server = service::start(c).await.unwrap();
    let create = r#"{"session_id":"cam","width":2048,"height":480}"#;
    let (status, _, _) = http_common::request_with(
        server.http_addr,
        "POST",
        "/v1/sessions",
        &["content-type: application/json", "authorization: Bearer key-writer-a"],
        create,
    )
    .await;
    assert_eq!(status, 200);
    let path = "/v1/sessions/cam/events";
    let none = SseClient::connect(server.http_addr, path, &[], false).await;
    assert_eq!(none.status, 401);
    let wrong = SseClient::connect(server.http_addr, path, &["authorization: Bearer nope"], false).await;
    assert_eq!(wrong.status, 401);
    // Another tenant's reader does not see the session at all.
    let other = SseClient::connect(server.http_addr, path, &["authorization: Bearer key-reader-b"], false).await;
    assert_eq!(other.status, 404);
    assert!(other.rest().await.contains("NOT_FOUND"));
    let reader = SseClient::connect(server.http_addr, path, &["authorization: Bearer key-reader-a"], false).await;
    assert_eq!(reader.status, 200);
    // Only an admin names another tenant.
    let sneaky = SseClient::connect(
        server.http_addr,
        "/v1/events",
        &["authorization: Bearer key-reader-b", "x-cylindtrack-tenant: a"],
        false,
    )
    .await;
    assert_eq!(sneaky.status, 403);
    let mut b_changes =
        SseClient::connect(server.http_addr, "/v1/events", &["authorization: Bearer key-reader-b"], false).await;
    let mut a_changes =
        SseClient::connect(server.http_addr, "/v1/events", &["authorization: Bearer key-reader-a"], false).await;
    let (status, _, _) = http_common::request_with(
        server.http_addr,
        "POST",
        "/v1/sessions",
        &["content-type: application/json", "authorization: Bearer key-writer-a"],
        r#"{"session_id":"cam-2","width":2048,"height":480}"#,
    )
    .await;
    assert_eq!(status, 200);
    assert_eq!(a_changes.next_within(10).await.unwrap().json()["session_id"], "cam-2");
    let quiet = tokio::time::timeout(std::time::Duration::from_millis(500), b_changes.next()).await;
    assert!(quiet.is_err(), "tenant b hears nothing of tenant a: {quiet:?}");
    // The page is open (it holds no data); its data routes are not.
    let (status, head, page) = http_common::request_with(server.http_addr, "GET", "/ui", &[], "").await;
    assert!(status == 200 && head.contains("text/html") && page.contains("app.js"), "{status} {head}");
    let (status, head, _) = http_common::request_with(server.http_addr, "GET", "/ui/app.js", &[], "").await;
    assert!(status == 200 && head.contains("text/javascript"), "{status} {head}");
    let (status, _, _) = http_common::request_with(server.http_addr, "GET", "/ui/nope.js", &[], "").await;
    assert_eq!(status, 404);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_quiet_stream_outlives_the_idle_timeout_on_its_keep_alives() {
    // A connection with nothing to read for `limits.idle_timeout_secs` is
    // closed; a subscriber reads nothing ever, and its stream must stay.
    let mut c = config();
    c.limits.idle_timeout_secs = 1.0;
    c.events.keepalive_secs = 0.25;
    let server = service::start(c).await.unwrap();
    let create = r#"{"session_id":"quiet","width":2048,"height":480}"#;
    assert_eq!(json(&server, "POST", "/v1/sessions", create).await.0, 200);
    let mut s = SseClient::connect(server.http_addr, "/v1/sessions/quiet/events", &[], false).await;
    tokio::time::sleep(std::time::Duration::from_secs(3)).await;
    // A stream attached now: the idle timeout closes quiet gRPC
    // connections too, which is not what this test is about.
    let mut feed = Feed::open(&server, "quiet").await;
    let r = feed.send(frame(1, 2)).await;
    let e = s.next_within(10).await.expect("the stream is still open after three idle timeouts");
    assert_eq!(e.json()["frame_index"].as_u64(), Some(r.frame_index));
    server.shutdown().await.unwrap();
}
