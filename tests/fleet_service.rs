//! The fleet fuser in the service, on hand-built scenes whose answers are
//! known: two robots seeing one person give both tracks one `fleet_id` on
//! every door (the JSON answer, gRPC `WatchFleet`, `/v1/fleet/*`, history),
//! a restart resumes the same ids, tenants never share, a late frame is
//! counted and still answered, a closed session stops feeding, and the
//! fleet doors say so when fusion is off.

mod http_common;

use cylindtrack::geometry::ErpFrame;
use cylindtrack::service::auth::{IdentityLimits, KeyEntry, Role, hash_key};
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb};
use cylindtrack::service::{self, Server, config::ServiceConfig};
use http_common::{SseClient, request_with};
use serde_json::{Value, json};
use std::f64::consts::PI;

/// Robots: where they stand and which way they face (map frame).
const ROBOT_A: (f64, f64, f64) = (0.0, 0.0, 0.0);
const ROBOT_B: (f64, f64, f64) = (6.0, 0.0, PI);
/// Person 1 between both robots; person 2 near robot A only.
const PERSON_1: (f64, f64) = (3.0, 0.5);
const PERSON_2: (f64, f64) = (1.0, -2.5);

fn key(name: &str, tenant: &str) -> KeyEntry {
    KeyEntry {
        name: name.into(),
        sha256: hash_key(&format!("key-{name}")),
        tenant: tenant.into(),
        role: Role::Writer,
        limits: IdentityLimits::default(),
    }
}

fn config(dir: &std::path::Path) -> ServiceConfig {
    let mut c =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    c.store.url = format!("sqlite://{}", dir.join("store.db").display());
    c.store.checkpoint_every = 5;
    c.fleet.enabled = true;
    c.fleet.persist_interval_secs = 0.05;
    c.auth.keys = vec![key("a", "tenant-a"), key("b", "tenant-b")];
    c.auth.metrics = cylindtrack::service::auth::Exposure::Authenticated;
    c
}

/// The detection a robot at `robot` makes of a person at `person`: its
/// longitude is the map bearing seen from the robot's heading, clockwise,
/// its depth the range (docs/method.md §12, inverted).
fn detection(robot: (f64, f64, f64), person: (f64, f64)) -> Value {
    let frame = ErpFrame::new(2048.0, 480.0).unwrap();
    let (dx, dy) = (person.0 - robot.0, person.1 - robot.1);
    let theta = cylindtrack::geometry::wrap(robot.2 - dy.atan2(dx));
    let range = dx.hypot(dy);
    let w = 60.0 / range;
    json!({"box": {"x": frame.x_of_theta(theta) - w / 2.0, "y": 150.0, "w": w, "h": 300.0 / range},
           "score": 0.9, "depth": range})
}

fn frame_body(k: u64, t0: f64, robot: (f64, f64, f64), people: &[(f64, f64)], late_by: f64) -> String {
    let detections: Vec<Value> = people.iter().map(|&p| detection(robot, p)).collect();
    json!({"frame_index": k, "timestamp": t0 + 0.1 * k as f64 - late_by, "ego_yaw": 0.0,
           "pose": {"x": robot.0, "y": robot.1, "yaw": robot.2}, "detections": detections})
    .to_string()
}

async fn call(server: &Server, who: &str, method: &str, path: &str, body: &str) -> (u16, Value) {
    let auth = format!("authorization: Bearer key-{who}");
    let headers = [auth.as_str(), "content-type: application/json"];
    let (status, _, body) = request_with(server.http_addr, method, path, &headers, body).await;
    (status, serde_json::from_str(&body).unwrap_or(Value::String(body)))
}

async fn open(server: &Server, who: &str, id: &str) {
    let body = json!({"session_id": id, "width": 2048, "height": 480, "fps": 10.0, "preset": "gated"}).to_string();
    let (status, v) = call(server, who, "POST", "/v1/sessions", &body).await;
    assert_eq!(status, 200, "{v}");
}

