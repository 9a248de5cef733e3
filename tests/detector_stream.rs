//! A stateful (streaming) detector: each session's state is fed back frame
//! after frame, stacked with other sessions' in shared batches, and never
//! seen by another session — after interleaving, a cancelled frame, an
//! evicted session, a closed and reopened id — and it survives kill -9 in
//! the session's checkpoint.
//!
//! The model (`detr_stream`, made by tools/detector_reference.py) has the
//! history in its depth: with x_t the mean of frame t's input tensor (v/255
//! for a frame of one grey level v) and the state starting at 0.5,
//! `depth_t = 1 + x_t + 0.5 x_{t-1} + 0.25 x_{t-2}`. The expected depths
//! below are that formula, computed here from the grey levels sent.

#[macro_use]
mod tiers;

mod detector_common;
mod store_common;

use cylindtrack::Error;
use cylindtrack::detector::{
    DetectorPool, EngineOptions, ImageFormat, ImageInput, ModelSpec, PoolMetrics, PoolSettings, SequenceStep,
    StreamState,
};
use cylindtrack::service::auth::Caller;
use cylindtrack::service::auth::Identity;
use cylindtrack::service::config::ServiceConfig;
use cylindtrack::service::proto as pb;
use cylindtrack::service::wire::frame::{FrameInput, FramePayload};
use cylindtrack::session::{InputKind, SessionKey, SessionSpec};
use detector_common::{models, runtime, setup};
use std::sync::Arc;
use std::time::{Duration, Instant};
use store_common::Stream;

const W: u32 = 64;
const H: u32 = 32;
const INITIAL: f64 = 0.5;
const RESET_GAP: u64 = 2;

fn model() -> std::path::PathBuf {
    models().join("detr_stream.onnx")
}

fn grey(v: u8) -> ImageInput {
    ImageInput { format: ImageFormat::Rgb8, data: vec![v; (W * H * 3) as usize], width: Some(W), height: Some(H) }
}

/// The depth the model must give frame `t` of a sequence that started at
/// frame `start`: its state holds the frames the sequence detected before
/// `t` (whatever their indices), the initial value before the first.
fn expected(levels: &[(u64, u8)], start: u64, t: u64) -> f64 {
    let seen: Vec<f64> =
        levels.iter().filter(|(f, _)| (start..=t).contains(f)).map(|(_, v)| *v as f64 / 255.0).collect();
    let back = |k: usize| if seen.len() > k { seen[seen.len() - 1 - k] } else { INITIAL };
    assert!(levels.iter().any(|(f, _)| *f == t), "a level for frame {t}");
    1.0 + back(0) + 0.5 * back(1) + 0.25 * back(2)
}

/// The formula in f64 against the model's f32 arithmetic (a mean over
/// 6144 values, then three sums).
const FORMULA_TOLERANCE: f64 = 5e-5;

fn pool(settings: PoolSettings) -> DetectorPool {
    let spec = Arc::new(ModelSpec::load(&model(), None).unwrap());
    DetectorPool::start(&runtime(), &model(), spec, &EngineOptions::default(), &settings, |_| PoolMetrics::default())
        .unwrap()
}

fn settings(max_batch: usize, delay_us: u64) -> PoolSettings {
    PoolSettings { workers: 1, max_batch, max_queue_delay_us: delay_us, queue_capacity: 64 }
}

/// Both confident boxes carry the same depth; returns it.
fn depth_of(detections: &[cylindtrack::tracker::Detection]) -> f64 {
    assert_eq!(detections.len(), 2, "{detections:?}");
    let d = detections[0].depth.unwrap();
    assert!((detections[1].depth.unwrap() - d).abs() < 1e-9);
    d
}

/// One sequence through the pool as the service drives it: each frame
/// continues from the last frame's state unless the gap restarts it.
struct Sequence {
    id: u64,
    last: Option<Arc<StreamState>>,
    start: u64,
    levels: Vec<(u64, u8)>,
}

impl Sequence {
    fn new(id: u64) -> Self {
        Self { id, last: None, start: 1, levels: Vec::new() }
    }

