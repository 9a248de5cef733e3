//! `cylindtrack bench detector`: the detector on rendered panoramas, in one
//! run so that every figure is a ratio against a baseline measured beside it.
//!
//! - direct: `Engine::run` + decode on ready batches, per batch size (the
//!   baseline: ort called directly with the same batches);
//! - pool: the same frames through `DetectorPool` with `max_batch = b`, all
//!   offered at once (throughput), as a ratio of direct at the same `b`;
//! - latency: frames arriving one at a time at half the pool's throughput,
//!   p50/p99 against `max_queue_delay_us` plus one full batch's compute;
//! - stream: one session streaming 480x2048 JPEG frames through the gRPC
//!   service (decode, preprocess, detect, track), frames per second, and
//!   the same for a baseline model in alternating runs;
//! - a stateful model (`[stream]`): direct and pool both go round by round,
//!   `b` sequences a round, each frame fed its sequence's last state (the
//!   direct side stacks and splits the states itself, as a caller of ort
//!   would); and the resident memory of idle sessions that each detected a
//!   frame, against the same sessions with the baseline model.

use crate::detector::{self, DetectorPool, Engine, EngineOptions, InputGeometry, ModelSpec, PoolMetrics, PoolSettings};
use crate::service::config::ServiceConfig;
use crate::service::proto::tracking_service_client::TrackingServiceClient;
use crate::service::proto::{self as pb, track_request};
use crate::{Error, Result};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub struct DetectorBenchArgs {
    pub model: PathBuf,
    pub batches: Vec<usize>,
    pub frames: usize,
    pub options: EngineOptions,
    pub max_queue_delay_us: u64,
    pub stream_frames: usize,
    /// Alternating direct/pool passes per batch size; the best of each counts.
    pub repeats: usize,
    /// A second model for the stream and idle-memory rows (the stateless
    /// reference beside a stateful one).
    pub baseline_model: Option<PathBuf>,
    /// Sessions for the idle-memory row (0 skips it).
    pub idle_sessions: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct BatchRow {
    pub batch: usize,
    /// Frames per second, ort called directly on ready batches.
    pub direct_fps: f64,
    /// Frames per second through the pool, everything offered at once.
    pub pool_fps: f64,
    pub pool_over_direct: f64,
    /// One batch of this size, direct, milliseconds (median).
    pub batch_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct LatencyRow {
    pub max_batch: usize,
    pub max_queue_delay_us: u64,
    pub offered_fps: f64,
    /// Submit to answer.
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Of that, waiting in the queue (p99) and the batch's own inference
    /// and decoding inside the pool (p99).
    pub queue_p99_ms: f64,
    pub compute_p99_ms: f64,
    /// `max_queue_delay_us` plus one batch's compute (`compute_p99_ms`).
    pub bound_ms: f64,
    pub mean_batch: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct StreamRow {
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    pub mean_detections: f64,
}

/// Resident memory of idle sessions that each detected one frame.
#[derive(Debug, Clone, Serialize)]
pub struct IdleRow {
    pub model: String,
    pub sessions: usize,
    /// The model's state per session (0 for a stateless model).
    pub state_bytes_per_session: usize,
    pub rss_before_bytes: u64,
    pub rss_after_bytes: u64,
    pub bytes_per_session: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct DetectorBenchReport {
    pub model: String,
    pub provider: String,
    pub threads: usize,
    pub input: String,
    /// Whether the model carries state (`[stream]`): the batch rows then go
    /// round by round with states stacked.
    pub stateful: bool,
    pub batches: Vec<BatchRow>,
    pub latency: Vec<LatencyRow>,
    pub stream: Option<StreamRow>,
    /// The baseline model's stream in the same run, and this model's fps
    /// over it.
    pub stream_baseline: Option<StreamRow>,
    pub stream_over_baseline: Option<f64>,
    pub idle: Vec<IdleRow>,
}

/// Rendered 2048x480 frames of a simulated scene.
fn rendered(frames: usize) -> Result<Vec<image::RgbImage>> {
    let mut args = crate::commands::simulate::SimulateArgs::new("crowd", 7);
    args.frames = Some(frames as u64);
    let seq = args.sequence()?;
    Ok(seq.frames.iter().map(|f| crate::sim::raster::render_frame(&seq.frame, f)).collect())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() as f64 * q).ceil() as usize).clamp(1, sorted.len()) - 1]
}

pub async fn run(args: &DetectorBenchArgs) -> Result<DetectorBenchReport> {
    if args.frames == 0 || args.batches.is_empty() || args.batches.contains(&0) {
        return Err(Error::invalid("--batches", "batch sizes and --frames must be at least 1"));
    }
    let spec = Arc::new(ModelSpec::load(&args.model, None)?);
    let runtime = detector::runtime::load(None, args.options.provider)?;
    let mut engine = Engine::load(&runtime, &args.model, spec.clone(), &args.options)?;
    let pictures = rendered(args.frames)?;
    let prepared: Vec<(Vec<f32>, InputGeometry)> = pictures
        .iter()
        .map(|p| {
            let frame = detector::RgbFrame::new(p.width() as usize, p.height() as usize, p.as_raw().clone())?;
            Ok(detector::pool::preprocess(&spec, &frame))
        })
        .collect::<Result<_>>()?;
    let batches: Vec<usize> = match engine.fixed_batch() {
        Some(1) => vec![1],
        _ => args.batches.clone(),
    };

    let mut rows = Vec::new();
    for &b in &batches {
        if spec.stream.is_some() {
            rows.push(stateful_row(args, &runtime, &mut engine, &spec, &prepared, b).await?);
            continue;
        }
        // direct: stacked once, outside the timing, as a caller with ready batches would
        let stacked: Vec<(Vec<f32>, usize)> = prepared
            .chunks(b)
            .map(|chunk| (chunk.iter().flat_map(|(input, _)| input.iter().copied()).collect(), chunk.len()))
            .collect();
        engine.run(&stacked[0].0, &[], stacked[0].1)?; // warm-up: ort sizes its buffers on the first call
        let settings = PoolSettings {
            workers: 1,
            max_batch: b,
            max_queue_delay_us: args.max_queue_delay_us,
            queue_capacity: args.frames,
        };
        let pool = DetectorPool::start(&runtime, &args.model, spec.clone(), &args.options, &settings, |_| {
            PoolMetrics::default()
        })?;
        pool.submit(prepared[0].0.clone(), prepared[0].1, None)?
            .await
            .map_err(|_| Error::Internal("worker gone".into()))??;
        // Alternating passes, best of each: a shared 2-core machine disturbs
        // single passes by more than the difference being measured.
        let (mut direct_fps, mut pool_fps) = (0.0f64, 0.0f64);
        let mut batch_times = Vec::new();
        for _ in 0..args.repeats.max(1) {
            let start = Instant::now();
            for (k, (input, n)) in stacked.iter().enumerate() {
                let t = Instant::now();
                let outputs = engine.run(input, &[], *n)?;
                for j in 0..*n {
                    detector::decode::decode(&spec, &outputs, j, &prepared[k * b + j].1)?;
                }
                if *n == b {
                    batch_times.push(t.elapsed().as_secs_f64());
                }
            }
            direct_fps = direct_fps.max(args.frames as f64 / start.elapsed().as_secs_f64());

            let inputs: Vec<(Vec<f32>, InputGeometry)> = prepared.clone();
            let start = Instant::now();
            let receivers: Vec<_> =
                inputs.into_iter().map(|(i, g)| pool.submit(i, g, None)).collect::<detector::Result<_>>()?;
            for r in receivers {
                r.await.map_err(|_| Error::Internal("worker gone".into()))??;
            }
            pool_fps = pool_fps.max(args.frames as f64 / start.elapsed().as_secs_f64());
        }
        rows.push(BatchRow {
            batch: b,
            direct_fps,
            pool_fps,
            pool_over_direct: pool_fps / direct_fps,
            batch_ms: if batch_times.is_empty() { f64::NAN } else { 1e3 * median(batch_times) },
        });
        drop(pool);
    }

    let mut latency = Vec::new();
    // a stateful model's frames come round by round, not one at a time
    let single_frames = spec.stream.is_none();
    for row in rows.iter().filter(|r| single_frames && (r.batch == *batches.last().unwrap_or(&1) || r.batch == 1)) {
        let settings = PoolSettings {
            workers: 1,
            max_batch: row.batch,
            max_queue_delay_us: args.max_queue_delay_us,
            queue_capacity: args.frames,
        };
        let pool =
            Arc::new(DetectorPool::start(&runtime, &args.model, spec.clone(), &args.options, &settings, |_| {
                PoolMetrics::default()
            })?);
        let offered_fps = 0.5 * row.pool_fps;
        let gap = Duration::from_secs_f64(1.0 / offered_fps);
        let mut waiting = Vec::new();
        let first = Instant::now();
        for (k, (input, geometry)) in prepared.iter().enumerate() {
            let due = first + gap * k as u32;
            tokio::time::sleep_until(due.into()).await;
            let sent = Instant::now();
            let rx = pool.submit(input.clone(), *geometry, None)?;
            waiting.push(tokio::spawn(async move {
                let got = rx.await.map_err(|_| Error::Internal("worker gone".into()))??;
                let total = sent.elapsed().as_secs_f64() * 1e3;
                Ok::<_, Error>((total, got.queue_us as f64 / 1e3, got.inference_us as f64 / 1e3, got.batch_size))
            }));
        }
        let (mut ms, mut queue, mut compute) = (Vec::new(), Vec::new(), Vec::new());
        let mut batch_sum = 0usize;
        for w in waiting {
            let (t, q, c, b) = w.await.map_err(|e| Error::Internal(e.to_string()))??;
            ms.push(t);
            queue.push(q);
            compute.push(c);
            batch_sum += b;
        }
        for v in [&mut ms, &mut queue, &mut compute] {
            v.sort_by(f64::total_cmp);
        }
        let compute_p99_ms = percentile(&compute, 0.99);
        latency.push(LatencyRow {
            max_batch: row.batch,
            max_queue_delay_us: args.max_queue_delay_us,
            offered_fps,
            p50_ms: percentile(&ms, 0.5),
            p99_ms: percentile(&ms, 0.99),
            max_ms: *ms.last().unwrap_or(&0.0),
            queue_p99_ms: percentile(&queue, 0.99),
            compute_p99_ms,
            bound_ms: args.max_queue_delay_us as f64 / 1e3 + compute_p99_ms,
            mean_batch: batch_sum as f64 / ms.len() as f64,
        });
    }

    // Alternating runs of the model and the baseline, best of each: the
    // ratio is of two measurements taken side by side.
    let (mut stream_row, mut baseline_row): (Option<StreamRow>, Option<StreamRow>) = (None, None);
    let faster = |best: &mut Option<StreamRow>, r: StreamRow| {
        if best.as_ref().is_none_or(|b| r.fps > b.fps) {
            *best = Some(r);
        }
    };
    if args.stream_frames > 0 {
        for _ in 0..args.repeats.max(1) {
            faster(&mut stream_row, stream(args, &args.model, &pictures).await?);
            if let Some(baseline) = &args.baseline_model {
                faster(&mut baseline_row, stream(args, baseline, &pictures).await?);
            }
        }
    }
    // Each model's sessions stay open until both are measured: memory one
    // server freed would be reused by the next and read as none.
    let mut idle = Vec::new();
    let mut servers = Vec::new();
    if args.idle_sessions > 0 {
        for model in std::iter::once(&args.model).chain(args.baseline_model.as_ref()) {
            let (row, server) = idle_memory(args, model, &pictures[0]).await?;
            idle.push(row);
            servers.push(server);
        }
    }
    for server in servers {
        server.shutdown().await?;
    }
    let stream_over_baseline = stream_row.as_ref().zip(baseline_row.as_ref()).map(|(s, b)| s.fps / b.fps);
    Ok(DetectorBenchReport {
        model: args.model.display().to_string(),
        provider: engine.provider().name().into(),
        threads: args.options.threads,
        input: format!("{}x{} from 2048x480 renders", spec.width, spec.height),
        stateful: spec.stream.is_some(),
        batches: rows,
        latency,
        stream: stream_row,
        stream_baseline: baseline_row,
        stream_over_baseline,
        idle,
    })
}

/// A stateful model at batch `b`: `b` sequences, one frame each per round,
/// every frame fed its sequence's state from the round before; direct
/// (stack, run, decode, split) against the pool (submit with the state,
/// await the round), alternating, best of each.
async fn stateful_row(
    args: &DetectorBenchArgs,
    runtime: &detector::Runtime,
    engine: &mut Engine,
    spec: &Arc<ModelSpec>,
    prepared: &[(Vec<f32>, InputGeometry)],
    b: usize,
) -> Result<BatchRow> {
    use crate::detector::{SequenceStep, StreamState};
    let rounds: Vec<&[(Vec<f32>, InputGeometry)]> = prepared.chunks_exact(b).collect();
    if rounds.is_empty() {
        return Err(Error::invalid("--frames", format!("a batch of {b} needs at least {b} frames")));
    }
    let settings =
        PoolSettings { workers: 1, max_batch: b, max_queue_delay_us: args.max_queue_delay_us, queue_capacity: b };
    let pool =
        DetectorPool::start(runtime, &args.model, spec.clone(), &args.options, &settings, |_| PoolMetrics::default())?;
    let frames = rounds.len() * b;
    let (mut direct_fps, mut pool_fps) = (0.0f64, 0.0f64);
    let mut batch_times = Vec::new();
    // one warm-up pass each, then the timed ones
    for pass in 0..=args.repeats.max(1) {
        let mut states: Vec<Option<StreamState>> = vec![None; b];
        let start = Instant::now();
        for (r, round) in rounds.iter().enumerate() {
            let t = Instant::now();
            let input: Vec<f32> = round.iter().flat_map(|(i, _)| i.iter().copied()).collect();
            let stacked = engine.stack_states(states.iter().map(Option::as_ref));
            let outputs = engine.run(&input, &stacked, b)?;
            for (j, (_, geometry)) in round.iter().enumerate() {
                detector::decode::decode(spec, &outputs, j, geometry)?;
                states[j] = engine.state_of(&outputs, j, r as u64 + 1)?;
            }
            if pass > 0 {
                batch_times.push(t.elapsed().as_secs_f64());
            }
        }
        if pass > 0 {
            direct_fps = direct_fps.max(frames as f64 / start.elapsed().as_secs_f64());
        }

        let mut states: Vec<Option<Arc<StreamState>>> = vec![None; b];
        let start = Instant::now();
        for (r, round) in rounds.iter().enumerate() {
            let receivers: Vec<_> = round
                .iter()
                .enumerate()
                .map(|(j, (input, geometry))| {
                    let step = SequenceStep { sequence: j as u64, frame: r as u64 + 1, previous: states[j].clone() };
                    pool.submit(input.clone(), *geometry, Some(step))
                })
                .collect::<detector::Result<_>>()?;
            for (j, rx) in receivers.into_iter().enumerate() {
                states[j] = rx.await.map_err(|_| Error::Internal("worker gone".into()))??.state;
            }
        }
        if pass > 0 {
            pool_fps = pool_fps.max(frames as f64 / start.elapsed().as_secs_f64());
        }
    }
    Ok(BatchRow {
        batch: b,
        direct_fps,
        pool_fps,
        pool_over_direct: pool_fps / direct_fps,
        batch_ms: 1e3 * median(batch_times),
    })
}

/// Opens `idle_sessions` sessions on a service running `model`, detects one
/// frame of each (8 at a time, so batches form), lets them go idle and
/// measures the resident memory they hold; the server stays up (the
/// caller shuts it down once every row is measured).
async fn idle_memory(
    args: &DetectorBenchArgs,
    model: &std::path::Path,
    picture: &image::RgbImage,
) -> Result<(IdleRow, crate::service::Server)> {
    use crate::service::auth::Caller;
    use crate::service::auth::Identity;
    use crate::service::wire::frame::{FrameInput, FramePayload};
    use crate::session::{InputKind, SessionKey, SessionSpec};
    let mut config =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    config.detector.model = Some(model.to_path_buf());
    config.detector.provider = args.options.provider;
    config.detector.threads = args.options.threads;
    config.detector.max_batch = 8;
    config.detector.queue_capacity = 64;
    config.limits.max_sessions = args.idle_sessions;
    config.sessions.idle_timeout_secs = 1e9;
    let server = crate::service::start(config).await?;
    let manager = server.manager.clone();
    let state_bytes = ModelSpec::load(model, None)?.stream.map_or(0, |s| s.values() * size_of::<f32>());
    let spec = SessionSpec {
        width: 2048,
        height: 480,
        fps: 30.0,
        preset: String::new(),
        settings: Default::default(),
        input: InputKind::Images,
        mounting: None,
    }
    .with_defaults();
    let caller = Caller { identity: Arc::new(Identity::anonymous("default")), tenant: "default".into() };
    let image = detector::ImageInput {
        format: detector::ImageFormat::Rgb8,
        data: picture.as_raw().clone(),
        width: Some(picture.width()),
        height: Some(picture.height()),
    };
    let before = crate::commands::bench::rss_bytes()?;
    for chunk in (0..args.idle_sessions).collect::<Vec<_>>().chunks(8) {
        let mut tasks = Vec::new();
        for &i in chunk {
            let (session, _) = manager.open(SessionKey::new("default", &format!("robot-{i}/cam-0"))?, spec.clone())?;
            let (manager, caller, image) = (manager.clone(), caller.clone(), image.clone());
            tasks.push(tokio::spawn(async move {
                let frame = FrameInput {
                    frame_index: 1,
                    ego_yaw: None,
                    pose: None,
                    timestamp: None,
                    payload: FramePayload::Image(image),
                };
                manager.answer(&session, &caller, Ok(frame), Instant::now()).await.map(|_| ())
            }));
        }
        for t in tasks {
            t.await.map_err(|e| Error::Internal(e.to_string()))??;
        }
    }
    manager.compact_idle();
    let after = crate::commands::bench::rss_bytes()?;
    let row = IdleRow {
        model: model.display().to_string(),
        sessions: args.idle_sessions,
        state_bytes_per_session: state_bytes,
        rss_before_bytes: before,
        rss_after_bytes: after,
        bytes_per_session: after.saturating_sub(before) as f64 / args.idle_sessions as f64,
    };
    Ok((row, server))
}

/// One session streaming JPEG frames through the service, as a robot would.
async fn stream(args: &DetectorBenchArgs, model: &std::path::Path, pictures: &[image::RgbImage]) -> Result<StreamRow> {
    let mut config =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    config.detector.model = Some(model.to_path_buf());
    config.detector.provider = args.options.provider;
    config.detector.device_id = args.options.device_id;
    config.detector.threads = args.options.threads;
    config.detector.max_queue_delay_us = 0;
    let server = crate::service::start(config).await?;
    let jpegs: Vec<Vec<u8>> = pictures
        .iter()
        .map(|p| {
            let mut data = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut std::io::Cursor::new(&mut data), 88)
                .encode_image(p)
                .map(|()| data)
                .map_err(|e| Error::Internal(format!("jpeg: {e}")))
        })
        .collect::<Result<_>>()?;
    let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .map_err(|e| Error::Unavailable(e.to_string()))?
        .max_encoding_message_size(64 << 20);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let open =
        pb::SessionOpen { session_id: "bench/cam-0".into(), width: 2048, height: 480, fps: 30.0, ..Default::default() };
    tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await.ok();
    let frames = args.stream_frames;
    let sender = tokio::spawn(async move {
        for k in 0..frames {
            let data = jpegs[k % jpegs.len()].clone();
            let frame = pb::Frame {
                frame_index: k as u64 + 1,
                input: Some(pb::frame::Input::Image(pb::Image {
                    format: pb::ImageFormat::Jpeg as i32,
                    data,
                    width: 0,
                    height: 0,
                })),
                ..Default::default()
            };
            if tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame)) }).await.is_err() {
                break;
            }
        }
    });
    let start = Instant::now();
    let mut responses = client
        .track(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .map_err(|s| Error::Unavailable(s.to_string()))?
        .into_inner();
    let (mut n, mut detections) = (0usize, 0usize);
    while let Some(r) = responses.message().await.map_err(|s| Error::Unavailable(s.to_string()))? {
        if let Some(e) = r.error {
            return Err(Error::Internal(format!("frame {}: {}", r.frame_index, e.message)));
        }
        detections += r.timings.map_or(0, |t| t.detections as usize);
        n += 1;
    }
    let fps = n as f64 / start.elapsed().as_secs_f64();
    let _ = sender.await;
    server.shutdown().await?;
    Ok(StreamRow { frames: n, width: 2048, height: 480, fps, mean_detections: detections as f64 / n.max(1) as f64 })
}

