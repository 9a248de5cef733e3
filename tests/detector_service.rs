//! Frames in, tracks out, through the real service: image frames streamed
//! over gRPC are detected by the reference model and tracked; bad images are
//! answered in-band and the stream goes on; health, readiness and metrics
//! say which provider runs; a detector that cannot load either stops the
//! start or, when not required, is reported per frame. And, as processes:
//! tracking from rendered frames against tracking from the simulator's own
//! detections, both scored by `cylindtrack eval`.

#[macro_use]
mod tiers;

mod detector_common;
mod http_common;
mod store_common;

use cylindtrack::commands::simulate::SimulateArgs;
use cylindtrack::service::config::ServiceConfig;
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, Server};
use detector_common::{root, setup};
use std::io::Cursor;
use std::process::Command;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

const W: u32 = 2048;
const H: u32 = 480;

fn reference_model() -> std::path::PathBuf {
    root().join("models/reference/detector.onnx")
}

fn config_with_detector() -> ServiceConfig {
    let mut c = detector_common::service_config(reference_model());
    c.detector.max_batch = 4;
    c.detector.max_queue_delay_us = 1000;
    c
}

fn jpeg(img: &image::RgbImage) -> Vec<u8> {
    let mut data = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut Cursor::new(&mut data), 88).encode_image(img).unwrap();
    data
}

/// Rendered frames of a simulated seam scene, as JPEG.
fn rendered(frames: u64) -> Vec<Vec<u8>> {
    let mut args = SimulateArgs::new("seam", 3);
    args.frames = Some(frames);
    let seq = args.sequence().unwrap();
    seq.frames.iter().map(|f| jpeg(&cylindtrack::sim::raster::render_frame(&seq.frame, f))).collect()
}

fn session_open(id: &str) -> pb::SessionOpen {
    pb::SessionOpen {
        session_id: id.into(),
        width: W,
        height: H,
        fps: 30.0,
        input: pb::InputKind::Images as i32,
        ..Default::default()
    }
}

fn open(id: &str) -> pb::TrackRequest {
    pb::TrackRequest { kind: Some(track_request::Kind::Open(session_open(id))) }
}

fn image_frame(index: u64, format: pb::ImageFormat, data: Vec<u8>) -> pb::TrackRequest {
    pb::TrackRequest {
        kind: Some(track_request::Kind::Frame(pb::Frame {
            frame_index: index,
            input: Some(pb::frame::Input::Image(pb::Image { format: format as i32, data, width: 0, height: 0 })),
            ..Default::default()
        })),
    }
}

async fn stream(grpc: std::net::SocketAddr, requests: Vec<pb::TrackRequest>) -> Vec<pb::TrackResponse> {
    let mut client = TrackingServiceClient::connect(format!("http://{grpc}"))
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20);
    let (tx, rx) = mpsc::channel(8);
    let sender = tokio::spawn(async move {
        for r in requests {
            tx.send(r).await.unwrap();
        }
    });
    let mut responses = client.track(ReceiverStream::new(rx)).await.unwrap().into_inner();
    let mut out = Vec::new();
    while let Some(r) = responses.message().await.unwrap() {
        out.push(r);
    }
    sender.await.unwrap();
    out
}

