//! `cylindtrack bench events`: what event subscribers cost the robots.
//!
//! One session streams at 30 frames a second (the watched one) while
//! `sessions` others stream as fast as their answers come; in the rounds
//! "with", `subscribers` event-stream clients read the watched session's
//! frames. Rounds without and with alternate in one run, against one
//! server; the streaming sessions' throughput and p99 latency with
//! subscribers are reported as ratios of without (medians over rounds).

use crate::Result;
use crate::client::loadgen::{LoadOptions, LoadReport, SessionEnd};
use crate::service::config::ServiceConfig;
use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

#[derive(Debug, Clone, Serialize)]
pub struct EventsRound {
    pub subscribers: usize,
    pub frames_per_second: f64,
    pub p50_us: u64,
    pub p99_us: u64,
    /// Frame events the subscribers received, all together, and the frames
    /// they skipped (a full buffer).
    pub events_received: u64,
    pub events_skipped: u64,
    pub watched_frames: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct EventsReport {
    pub sessions: usize,
    pub subscribers: usize,
    pub frames: u64,
    pub detections: usize,
    pub rounds: Vec<EventsRound>,
    /// Medians over rounds: with subscribers / without.
    pub throughput_ratio: f64,
    pub p99_ratio: f64,
}

/// A subscriber that reads the stream as it comes and counts its events.
async fn subscribe(addr: std::net::SocketAddr, path: String, frames: Arc<AtomicU64>, skipped: Arc<AtomicU64>) {
    let Ok(mut s) = tokio::net::TcpStream::connect(addr).await else { return };
    let req = format!("GET {path} HTTP/1.1\r\nhost: bench\r\naccept: text/event-stream\r\n\r\n");
    if s.write_all(req.as_bytes()).await.is_err() {
        return;
    }
    let mut buffer = vec![0u8; 1 << 16];
    let markers = [
        (memchr::memmem::Finder::new(b"event: frame\n"), &frames),
        (memchr::memmem::Finder::new(b"event: skipped\n"), &skipped),
    ];
    // The last bytes read, for markers split across two reads: a window of
    // `L - 1` bytes either side of the boundary holds exactly those.
    let mut previous: Vec<u8> = Vec::new();
    while let Ok(n) = s.read(&mut buffer).await {
        if n == 0 {
            return;
        }
        let data = &buffer[..n];
        for (finder, counter) in &markers {
            let edge = finder.needle().len() - 1;
            let mut window = previous[previous.len().saturating_sub(edge)..].to_vec();
            window.extend_from_slice(&data[..edge.min(n)]);
            let found = finder.find_iter(&window).count() + finder.find_iter(data).count();
            counter.fetch_add(found as u64, Ordering::Relaxed);
        }
        previous.clear();
        previous.extend_from_slice(&data[n.saturating_sub(16)..]);
    }
}

fn load(
    target: std::net::SocketAddr,
    sessions: usize,
    frames: u64,
    detections: usize,
    rate: f64,
    prefix: String,
) -> LoadOptions {
    LoadOptions {
        target: target.to_string(),
        sessions,
        frames,
        detections,
        rate,
        width: 2048,
        height: 480,
        preset: crate::tracker::Preset::DEFAULT.name().into(),
        prefix,
        images: None,
        client: Default::default(),
        end: SessionEnd::Keep,
        fleet: false,
        embeddings: 0,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub async fn run(
    sessions: usize,
    subscribers: usize,
    frames: u64,
    detections: usize,
    rounds: usize,
) -> Result<EventsReport> {
    let mut config =
        ServiceConfig { grpc_addr: "127.0.0.1:0".into(), http_addr: "127.0.0.1:0".into(), ..Default::default() };
    config.events.max_subscribers = subscribers.max(1) * 2;
    let server = crate::service::start(config).await?;
    let mut results = Vec::new();
    for round in 0..rounds.max(1) * 2 {
        let with = round % 2 == 1;
        let watched_prefix = format!("watched-{round}");
        // The watched session runs for the whole round; opened first so
        // that subscribers find it.
        let watched = tokio::spawn(crate::client::loadgen::run(load(
            server.grpc_addr,
            1,
            1_000_000,
            detections,
            30.0,
            watched_prefix.clone(),
        )));
        let watched_key = crate::session::SessionKey::new("default", &format!("{watched_prefix}-0"))?;
        for _ in 0..500 {
            if server.manager.get(&watched_key).is_ok() {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        }
        let (received, skipped) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
        // The subscribers are tasks of this process's runtime, beside the
        // server and the load generator: they share its cores and workers.
        // (A thread of their own did worse on 2 cores: three busy threads,
        // and the server preempted mid-frame.)
        let readers: Vec<_> = (0..if with { subscribers } else { 0 })
            .map(|_| {
                let path = format!("/v1/sessions/{watched_prefix}-0/events");
                tokio::spawn(subscribe(server.http_addr, path, received.clone(), skipped.clone()))
            })
            .collect();
        tokio::time::sleep(std::time::Duration::from_millis(300)).await;
        let report: LoadReport = crate::client::loadgen::run(load(
            server.grpc_addr,
            sessions,
            frames,
            detections,
            0.0,
            format!("busy-{round}"),
        ))
        .await?;
        watched.abort();
        for r in readers {
            r.abort();
        }
        let watched_frames = server.manager.get(&watched_key).map(|s| s.info().frames).unwrap_or(0);
        for i in 0..sessions {
            let _ = server
                .manager
                .close(&crate::session::SessionKey::new("default", &format!("busy-{round}-{i}"))?, false)
                .await;
        }
        let _ = server.manager.close(&watched_key, false).await;
        results.push(EventsRound {
            subscribers: if with { subscribers } else { 0 },
            frames_per_second: report.frames_per_second,
            p50_us: report.latency_us.p50,
            p99_us: report.latency_us.p99,
            events_received: received.load(Ordering::Relaxed),
            events_skipped: skipped.load(Ordering::Relaxed),
            watched_frames,
        });
    }
    server.shutdown().await?;
    let pairs: Vec<(&EventsRound, &EventsRound)> = results.chunks(2).map(|c| (&c[0], &c[1])).collect();
    let throughput_ratio = median(pairs.iter().map(|(off, on)| on.frames_per_second / off.frames_per_second).collect());
    let p99_ratio = median(pairs.iter().map(|(off, on)| on.p99_us as f64 / off.p99_us as f64).collect());
    Ok(EventsReport { sessions, subscribers, frames, detections, rounds: results, throughput_ratio, p99_ratio })
}

pub fn markdown(r: &EventsReport) -> String {
    let mut out = format!(
        "# Event subscribers against the streaming sessions\n\n`cylindtrack bench events --sessions {} --subscribers {} --frames {} --rounds {}`\n\n\
         {} sessions streaming as fast as answered ({} detections a frame, {} frames each) beside one 30 fps session; \
         in the rounds with subscribers, {} event-stream clients read that session's frames.\n\n\
         | round | subscribers | frames/s | p50 us | p99 us | events received | skipped marks | watched frames |\n|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        r.sessions,
        r.subscribers,
        r.frames,
        r.rounds.len() / 2,
        r.sessions,
        r.detections,
        r.frames,
        r.subscribers
    );
    for (i, x) in r.rounds.iter().enumerate() {
        out.push_str(&format!(
            "| {} | {} | {:.0} | {} | {} | {} | {} | {} |\n",
            i + 1,
            x.subscribers,
            x.frames_per_second,
            x.p50_us,
            x.p99_us,
            x.events_received,
            x.events_skipped,
            x.watched_frames
        ));
    }
    out.push_str(&format!(
        "\nWith subscribers / without (medians over pairs of rounds): throughput **{:.3}**, p99 latency **{:.3}**.\n",
        r.throughput_ratio, r.p99_ratio
    ));
    out
}
