//! `cylindtrack bench`: the benchmark scene and a per-frame timing of
//! `Tracker::step` on it, used by `tools/bench_trackers.py` to compare
//! against Python trackers in one run.

pub mod echo;
pub mod events;
pub mod fleet;
pub mod fuse;
pub mod fuse_chaos;

use crate::Result;
use crate::client::loadgen::synthetic_detections;
use crate::client::loadgen::{LoadOptions, LoadReport, SessionEnd};
use crate::geometry::ErpFrame;
use crate::service::config::ServiceConfig;
use crate::sim::bench_scene;
use crate::tracker::{Tracker, TrackerConfig};
use std::time::Instant;

#[derive(Debug, Clone, serde::Serialize)]
pub struct SpeedReport {
    pub preset: String,
    pub objects: usize,
    pub frames: usize,
    pub detections_per_frame: f64,
    pub us_per_frame: f64,
    pub tracks_last_frame: usize,
}

/// Times every frame of the scene, `repeats` times over, and keeps the best
/// pass (the least disturbed by the rest of the machine).
pub fn speed(
    preset: &str,
    overrides: &[String],
    scene: &str,
    objects: usize,
    frames: usize,
    seed: u64,
    repeats: usize,
) -> Result<SpeedReport> {
    let config = TrackerConfig::named(preset)?.with_overrides(overrides.iter().map(String::as_str))?;
    let (erp, sequence) = match scene {
        "bench" => {
            let s = bench_scene(objects, frames, seed);
            (s.frame, s.frames)
        }
        "service" => (
            ErpFrame::new(2048.0, 480.0)?,
            (1..=frames as u64).map(|f| synthetic_detections(f, objects, 2048, 480)).collect(),
        ),
        other => {
            return Err(crate::Error::invalid("--scene", format!("{other:?} is not one of bench, service")));
        }
    };
    let mut best = f64::INFINITY;
    let mut tracks_last_frame = 0;
    for _ in 0..repeats.max(1) {
        let mut tracker = Tracker::new(config.clone(), erp, 30.0)?;
        let start = Instant::now();
        for (i, dets) in sequence.iter().enumerate() {
            tracks_last_frame = tracker.step(i as u64 + 1, dets, None)?.tracks.len();
        }
        best = best.min(start.elapsed().as_secs_f64());
    }
    let total: usize = sequence.iter().map(Vec::len).sum();
    Ok(SpeedReport {
        preset: std::iter::once(preset.to_string())
            .chain(overrides.iter().map(|o| format!("--set {o}")))
            .collect::<Vec<_>>()
            .join(" "),
        objects,
        frames,
        detections_per_frame: total as f64 / frames as f64,
        us_per_frame: best * 1e6 / frames as f64,
        tracks_last_frame,
    })
}

