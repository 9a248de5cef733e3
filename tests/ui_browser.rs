//! The live view in a real browser: Debian's Chromium driven by
//! playwright-core (`tests/ui/check.mjs`; `make browser-env` installs both)
//! watches a simulated seam sequence streamed over gRPC with the robot's
//! poses, and checks that the session appears, the track count equals the
//! stream's last answer, a track that crosses the seam keeps one id on the
//! strip, and the map shows the robot and the fleet fuser's people. Screenshots go to
//! `CYLINDTRACK_UI_SCREENSHOTS` when set (`make ui-screenshots`: docs/img).

#[macro_use]
mod tiers;

use cylindtrack::commands::map_accuracy::pose_of;
use cylindtrack::commands::simulate::SimulateArgs;
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, config::ServiceConfig};
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

fn chromium() -> String {
    std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_shows_the_session_its_tracks_one_id_across_the_seam_and_the_robot_on_the_map() {
    needs!("ui_browser", Chromium);
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    assert!(
        Path::new(&chromium()).is_file() && root.join("tests/ui/node_modules/playwright-core").is_dir(),
        "the browser test needs Chromium ({}) and playwright-core (tests/ui/node_modules): run `make browser-env`",
        chromium()
    );
    let mut config =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    // The map draws the fused fleet tracks too.
    config.fleet.enabled = true;
    let server = service::start(config).await.unwrap();
    let id = "robot-5/cam-0";
    let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let (tx, rx) = mpsc::channel(8);
    let open = pb::SessionOpen { session_id: id.into(), width: 2048, height: 480, ..Default::default() };
    tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await.unwrap();
    let mut answers = client.track(ReceiverStream::new(rx)).await.unwrap().into_inner();
    let mut args = SimulateArgs::new("seam", 3);
    args.frames = Some(180);
    let seq = args.sequence().unwrap();
    let frame_msg = |f: &cylindtrack::sim::SimFrame| {
        let items = f
            .detections
            .iter()
            .map(|d| pb::Detection {
                r#box: Some(pb::Box {
                    x: d.detection.bbox.x,
                    y: d.detection.bbox.y,
                    w: d.detection.bbox.w,
                    h: d.detection.bbox.h,
                }),
                score: d.detection.score,
                depth: d.detection.depth,
                ..Default::default()
            })
            .collect();
        let p = pose_of(f.pose.yaw);
        pb::TrackRequest {
            kind: Some(track_request::Kind::Frame(pb::Frame {
                frame_index: f.index,
                pose: Some(pb::Pose { x: p.x, y: p.y, yaw: p.yaw }),
                input: Some(pb::frame::Input::Detections(pb::Detections { items })),
                ..Default::default()
            })),
        }
    };
    // The first frame, so that the session is listed with a frame when the page opens.
    tx.send(frame_msg(&seq.frames[0])).await.unwrap();
    let mut last = answers.message().await.unwrap().unwrap();

    let mut check = Command::new("node");
    check
        .arg(root.join("tests/ui/check.mjs"))
        .args(["--base", &format!("http://{}", server.http_addr), "--session", id])
        .env("CHROMIUM", chromium())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    if let Ok(dir) = std::env::var("CYLINDTRACK_UI_SCREENSHOTS") {
        std::fs::create_dir_all(&dir).unwrap();
        check.args(["--screenshots", &dir]);
    }
    let mut child = check.spawn().expect("node runs");
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let ready = tokio::task::spawn_blocking(move || {
        let mut line = String::new();
        while out.read_line(&mut line).unwrap() > 0 {
            if line.trim() == "READY" {
                return Some(out);
            }
            line.clear();
        }
        None
    });
    let mut out = tokio::time::timeout(Duration::from_secs(60), ready)
        .await
        .expect("the page shows the session within a minute")
        .unwrap()
        .expect("check.mjs said READY (its stderr says why not)");

    // A track whose centre jumps by more than half the width between two
    // answers crossed the seam under one id.
    let width = 2048.0;
    let mut centres = std::collections::HashMap::new();
    let mut crossing = None;
    let note = |r: &pb::TrackResponse,
                centres: &mut std::collections::HashMap<u64, f64>,
                crossing: &mut Option<(u64, u64)>| {
        for t in &r.tracks {
            let b = t.r#box.unwrap();
            let cx = (b.x + b.w / 2.0).rem_euclid(width);
            if let Some(before) = centres.insert(t.id, cx)
                && (cx - before).abs() > width / 2.0
                && crossing.is_none()
            {
                *crossing = Some((t.id, r.frame_index));
            }
        }
    };
    note(&last, &mut centres, &mut crossing);
    for f in &seq.frames[1..] {
        tx.send(frame_msg(f)).await.unwrap();
        last = answers.message().await.unwrap().unwrap();
        assert!(last.error.is_none(), "{:?}", last.error);
        note(&last, &mut centres, &mut crossing);
        // About the scene's 30 frames a second, as a robot streams.
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    let (crossing_id, crossing_frame) = crossing.expect("the seam scene has a track crossing the seam");
    let expectations = serde_json::json!({
        "last_frame": last.frame_index,
        "track_count": last.tracks.len(),
        "crossing_id": crossing_id,
        "crossing_frame": crossing_frame,
    });
    let mut stdin = child.stdin.take().unwrap();
    writeln!(stdin, "{expectations}").unwrap();
    drop(stdin);
    let status = tokio::task::spawn_blocking(move || {
        let mut rest = String::new();
        let _ = std::io::Read::read_to_string(out.get_mut(), &mut rest);
        (child.wait().unwrap(), rest)
    });
    let (status, rest) = tokio::time::timeout(Duration::from_secs(120), status).await.expect("check.mjs ends").unwrap();
    assert!(status.success(), "the browser check failed ({status}); its output: {rest}");
    assert!(rest.contains("OK"), "{rest}");
    drop(tx);
    server.shutdown().await.unwrap();
}
