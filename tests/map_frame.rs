//! Tracks in the fleet's map frame, against positions worked out
//! independently: the simulator's people (its world placed in a map), a
//! driving robot among standing and walking people laid out by hand, and
//! the service's plumbing (gRPC, JSON, history, checkpoints, the ego yaw
//! rule when both a pose and `ego_yaw` are sent).

#[macro_use]
mod tiers;
mod detector_common;

use cylindtrack::commands::map_accuracy::{self, map_errors, summarize};
use cylindtrack::commands::simulate::SimulateArgs;
use cylindtrack::geometry::{BBox, ErpFrame, wrap};
use cylindtrack::map::{CameraInMap, Mounting, Pose};
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, config::ServiceConfig};
use cylindtrack::tracker::{Detection, Tracker, TrackerConfig};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

fn sequence(scenario: &str, seed: u64, frames: u64) -> cylindtrack::sim::SimSequence {
    let mut args = SimulateArgs::new(scenario, seed);
    args.frames = Some(frames);
    args.sequence().unwrap()
}

#[test]
fn map_positions_from_simulated_detections_land_on_the_simulators_people() {
    for scenario in ["turning", "mixed"] {
        let seq = sequence(scenario, 201, 240);
        let errors = map_errors(&seq, &seq.detections(), "gated").unwrap();
        let row = summarize("simulated detections", &seq, &errors);
        eprintln!("{row:?}");
        assert!(row.matched > 500, "{scenario}: {row:?}");
        // The simulated depth model is off by several per cent of the range;
        // the map error is of that order, not of the metres that a wrong
        // transform gives.
        assert!(row.median_relative < 0.12, "{scenario}: {row:?}");
        assert!(row.median_m < 0.6, "{scenario}: {row:?}");
    }
}

#[test]
fn a_wrong_transform_is_caught_by_the_same_measure() {
    // The robot turns in `turning`: placing tracks as if it did not (the
    // pose's yaw frozen at the first frame) moves them by metres.
    let seq = sequence("turning", 201, 240);
    let good = summarize("ok", &seq, &map_errors(&seq, &seq.detections(), "gated").unwrap());
    let mut frozen = seq.clone();
    let first_yaw = frozen.frames[0].pose.yaw;
    for f in &mut frozen.frames {
        f.pose.yaw = first_yaw;
    }
    let bad = summarize("frozen yaw", &frozen, &map_errors(&frozen, &seq.detections(), "gated").unwrap());
    eprintln!("{good:?}\n{bad:?}");
    assert!(bad.median_m > 3.0 * good.median_m, "{good:?} {bad:?}");
}

/// Where a person at map `(px, py)` appears to a camera.
fn observe(frame: &ErpFrame, camera: &CameraInMap, px: f64, py: f64) -> Detection {
    let (dx, dy) = (px - camera.x, py - camera.y);
    let range = dx.hypot(dy);
    let theta = wrap(camera.heading - dy.atan2(dx));
    let w = 2.0 * (0.25f64 / range).asin() / frame.radians_per_pixel();
    let h = (600.0 / range).min(400.0);
    let cx = frame.x_of_theta(theta);
    Detection::new(BBox::new(cx - w / 2.0, 240.0 - h / 2.0, w, h), 0.9).with_depth(range)
}

