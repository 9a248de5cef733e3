//! `cylindtrack bench fuse`: how many frames a second `cylindtrack fuse`
//! processes sustain, with 1, 2, 4 ... of them sharing the tenants, in one
//! run on one stream (docs/fleet-scale.md).
//!
//! The stream is filled first with every tenant's frames, as the service
//! publishes them (the whole track JSON, `fleet_input` included): robots on
//! a grid 10 m apart, each seeing its own `people` walking circles around
//! it, every track tracked and placed in the map. Then each count of fuser
//! processes reads all of it from the start, with buckets of its own; the
//! rate is the frames fused per second between the moment every process
//! holds its share of the shards and the moment 98 % of the frames are
//! fused.

use crate::service::fuse::shard_of;
use crate::service::nats::subject_token;
use crate::tracker::{MapMotion, TrackState};
use crate::{Error, Result};
use cylindtrack_api::json::{BoxJson, TrackJson};
use serde::Serialize;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct FuseBenchArgs {
    pub nats: String,
    pub tenants: usize,
    pub robots: usize,
    pub people: usize,
    pub fps: f64,
    pub seconds: f64,
    pub fusers: Vec<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct FuseBenchRow {
    pub fusers: usize,
    pub frames: u64,
    pub seconds: f64,
    pub frames_per_second: f64,
    /// Against one fuser in the same run.
    pub speedup: f64,
}

/// A frame message of robot `robot` at frame `k`, as the service publishes it.
fn frame_message(args: &FuseBenchArgs, robot: usize, k: u64, arrival: f64) -> Vec<u8> {
    let cols = (args.robots as f64).sqrt().ceil() as usize;
    let (cx, cy) = (10.0 * (robot % cols) as f64, 10.0 * (robot / cols) as f64);
    let time = arrival;
    let t = k as f64 / args.fps;
    let tracks: Vec<TrackJson> = (0..args.people)
        .map(|p| {
            let radius = 1.5 + 2.5 * (p as f64 / args.people.max(1) as f64);
            let speed = 0.8 / radius;
            let phase = p as f64 * 2.4 + robot as f64;
            let angle = phase + speed * t;
            let (s, c) = angle.sin_cos();
            TrackJson {
                id: p as u64 + 1,
                bbox: BoxJson { x: 100.0 + 90.0 * p as f64, y: 120.0, w: 30.0, h: 90.0 },
                theta: angle,
                theta_velocity: speed,
                y_center: 165.0,
                aspect: 0.33,
                height: 90.0,
                y_center_velocity: 0.0,
                aspect_velocity: 0.0,
                height_velocity: 0.0,
                depth: Some(radius),
                depth_velocity: Some(0.0),
                observed_depth: Some(radius),
                score: 0.9,
                class_id: None,
                state: TrackState::Tracked,
                age: k + 1,
                hits: k + 1,
                ground_x: Some(radius * s),
                ground_z: Some(radius * c),
                map: Some(MapMotion {
                    x: cx + radius * c,
                    y: cy + radius * s,
                    vx: -radius * speed * s,
                    vy: radius * speed * c,
                }),
                fleet_id: 0,
            }
        })
        .collect();
    let body = serde_json::json!({
        "session_id": format!("robot-{robot}"),
        "frame_index": k + 1,
        "tracks": tracks,
        "removed": [],
        "timings": {"tracker_us": 40, "server_us": 90},
        "pose": {"x": cx, "y": cy, "yaw": 0.0},
        "has_image": false,
        "width": 2048,
        "height": 480,
        "fleet_input": {"time": time, "arrival": arrival, "camera": [cx, cy]},
    });
    serde_json::to_vec(&body).expect("a frame serializes")
}

/// Tenant names one to a shard, so that `n` fusers get even work.
fn tenants_one_per_shard(n: usize) -> Vec<String> {
    let mut out = Vec::new();
    for shard in 0..n as u32 {
        let name = (0..).map(|i| format!("tenant-{i}")).find(|t| shard_of(t, n as u32) == shard).expect("some name");
        out.push(name);
    }
    out
}

/// A name no earlier run used (streams, buckets, databases, folders).
pub(crate) fn unique(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    format!("{prefix}{}", nanos % 1_000_000_000_000)
}

struct Fuser {
    child: Child,
    http: String,
}

impl Drop for Fuser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_fuser(config: &std::path::Path) -> Result<Fuser> {
    let exe = std::env::current_exe().map_err(|e| Error::Internal(e.to_string()))?;
    let mut child = Command::new(exe)
        .args(["fuse", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--config"])
        .arg(config)
        .env("CYLINDTRACK__LOG__LEVEL", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| Error::Internal(format!("cylindtrack fuse does not start: {e}")))?;
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("piped"))
        .read_line(&mut line)
        .map_err(|e| Error::Internal(e.to_string()))?;
    let http = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("http="))
        .ok_or_else(|| Error::Internal(format!("fuse did not announce itself: {line:?}")))?
        .to_owned();
    Ok(Fuser { child, http })
}

async fn metric(http: &str, name: &str) -> f64 {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let Ok(mut s) = tokio::net::TcpStream::connect(http).await else { return 0.0 };
    if s.write_all(b"GET /metrics HTTP/1.0\r\nhost: x\r\n\r\n").await.is_err() {
        return 0.0;
    }
    let mut text = String::new();
    let _ = s.read_to_string(&mut text).await;
    text.lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
        .and_then(|l| l.rsplit(' ').next()?.parse().ok())
        .unwrap_or(0.0)
}

/// Fills a stream, then times each count of fusers on it.
pub async fn run(args: &FuseBenchArgs) -> Result<Vec<FuseBenchRow>> {
    let bus = |e: &dyn std::fmt::Display| Error::Unavailable(format!("NATS at {}: {e}", args.nats));
    let js = async_nats::jetstream::new(async_nats::connect(args.nats.as_str()).await.map_err(|e| bus(&e))?);
    let (prefix, stream) = (unique("ctbench"), unique("CTBENCH"));
    js.create_stream(async_nats::jetstream::stream::Config {
        name: stream.clone(),
        subjects: vec![format!("{prefix}.>")],
        ..Default::default()
    })
    .await
    .map_err(|e| bus(&e))?;
    let shards = args.fusers.iter().copied().max().unwrap_or(1).max(args.tenants);
    let tenants = tenants_one_per_shard(args.tenants);
    let frames_per_robot = (args.seconds * args.fps) as u64;
    let start = crate::service::fleet::unix_seconds() - args.seconds - 1.0;
    let mut total = 0u64;
    let started = Instant::now();
    let mut acks = Vec::new();
    for k in 0..frames_per_robot {
        let arrival = start + k as f64 / args.fps;
        for tenant in &tenants {
            for robot in 0..args.robots {
                let subject = format!("{prefix}.{}.robot-{robot}.frames", subject_token(tenant));
                let payload = frame_message(args, robot, k, arrival);
                acks.push(js.publish(subject, payload.into()).await.map_err(|e| bus(&e))?);
                total += 1;
                if acks.len() >= 512 {
                    for ack in acks.drain(..) {
                        ack.await.map_err(|e| bus(&e))?;
                    }
                }
            }
        }
    }
    for ack in acks {
        ack.await.map_err(|e| bus(&e))?;
    }
    eprintln!("{total} frames on the stream in {:.1} s", started.elapsed().as_secs_f64());
    let dir = std::env::temp_dir().join(unique("ct-bench-fuse"));
    std::fs::create_dir_all(&dir).map_err(|e| Error::Internal(e.to_string()))?;
    let mut rows: Vec<FuseBenchRow> = Vec::new();
    for &count in &args.fusers {
        let config = dir.join(format!("fuse-{count}.toml"));
        let text = format!(
            "[nats]\nurl = \"{}\"\nsubject_prefix = \"{prefix}\"\nstream = \"{stream}\"\ncreate_stream = false\n\n\
             [fuse]\nbucket = \"{}\"\nshards = {shards}\n\
             lease_secs = 2.0\ntenants = {:?}\n",
            args.nats,
            unique("ctbench"),
            tenants
        );
        std::fs::write(&config, text).map_err(|e| Error::Internal(e.to_string()))?;
        let fusers: Vec<Fuser> = (0..count).map(|_| start_fuser(&config)).collect::<Result<_>>()?;
        let share = shards.div_ceil(count) as f64;
        let deadline = Instant::now() + Duration::from_secs(600);
        let (mut t0, mut applied0) = (None, 0.0);
        let (seconds, applied) = loop {
            let (mut applied, mut held, mut settled) = (0.0, 0.0, true);
            for f in &fusers {
                applied += metric(&f.http, "cylindtrack_fuse_frames_total{outcome=\"applied\"}").await;
                let shards = metric(&f.http, "cylindtrack_fuse_shards").await;
                settled &= shards <= share;
                held += shards;
            }
            if t0.is_none() && settled && held as usize == shards {
                t0 = Some(Instant::now());
                applied0 = applied;
            }
            if let Some(t0) = t0
                && applied >= 0.98 * total as f64
            {
                break (t0.elapsed().as_secs_f64(), applied - applied0);
            }
            if Instant::now() > deadline {
                return Err(Error::Internal(format!("{count} fusers did not finish within 10 minutes")));
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        drop(fusers);
        let rate = applied / seconds.max(1e-9);
        let one = rows.first().map_or(rate, |r| r.frames_per_second);
        rows.push(FuseBenchRow {
            fusers: count,
            frames: applied as u64,
            seconds,
            frames_per_second: rate,
            speedup: rate / one,
        });
        eprintln!("{count} fusers: {:.0} frames/s", rate);
    }
    let _ = js.delete_stream(&stream).await;
    std::fs::remove_dir_all(&dir).ok();
    Ok(rows)
}

pub fn markdown(args: &FuseBenchArgs, rows: &[FuseBenchRow]) -> String {
    let mut out = format!(
        "# cylindtrack fuse: frames fused per second\n\n\
         `cylindtrack bench fuse --tenants {} --robots {} --people {} --fps {} --seconds {} --fusers {}`: \
         {} tenants x {} robots x {} people, {} s at {} fps each, read from the start of one stream by each \
         count of fuser processes in turn (machine: {} cores).\n\n\
         | fusers | frames timed | seconds | frames/s | against one |\n|---:|---:|---:|---:|---:|\n",
        args.tenants,
        args.robots,
        args.people,
        args.fps,
        args.seconds,
        args.fusers.iter().map(ToString::to_string).collect::<Vec<_>>().join(","),
        args.tenants,
        args.robots,
        args.people,
        args.seconds,
        args.fps,
        std::thread::available_parallelism().map_or(1, |n| n.get()),
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {:.1} | {:.0} | {:.2} |\n",
            r.fusers, r.frames, r.seconds, r.frames_per_second, r.speedup
        ));
    }
    out
}
