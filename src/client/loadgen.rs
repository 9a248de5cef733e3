//! `cylindtrack loadgen`: concurrent streaming sessions against a server,
//! reporting throughput, per-frame round-trip latency and errors by code.
//!
//! Each session is closed-loop (a frame is sent when the previous answer
//! arrived), optionally paced to `rate` frames per second, so that the
//! latency figures are round trips rather than queueing in the client.

use crate::geometry::BBox;
use crate::service::proto::{self as pb, track_request};
use crate::tracker::Detection;
use crate::{Error, Result};
use hdrhistogram::Histogram;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub target: String,
    pub sessions: usize,
    pub frames: u64,
    pub detections: usize,
    /// Frames per second per session; 0 means as fast as answers come.
    pub rate: f64,
    pub width: u32,
    pub height: u32,
    pub preset: String,
    /// Session ids are `<prefix>-<i>`.
    pub prefix: String,
    /// Send these images (cycled) instead of synthetic detections, so the
    /// server's detector pool is under load.
    pub images: Option<std::sync::Arc<Vec<pb::Image>>>,
    /// Credentials and TLS.
    pub client: super::ClientOptions,
    /// What becomes of each session after its last frame.
    pub end: SessionEnd,
    /// Each session a robot at its own place in the map: every frame
    /// carries the robot's pose and a timestamp, so that a server with
    /// `[fleet] enabled` fuses them ([`robot_pose`]).
    pub fleet: bool,
    /// Appearance embeddings of this many values on every synthetic
    /// detection (0: none), one look per person ([`synthetic_look`]).
    pub embeddings: usize,
}

/// What a load run does with the sessions it opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SessionEnd {
    /// Leave them to the server's idle timeout (and in its store).
    #[default]
    Keep,
    /// `CloseSession`: gone from the listing, history kept.
    Close,
    /// `CloseSession` with purge: the history deleted too.
    Purge,
}

#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub target: String,
    pub sessions: usize,
    pub frames_sent: u64,
    /// Responses received (including in-band frame errors).
    pub frames_answered: u64,
    /// Frames the run was to send and never got a response for: a server
    /// that died or ended streams early. Not zero means the run failed.
    pub frames_unanswered: u64,
    pub seconds: f64,
    pub frames_per_second: f64,
    pub latency_us: LatencyUs,
    /// What the server reported inside its responses (`timings`): its own
    /// time per frame and the tracker's part of it, so that a round trip
    /// splits into the server's work and everything around it.
    pub server_us: ServerTimingsUs,
    pub errors: BTreeMap<String, u64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ServerTimingsUs {
    pub server_p50: u64,
    pub server_p99: u64,
    pub server_mean: f64,
    pub tracker_p50: u64,
    pub tracker_mean: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct LatencyUs {
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub max: u64,
    pub mean: f64,
}

impl LoadReport {
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "target {}  sessions {}  frames {}/{}  {:.2} s  {:.0} frames/s\nlatency us: p50 {}  p90 {}  p99 {}  max {}  mean {:.1}\n",
            self.target,
            self.sessions,
            self.frames_answered,
            self.frames_sent,
            self.seconds,
            self.frames_per_second,
            self.latency_us.p50,
            self.latency_us.p90,
            self.latency_us.p99,
            self.latency_us.max,
            self.latency_us.mean
        );
        s.push_str(&format!(
            "server-side us: p50 {}  mean {:.1}  (tracker p50 {}  mean {:.1})\n",
            self.server_us.server_p50,
            self.server_us.server_mean,
            self.server_us.tracker_p50,
            self.server_us.tracker_mean
        ));
        if self.frames_unanswered > 0 {
            s.push_str(&format!("UNANSWERED: {} frames got no response\n", self.frames_unanswered));
        }
        if self.errors.is_empty() {
            s.push_str("errors: none\n");
        } else {
            let list: Vec<String> = self.errors.iter().map(|(k, v)| format!("{k} {v}")).collect();
            s.push_str(&format!("errors: {}\n", list.join(", ")));
        }
        s
    }
}