#[test]
fn a_driving_turning_robot_sees_standing_people_stand_and_a_walker_walk() {
    let frame = ErpFrame::new(2048.0, 480.0).unwrap();
    let fps = 30.0;
    let mounting = Mounting { yaw: 0.4, x: 0.3, y: -0.1 };
    let standing = [(4.0, 2.5), (1.0, -3.0), (-2.0, 2.5), (6.0, -4.0)];
    let walker = |k: f64| (2.0 + 1.2 * k / fps, 5.0);
    let pose = |k: f64| Pose { x: 0.04 * k, y: 0.5 * (k / 60.0).sin(), yaw: 0.25 * k / fps };
    let mut tracker = Tracker::new(TrackerConfig::named("gated").unwrap(), frame, fps).unwrap();
    let mut previous: Option<CameraInMap> = None;
    let (mut worst_position, mut still_speeds, mut walker_velocity) = (0.0f64, Vec::new(), Vec::new());
    for k in 1..=150u64 {
        let camera = CameraInMap::new(k, pose(k as f64), &mounting, previous.as_ref(), fps);
        let mut people: Vec<(f64, f64)> = standing.to_vec();
        people.push(walker(k as f64));
        let dets: Vec<Detection> = people.iter().map(|&(x, y)| observe(&frame, &camera, x, y)).collect();
        let mut step = tracker.step(k, &dets, camera.ego_yaw_since(previous.as_ref())).unwrap();
        camera.place_all(&mut step, fps);
        previous = Some(camera);
        if k < 40 {
            continue; // the filters' velocities settle
        }
        assert_eq!(step.tracks.len(), people.len(), "frame {k}");
        for t in &step.tracks {
            let m = t.map.expect("every track has depth");
            let (i, d) = people
                .iter()
                .enumerate()
                .map(|(i, p)| (i, (p.0 - m.x).hypot(p.1 - m.y)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            worst_position = worst_position.max(d);
            if i < standing.len() {
                still_speeds.push(m.vx.hypot(m.vy));
            } else {
                walker_velocity.push((m.vx, m.vy));
            }
        }
    }
    still_speeds.sort_by(f64::total_cmp);
    let (median_still, worst_still) = (still_speeds[still_speeds.len() / 2], still_speeds[still_speeds.len() - 1]);
    eprintln!(
        "worst position {worst_position:.3} m, standing speed median {median_still:.3} worst {worst_still:.3} m/s"
    );
    assert!(worst_position < 0.15, "{worst_position}");
    // Without the camera's own motion a standing person would seem to move
    // at the robot's 1.2 m/s; the filters' constant-velocity lag while the
    // robot passes close by is what is left.
    assert!(median_still < 0.1 && worst_still < 0.5, "{median_still} {worst_still}");
    let n = walker_velocity.len() as f64;
    let (vx, vy) = walker_velocity.iter().fold((0.0, 0.0), |a, v| (a.0 + v.0 / n, a.1 + v.1 / n));
    eprintln!("walker mean velocity ({vx:.3}, {vy:.3}) m/s, truth (1.2, 0)");
    assert!((vx - 1.2).abs() < 0.15 && vy.abs() < 0.15, "({vx}, {vy})");
}

#[test]
fn map_positions_from_the_reference_detector_on_rendered_frames() {
    needs!("map_frame", Pip);
    detector_common::setup("setup_ort.sh");
    let seq = sequence("turning", 202, 60);
    let model = std::path::Path::new("models/reference/detector.onnx");
    let detected = map_accuracy::detected(model, &seq).unwrap();
    let row = summarize("reference detector", &seq, &map_errors(&seq, &detected, "gated").unwrap());
    eprintln!("{row:?}");
    assert!(row.matched > 100, "{row:?}");
    assert!(row.median_relative < 0.25, "{row:?}");
}

fn config(dir: &std::path::Path) -> ServiceConfig {
    let mut c =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    c.store.url = format!("sqlite://{}", dir.join("store.db").display());
    c.store.checkpoint_every = 10;
    c
}

const MOUNTING: Mounting = Mounting { yaw: -0.3, x: 0.2, y: 0.05 };

fn robot_pose(k: u64) -> Pose {
    Pose { x: 3.0 + 0.03 * k as f64, y: -1.0, yaw: 2.9 + 0.02 * k as f64 }
}

fn scene(k: u64) -> Vec<Detection> {
    (0..4)
        .map(|i| {
            let x = (1900.0 + 520.0 * i as f64 + 2.0 * k as f64) % 2048.0;
            Detection::new(BBox::new(x, 150.0, 28.0, 90.0), 0.9).with_depth(3.0 + i as f64)
        })
        .collect()
}

fn proto_frame(k: u64, ego_yaw: Option<f64>) -> pb::Frame {
    let items = scene(k)
        .iter()
        .map(|d| pb::Detection {
            r#box: Some(pb::Box { x: d.bbox.x, y: d.bbox.y, w: d.bbox.w, h: d.bbox.h }),
            score: d.score,
            depth: d.depth,
            ..Default::default()
        })
        .collect();
    let p = robot_pose(k);
    pb::Frame {
        frame_index: k,
        ego_yaw,
        pose: Some(pb::Pose { x: p.x, y: p.y, yaw: p.yaw }),
        input: Some(pb::frame::Input::Detections(pb::Detections { items })),
        ..Default::default()
    }
}

async fn stream(
    server: &service::Server,
    id: &str,
) -> (mpsc::Sender<pb::TrackRequest>, tonic::Streaming<pb::TrackResponse>) {
    let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let (tx, rx) = mpsc::channel(8);
    let open = pb::SessionOpen {
        session_id: id.into(),
        width: 2048,
        height: 480,
        mounting: Some(pb::Mounting { yaw: MOUNTING.yaw, x: MOUNTING.x, y: MOUNTING.y }),
        ..Default::default()
    };
    tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await.unwrap();
    let rx = client.track(ReceiverStream::new(rx)).await.unwrap().into_inner();
    (tx, rx)
}

async fn send(
    s: &mut (mpsc::Sender<pb::TrackRequest>, tonic::Streaming<pb::TrackResponse>),
    f: pb::Frame,
) -> pb::TrackResponse {
    s.0.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(f)) }).await.unwrap();
    s.1.message().await.unwrap().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_places_tracks_in_grpc_json_history_and_across_a_restart() {
    // The library's answer: the tracker with the poses' ego yaw, placed.
    let mut tracker =
        Tracker::new(TrackerConfig::named("gated").unwrap(), ErpFrame::new(2048.0, 480.0).unwrap(), 30.0).unwrap();
    let mut previous: Option<CameraInMap> = None;
    let mut want = Vec::new();
    for k in 1..=40 {
        let camera = CameraInMap::new(k, robot_pose(k), &MOUNTING, previous.as_ref(), 30.0);
        let mut step = tracker.step(k, &scene(k), camera.ego_yaw_since(previous.as_ref())).unwrap();
        camera.place_all(&mut step, 30.0);
        previous = Some(camera);
        want.push(step);
    }
    let same = |r: &pb::TrackResponse, k: u64| {
        let w = &want[k as usize - 1];
        assert!(r.error.is_none(), "{:?}", r.error);
        assert_eq!(r.tracks.len(), w.tracks.len(), "frame {k}");
        for (t, u) in r.tracks.iter().zip(&w.tracks) {
            let (m, n) = (t.map.unwrap(), u.map.unwrap());
            assert_eq!(t.id, u.id);
            assert!((m.x - n.x).abs() < 1e-9 && (m.y - n.y).abs() < 1e-9, "frame {k}: {m:?} {n:?}");
            assert!((m.vx - n.vx).abs() < 1e-9 && (m.vy - n.vy).abs() < 1e-9, "frame {k}: {m:?} {n:?}");
        }
    };
    let dir = tempfile::tempdir().unwrap();
    let server = service::start(config(dir.path())).await.unwrap();
    let mut s = stream(&server, "rover/cam").await;
    for k in 1..=25 {
        let r = send(&mut s, proto_frame(k, None)).await;
        same(&r, k);
        assert_eq!(r.pose.map(|p| p.yaw), Some(robot_pose(k).yaw));
    }
    // A replay answers the same placed tracks.
    same(&send(&mut s, proto_frame(25, None)).await, 25);
    // A bad pose is refused naming the field, and changes nothing.
    let mut bad = proto_frame(26, None);
    bad.pose.as_mut().unwrap().y = f64::NAN;
    let refused = send(&mut s, bad).await.error.expect("refused");
    assert!(refused.code == "INVALID_ARGUMENT" && refused.message.contains("frame.pose.y"), "{refused:?}");
    // JSON: the session and its last frame's tracks in the map.
    let (status, _, body) = tcp_get(server.http_addr, "/v1/sessions/rover%2Fcam").await;
    assert_eq!(status, 200);
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["mounting"]["yaw"].as_f64(), Some(MOUNTING.yaw));
    assert_eq!(v["pose"]["x"].as_f64(), Some(robot_pose(25).x));
    drop(s);
    server.shutdown().await.unwrap();

    // Restarted on the same store: resumed from the drain's checkpoint at
    // 25, the next frame's ego yaw and camera velocity come from pose 25.
    let server = service::start(config(dir.path())).await.unwrap();
    let mut s = stream(&server, "rover/cam").await;
    for k in 26..=40 {
        same(&send(&mut s, proto_frame(k, None)).await, k);
    }
    let (status, _, body) =
        tcp_get(server.http_addr, "/v1/sessions/rover%2Fcam/tracks?from_frame=20&to_frame=30").await;
    assert_eq!(status, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    for f in v["frames"].as_array().unwrap() {
        let k = f["frame_index"].as_u64().unwrap();
        for (t, u) in f["tracks"].as_array().unwrap().iter().zip(&want[k as usize - 1].tracks) {
            let n = u.map.unwrap();
            // Stored in single precision.
            assert_eq!(t["map"]["x"].as_f64().unwrap() as f32, n.x as f32, "history of frame {k}");
            assert_eq!(t["map"]["vy"].as_f64().unwrap() as f32, n.vy as f32, "history of frame {k}");
        }
    }
    drop(s);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_explicit_ego_yaw_wins_over_the_poses() {
    let dir = tempfile::tempdir().unwrap();
    let server = service::start(config(dir.path())).await.unwrap();
    let mut from_poses = stream(&server, "a").await;
    let mut explicit = stream(&server, "b").await;
    let mut told_otherwise = stream(&server, "c").await;
    for k in 1..=30 {
        let ego = (k > 1).then(|| -(robot_pose(k).yaw - robot_pose(k - 1).yaw));
        let a = send(&mut from_poses, proto_frame(k, None)).await;
        let b = send(&mut explicit, proto_frame(k, ego)).await;
        // The poses say the robot turns; this client's odometry says it does not.
        let c = send(&mut told_otherwise, proto_frame(k, Some(0.0))).await;
        // The longitude rate shows which turn was taken out: the poses'
        // 0.02 rad a frame, or none.
        let thetas = |r: &pb::TrackResponse| r.tracks.iter().map(|t| t.theta_velocity).collect::<Vec<_>>();
        let apart = |x: &[f64], y: &[f64]| {
            assert_eq!(x.len(), y.len(), "frame {k}");
            x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max)
        };
        assert!(apart(&thetas(&a), &thetas(&b)) < 1e-9, "frame {k}: the poses' ego yaw is the explicit one");
        if k > 10 {
            assert!(apart(&thetas(&a), &thetas(&c)) > 5e-3, "frame {k}: ego_yaw = 0 was applied, not the poses'");
        }
    }
    drop((from_poses, explicit, told_otherwise));
    server.shutdown().await.unwrap();
}

async fn tcp_get(addr: std::net::SocketAddr, path: &str) -> (u16, String, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.1\r\nhost: t\r\nconnection: close\r\n\r\n").as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    let (head, body) = out.split_once("\r\n\r\n").unwrap();
    (head[9..12].parse().unwrap(), head.to_string(), body.to_string())
}