pub fn table(r: &DetectorBenchReport) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(out, "detector {} on {} ({} threads), input {}", r.model, r.provider, r.threads, r.input);
    let _ =
        writeln!(out, "{:>5} {:>12} {:>12} {:>10} {:>10}", "batch", "direct fps", "pool fps", "pool/dir", "batch ms");
    for b in &r.batches {
        let _ = writeln!(
            out,
            "{:>5} {:>12.1} {:>12.1} {:>10.3} {:>10.2}",
            b.batch, b.direct_fps, b.pool_fps, b.pool_over_direct, b.batch_ms
        );
    }
    let _ = writeln!(out, "latency at half the pool's throughput:");
    for l in &r.latency {
        let _ = writeln!(
            out,
            "  max_batch {:>3}, delay {} us, {:.1} fps offered: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms; queue p99 {:.2} ms, compute p99 {:.2} ms; bound (delay + compute) {:.2} ms; mean batch {:.2}",
            l.max_batch,
            l.max_queue_delay_us,
            l.offered_fps,
            l.p50_ms,
            l.p99_ms,
            l.max_ms,
            l.queue_p99_ms,
            l.compute_p99_ms,
            l.bound_ms,
            l.mean_batch
        );
    }
    if let Some(s) = &r.stream {
        let _ = writeln!(
            out,
            "stream: {} frames {}x{} JPEG through gRPC (decode, detect, track): {:.1} fps, {:.1} detections/frame",
            s.frames, s.height, s.width, s.fps, s.mean_detections
        );
    }
    if let (Some(b), Some(ratio)) = (&r.stream_baseline, r.stream_over_baseline) {
        let _ = writeln!(out, "baseline stream: {:.1} fps; this model / baseline: {ratio:.3}", b.fps);
    }
    for i in &r.idle {
        let _ = writeln!(
            out,
            "idle: {} sessions of {} after one frame each: {:.1} KiB resident per session (state {:.1} KiB), {:.0} MiB in all",
            i.sessions,
            i.model,
            i.bytes_per_session / 1024.0,
            i.state_bytes_per_session as f64 / 1024.0,
            i.rss_after_bytes.saturating_sub(i.rss_before_bytes) as f64 / (1 << 20) as f64
        );
    }
    out
}