/// Parses `1,16,256`.
pub fn parse_list(s: &str) -> Result<Vec<usize>> {
    s.split(',')
        .map(|v| {
            v.trim().parse::<usize>().map_err(|_| crate::Error::invalid("--sessions", format!("{v:?} is not a count")))
        })
        .collect()
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ServiceBenchRow {
    pub sessions: usize,
    /// The round whose throughput ratio is the median.
    pub service: LoadReport,
    pub echo: LoadReport,
    /// Median over rounds of service frames/s over echo frames/s, each
    /// round's pair measured back to back.
    pub throughput_ratio: f64,
    /// Median over rounds of service p50 minus echo p50, microseconds.
    pub p50_overhead_us: i64,
    /// Every round's ratio and p50 difference, in the order run.
    pub round_ratios: Vec<f64>,
    pub round_p50_overheads_us: Vec<i64>,
}

fn median(values: &[i64]) -> i64 {
    let mut sorted = values.to_vec();
    sorted.sort_unstable();
    sorted[sorted.len() / 2]
}

/// Starts the service and the echo in this process on loopback and runs the
/// same load against each, `rounds` times per row. The two of a round run
/// back to back, in alternating order, so that a machine whose speed drifts
/// (these are shared) affects both alike; the medians over rounds are
/// reported.
/// What `bench service` measures the service against.
#[derive(Debug, Clone, PartialEq)]
pub enum Baseline {
    /// The echo, both in plaintext.
    Echo,
    /// The same service without credentials, against the service with an
    /// API key that every stream presents.
    Keyless,
    /// The echo with TLS, against the service with TLS; the folder holds
    /// `ca.pem`, `server.pem` and `server.key` (tools/make_test_certs.sh).
    TlsEcho(std::path::PathBuf),
}

/// The key `Baseline::Keyless`'s measured service requires.
const BENCH_KEY: &str = "bench-key-0123456789abcdef";

pub async fn service(
    sessions: &[usize],
    frames: u64,
    detections: usize,
    rounds: usize,
    baseline: &Baseline,
) -> Result<Vec<ServiceBenchRow>> {
    let plain =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    let mut config = plain.clone();
    let mut client = crate::client::ClientOptions::default();
    let mut baseline_client = crate::client::ClientOptions::default();
    match baseline {
        Baseline::Echo => {}
        Baseline::Keyless => {
            config.auth.keys = vec![crate::service::auth::KeyEntry {
                name: "bench".into(),
                sha256: crate::service::auth::hash_key(BENCH_KEY),
                tenant: "default".into(),
                role: crate::service::auth::Role::Writer,
                limits: Default::default(),
            }];
            client.api_key = Some(BENCH_KEY.into());
        }
        Baseline::TlsEcho(dir) => {
            config.tls.cert = Some(dir.join("server.pem"));
            config.tls.key = Some(dir.join("server.key"));
            client.tls_ca = Some(dir.join("ca.pem"));
            client.tls_domain = Some("localhost".into());
            baseline_client = client.clone();
        }
    }
    let server = crate::service::start(config).await?;
    let (keyless, (echo_addr, echo_task)) = match baseline {
        Baseline::Echo => (None, echo::spawn("127.0.0.1:0").await?),
        Baseline::TlsEcho(dir) => (None, echo::spawn_tls("127.0.0.1:0", dir).await?),
        Baseline::Keyless => {
            let other = crate::service::start(plain).await?;
            let addr = other.grpc_addr;
            (Some(other), (addr, tokio::spawn(async {})))
        }
    };
    let mut rows = Vec::new();
    let mut run_index = 0usize;
    for &n in sessions {
        // Fewer frames per session at high concurrency keeps the run short.
        let per_session = (frames / n.max(1) as u64).max(20);
        let mut pairs = Vec::new();
        for round in 0..rounds.max(1) {
            let mut options = |target: std::net::SocketAddr, client: &crate::client::ClientOptions| {
                run_index += 1;
                LoadOptions {
                    target: target.to_string(),
                    sessions: n,
                    frames: per_session,
                    detections,
                    rate: 0.0,
                    width: 2048,
                    height: 480,
                    preset: "cylindtrack".into(),
                    prefix: format!("bench-{run_index}"),
                    images: None,
                    client: client.clone(),
                    // The server is this run's own; closing would only add calls.
                    end: SessionEnd::Keep,
                    fleet: false,
                    embeddings: 0,
                }
            };
            let (echo, service) = if round % 2 == 0 {
                let echo = crate::client::loadgen::run(options(echo_addr, &baseline_client)).await?;
                (echo, crate::client::loadgen::run(options(server.grpc_addr, &client)).await?)
            } else {
                let service = crate::client::loadgen::run(options(server.grpc_addr, &client)).await?;
                (crate::client::loadgen::run(options(echo_addr, &baseline_client)).await?, service)
            };
            // Sessions of a finished round are closed so that later rows
            // measure a server holding only their own.
            for i in 0..n {
                for index in [run_index - 1, run_index] {
                    let key = crate::session::SessionKey::new("default", &format!("bench-{index}-{i}"))?;
                    let _ = server.manager.close(&key, false).await;
                    if let Some(other) = &keyless {
                        let _ = other.manager.close(&key, false).await;
                    }
                }
            }
            pairs.push((service, echo));
        }
        let round_ratios: Vec<f64> = pairs.iter().map(|(s, e)| s.frames_per_second / e.frames_per_second).collect();
        let round_p50_overheads_us: Vec<i64> =
            pairs.iter().map(|(s, e)| s.latency_us.p50 as i64 - e.latency_us.p50 as i64).collect();
        // The round whose ratio is the median; a NaN ratio (a round that
        // answered nothing on either side) sorts as equal instead of panicking.
        let mut order: Vec<usize> = (0..pairs.len()).collect();
        order.sort_by(|&a, &b| round_ratios[a].partial_cmp(&round_ratios[b]).unwrap_or(std::cmp::Ordering::Equal));
        let middle = order[order.len() / 2];
        let throughput_ratio = round_ratios[middle];
        let (service, echo) = pairs[middle].clone();
        rows.push(ServiceBenchRow {
            sessions: n,
            service,
            echo,
            throughput_ratio,
            p50_overhead_us: median(&round_p50_overheads_us),
            round_ratios,
            round_p50_overheads_us,
        });
    }
    echo_task.abort();
    server.shutdown().await?;
    if let Some(other) = keyless {
        other.shutdown().await?;
    }
    Ok(rows)
}

pub fn service_table(rows: &[ServiceBenchRow]) -> String {
    let mut s = String::from(
        "| sessions | service frames/s | echo frames/s | ratio (median) | service p50 us | echo p50 us | p50 overhead us (median) | service in-server p50 us (tracker) | service p99 us | echo p99 us | ratios by round |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let by_round: Vec<String> = r.round_ratios.iter().map(|v| format!("{v:.2}")).collect();
        s.push_str(&format!(
            "| {} | {:.0} | {:.0} | {:.2} | {} | {} | {:+} | {} ({}) | {} | {} | {} |\n",
            r.sessions,
            r.service.frames_per_second,
            r.echo.frames_per_second,
            r.throughput_ratio,
            r.service.latency_us.p50,
            r.echo.latency_us.p50,
            r.p50_overhead_us,
            r.service.server_us.server_p50,
            r.service.server_us.tracker_p50,
            r.service.latency_us.p99,
            r.echo.latency_us.p99,
            by_round.join(" ")
        ));
    }
    s
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct MemoryReport {
    pub sessions: usize,
    pub live_tracks_per_session: f64,
    pub rss_before_bytes: u64,
    pub rss_after_bytes: u64,
    pub bytes_per_session: f64,
}

pub(crate) fn rss_bytes() -> Result<u64> {
    let status = std::fs::read_to_string("/proc/self/status").map_err(|e| crate::Error::io("/proc/self/status", e))?;
    let kb = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .ok_or_else(|| crate::Error::Internal("no VmRSS in /proc/self/status".into()))?;
    Ok(kb * 1024)
}

/// Opens `sessions` sessions through the session manager, gives each
/// `tracks` confirmed tracks with depth, lets them go idle, and measures the
/// resident memory they take.
pub fn memory(sessions: usize, tracks: usize) -> Result<MemoryReport> {
    use crate::geometry::BBox;
    use crate::service::metrics::Metrics;
    use crate::service::sessions::SessionManager;
    use crate::service::wire::frame::{FrameInput, FramePayload};
    use crate::session::{InputKind, SessionKey, SessionSpec};
    use crate::tracker::Detection;
    let mut config = ServiceConfig::default();
    config.limits.max_sessions = sessions;
    config.sessions.idle_timeout_secs = 1e9;
    let manager = SessionManager::new(config, std::sync::Arc::new(Metrics::new()));
    let spec = SessionSpec {
        width: 2048,
        height: 480,
        fps: 30.0,
        preset: "cylindtrack".into(),
        settings: Default::default(),
        input: InputKind::Detections,
        mounting: None,
    };
    let frame = |f: u64| -> Vec<Detection> {
        (0..tracks)
            .map(|k| {
                let x = (k as f64 * 2048.0 / tracks as f64 + f as f64).rem_euclid(2048.0);
                Detection::new(BBox::new(x, (k % 5) as f64 * 60.0, 12.0, 80.0), 0.9).with_depth(2.0 + (k % 7) as f64)
            })
            .collect()
    };
    let frames: Vec<Vec<Detection>> = (1..=3).map(frame).collect();
    let before = rss_bytes()?;
    let mut live = 0usize;
    for i in 0..sessions {
        let (session, _) = manager.open(SessionKey::new("default", &format!("robot-{i}/cam-0"))?, spec.clone())?;
        for (f, dets) in frames.iter().enumerate() {
            let input = FrameInput {
                frame_index: f as u64 + 1,
                ego_yaw: None,
                pose: None,
                timestamp: None,
                payload: FramePayload::Detections(dets.clone()),
            };
            manager.track(&session, input)?;
        }
        live += session.info().live_tracks;
    }
    manager.compact_idle();
    let after = rss_bytes()?;
    Ok(MemoryReport {
        sessions,
        live_tracks_per_session: live as f64 / sessions as f64,
        rss_before_bytes: before,
        rss_after_bytes: after,
        bytes_per_session: (after.saturating_sub(before)) as f64 / sessions as f64,
    })
}