/// K boxes walking across the panorama, the same for every session: box,
/// score and depth of each.
fn synthetic_boxes(
    frame_index: u64,
    detections: usize,
    width: u32,
    height: u32,
) -> impl Iterator<Item = (BBox, f64, f64)> {
    let (w, h) = (width as f64, height as f64);
    (0..detections).map(move |k| {
        let lane = k as f64;
        let xc = (lane * w / detections.max(1) as f64 + (1.0 + lane % 3.0) * frame_index as f64).rem_euclid(w);
        let bh = 0.2 * h;
        let y = (lane * 37.0).rem_euclid(h - bh);
        let score = 0.6 + 0.39 * ((lane * 0.7 + frame_index as f64 * 0.1).sin() * 0.5 + 0.5);
        // People at distinct distances, as in a real scene; equal depths
        // would let far-apart boxes match on depth alone.
        (BBox::new(xc - 0.2 * bh, y, 0.4 * bh, bh), score, 1.5 + 0.37 * lane)
    })
}

/// The loadgen stream as the tracker takes it (`benches/tracker_step.rs` and
/// `bench speed --scene service` time the tracker alone on it).
pub fn synthetic_detections(frame_index: u64, detections: usize, width: u32, height: u32) -> Vec<Detection> {
    synthetic_boxes(frame_index, detections, width, height)
        .map(|(b, score, depth)| Detection::new(b, score).with_depth(depth))
        .collect()
}

/// The loadgen stream as the wire carries it, built directly: the client's
/// cost is part of both sides of `bench service`.
pub fn synthetic_frame(frame_index: u64, detections: usize, width: u32, height: u32) -> pb::Frame {
    let items = synthetic_boxes(frame_index, detections, width, height)
        .map(|(b, score, depth)| pb::Detection {
            r#box: Some(pb::Box { x: b.x, y: b.y, w: b.w, h: b.h }),
            score,
            depth: Some(depth),
            class_id: None,
            embedding: Vec::new(),
        })
        .collect();
    pb::Frame {
        frame_index,
        timestamp: None,
        ego_yaw: None,
        input: Some(pb::frame::Input::Detections(pb::Detections { items })),
        pose: None,
    }
}

/// Where session `index`'s robot stands with `fleet`: a grid of ten
/// columns 10 m apart, facing along `x`. The synthetic people stand 1.5 to
/// 8.5 m from their robot, so neighbours' outer people come within the
/// fuser's reach of each other, as in a real hall, and it has other robots'
/// fleet tracks to weigh on every frame.
pub fn robot_pose(index: usize) -> pb::Pose {
    pb::Pose { x: 10.0 * (index % 10) as f64, y: 10.0 * (index / 10) as f64, yaw: 0.0 }
}

/// Person `lane`'s look: a unit vector of `dim` values, the same on every
/// frame and session, and different for every lane.
pub fn synthetic_look(lane: usize, dim: usize) -> Vec<f32> {
    let v: Vec<f64> = (0..dim).map(|j| ((lane as f64 + 1.0) * (j as f64 + 1.0) * 0.7).cos()).collect();
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    v.into_iter().map(|x| (x / norm) as f32).collect()
}

struct SessionOutcome {
    latencies: Vec<u64>,
    /// `(server_us, tracker_us)` of each answered frame.
    server_timings: Vec<(u64, u64)>,
    sent: u64,
    errors: BTreeMap<String, u64>,
}