    async fn detect(&mut self, pool: &DetectorPool, frame: u64, level: u8) -> (f64, f64, usize) {
        let stream = pool.spec().stream.as_ref().unwrap();
        let previous = stream.continued(self.last.as_ref(), frame);
        if previous.is_none() {
            self.start = frame;
        }
        let step = SequenceStep { sequence: self.id, frame, previous };
        let got = pool.detect(grey(level), (W, H), Some(step)).await.unwrap();
        self.levels.push((frame, level));
        self.last = got.state.clone();
        assert_eq!(got.state.as_ref().unwrap().frame, frame);
        (depth_of(&got.detections), expected(&self.levels, self.start, frame), got.batch_size)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sequence_carries_its_state_frame_to_frame_and_a_gap_restarts_it() {
    needs!("detector_stream", Pip);
    let pool = pool(settings(1, 0));
    assert_eq!(pool.spec().stream.as_ref().unwrap().reset_gap, RESET_GAP);
    let mut s = Sequence::new(1);
    // frames 1..=5, then 7 (a gap of 2: continues), then 10 (a gap of 3 > reset_gap: restarts)
    for (frame, level) in [(1, 40u8), (2, 200), (3, 10), (4, 250), (5, 0), (7, 128), (10, 77), (11, 3)] {
        let (got, want, _) = s.detect(&pool, frame, level).await;
        assert!((got - want).abs() < FORMULA_TOLERANCE, "frame {frame}: depth {got}, the formula {want}");
        assert_eq!(s.start, if frame >= 10 { 10 } else { 1 }, "frame {frame}");
    }
    // The start really is the initial state: 1 + x + 0.75 * 0.5.
    let mut fresh = Sequence::new(2);
    let (got, _, _) = fresh.detect(&pool, 1, 255).await;
    assert!((got - (2.0 + 0.375)).abs() < FORMULA_TOLERANCE, "{got}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn interleaved_sequences_in_shared_batches_get_what_each_gets_alone() {
    needs!("detector_stream", Pip);
    let shared = Arc::new(pool(settings(4, 30_000)));
    let alone = pool(settings(1, 0));
    let levels = |seq: u64, f: u64| ((seq * 37 + f * f * 11) % 256) as u8;
    let mut sequences: Vec<Sequence> = (1..=6).map(Sequence::new).collect();
    let mut shared_batches = 0;
    let mut depths: std::collections::HashMap<(u64, u64), f64> = Default::default();
    for frame in 1..=10u64 {
        // every sequence's frame `frame` at once, so batches mix sequences
        let mut tasks = Vec::new();
        for mut s in std::mem::take(&mut sequences) {
            let pool = shared.clone();
            tasks.push(tokio::spawn(async move {
                let r = s.detect(&pool, frame, levels(s.id, frame)).await;
                (s, r)
            }));
        }
        for t in tasks {
            let (s, (got, want, batch)) = t.await.unwrap();
            assert!((got - want).abs() < FORMULA_TOLERANCE, "sequence {} frame {frame}: {got} vs {want}", s.id);
            depths.insert((s.id, frame), got);
            shared_batches += (batch > 1) as usize;
            sequences.push(s);
        }
    }
    assert!(shared_batches > 0, "no batch held frames of two sequences: the test proved nothing");
    // Alone, one frame per call: the same depths.
    for s in &sequences {
        let mut solo = Sequence::new(100 + s.id);
        for &(frame, level) in &s.levels {
            let (got, _, batch) = solo.detect(&alone, frame, level).await;
            assert_eq!(batch, 1);
            let shared = depths[&(s.id, frame)];
            assert!((got - shared).abs() < 1e-5, "sequence {} frame {frame}: alone {got}, shared {shared}", s.id);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_never_holds_two_frames_of_one_sequence() {
    needs!("detector_stream", Pip);
    let metrics = PoolMetrics::default();
    let batch_size = metrics.batch_size.clone();
    let spec = Arc::new(ModelSpec::load(&model(), None).unwrap());
    let pool = DetectorPool::start(
        &runtime(),
        &model(),
        spec.clone(),
        &EngineOptions::default(),
        &settings(8, 100_000),
        |_| metrics,
    )
    .unwrap();
    let input = |v: u8| {
        let frame =
            cylindtrack::detector::RgbFrame::new(W as usize, H as usize, vec![v; (W * H * 3) as usize]).unwrap();
        cylindtrack::detector::pool::preprocess(&spec, &frame)
    };
    // Four frames of sequence 1 and one of sequence 2, queued together.
    let mut receivers = Vec::new();
    for (sequence, frame) in [(1, 1), (1, 2), (2, 1), (1, 3), (1, 4)] {
        let (i, g) = input(10 * frame as u8);
        let step = SequenceStep { sequence, frame, previous: None };
        receivers.push(pool.submit(i, g, Some(step)).unwrap());
    }
    let mut sizes = Vec::new();
    for r in receivers {
        sizes.push(r.await.unwrap().unwrap().batch_size);
    }
    assert_eq!(sizes, vec![2, 1, 2, 1, 1], "sequence 1's frames each in a batch of their own, 2 joins the first");
    assert_eq!(batch_size.get_sample_count(), 4);
}

#[test]
fn a_stateful_model_without_its_contract_or_with_another_shape_is_refused_by_name() {
    needs!("detector_stream", Pip);
    let dir = tempfile::tempdir().unwrap();
    let onnx = dir.path().join("m.onnx");
    std::fs::copy(model(), &onnx).unwrap();
    let contract = std::fs::read_to_string(models().join("detr_stream.toml")).unwrap();
    let stateless = contract.split("[stream]").next().unwrap().to_string();
    let load = |text: &str| {
        std::fs::write(dir.path().join("m.toml"), text).unwrap();
        let spec = Arc::new(ModelSpec::load(&onnx, None)?);
        cylindtrack::detector::Engine::load(&runtime(), &onnx, spec, &EngineOptions::default()).map(|_| ())
    };
    let e = load(&stateless).unwrap_err().to_string();
    assert!(e.contains("`state`") && e.contains("[[stream.state]]"), "{e}");
    let e = load(&contract.replace("shape = [2, 4]", "shape = [3, 4]")).unwrap_err().to_string();
    assert!(e.contains("state input `state`") && e.contains("[B, 3, 4]"), "{e}");
    let e = load(&contract.replace("output = \"state_out\"", "output = \"nope\"")).unwrap_err().to_string();
    assert!(e.contains("`nope`"), "{e}");
    let e = load(&contract.replace("reset_gap = 2", "reset_gap = 0")).unwrap_err().to_string();
    assert!(e.contains("stream.reset_gap"), "{e}");
    load(&contract).unwrap();
}

// ---------------------------------------------------------------------------
// Through the service

fn config() -> ServiceConfig {
    let mut c = detector_common::service_config(model());
    c.detector.max_batch = 4;
    c.detector.max_queue_delay_us = 20_000;
    c
}

fn spec() -> SessionSpec {
    SessionSpec {
        width: W,
        height: H,
        fps: 10.0,
        preset: String::new(),
        settings: Default::default(),
        input: InputKind::Images,
        mounting: None,
    }
    .with_defaults()
}

fn caller() -> Caller {
    Caller { identity: Arc::new(Identity::anonymous("default")), tenant: "default".into() }
}

fn image_frame(frame_index: u64, level: u8) -> FrameInput {
    FrameInput { frame_index, ego_yaw: None, pose: None, timestamp: None, payload: FramePayload::Image(grey(level)) }
}

/// The observed depth of every tracked track (all matched this frame);
/// `None` before the tracker confirms one.
fn observed(step: &cylindtrack::tracker::StepOutput) -> Option<f64> {
    let tracked: Vec<f64> = step
        .tracks
        .iter()
        .filter(|t| t.state == cylindtrack::tracker::TrackState::Tracked)
        .map(|t| t.observed_depth.unwrap())
        .collect();
    let first = *tracked.first()?;
    assert!(tracked.iter().all(|d| (d - first).abs() < 1e-9), "{tracked:?}");
    Some(first)
}

/// A session's frames as the service saw them, checked against the formula.
struct Checked {
    key: SessionKey,
    start: u64,
    levels: Vec<(u64, u8)>,
    checked: usize,
    /// Frames that shared their batch with another session's.
    shared: usize,
}

impl Checked {
    fn new(id: &str) -> Self {
        let key = SessionKey { tenant: "default".into(), id: id.into() };
        Self { key, start: 1, levels: Vec::new(), checked: 0, shared: 0 }
    }

    fn restart_at(&mut self, frame: u64) {
        self.start = frame;
        self.levels.clear();
    }

    async fn send(&mut self, server: &cylindtrack::service::Server, frame: u64, level: u8) {
        let session = server.manager.get(&self.key).unwrap();
        let r =
            server.manager.answer(&session, &caller(), Ok(image_frame(frame, level)), Instant::now()).await.unwrap();
        self.shared += (r.detector.as_ref().unwrap().batch_size > 1) as usize;
        self.levels.retain(|(f, _)| *f != frame);
        self.levels.push((frame, level));
        if let Some(d) = observed(&r.step) {
            let want = expected(&self.levels, self.start, frame);
            assert!(
                (d - want).abs() < FORMULA_TOLERANCE,
                "{} frame {frame}: depth {d}, the formula {want}",
                self.key.id
            );
            self.checked += 1;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_detect_as_each_alone_through_cancels_replays_evictions_and_reopens() {
    needs!("detector_stream", Pip);
    let server = cylindtrack::service::start(config()).await.unwrap();
    let m = server.manager.clone();
    let mut a = Checked::new("robot-a/cam-0");
    let mut b = Checked::new("robot-b/cam-0");
    m.open(a.key.clone(), spec()).unwrap();
    m.open(b.key.clone(), spec()).unwrap();
    for f in 1..=8u64 {
        let (la, lb) = ((f * 29 % 256) as u8, (255 - f * 17 % 256) as u8);
        tokio::join!(a.send(&server, f, la), b.send(&server, f, lb));
    }
    assert!(a.checked >= 5 && b.checked >= 5, "{} {}", a.checked, b.checked);
    assert!(a.shared > 0, "no frame shared a batch: the interleaving proved nothing");

    // A cancelled frame: answered by no one, it leaves the state as it was.
    let session = m.get(&a.key).unwrap();
    let cancelled = tokio::time::timeout(
        Duration::from_millis(2),
        m.answer(&session, &caller(), Ok(image_frame(9, 1)), Instant::now()),
    )
    .await;
    assert!(cancelled.is_err(), "the frame should still have been waiting for its batch");
    a.send(&server, 9, 200).await;
    // A replay of the last frame does not run the detector or move the state.
    let replay = m.answer(&session, &caller(), Ok(image_frame(9, 200)), Instant::now()).await.unwrap();
    assert!(replay.replayed);
    a.send(&server, 10, 90).await;

    // Closed and reopened: a new sequence from the initial state.
    m.close(&a.key, false).await.unwrap();
    m.open(a.key.clone(), spec()).unwrap();
    a.restart_at(11);
    for f in 11..=15 {
        a.send(&server, f, (f * 3) as u8).await;
    }

    // Evicted when idle, then opened again: a new sequence too.
    server.shutdown().await.unwrap();
    let mut evicting = config();
    evicting.sessions.idle_timeout_secs = 0.05;
    // only the sweep below evicts, never the background one mid-stream
    evicting.sessions.sweep_interval_secs = 3600.0;
    let server = cylindtrack::service::start(evicting).await.unwrap();
    let m = server.manager.clone();
    let mut b = Checked::new("robot-b/cam-0");
    m.open(b.key.clone(), spec()).unwrap();
    for f in 1..=4 {
        b.send(&server, f, (f * 50) as u8).await;
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(m.sweep_idle(), 1);
    assert!(matches!(m.get(&b.key), Err(Error::NotFound(_))));
    m.open(b.key.clone(), spec()).unwrap();
    b.restart_at(5);
    for f in 5..=9 {
        b.send(&server, f, (f * 21) as u8).await;
    }
    assert!(b.checked >= 6, "{}", b.checked);
    server.shutdown().await.unwrap();
}

// ---------------------------------------------------------------------------
// kill -9

fn open_msg(id: &str) -> pb::SessionOpen {
    pb::SessionOpen {
        session_id: id.into(),
        width: W,
        height: H,
        fps: 10.0,
        input: pb::InputKind::Images as i32,
        ..Default::default()
    }
}

fn frame_msg(frame_index: u64, level: u8) -> pb::Frame {
    pb::Frame {
        frame_index,
        input: Some(pb::frame::Input::Image(pb::Image {
            format: pb::ImageFormat::Rgb8 as i32,
            data: vec![level; (W * H * 3) as usize],
            width: W,
            height: H,
        })),
        ..Default::default()
    }
}

async fn open_stream(addr: &str, id: &str) -> Stream {
    Stream::open_with(&mut store_common::connect(addr).await, open_msg(id)).await.unwrap()
}

/// Frame `f` of one grey level; the tracked tracks' observed depth (`None`
/// before one is confirmed).
async fn tracked_depth(s: &mut Stream, f: u64, level: u8) -> Option<f64> {
    let r = s.send(frame_msg(f, level)).await.unwrap();
    assert!(r.error.is_none(), "frame {f}: {:?}", r.error);
    r.tracks.iter().find(|t| t.state == pb::TrackState::Tracked as i32).map(|t| t.observed_depth.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_resumed_after_kill_9_detects_exactly_as_one_that_never_stopped() {
    needs!("detector_stream", Pip);
    setup("setup_ort.sh");
    let dir = tempfile::tempdir().unwrap();
    let env = vec![
        ("CYLINDTRACK__STORE__DATA_DIR", dir.path().join("data").display().to_string()),
        ("CYLINDTRACK__STORE__CHECKPOINT_EVERY", "5".to_string()),
        ("CYLINDTRACK__DETECTOR__MODEL", model().display().to_string()),
        ("CYLINDTRACK__DETECTOR__THREADS", "1".to_string()),
    ];
    let level = |f: u64| ((f * 71 + 13) % 256) as u8;
    let levels: Vec<(u64, u8)> = (1..=20).map(|f| (f, level(f))).collect();
    let id = "robot-9/cam-0";
    // The session that never stopped: the same frames through a pool here.
    let never_stopped = {
        let pool = pool(settings(1, 0));
        let mut s = Sequence::new(1);
        let mut depths = Vec::new();
        for &(f, v) in &levels {
            depths.push(s.detect(&pool, f, v).await.0);
        }
        depths
    };

    let mut first = store_common::ServerProcess::start(&env, &dir.path().join("first.log"));
    let mut s = open_stream(&first.grpc, id).await;
    for f in 1..=12 {
        if let Some(d) = tracked_depth(&mut s, f, level(f)).await {
            assert!((d - expected(&levels, 1, f)).abs() < FORMULA_TOLERANCE, "frame {f}");
        }
    }
    // Checkpoints at frames 5 and 10, then frames 11 and 12 are lost with the process.
    store_common::eventually(200, "two checkpoints", || async {
        first.metric("cylindtrack_store_checkpoints_total").await >= 2.0
    })
    .await;
    first.kill9();
    drop(s);

    let second = store_common::ServerProcess::start(&env, &dir.path().join("second.log"));
    let mut s = open_stream(&second.grpc, id).await;
    // The restored state is frame 10's: frames 11.. continue the sequence
    // as if the process had never stopped (a restart would read 0.5 for
    // frames 9 and 10 and miss by 0.18 at frame 11).
    for f in 11..=20 {
        let d = tracked_depth(&mut s, f, level(f)).await.expect("the restored tracks are confirmed");
        let want = never_stopped[f as usize - 1];
        assert!((d - want).abs() < 1e-5, "frame {f} after the restart: depth {d}, never stopped {want}");
        assert!((d - expected(&levels, 1, f)).abs() < FORMULA_TOLERANCE);
    }
}

#[test]
fn the_detector_bench_measures_a_stateful_model_round_by_round_beside_a_baseline() {
    needs!("detector_stream", Pip);
    setup("setup_ort.sh");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
        .args(["bench", "detector", "--batches", "1,2", "--frames", "4", "--repeats", "1", "--stream-frames", "6"])
        .args(["--idle-sessions", "3", "--json", "--model"])
        .arg(model())
        .arg("--baseline-model")
        .arg(models().join("detr.onnx"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["stateful"], true);
    let batches: Vec<u64> =
        report["batches"].as_array().unwrap().iter().map(|b| b["batch"].as_u64().unwrap()).collect();
    assert_eq!(batches, vec![1, 2]);
    for b in report["batches"].as_array().unwrap() {
        assert!(b["pool_over_direct"].as_f64().unwrap() > 0.0, "{b}");
    }
    assert_eq!(report["stream"]["frames"], 6);
    assert_eq!(report["stream_baseline"]["frames"], 6);
    let idle = report["idle"].as_array().unwrap();
    assert_eq!(idle.len(), 2);
    assert_eq!(idle[0]["state_bytes_per_session"], 2 * 4 * 4, "[2, 4] f32 values");
    assert_eq!(idle[1]["state_bytes_per_session"], 0, "the baseline is stateless");
}

/// The shipped SSTC model: two rendered sequences interleaved in shared
/// batches detect exactly as each does alone through the engine, frame by
/// frame with its own state.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_shipped_sstc_model_streams_two_sessions_in_shared_batches_as_each_alone() {
    needs!("detector_stream", Pip);
    use cylindtrack::commands::simulate::SimulateArgs;
    use cylindtrack::detector::{Engine, RgbFrame};
    let path = detector_common::root().join("models/sstc/detector.onnx");
    let spec = Arc::new(ModelSpec::load(&path, None).unwrap());
    assert!(spec.stream.is_some());
    let render = |scenario: &str, seed: u64| -> Vec<image::RgbImage> {
        let mut args = SimulateArgs::new(scenario, seed);
        args.frames = Some(5);
        let seq = args.sequence().unwrap();
        seq.frames.iter().map(|f| cylindtrack::sim::raster::render_frame(&seq.frame, f)).collect()
    };
    let scenes = [render("crowd", 5), render("seam", 6)];
    let (fw, fh) = (scenes[0][0].width(), scenes[0][0].height());
    let rgb = |img: &image::RgbImage| ImageInput {
        format: ImageFormat::Rgb8,
        data: img.as_raw().clone(),
        width: Some(img.width()),
        height: Some(img.height()),
    };

    let mut engine = Engine::load(&runtime(), &path, spec.clone(), &EngineOptions::default()).unwrap();
    let mut alone: Vec<Vec<Vec<cylindtrack::tracker::Detection>>> = Vec::new();
    for scene in &scenes {
        let mut state: Option<StreamState> = None;
        let mut per_frame = Vec::new();
        for (k, img) in scene.iter().enumerate() {
            let frame = RgbFrame::new(fw as usize, fh as usize, img.as_raw().clone()).unwrap();
            let (d, s) = engine.detect_sequences(&[frame], &[(k as u64 + 1, state.as_ref())]).unwrap().remove(0);
            state = s;
            per_frame.push(d);
        }
        alone.push(per_frame);
    }

    let pool = Arc::new(
        DetectorPool::start(&runtime(), &path, spec, &EngineOptions::default(), &settings(2, 200_000), |_| {
            PoolMetrics::default()
        })
        .unwrap(),
    );
    let mut states: [Option<Arc<StreamState>>; 2] = [None, None];
    for k in 0..5 {
        let tasks: Vec<_> = (0..2)
            .map(|s| {
                let (pool, image, previous) = (pool.clone(), rgb(&scenes[s][k]), states[s].clone());
                let step = SequenceStep { sequence: s as u64 + 1, frame: k as u64 + 1, previous };
                tokio::spawn(async move { pool.detect(image, (fw, fh), Some(step)).await.unwrap() })
            })
            .collect();
        for (s, t) in tasks.into_iter().enumerate() {
            let got = t.await.unwrap();
            assert_eq!(got.batch_size, 2, "both sessions' frames share each batch");
            let want = &alone[s][k];
            assert_eq!(got.detections.len(), want.len(), "scene {s} frame {k}");
            for (g, w) in got.detections.iter().zip(want) {
                assert!((g.bbox.x - w.bbox.x).abs() < 1e-3 && (g.score - w.score).abs() < 1e-5);
                assert!((g.depth.unwrap() - w.depth.unwrap()).abs() < 1e-5, "scene {s} frame {k}");
            }
            states[s] = got.state;
        }
    }
    assert!(alone.iter().flatten().any(|d| !d.is_empty()), "the renders hold people");
    // The state matters: the last frame detected from a fresh start differs.
    let last = RgbFrame::new(fw as usize, fh as usize, scenes[0][4].as_raw().clone()).unwrap();
    let fresh = engine.detect(&[last]).unwrap().remove(0);
    let moved =
        fresh.iter().zip(&alone[0][4]).map(|(f, c)| (f.depth.unwrap() - c.depth.unwrap()).abs()).fold(0.0, f64::max);
    assert!(moved > 1e-4, "the mixer's state changed no depth ({moved})");
}
