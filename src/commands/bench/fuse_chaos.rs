//! `cylindtrack bench fuse --chaos`: three `serve` replicas on PostgreSQL,
//! two `cylindtrack fuse` processes and NATS, with a simulated fleet of
//! robots streaming in real time; once without faults, once with replicas
//! and fusers killed with SIGKILL at random (and started again). Reports
//! the fleet updates lost and duplicated, the fleet IDF1 of both runs
//! against the simulator's ground truth, and the takeover times
//! (docs/fleet-scale.md).
//!
//! A robot whose replica dies reconnects to the next one alive, attaches
//! to its session (resumed from the store once the dead replica's lease
//! runs out) and sends again from the frame after the last stored one.

use super::fuse::unique;
use crate::eval::fleet::{evaluate_fleet, steps_from};
use crate::service::fleet::FleetUpdateJson;
use crate::service::proto::tracking_service_client::TrackingServiceClient;
use crate::service::proto::{self as pb, track_request};
use crate::sim::fleet::{FleetRun, FleetScenario, RobotRun, simulate_fleet};
use crate::{Error, Result};
use futures_util::StreamExt;
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

pub struct ChaosArgs {
    pub nats: String,
    pub postgres: String,
    pub robots: usize,
    pub people: usize,
    pub seconds: f64,
    pub kills: usize,
    pub seed: u64,
    /// `fuse.reorder_secs` and `fleet.fuser.max_clock_skew` of the run: a
    /// robot that comes back after its replica died sends its frames late.
    pub reorder_secs: f64,
    pub max_clock_skew: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ChaosRun {
    pub faults: bool,
    pub frames_sent: u64,
    pub frames_resent: u64,
    pub fleet_messages: u64,
    pub updates: u64,
    pub lost: u64,
    pub duplicated: u64,
    pub epochs: usize,
    pub idf1: f64,
    pub kills: Vec<Kill>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Kill {
    pub at_seconds: f64,
    pub what: String,
    /// Kill to the next fleet update (a fuser) or to the first answer of
    /// another replica to one of its robots (a replica), seconds.
    pub takeover_seconds: Option<f64>,
}

/// SplitMix64: the schedule of kills from the seed (the package's own
/// random crates are for its tests only).
struct SplitMix(u64);

impl SplitMix {
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn internal(e: impl std::fmt::Display) -> Error {
    Error::Internal(e.to_string())
}

/// The scene: `robots` patrolling a hall that grows with them, `people`
/// walking, appearance on.
pub fn scene(args: &ChaosArgs) -> Result<FleetRun> {
    let mut s = FleetScenario::named("warehouse")?;
    let scale = (args.robots as f64 / 4.0).sqrt();
    s.robots = args.robots;
    s.people = args.people;
    s.area = (24.0 * scale, 16.0 * scale);
    s.shelves.clear();
    s.fps = vec![10.0];
    s.seconds = args.seconds;
    s.appearance_noise = Some(1.5);
    Ok(simulate_fleet(&s, args.seed)?)
}

struct Process {
    child: Option<Child>,
    args: Vec<String>,
    env: Vec<(String, String)>,
    log: PathBuf,
    /// The gRPC address it announced (kept across restarts).
    grpc: String,
}

impl Process {
    fn spawn(&mut self) -> Result<()> {
        let exe = std::env::current_exe().map_err(internal)?;
        let log = std::fs::OpenOptions::new().create(true).append(true).open(&self.log).map_err(internal)?;
        let mut child = Command::new(exe)
            .args(&self.args)
            .envs(self.env.iter().cloned())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .map_err(internal)?;
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line).map_err(internal)?;
        let grpc = line.split_whitespace().find_map(|w| w.strip_prefix("grpc=")).map(str::to_owned);
        self.grpc = grpc.ok_or_else(|| internal(format!("{:?} did not announce itself: {line:?}", self.args)))?;
        self.child = Some(child);
        Ok(())
    }

    fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    fn terminate(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = Command::new("kill").args(["-TERM", &c.id().to_string()]).status();
            let deadline = Instant::now() + Duration::from_secs(30);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = c.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        self.kill9();
    }
}

fn psql(postgres: &str, sql: &str) -> Result<()> {
    let out = Command::new("psql")
        .args([postgres, "-v", "ON_ERROR_STOP=1", "-c", sql])
        .output()
        .map_err(|e| Error::Unavailable(format!("psql does not run ({e}); the chaos run needs PostgreSQL's client")))?;
    if !out.status.success() {
        return Err(Error::Unavailable(format!("psql: {}", String::from_utf8_lossy(&out.stderr).trim())));
    }
    Ok(())
}

/// The session of a simulated robot, as its client opens it.
pub fn session_open(robot: &RobotRun) -> pb::SessionOpen {
    pb::SessionOpen {
        session_id: robot.name.clone(),
        width: robot.sequence.frame.width as u32,
        height: robot.sequence.frame.height as u32,
        fps: robot.sequence.fps,
        ..Default::default()
    }
}

/// Frame `j` of a simulated robot as its client sends it: the detections
/// (with their embeddings), the reported pose, the odometry's ego yaw and
/// the robot's time after `base` (Unix seconds). Frame indices start at 1.
pub fn frame_request(robot: &RobotRun, j: usize, base: f64) -> pb::TrackRequest {
    let frame = &robot.sequence.frames[j];
    let items = frame
        .detections
        .iter()
        .map(|d| {
            let d = &d.detection;
            pb::Detection {
                r#box: Some(pb::Box { x: d.bbox.x, y: d.bbox.y, w: d.bbox.w, h: d.bbox.h }),
                score: d.score,
                depth: d.depth,
                class_id: d.class,
                embedding: d.embedding.as_deref().map(<[f32]>::to_vec).unwrap_or_default(),
            }
        })
        .collect();
    let pose = robot.reported[j];
    pb::TrackRequest {
        kind: Some(track_request::Kind::Frame(pb::Frame {
            frame_index: j as u64 + 1,
            timestamp: Some(base + robot.times[j]),
            ego_yaw: Some(frame.ego_yaw),
            pose: Some(pb::Pose { x: pose.x, y: pose.y, yaw: pose.yaw }),
            input: Some(pb::frame::Input::Detections(pb::Detections { items })),
        })),
    }
}

/// What the robots' clients saw.
#[derive(Default)]
struct ClientLog {
    sent: u64,
    resent: u64,
    /// (when, robot, replica) of each answer.
    answers: Vec<(Instant, usize, usize)>,
}

/// One robot: its frames in real time, to its replica or the next alive.
#[allow(clippy::too_many_arguments)]
async fn robot(
    run: Arc<FleetRun>,
    k: usize,
    replicas: Arc<Mutex<Vec<String>>>,
    alive: Arc<Vec<AtomicBool>>,
    start: Instant,
    base: f64,
    log: Arc<Mutex<ClientLog>>,
) {
    let robot = &run.robots[k];
    let n = robot.sequence.frames.len();
    let mut answered = 0usize;
    let mut attempt = 0usize;
    'connect: while answered < n {
        let index = (k + attempt) % alive.len();
        attempt += 1;
        if !alive[index].load(Ordering::SeqCst) {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        }
        let addr = replicas.lock().expect("replicas")[index].clone();
        let Ok(mut client) = TrackingServiceClient::connect(format!("http://{addr}")).await else {
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        let open = session_open(robot);
        let created = client.create_session(pb::CreateSessionRequest { open: Some(open.clone()) }).await;
        let Ok(created) = created else {
            // The dead replica's lease has not run out yet.
            tokio::time::sleep(Duration::from_millis(200)).await;
            continue;
        };
        let from = created.into_inner().last_frame.map_or(0, |f| f as usize);
        if from < answered {
            log.lock().expect("log").resent += (answered - from) as u64;
        }
        answered = from;
        let (tx, rx) = mpsc::channel(4);
        let _ = tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await;
        let Ok(stream) = client.track(ReceiverStream::new(rx)).await else { continue };
        let mut answers = stream.into_inner();
        while answered < n {
            if !alive[index].load(Ordering::SeqCst) {
                continue 'connect;
            }
            let j = answered;
            let due = start + Duration::from_secs_f64(robot.times[j].max(0.0));
            tokio::time::sleep_until(due.into()).await;
            let request = frame_request(robot, j, base);
            if tx.send(request).await.is_err() {
                continue 'connect;
            }
            match answers.message().await {
                Ok(Some(a)) if a.error.is_none() => {
                    answered = j + 1;
                    let mut log = log.lock().expect("log");
                    log.sent += 1;
                    log.answers.push((Instant::now(), k, index));
                }
                _ => continue 'connect,
            }
        }
    }
}

/// The fleet tracks a viewer of the updates would show at each ground
/// truth time: the active ones seen within `feed_live` s, predicted to it.
fn tracks_at_truth(run: &FleetRun, updates: &[FleetUpdateJson], base: f64, feed_live: f64) -> String {
    let mut views: BTreeMap<u64, (f64, crate::service::fleet::FleetTrackJson)> = BTreeMap::new();
    let mut next = 0;
    let mut out = String::new();
    for (t, _) in &run.truth {
        while next < updates.len() && updates[next].time - base <= *t + 1e-9 {
            let u = &updates[next];
            for id in &u.removed {
                views.remove(id);
            }
            for track in &u.tracks {
                views.insert(track.fleet_id, (u.time - base, track.clone()));
            }
            next += 1;
        }
        for (id, (at, v)) in &views {
            if v.active && v.last_seen - base >= t - feed_live {
                let dt = t - at;
                out.push_str(&format!("{t:.6},{id},{:.4},{:.4}\n", v.x + v.vx * dt, v.y + v.vy * dt));
            }
        }
    }
    out
}

/// One run of the whole fleet, with faults or without.
pub async fn run_once(args: &ChaosArgs, run: Arc<FleetRun>, faults: bool) -> Result<ChaosRun> {
    let work = std::env::temp_dir().join(unique("ct-fuse-chaos"));
    std::fs::create_dir_all(&work).map_err(internal)?;
    let (prefix, stream, bucket, db) = (unique("ctchaos"), unique("CTCHAOS"), unique("ctchaos"), unique("ctchaos"));
    psql(&args.postgres, &format!("CREATE DATABASE {db}"))?;
    let store_url = format!(
        "{}/{db}",
        args.postgres.trim_end_matches('/').rsplit_once('/').map_or(args.postgres.as_str(), |(a, _)| a)
    );
    let config = work.join("fleet.toml");
    std::fs::write(
        &config,
        format!(
            "[nats]\nurl = \"{}\"\nsubject_prefix = \"{prefix}\"\nstream = \"{stream}\"\n\n\
             [store]\nlease_secs = 3.0\nhistory = \"all\"\ncheckpoint_every = 10\n\n\
             [sessions]\nidle_timeout_secs = 60.0\n\n\
             [fleet.fuser]\nmax_clock_skew = {}\n\n             [fuse]\nbucket = \"{bucket}\"\nshards = 8\nlease_secs = 2.0\nreorder_secs = {}\n",
            args.nats, args.max_clock_skew, args.reorder_secs
        ),
    )
    .map_err(internal)?;
    let config_text = config.display().to_string();
    let mut replicas: Vec<Process> = (0..3)
        .map(|i| Process {
            child: None,
            args: ["serve", "--config", &config_text, "--store-url", &store_url, "--grpc-addr", "127.0.0.1:0"]
                .iter()
                .map(|s| s.to_string())
                .chain(["--http-addr".to_string(), "127.0.0.1:0".to_string()])
                .collect(),
            env: vec![
                ("CYLINDTRACK__STORE__REPLICA_ID".into(), format!("r{i}")),
                ("CYLINDTRACK__DETECTOR__MODEL".into(), String::new()),
            ],
            log: work.join(format!("replica-{i}.log")),
            grpc: String::new(),
        })
        .collect();
    for r in &mut replicas {
        r.spawn()?;
        // A restarted replica comes back on its own port.
        let port = r.grpc.clone();
        r.args[6] = port;
    }
    let mut fusers: Vec<Process> = (0..2)
        .map(|i| Process {
            child: None,
            args: ["fuse", "--config", &config_text, "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            env: vec![],
            log: work.join(format!("fuser-{i}.log")),
            grpc: String::new(),
        })
        .collect();
    for f in &mut fusers {
        f.spawn()?;
    }
    let addrs = Arc::new(Mutex::new(replicas.iter().map(|r| r.grpc.clone()).collect::<Vec<_>>()));
    let alive: Arc<Vec<AtomicBool>> = Arc::new((0..3).map(|_| AtomicBool::new(true)).collect());
    let nc = async_nats::connect(args.nats.as_str()).await.map_err(|e| Error::Unavailable(e.to_string()))?;
    let fleet_subject = format!("{prefix}.default.fleet");
    let mut live = nc.subscribe(fleet_subject.clone()).await.map_err(internal)?;
    let arrivals: Arc<Mutex<Vec<Instant>>> = Arc::default();
    let watcher = {
        let arrivals = arrivals.clone();
        tokio::spawn(async move {
            while live.next().await.is_some() {
                arrivals.lock().expect("arrivals").push(Instant::now());
            }
        })
    };

    let start = Instant::now() + Duration::from_millis(500);
    let base = crate::service::fleet::unix_seconds() + 0.5;
    let log: Arc<Mutex<ClientLog>> = Arc::default();
    let robots: Vec<_> = (0..run.robots.len())
        .map(|k| tokio::spawn(robot(run.clone(), k, addrs.clone(), alive.clone(), start, base, log.clone())))
        .collect();
    let mut kills = Vec::new();
    if faults {
        let mut rng = SplitMix(args.seed ^ 0x5eed);
        let spacing = args.seconds / (args.kills as f64 + 1.0);
        for i in 0..args.kills {
            let at = spacing * (i as f64 + 1.0) + (rng.unit() * 0.6 - 0.3) * spacing;
            tokio::time::sleep_until((start + Duration::from_secs_f64(at)).into()).await;
            let mut victim = (rng.unit() * 5.0) as usize % 5;
            if victim < 3 {
                // The replica serving the most robots now.
                let client = log.lock().expect("log");
                let mut last = BTreeMap::new();
                for (_, k, r) in &client.answers {
                    last.insert(*k, *r);
                }
                let mut load = [0usize; 3];
                for r in last.values() {
                    load[*r] += 1;
                }
                victim = (0..3).max_by_key(|&i| (load[i], usize::MAX - i)).unwrap_or(victim);
            }
            let killed = Instant::now();
            let what = if victim < 3 {
                alive[victim].store(false, Ordering::SeqCst);
                replicas[victim].kill9();
                format!("replica {victim}")
            } else {
                fusers[victim - 3].kill9();
                format!("fuser {}", victim - 3)
            };
            kills.push((killed, victim, what));
            tokio::time::sleep(Duration::from_secs_f64(2.0 + 2.0 * rng.unit())).await;
            if victim < 3 {
                replicas[victim].spawn()?;
                alive[victim].store(true, Ordering::SeqCst);
            } else {
                fusers[victim - 3].spawn()?;
            }
        }
    }
    for r in robots {
        let _ = r.await;
    }
    // Settled: no fleet message for 3 s (the fusers' idle flush included).
    loop {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let last = arrivals.lock().expect("arrivals").last().copied();
        if last.is_none_or(|t| t.elapsed() > Duration::from_secs(3)) {
            break;
        }
    }
    watcher.abort();
    for f in &mut fusers {
        f.terminate();
    }
    for r in &mut replicas {
        r.terminate();
    }
    let js = async_nats::jetstream::new(nc);
    let messages = read_fleet(&js, &stream, &fleet_subject).await?;
    let mut numbered: BTreeMap<u64, FleetUpdateJson> = BTreeMap::new();
    let mut epochs = std::collections::BTreeSet::new();
    let mut duplicated = 0;
    for (id, body) in &messages {
        let parts: Vec<&str> = id.split('/').collect();
        let n: u64 = parts.get(3).and_then(|n| n.parse().ok()).ok_or_else(|| internal(format!("message id {id}")))?;
        epochs.insert(parts[2].to_owned());
        if numbered.insert(n, serde_json::from_slice(body).map_err(internal)?).is_some() {
            duplicated += 1;
        }
    }
    let updates = numbered.keys().next_back().copied().unwrap_or(0);
    let lost = updates - numbered.len() as u64;
    let ordered: Vec<FleetUpdateJson> = numbered.into_values().collect();
    let fleet_text = tracks_at_truth(&run, &ordered, base, 0.5);
    let gt = crate::eval::fleet::parse_points(Path::new("fleet_gt.txt"), &run.truth_text())?;
    let tracks = crate::eval::fleet::parse_points(Path::new("fleet.txt"), &fleet_text)?;
    let idf1 = evaluate_fleet(&steps_from(gt, tracks), 1.0)?.idf1;

    let client = std::mem::take(&mut *log.lock().expect("log"));
    let arrivals = std::mem::take(&mut *arrivals.lock().expect("arrivals"));
    let kills = kills
        .into_iter()
        .map(|(killed, victim, what)| {
            let takeover = if victim < 3 {
                let served: Vec<usize> = {
                    let mut last = BTreeMap::new();
                    for (t, k, r) in &client.answers {
                        if *t < killed {
                            last.insert(*k, *r);
                        }
                    }
                    last.into_iter().filter(|(_, r)| *r == victim).map(|(k, _)| k).collect()
                };
                client
                    .answers
                    .iter()
                    .find(|(t, k, r)| *t > killed && served.contains(k) && *r != victim)
                    .map(|(t, _, _)| t.duration_since(killed).as_secs_f64())
            } else {
                arrivals.iter().find(|t| **t > killed).map(|t| t.duration_since(killed).as_secs_f64())
            };
            Kill { at_seconds: killed.duration_since(start).as_secs_f64(), what, takeover_seconds: takeover }
        })
        .collect();
    let report = ChaosRun {
        faults,
        frames_sent: client.sent,
        frames_resent: client.resent,
        fleet_messages: messages.len() as u64,
        updates,
        lost,
        duplicated,
        epochs: epochs.len(),
        idf1,
        kills,
    };
    let _ = js.delete_stream(&stream).await;
    let _ = psql(&args.postgres, &format!("DROP DATABASE IF EXISTS {db} WITH (FORCE)"));
    std::fs::remove_dir_all(&work).ok();
    Ok(report)
}

async fn read_fleet(
    js: &async_nats::jetstream::Context,
    stream: &str,
    subject: &str,
) -> Result<Vec<(String, bytes::Bytes)>> {
    use async_nats::jetstream::consumer;
    let stream = js.get_stream(stream).await.map_err(internal)?;
    let mut consumer = stream
        .create_consumer(consumer::pull::Config {
            deliver_policy: consumer::DeliverPolicy::All,
            filter_subject: subject.into(),
            ack_policy: consumer::AckPolicy::None,
            ..Default::default()
        })
        .await
        .map_err(internal)?;
    let mut out = Vec::new();
    loop {
        let mut batch = consumer
            .batch()
            .max_messages(1000)
            .expires(Duration::from_millis(300))
            .messages()
            .await
            .map_err(internal)?;
        while let Some(Ok(m)) = batch.next().await {
            let id = m.headers.as_ref().and_then(|h| h.get("Nats-Msg-Id")).map(|v| v.to_string()).unwrap_or_default();
            out.push((id, m.payload.clone()));
        }
        if consumer.info().await.map_err(internal)?.num_pending == 0 {
            return Ok(out);
        }
    }
}

pub fn markdown(args: &ChaosArgs, runs: &[ChaosRun]) -> String {
    let mut out = format!(
        "# cylindtrack fuse under SIGKILL: 3 replicas on PostgreSQL, 2 fusers, NATS\n\n\
         `cylindtrack bench fuse --chaos --robots {} --chaos-people {} --seconds {} --kills {} --seed {} \
         --reorder-secs {} --clock-skew {}`: {} robots at 10 fps streaming the simulator's hall in real time, \
         once without faults and once with {} SIGKILLs of a replica (the busiest) or a fuser at random (each \
         started again 2-4 s later).\n\n\
         | run | frames answered | sent again | fleet messages | updates | lost | duplicated | epochs | fleet IDF1 at 1 m |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        args.robots,
        args.people,
        args.seconds,
        args.kills,
        args.seed,
        args.reorder_secs,
        args.max_clock_skew,
        args.robots,
        args.kills
    );
    for r in runs {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {:.1} |\n",
            if r.faults { "with kills" } else { "without faults" },
            r.frames_sent,
            r.frames_resent,
            r.fleet_messages,
            r.updates,
            r.lost,
            r.duplicated,
            r.epochs,
            r.idf1
        ));
    }
    out.push_str("\n| kill at (s) | what | takeover (s) |\n|---:|---|---:|\n");
    for r in runs.iter().filter(|r| r.faults) {
        for k in &r.kills {
            let t = k.takeover_seconds.map_or("none seen".to_string(), |t| format!("{t:.2}"));
            out.push_str(&format!("| {:.1} | {} | {t} |\n", k.at_seconds, k.what));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::fleet::GroundPoint;

    #[test]
    fn a_viewer_of_the_updates_shows_active_tracks_predicted_and_forgets_removed_ones() {
        let mut s = FleetScenario::named("corridor").unwrap();
        s.seconds = 1.0;
        let run = simulate_fleet(&s, 1).unwrap();
        let track = |id, x, active| crate::service::fleet::FleetTrackJson {
            fleet_id: id,
            x,
            y: 0.0,
            vx: 1.0,
            vy: 0.0,
            covariance: [1.0, 0.0, 1.0],
            active,
            last_seen: 100.0,
            feeds: vec![],
        };
        let update = |time, tracks, removed| FleetUpdateJson { time, kind: "update".into(), tracks, removed };
        let updates = vec![
            update(100.0, vec![track(1, 0.0, true), track(2, 5.0, false)], vec![]),
            update(100.3, vec![], vec![1]),
        ];
        let text = tracks_at_truth(&run, &updates, 100.0, 0.5);
        let rows: Vec<GroundPoint> = crate::eval::fleet::parse_points(Path::new("t"), &text)
            .unwrap()
            .into_iter()
            .map(|(t, p, _)| GroundPoint { x: p.x - t, ..p })
            .collect();
        assert!(!rows.is_empty());
        // Track 1 only (2 is lost), at x = 0 + 1 m/s * t, until its removal.
        assert!(rows.iter().all(|p| p.id == 1 && p.x.abs() < 1e-3), "{rows:?}");
        let last = text.lines().last().unwrap().split(',').next().unwrap().parse::<f64>().unwrap();
        assert!(last < 0.3 + 1e-6, "removed at 0.3 s: {text}");
    }
}