async fn run_session(channel: Channel, options: LoadOptions, index: usize) -> SessionOutcome {
    let mut outcome = SessionOutcome {
        latencies: Vec::with_capacity(options.frames as usize),
        server_timings: Vec::with_capacity(options.frames as usize),
        sent: 0,
        errors: BTreeMap::new(),
    };
    let Ok(mut client) = options.client.client(channel) else {
        *outcome.errors.entry("INVALID_ARGUMENT".to_string()).or_default() += 1;
        return outcome;
    };
    let (tx, rx) = mpsc::channel(4);
    let session_id = format!("{}-{index}", options.prefix);
    let open = pb::SessionOpen {
        session_id: session_id.clone(),
        width: options.width,
        height: options.height,
        fps: 30.0,
        preset: options.preset.clone(),
        ..Default::default()
    };
    if tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await.is_err() {
        return outcome;
    }
    let mut responses = match client.track(super::routed(ReceiverStream::new(rx), &session_id)).await {
        Ok(r) => r.into_inner(),
        Err(status) => {
            *outcome.errors.entry(crate::error::code_name(status.code()).to_string()).or_default() += 1;
            return outcome;
        }
    };
    let period = (options.rate > 0.0).then(|| Duration::from_secs_f64(1.0 / options.rate));
    let start = Instant::now();
    for f in 1..=options.frames {
        if let Some(p) = period {
            // Sessions start spread over one period: a fleet's cameras are
            // not in phase, and in-phase sessions would measure a burst of
            // every session's frame at once instead of the steady rate.
            let phase = p.mul_f64(index as f64 / options.sessions as f64);
            let due = start + phase + p * (f - 1) as u32;
            tokio::time::sleep_until(due.into()).await;
        }
        let frame = match &options.images {
            Some(images) => pb::Frame {
                frame_index: f,
                input: Some(pb::frame::Input::Image(images[(f - 1) as usize % images.len()].clone())),
                ..Default::default()
            },
            None => synthetic_frame(f, options.detections, options.width, options.height),
        };
        let mut frame = frame;
        if let (Some(pb::frame::Input::Detections(d)), true) = (&mut frame.input, options.embeddings > 0) {
            for (lane, item) in d.items.iter_mut().enumerate() {
                item.embedding = synthetic_look(lane, options.embeddings);
            }
        }
        let frame = if options.fleet {
            let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
            pb::Frame { timestamp: Some(now.as_secs_f64()), pose: Some(robot_pose(index)), ..frame }
        } else {
            frame
        };
        let sent_at = Instant::now();
        if tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Frame(frame)) }).await.is_err() {
            *outcome.errors.entry("STREAM_CLOSED".to_string()).or_default() += 1;
            break;
        }
        outcome.sent += 1;
        match responses.message().await {
            Ok(Some(r)) => {
                outcome.latencies.push(sent_at.elapsed().as_micros() as u64);
                if let Some(t) = &r.timings {
                    outcome.server_timings.push((t.server_us, t.tracker_us));
                }
                if let Some(e) = r.error {
                    *outcome.errors.entry(e.code).or_default() += 1;
                }
            }
            // The server ended the stream with OK before the last frame.
            Ok(None) => {
                *outcome.errors.entry("STREAM_ENDED_EARLY".to_string()).or_default() += 1;
                break;
            }
            Err(status) => {
                *outcome.errors.entry(crate::error::code_name(status.code()).to_string()).or_default() += 1;
                break;
            }
        }
    }
    drop(tx);
    // Drain to the end of the stream so the server sees a clean half-close.
    while let Ok(Some(_)) = responses.message().await {}
    if options.end != SessionEnd::Keep {
        let request =
            pb::CloseSessionRequest { session_id: session_id.clone(), purge: options.end == SessionEnd::Purge };
        if let Err(status) = client.close_session(super::routed(request, &session_id)).await {
            *outcome.errors.entry(format!("CLOSE_{}", crate::error::code_name(status.code()))).or_default() += 1;
        }
    }
    outcome
}

/// Reads a folder of frames (as `simulate --render` writes them) for `images`.
pub fn load_images(dir: &std::path::Path) -> Result<Vec<pb::Image>> {
    super::stream::image_files(dir)?
        .into_iter()
        .map(|(_, path, format)| {
            let data = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
            Ok(pb::Image { format: format as i32, data, width: 0, height: 0 })
        })
        .collect()
}

/// p50 and mean of the `(server_us, tracker_us)` pairs the responses carried.
fn summarize_server_timings(timings: &[(u64, u64)]) -> ServerTimingsUs {
    let mut server = Histogram::<u64>::new(3).expect("valid precision");
    let mut tracker = Histogram::<u64>::new(3).expect("valid precision");
    // A server's figures are not trusted to fit: clamped to about 13 days,
    // well inside what an auto-resizing histogram holds (`saturating_record`
    // would not resize, and would count every figure past its first range as
    // its top, 2 us).
    const MOST_US: u64 = 1 << 40;
    for &(s, t) in timings {
        server.record(s.min(MOST_US)).expect("clamped figure fits");
        tracker.record(t.min(MOST_US)).expect("clamped figure fits");
    }
    ServerTimingsUs {
        server_p50: server.value_at_quantile(0.5),
        server_p99: server.value_at_quantile(0.99),
        server_mean: server.mean(),
        tracker_p50: tracker.value_at_quantile(0.5),
        tracker_mean: tracker.mean(),
    }
}