async fn http_get(server: &Server, path: &str) -> (u16, String) {
    store_common::http(&server.http_addr.to_string(), "GET", path).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn image_frames_come_back_as_tracks_and_bad_images_are_answered_in_band() {
    needs!("detector_service", Pip);
    let server = service::start(config_with_detector()).await.unwrap();
    let frames = rendered(40);
    let mut requests = vec![open("robot-1/cam-0")];
    for (k, data) in frames.iter().enumerate() {
        let index = k as u64 + 1;
        let request = match index {
            // a corrupt JPEG and a PNG of the wrong size in the middle of the stream
            15 => image_frame(index, pb::ImageFormat::Jpeg, data[..data.len() / 50].to_vec()),
            16 => {
                let mut png = Vec::new();
                image::RgbImage::new(640, 160).write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
                image_frame(index, pb::ImageFormat::Png, png)
            }
            _ => image_frame(index, pb::ImageFormat::Jpeg, data.clone()),
        };
        requests.push(request);
    }
    let responses = stream(server.grpc_addr, requests).await;
    assert_eq!(responses.len(), frames.len(), "one response per frame");
    for (k, r) in responses.iter().enumerate() {
        assert_eq!(r.frame_index, k as u64 + 1, "responses in order");
    }
    let corrupt = responses[14].error.as_ref().expect("frame 15 is refused");
    assert_eq!(corrupt.code, "INVALID_ARGUMENT");
    assert!(corrupt.message.contains("frame.image.data"), "{}", corrupt.message);
    let small = responses[15].error.as_ref().expect("frame 16 is refused");
    assert!(small.message.contains("640x160") && small.message.contains("2048x480"), "{}", small.message);

    let good: Vec<&pb::TrackResponse> = responses.iter().filter(|r| r.error.is_none()).collect();
    assert_eq!(good.len(), frames.len() - 2, "the stream goes on after a bad frame");
    let last = good.last().unwrap();
    assert!(!last.tracks.is_empty(), "people in the scene become tracks");
    assert!(last.tracks.iter().all(|t| t.depth.is_some_and(|d| d > 0.0)), "the detector's depth reaches the tracks");
    let timings = last.timings.as_ref().unwrap();
    assert!(timings.detector_us > 0 && timings.detector_batch >= 1 && timings.detections > 0, "{timings:?}");
    assert!(timings.server_us >= timings.detector_us);

    let (status, ready) = http_get(&server, "/readyz").await;
    assert_eq!(status, 200);
    assert!(ready.contains("ready: provider cpu"), "{ready}");
    let (_, metrics) = http_get(&server, "/metrics").await;
    let batches = metrics
        .lines()
        .find(|l| l.starts_with("cylindtrack_detector_batch_size_count{provider=\"cpu\"}"))
        .expect("batch size histogram");
    let count: f64 = batches.split_whitespace().last().unwrap().parse().unwrap();
    assert!(count >= 1.0 && count <= (frames.len() - 2) as f64, "{batches}");
    assert!(metrics.contains("cylindtrack_detector_info{model="), "detector info gauge");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_share_batches_and_each_keeps_its_frame_order() {
    needs!("detector_service", Pip);
    let mut config = config_with_detector();
    // long enough for the four streams' frames to meet in the queue
    config.detector.max_queue_delay_us = 100_000;
    let server = service::start(config).await.unwrap();
    let frames = rendered(6);
    let streams: Vec<_> = (0..4)
        .map(|k| {
            let mut requests = vec![open(&format!("robot-{k}/cam-0"))];
            requests.extend(
                frames.iter().enumerate().map(|(i, d)| image_frame(i as u64 + 1, pb::ImageFormat::Jpeg, d.clone())),
            );
            stream(server.grpc_addr, requests)
        })
        .collect();
    let results = futures_join_all(streams).await;
    let mut largest = 0;
    for responses in &results {
        let indices: Vec<u64> = responses.iter().map(|r| r.frame_index).collect();
        assert_eq!(indices, (1..=frames.len() as u64).collect::<Vec<_>>(), "each session in its own order");
        assert!(responses.iter().all(|r| r.error.is_none()));
        largest = largest.max(responses.iter().map(|r| r.timings.as_ref().unwrap().detector_batch).max().unwrap());
    }
    assert!(largest > 1, "frames of different sessions must share a batch (largest {largest})");
    // the same frames give the same tracks in every session, batched or not
    for responses in &results[1..] {
        for (a, b) in responses.iter().zip(&results[0]) {
            let ids = |r: &pb::TrackResponse| r.tracks.iter().map(|t| t.id).collect::<Vec<_>>();
            assert_eq!(ids(a), ids(b), "frame {}", a.frame_index);
        }
    }
    server.shutdown().await.unwrap();
}

async fn futures_join_all<F>(futures: Vec<F>) -> Vec<F::Output>
where
    F: std::future::Future + Send + 'static,
    F::Output: Send + 'static,
{
    let handles: Vec<_> = futures.into_iter().map(tokio::spawn).collect();
    let mut out = Vec::new();
    for h in handles {
        out.push(h.await.unwrap());
    }
    out
}

async fn http_post(server: &Server, path: &str, content_type: &str, body: &[u8]) -> (u16, serde_json::Value) {
    http_post_to(server.http_addr, path, content_type, body).await
}

async fn http_post_to(
    addr: std::net::SocketAddr,
    path: &str,
    content_type: &str,
    body: &[u8],
) -> (u16, serde_json::Value) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "POST {path} HTTP/1.1\r\nhost: x\r\ncontent-type: {content_type}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).await.unwrap();
    s.write_all(body).await.unwrap();
    let mut text = Vec::new();
    s.read_to_end(&mut text).await.unwrap();
    let text = String::from_utf8_lossy(&text);
    let status = text.split_whitespace().nth(1).unwrap().parse().unwrap();
    let body = text.split("\r\n\r\n").nth(1).unwrap_or_default();
    (status, serde_json::from_str(body).unwrap_or(serde_json::Value::Null))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_clients_post_images_and_get_tracks() {
    needs!("detector_service", Pip);
    let mut config = config_with_detector();
    // The provider's default: one frame per call on CPU, so a lone frame
    // never waits max_queue_delay_us for company.
    config.detector.max_batch = 0;
    let server = service::start(config).await.unwrap();
    let (_, ready) = http_get(&server, "/readyz").await;
    assert!(ready.contains("provider cpu, max_batch 1,"), "{ready}");
    let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    // Declared for detections (the HTTP create's default), then fed images.
    let create = br#"{"session_id":"robot-4/cam-0","width":2048,"height":480}"#;
    let (status, made) = http_post(&server, "/v1/sessions", "application/json", create).await;
    assert_eq!((status, made["input"].as_str()), (200, Some("detections")), "{made}");
    let frames = rendered(5);
    let mut last = serde_json::Value::Null;
    for (k, data) in frames.iter().enumerate() {
        let path = format!("/v1/sessions/robot-4%2Fcam-0/images?frame_index={}", k + 1);
        let (status, body) = http_post(&server, &path, "image/jpeg", data).await;
        assert_eq!(status, 200, "{body}");
        last = body;
    }
    assert!(!last["tracks"].as_array().unwrap().is_empty(), "{last}");
    // The detector's part, as the gRPC answer carries it.
    let timings = &last["timings"];
    assert!(timings["detector_us"].as_u64().unwrap() > 0 && timings["detections"].as_u64().unwrap() > 0, "{last}");
    assert_eq!(timings["detector_batch"], 1, "{last}");
    assert!(timings["server_us"].as_u64().unwrap() >= timings["detector_us"].as_u64().unwrap(), "{last}");
    let got = client.get_session(pb::GetSessionRequest { session_id: "robot-4/cam-0".into() }).await.unwrap();
    assert_eq!(got.into_inner().input, pb::InputKind::Images as i32, "the session says what it is fed");
    let (_, listed) = http_post(&server, "/v1/sessions", "application/json", create).await;
    assert_eq!(listed["input"], "images", "{listed}");
    let images = br#"{"session_id":"robot-5/cam-0","width":2048,"height":480,"input":"images"}"#;
    let (status, made) = http_post(&server, "/v1/sessions", "application/json", images).await;
    assert_eq!((status, made["input"].as_str()), (200, Some("images")), "HTTP create takes input: {made}");
    let (status, body) =
        http_post(&server, "/v1/sessions/robot-4%2Fcam-0/images?frame_index=9", "text/plain", b"x").await;
    assert_eq!(status, 415);
    assert!(body["message"].as_str().unwrap().contains("content-type"), "{body}");
    let (status, body) =
        http_post(&server, "/v1/sessions/robot-4%2Fcam-0/images?frame_index=9", "image/png", b"xyz").await;
    assert_eq!((status, body["code"].as_str()), (400, Some("INVALID_ARGUMENT")), "{body}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retrying_the_last_image_frame_replays_without_detecting_again() {
    needs!("detector_service", Pip);
    let server = service::start(config_with_detector()).await.unwrap();
    let frames = rendered(3);
    let requests = vec![
        open("robot-2/cam-0"),
        image_frame(1, pb::ImageFormat::Jpeg, frames[0].clone()),
        image_frame(2, pb::ImageFormat::Jpeg, frames[1].clone()),
        image_frame(2, pb::ImageFormat::Jpeg, frames[1].clone()),
        image_frame(1, pb::ImageFormat::Jpeg, frames[0].clone()),
    ];
    let r = stream(server.grpc_addr, requests).await;
    assert!(r[2].replayed && r[2].tracks == r[1].tracks);
    assert_eq!(r[2].timings.as_ref().unwrap().detector_us, 0, "a replay does not run the detector");
    let late = r[3].error.as_ref().unwrap();
    assert_eq!(late.code, "FAILED_PRECONDITION");
    assert!(late.message.contains("frame_index 1") && late.message.contains("last frame 2"), "{}", late.message);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_detector_that_cannot_load_stops_the_start_or_is_reported_per_frame() {
    needs!("detector_service", Pip);
    let mut config = config_with_detector();
    config.detector.model = Some("/nonexistent/detector.onnx".into());
    let e = service::start(config.clone()).await.err().expect("a required detector that cannot load stops the start");
    assert!(e.to_string().contains("/nonexistent/detector.onnx"), "{e}");

    config.detector.required = false;
    let server = service::start(config).await.unwrap();
    let (status, ready) = http_get(&server, "/readyz").await;
    assert_eq!(status, 200, "detections are still served");
    assert!(ready.contains("failed:") && ready.contains("/nonexistent/detector.onnx"), "{ready}");
    let detections = pb::TrackRequest {
        kind: Some(track_request::Kind::Frame(pb::Frame {
            frame_index: 2,
            input: Some(pb::frame::Input::Detections(pb::Detections {
                items: vec![pb::Detection {
                    r#box: Some(pb::Box { x: 10.0, y: 10.0, w: 20.0, h: 50.0 }),
                    score: 0.9,
                    ..Default::default()
                }],
            })),
            ..Default::default()
        })),
    };
    let r = stream(
        server.grpc_addr,
        vec![open("robot-3/cam-0"), image_frame(1, pb::ImageFormat::Png, vec![1, 2, 3]), detections],
    )
    .await;
    let refused = r[0].error.as_ref().unwrap();
    assert_eq!(refused.code, "FAILED_PRECONDITION");
    assert!(refused.message.contains("could not be loaded"), "{}", refused.message);
    assert!(r[1].error.is_none() && r[1].tracks.len() == 1);
    server.shutdown().await.unwrap();
}

fn cylindtrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
}

fn idf1(gt: &std::path::Path, tracks: &std::path::Path) -> f64 {
    let out = cylindtrack()
        .args(["eval", "--width", "2048", "--height", "480", "--json", "--gt"])
        .arg(gt)
        .arg("--tracks")
        .arg(tracks)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // file mode: the sequence's row and the combined row are the same numbers
    let row = json.as_object().and_then(|o| o.values().next()).expect("a row in the eval JSON");
    row["IDF1"].as_f64().expect("IDF1 in the eval JSON")
}

/// The README's demo, end to end: simulate with frames, serve with the
/// reference detector, stream the frames, score; and the same scene tracked
/// from the simulator's own detections, for comparison.
#[test]
fn tracking_from_rendered_frames_comes_within_reach_of_tracking_from_simulated_detections() {
    needs!("detector_service", Pip);
    setup("setup_ort.sh");
    let dir = tempfile::tempdir().unwrap();
    let status = cylindtrack()
        .args(["simulate", "--scenario", "seam", "--seed", "11", "--frames", "150", "--render", "--out"])
        .arg(dir.path())
        .status()
        .unwrap();
    assert!(status.success());
    let seq = dir.path().join("seam-11");
    let env = [
        ("CYLINDTRACK__DETECTOR__MODEL", reference_model().display().to_string()),
        ("CYLINDTRACK__DETECTOR__THREADS", "1".to_string()),
        ("CYLINDTRACK__DETECTOR__MAX_BATCH", "4".to_string()),
        ("CYLINDTRACK__STORE__URL", "none".to_string()),
    ];
    let server = store_common::ServerProcess::start(&env, &dir.path().join("serve.log"));
    let grpc = server.grpc.clone();

    let from_frames = dir.path().join("from_frames.txt");
    let out = cylindtrack()
        .args(["stream", "--target", &grpc, "--width", "2048", "--height", "480", "--images"])
        .arg(seq.join("img1"))
        .arg("--out")
        .arg(&from_frames)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let from_detections = dir.path().join("from_detections.txt");
    let status = cylindtrack()
        .args(["track", "--width", "2048", "--height", "480", "--detections"])
        .arg(seq.join("det/det.txt"))
        .arg("--out")
        .arg(&from_detections)
        .status()
        .unwrap();
    assert!(status.success());

    let gt = seq.join("gt/gt.txt");
    let (frames_idf1, detections_idf1) = (idf1(&gt, &from_frames), idf1(&gt, &from_detections));
    eprintln!("IDF1 from rendered frames {frames_idf1:.1}, from simulated detections {detections_idf1:.1}");
    assert!(detections_idf1 > 50.0, "the simulated detections track well ({detections_idf1})");
    assert!(
        frames_idf1 > detections_idf1 - 20.0,
        "tracking from frames ({frames_idf1:.1}) must come within 20 IDF1 of tracking from detections ({detections_idf1:.1})"
    );
}

/// A GET whose body may be binary: status, lower-cased head, body bytes.
async fn http_get_bytes(server: &Server, path: &str) -> (u16, String, Vec<u8>) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(server.http_addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n").as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).await.unwrap();
    let at = raw.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
    let head = String::from_utf8_lossy(&raw[..at]).to_ascii_lowercase();
    (head[9..12].parse().unwrap(), head, raw[at + 4..].to_vec())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_watched_image_session_keeps_its_latest_image_for_the_page() {
    needs!("detector_service", Pip);
    let server = service::start(config_with_detector()).await.unwrap();
    let create = format!(r#"{{"session_id":"eye","width":{W},"height":{H},"input":"images"}}"#);
    assert_eq!(http_post(&server, "/v1/sessions", "application/json", create.as_bytes()).await.0, 200);
    let frames = rendered(3);
    // Nobody watches: nothing is kept.
    let (status, _) = http_post(&server, "/v1/sessions/eye/images?frame_index=1", "image/jpeg", &frames[0]).await;
    assert_eq!(status, 200);
    let (status, _, body) = http_get_bytes(&server, "/v1/sessions/eye/image").await;
    assert_eq!(status, 404, "{}", String::from_utf8_lossy(&body));
    let mut events = http_common::SseClient::connect(server.http_addr, "/v1/sessions/eye/events", &[], false).await;
    let latest = events.next_within(10).await.unwrap();
    assert_eq!((latest.json()["frame_index"].as_u64(), latest.json()["has_image"].as_bool()), (Some(1), Some(false)));
    let (status, _) = http_post(&server, "/v1/sessions/eye/images?frame_index=2", "image/jpeg", &frames[1]).await;
    assert_eq!(status, 200);
    let e = events.next_within(30).await.unwrap();
    assert_eq!((e.json()["frame_index"].as_u64(), e.json()["has_image"].as_bool()), (Some(2), Some(true)));
    let (status, head, body) = http_get_bytes(&server, "/v1/sessions/eye/image").await;
    assert_eq!(status, 200);
    assert!(head.contains("content-type: image/jpeg") && head.contains("x-frame-index: 2"), "{head}");
    assert_eq!(body, frames[1], "the image as sent");
    // Raw RGB8 comes back as PNG with the same pixels.
    let mut args = SimulateArgs::new("seam", 3);
    args.frames = Some(3);
    let seq = args.sequence().unwrap();
    let raw = cylindtrack::sim::raster::render_frame(&seq.frame, &seq.frames[2]);
    let path = format!("/v1/sessions/eye/images?frame_index=3&width={W}&height={H}");
    assert_eq!(http_post(&server, &path, "application/octet-stream", raw.as_raw()).await.0, 200);
    let (status, head, body) = http_get_bytes(&server, "/v1/sessions/eye/image").await;
    assert!(status == 200 && head.contains("content-type: image/png") && head.contains("x-frame-index: 3"), "{head}");
    let png = image::load_from_memory(&body).unwrap().to_rgb8();
    assert_eq!(png.as_raw(), raw.as_raw());
    server.shutdown().await.unwrap();
}

fn gauge(metrics: &str, name: &str) -> f64 {
    metrics
        .lines()
        .find_map(|l| l.strip_prefix(name).and_then(|rest| rest.trim().parse().ok()))
        .unwrap_or_else(|| panic!("no {name} in /metrics"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn image_sessions_have_a_pixel_limit_and_decodes_share_one_memory_budget() {
    needs!("detector_service", Pip);
    let mut config = config_with_detector();
    // Room for one frame of 2048x480 at a time (about 7 MiB with its
    // preprocessing buffers), so four sessions posting at once must queue.
    config.limits.decode_memory_bytes = 12 << 20;
    config.limits.decode_wait_secs = 30.0;
    let server = service::start(config).await.unwrap();
    let frames = rendered(3);

    // A session declared far larger than the model's input is refused per
    // frame, before anything is decoded, naming the setting.
    let huge = br#"{"session_id":"bomb/cam-0","width":8192,"height":8192,"input":"images"}"#;
    let (status, made) = http_post(&server, "/v1/sessions", "application/json", huge).await;
    assert_eq!(status, 200, "{made}");
    let (status, body) =
        http_post(&server, "/v1/sessions/bomb%2Fcam-0/images?frame_index=1", "image/jpeg", &frames[0]).await;
    assert_eq!((status, body["code"].as_str()), (400, Some("INVALID_ARGUMENT")), "{body}");
    assert!(body["message"].as_str().unwrap().contains("limits.max_image_pixels"), "{body}");

    // Four sessions at once through a budget that holds one: every frame is
    // answered, none is refused, and the budget is all given back.
    let posts = (0..4).map(|k| {
        let addr = server.http_addr;
        let frames = frames.clone();
        async move {
            let create = format!(r#"{{"session_id":"fair-{k}","width":{W},"height":{H},"input":"images"}}"#);
            let (status, made) = http_post_to(addr, "/v1/sessions", "application/json", create.as_bytes()).await;
            assert_eq!(status, 200, "{made}");
            let mut statuses = Vec::new();
            for (i, data) in frames.iter().enumerate() {
                let path = format!("/v1/sessions/fair-{k}/images?frame_index={}", i + 1);
                statuses.push(http_post_to(addr, &path, "image/jpeg", data).await.0);
            }
            statuses
        }
    });
    let statuses = futures_join_all(posts.collect()).await;
    assert!(statuses.iter().flatten().all(|&s| s == 200), "{statuses:?}");
    let (_, metrics) = http_get(&server, "/metrics").await;
    assert_eq!(gauge(&metrics, "cylindtrack_decode_memory_bytes"), 0.0, "the budget is given back");
    server.shutdown().await.unwrap();

    // A budget below one frame refuses it with RESOURCE_EXHAUSTED naming the
    // setting, and the session goes on taking frames that fit.
    let mut config = config_with_detector();
    config.limits.decode_memory_bytes = 1 << 20;
    let server = service::start(config).await.unwrap();
    let create = format!(r#"{{"session_id":"tight","width":{W},"height":{H},"input":"images"}}"#);
    assert_eq!(http_post(&server, "/v1/sessions", "application/json", create.as_bytes()).await.0, 200);
    let (status, body) = http_post(&server, "/v1/sessions/tight/images?frame_index=1", "image/jpeg", &frames[0]).await;
    assert_eq!((status, body["code"].as_str()), (429, Some("RESOURCE_EXHAUSTED")), "{body}");
    assert!(body["message"].as_str().unwrap().contains("limits.decode_memory_bytes"), "{body}");
    let (_, metrics) = http_get(&server, "/metrics").await;
    assert_eq!(gauge(&metrics, "cylindtrack_decode_memory_bytes"), 0.0);
    assert!(
        metrics.contains(r#"cylindtrack_quota_refusals_total{resource="decode_memory",scope="service"} 1"#),
        "the refusal is counted"
    );
    let frame = br#"{"frame_index":1,"detections":[]}"#;
    let (status, body) = http_post(&server, "/v1/sessions/tight/frames", "application/json", frame).await;
    assert_eq!(status, 200, "the refused image did not damage the session: {body}");
    server.shutdown().await.unwrap();
}