/// Every track of a frame answer: `(track id, fleet id)`.
fn fleet_ids(answer: &Value) -> Vec<(u64, u64)> {
    answer["tracks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| (t["id"].as_u64().unwrap(), t["fleet_id"].as_u64().unwrap()))
        .collect()
}

/// Both robots' frames `from..=to`; answers the last answers of a and b.
async fn run(server: &Server, who: &str, t0: f64, from: u64, to: u64) -> (Value, Value) {
    let mut last = (Value::Null, Value::Null);
    for k in from..=to {
        let a = frame_body(k, t0, ROBOT_A, &[PERSON_1, PERSON_2], 0.0);
        let (status, va) = call(server, who, "POST", "/v1/sessions/robot-a/frames", &a).await;
        assert_eq!(status, 200, "{va}");
        let b = frame_body(k, t0, ROBOT_B, &[PERSON_1], 0.0);
        let (status, vb) = call(server, who, "POST", "/v1/sessions/robot-b/frames", &b).await;
        assert_eq!(status, 200, "{vb}");
        last = (va, vb);
    }
    last
}

/// The fleet id of the track of an answer placed nearest `person`.
fn fleet_id_near(answer: &Value, person: (f64, f64)) -> u64 {
    let tracks = answer["tracks"].as_array().unwrap();
    let distance =
        |t: &Value| (t["map"]["x"].as_f64().unwrap() - person.0).hypot(t["map"]["y"].as_f64().unwrap() - person.1);
    let nearest = tracks.iter().min_by(|p, q| distance(p).total_cmp(&distance(q))).unwrap();
    assert!(distance(nearest) < 0.3, "{nearest}");
    nearest["fleet_id"].as_u64().unwrap()
}

/// The fleet id each robot's track of person 1 has, and robot a's of person 2.
fn person_ids(a: &Value, b: &Value) -> (u64, u64, u64) {
    assert_eq!((fleet_ids(a).len(), fleet_ids(b).len()), (2, 1), "{a} {b}");
    (fleet_id_near(a, PERSON_1), fleet_id_near(b, PERSON_1), fleet_id_near(a, PERSON_2))
}

fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_robots_seeing_one_person_share_a_fleet_id_on_every_door_and_across_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let server = service::start(config(dir.path())).await.unwrap();
    open(&server, "a", "robot-a").await;
    open(&server, "a", "robot-b").await;
    // A watcher from the start: its first message is the (empty) snapshot.
    let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let mut watch = tonic::Request::new(pb::WatchFleetRequest {});
    watch.metadata_mut().insert("authorization", "Bearer key-a".parse().unwrap());
    let mut watch = client.watch_fleet(watch).await.unwrap().into_inner();
    let first = watch.message().await.unwrap().unwrap();
    assert_eq!((first.kind.as_str(), first.tracks.len()), ("snapshot", 0));
    let mut sse =
        SseClient::connect(server.http_addr, "/v1/fleet/events", &["authorization: Bearer key-a"], false).await;
    assert_eq!(sse.status, 200);
    assert_eq!(sse.next_within(5).await.unwrap().event, "snapshot");

    let t0 = now();
    let (a, b) = run(&server, "a", t0, 1, 20).await;
    let (p1_a, p1_b, p2) = person_ids(&a, &b);
    assert!(p1_a != 0 && p2 != 0, "{a} {b}");
    assert_eq!(p1_a, p1_b, "two robots' tracks of one person: one fleet id");
    assert_ne!(p1_a, p2, "two people: two fleet ids");

    // The fleet view: two people, person 1 fed by both robots, where they stand.
    let (status, fleet) = call(&server, "a", "GET", "/v1/fleet/tracks", "").await;
    assert_eq!(status, 200, "{fleet}");
    let tracks = fleet["tracks"].as_array().unwrap();
    assert_eq!(tracks.len(), 2, "{fleet}");
    let one = tracks.iter().find(|t| t["fleet_id"].as_u64() == Some(p1_a)).unwrap();
    assert_eq!(one["feeds"].as_array().unwrap().len(), 2, "{one}");
    assert!(one["active"].as_bool().unwrap());
    let (x, y) = (one["x"].as_f64().unwrap(), one["y"].as_f64().unwrap());
    assert!((x - PERSON_1.0).hypot(y - PERSON_1.1) < 0.2, "{one}");

    // The watchers saw the same ids.
    let mut seen = std::collections::BTreeSet::new();
    while seen.len() < 2 {
        let u =
            tokio::time::timeout(std::time::Duration::from_secs(5), watch.message()).await.unwrap().unwrap().unwrap();
        assert_eq!(u.kind, "update");
        seen.extend(u.tracks.iter().map(|t| t.fleet_id));
    }
    assert_eq!(seen, [p1_a, p2].into_iter().collect());
    let update = sse.next_within(5).await.unwrap();
    assert_eq!(update.event, "update");
    assert!(update.json()["tracks"][0]["fleet_id"].as_u64().unwrap() > 0);

    // History keeps the fleet ids; the session info the refusals (none).
    // History rows are written behind the answers: wait for frame 20's.
    let mut history = Value::Null;
    for _ in 0..100 {
        let (status, h) = call(&server, "a", "GET", "/v1/sessions/robot-b/tracks?from_frame=20&to_frame=20", "").await;
        assert_eq!(status, 200, "{h}");
        history = h;
        if !history["frames"].as_array().unwrap().is_empty() {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert_eq!(history["frames"][0]["tracks"][0]["fleet_id"].as_u64(), Some(p1_a), "{history}");
    let (_, info) = call(&server, "a", "GET", "/v1/sessions/robot-b", "").await;
    assert_eq!(info["fleet_rejected"], json!({"clock": 0, "gate": 0, "late": 0, "pose_jump": 0}));
    // A replayed frame answers the fleet ids it had.
    let again = frame_body(20, t0, ROBOT_B, &[PERSON_1], 0.0);
    let (_, replay) = call(&server, "a", "POST", "/v1/sessions/robot-b/frames", &again).await;
    assert_eq!(replay["replayed"], json!(true));
    assert_eq!(fleet_ids(&replay)[0].1, p1_a);
    drop((watch, sse));
    server.shutdown().await.unwrap();

    // Restarted on the same store: the same people keep the same fleet ids.
    let server = service::start(config(dir.path())).await.unwrap();
    let (status, fleet) = call(&server, "a", "GET", "/v1/fleet/tracks", "").await;
    assert_eq!(status, 200);
    let mut ids: Vec<u64> =
        fleet["tracks"].as_array().unwrap().iter().map(|t| t["fleet_id"].as_u64().unwrap()).collect();
    ids.sort_unstable();
    let mut want = vec![p1_a, p2];
    want.sort_unstable();
    assert_eq!(ids, want, "{fleet}");
    let (a, b) = run(&server, "a", t0, 21, 30).await;
    assert_eq!(person_ids(&a, &b), (p1_a, p1_a, p2));

    // A closed session stops feeding: person 1 is fed by robot a alone.
    let (status, _) = call(&server, "a", "DELETE", "/v1/sessions/robot-b", "").await;
    assert_eq!(status, 204);
    let (_, fleet) = call(&server, "a", "GET", "/v1/fleet/tracks", "").await;
    let one =
        fleet["tracks"].as_array().unwrap().iter().find(|t| t["fleet_id"].as_u64() == Some(p1_a)).unwrap().clone();
    let feeds = one["feeds"].as_array().unwrap();
    assert_eq!(feeds.len(), 1, "{one}");
    assert_eq!(feeds[0]["session_id"], json!("robot-a"));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tenants_never_share_a_fleet_and_a_late_frame_is_counted_and_still_answered() {
    let dir = tempfile::tempdir().unwrap();
    let server = service::start(config(dir.path())).await.unwrap();
    // The same robots and people under two tenants.
    for who in ["a", "b"] {
        open(&server, who, "robot-a").await;
        open(&server, who, "robot-b").await;
    }
    let t0 = now();
    let (a1, b1) = run(&server, "a", t0, 1, 12).await;
    let (a2, b2) = run(&server, "b", t0, 1, 12).await;
    let (in_a, in_b) = (person_ids(&a1, &b1), person_ids(&a2, &b2));
    assert_eq!(in_a.0, in_a.1);
    assert_eq!(in_b.0, in_b.1);
    for who in ["a", "b"] {
        let (_, fleet) = call(&server, who, "GET", "/v1/fleet/tracks", "").await;
        let tracks = fleet["tracks"].as_array().unwrap();
        assert_eq!(tracks.len(), 2, "tenant {who} sees its own two people only: {fleet}");
        for t in tracks {
            assert!(
                t["feeds"].as_array().unwrap().iter().all(|f| f["session_id"].as_str().unwrap().starts_with("robot-"))
            );
        }
    }

    // Robot b of tenant a sends a frame timed a second behind the fleet:
    // beyond max_lateness (0.2 s). It is answered, and counted.
    let late = frame_body(13, t0, ROBOT_B, &[PERSON_1], 1.5);
    let (status, answer) = call(&server, "a", "POST", "/v1/sessions/robot-b/frames", &late).await;
    assert_eq!(status, 200, "{answer}");
    assert_eq!(answer["frame_index"], json!(13));
    assert_eq!(fleet_ids(&answer)[0].1, in_a.0, "a late frame keeps the ids its tracks had");
    let (_, info) = call(&server, "a", "GET", "/v1/sessions/robot-b", "").await;
    assert_eq!(info["fleet_rejected"]["late"], json!(1), "{info}");
    let (_, info) = call(&server, "b", "GET", "/v1/sessions/robot-b", "").await;
    assert_eq!(info["fleet_rejected"]["late"], json!(0), "the other tenant's robot b is another robot");
    let (_, _, metrics) = request_with(server.http_addr, "GET", "/metrics", &["authorization: Bearer key-a"], "").await;
    assert!(metrics.contains("cylindtrack_fleet_rejected_total{reason=\"late\"} 1"), "{metrics}");

    // A timestamp that is not a number of seconds is refused, naming it,
    // and the session is unchanged (frame 14 is still next).
    let bad = json!({"frame_index": 14, "timestamp": 1e300}).to_string();
    let (status, v) = call(&server, "a", "POST", "/v1/sessions/robot-b/frames", &bad).await;
    assert_eq!(status, 400, "{v}");
    assert!(v["message"].as_str().unwrap().contains("frame.timestamp"), "{v}");
    let (_, info) = call(&server, "a", "GET", "/v1/sessions/robot-b", "").await;
    assert_eq!(info["last_frame"], json!(13));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fleet_doors_say_when_fusion_is_off() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(dir.path());
    c.fleet.enabled = false;
    let server = service::start(c).await.unwrap();
    let (status, v) = call(&server, "a", "GET", "/v1/fleet/tracks", "").await;
    assert_eq!(status, 409, "{v}");
    assert!(
        v["message"].as_str().unwrap().contains("fleet.enabled") || v["message"].as_str().unwrap().contains("[fleet]")
    );
    let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let mut watch = tonic::Request::new(pb::WatchFleetRequest {});
    watch.metadata_mut().insert("authorization", "Bearer key-a".parse().unwrap());
    let status = client.watch_fleet(watch).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::FailedPrecondition, "{status:?}");
    // Frames are tracked as before, with no fleet ids.
    open(&server, "a", "robot-a").await;
    let (_, answer) =
        call(&server, "a", "POST", "/v1/sessions/robot-a/frames", &frame_body(1, now(), ROBOT_A, &[PERSON_1], 0.0))
            .await;
    assert!(fleet_ids(&answer).iter().all(|(_, f)| *f == 0), "{answer}");
    server.shutdown().await.unwrap();
}

/// `loadgen --fleet --embeddings 8` makes its sessions robots of one fleet:
/// every frame carries a pose and a timestamp (and every detection a look),
/// so the fuser binds every person each robot sees, and nothing is refused
/// (the bench of the fuser's cost stands on this).
#[tokio::test]
async fn loadgen_robots_feed_the_fleet() {
    use cylindtrack::client::loadgen::{LoadOptions, SessionEnd, run};
    let mut c =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    c.fleet.enabled = true;
    let server = service::start(c).await.unwrap();
    let (robots, people) = (3, 6);
    let report = run(LoadOptions {
        target: server.grpc_addr.to_string(),
        sessions: robots,
        frames: 40,
        detections: people,
        rate: 0.0,
        width: 2048,
        height: 480,
        preset: "gated".into(),
        prefix: "robot".into(),
        images: None,
        client: Default::default(),
        end: SessionEnd::Keep,
        fleet: true,
        // With looks, as a fleet with a re-identification head sends them.
        embeddings: 8,
    })
    .await
    .unwrap();
    assert!(report.errors.is_empty() && report.frames_unanswered == 0, "{report:?}");
    let (status, v) = call_open(&server, "/v1/fleet/tracks").await;
    assert_eq!(status, 200, "{v}");
    let tracks = v["tracks"].as_array().unwrap();
    for robot in 0..robots {
        let session = format!("robot-{robot}");
        let fed = tracks
            .iter()
            .filter(|t| t["feeds"].as_array().unwrap().iter().any(|f| f["session_id"] == session.as_str()))
            .count();
        assert_eq!(fed, people, "robot {robot} feeds one fleet track per person it sees: {v}");
    }
    for robot in 0..robots {
        let (_, info) = call_open(&server, &format!("/v1/sessions/robot-{robot}")).await;
        let refused: u64 = info["fleet_rejected"].as_object().unwrap().values().map(|n| n.as_u64().unwrap()).sum();
        assert_eq!(refused, 0, "{info}");
    }
    server.shutdown().await.unwrap();
}

async fn call_open(server: &Server, path: &str) -> (u16, Value) {
    let (status, _, body) = request_with(server.http_addr, "GET", path, &[], "").await;
    (status, serde_json::from_str(&body).unwrap_or(Value::Null))
}