/// Runs the load and returns the report.
pub async fn run(options: LoadOptions) -> Result<LoadReport> {
    if options.sessions == 0 || options.frames == 0 {
        return Err(Error::invalid("--sessions/--frames", "must be at least 1"));
    }
    // A handful of HTTP/2 connections, as a fleet gateway would hold, with
    // sessions multiplexed over them.
    let connections = options.sessions.clamp(1, 8);
    let mut channels = Vec::with_capacity(connections);
    for _ in 0..connections {
        channels.push(options.client.connect(&options.target).await?);
    }
    let start = Instant::now();
    let tasks: Vec<_> = (0..options.sessions)
        .map(|i| tokio::spawn(run_session(channels[i % connections].clone(), options.clone(), i)))
        .collect();
    let mut histogram = Histogram::<u64>::new(3).expect("valid precision");
    let mut server_timings = Vec::new();
    let mut errors = BTreeMap::new();
    let mut sent = 0;
    for t in tasks {
        let outcome = t.await.map_err(|e| Error::Internal(e.to_string()))?;
        sent += outcome.sent;
        for l in outcome.latencies {
            histogram.record(l.max(1)).expect("latency fits");
        }
        server_timings.extend(outcome.server_timings);
        for (k, v) in outcome.errors {
            *errors.entry(k).or_default() += v;
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let answered = histogram.len();
    let planned = options.sessions as u64 * options.frames;
    Ok(LoadReport {
        target: options.target,
        sessions: options.sessions,
        frames_sent: sent,
        frames_answered: answered,
        frames_unanswered: planned.saturating_sub(answered),
        seconds,
        frames_per_second: answered as f64 / seconds,
        latency_us: LatencyUs {
            p50: histogram.value_at_quantile(0.5),
            p90: histogram.value_at_quantile(0.9),
            p99: histogram.value_at_quantile(0.99),
            max: histogram.max(),
            mean: histogram.mean(),
        },
        server_us: summarize_server_timings(&server_timings),
        errors,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_looks_are_unit_vectors_one_per_person() {
        let looks: Vec<Vec<f32>> = (0..20).map(|lane| synthetic_look(lane, 32)).collect();
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (*x as f64) * (*y as f64)).sum::<f64>();
        for (i, a) in looks.iter().enumerate() {
            assert_eq!(a.len(), 32);
            assert!((dot(a, a) - 1.0).abs() < 1e-5);
            assert_eq!(a, &synthetic_look(i, 32), "the same on every frame");
            for b in &looks[i + 1..] {
                assert!(dot(a, b) < 0.99, "lane {i} looks like another");
            }
        }
    }

    #[test]
    fn server_timings_keep_slow_frames_and_clamp_absurd_ones() {
        let summary = summarize_server_timings(&[(4, 3), (5_000, 4_000), (2_000_000, 1_000)]);
        // hdrhistogram's three significant digits
        let close = |got: f64, want: f64| (got - want).abs() <= want * 1e-3;
        assert!(close(summary.server_mean, (4.0 + 5_000.0 + 2_000_000.0) / 3.0), "{summary:?}");
        assert!(close(summary.tracker_mean, (3.0 + 4_000.0 + 1_000.0) / 3.0), "{summary:?}");
        assert!(close(summary.server_p50 as f64, 5_000.0), "{summary:?}");
        let absurd = summarize_server_timings(&[(u64::MAX, 0)]);
        assert!(close(absurd.server_p50 as f64, (1u64 << 40) as f64), "{absurd:?}");
        let none = summarize_server_timings(&[]);
        assert_eq!((none.server_p50, none.tracker_p50), (0, 0));
    }
}
