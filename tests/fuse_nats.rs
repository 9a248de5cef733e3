//! `cylindtrack fuse` against the NATS server on 127.0.0.1:4222 (`.ci/run`
//! starts it): the fleet updates a fuser process publishes from the bus are
//! the service's own fuser's, update for update, on the simulator's
//! warehouse; they stay so when the robots' messages interleave otherwise
//! within the reorder window, when the fuser is killed with SIGKILL over and
//! over while the robots stream (none lost, none twice), and when one of
//! two fusers dies and the other takes its tenants over.

#[macro_use]
mod tiers;

use async_nats::jetstream::{self, consumer};
use cylindtrack::commands::bench::fuse_chaos::{frame_request, session_open};
use cylindtrack::service::proto::tracking_service_client::TrackingServiceClient;
use cylindtrack::service::proto::{self as pb, track_request};
use cylindtrack::service::{self, config::ServiceConfig};
use cylindtrack::sim::fleet::{FleetScenario, simulate_fleet};
use futures_util::StreamExt;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

const NATS: &str = "nats://127.0.0.1:4222";

fn unique(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
    format!("{prefix}{}x{}", std::process::id(), nanos % 1_000_000_000_000)
}

/// The configuration of the service and the fusers of one test: the robots'
/// clocks are set 1000 s back, so the fleet's clock check is widened.
fn config_text(prefix: &str, stream: &str, bucket: &str, shards: u32) -> String {
    format!(
        "[nats]\nurl = \"{NATS}\"\nsubject_prefix = \"{prefix}\"\nstream = \"{stream}\"\n\n\
         [fleet]\nenabled = true\n\n[fleet.fuser]\nmax_clock_skew = 100000.0\n\n\
         [fuse]\nbucket = \"{bucket}\"\nshards = {shards}\nlease_secs = 2.0\ncheckpoint_interval_secs = 0.3\n\
         idle_flush_secs = 0.5\ndiscover_interval_secs = 0.3\n"
    )
}

fn service_config(text: &str) -> ServiceConfig {
    let dir = std::env::temp_dir().join(unique("ct-fuse-config"));
    std::fs::write(&dir, text).unwrap();
    let mut c = ServiceConfig::load(Some(&dir)).unwrap();
    std::fs::remove_file(&dir).ok();
    c.grpc_addr = "127.0.0.1:0".into();
    c.http_addr = "127.0.0.1:0".into();
    // A store would bring back the fleet and the sessions of an earlier run.
    c.store.url = "none".into();
    c
}

/// `cylindtrack fuse` as a child process; dropped: SIGKILL.
struct Fuser {
    child: Child,
    http_addr: String,
    log: PathBuf,
}

impl Fuser {
    fn start(config: &Path, log: &Path) -> Fuser {
        let stderr = std::fs::OpenOptions::new().create(true).append(true).open(log).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_cylindtrack"))
            .args(["fuse", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--config"])
            .arg(config)
            .env("CYLINDTRACK__LOG__LEVEL", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("cylindtrack fuse starts");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        let http_addr = line.split_whitespace().find_map(|w| w.strip_prefix("http=")).map(str::to_string);
        assert!(line.starts_with("cylindtrack fusing "), "fuse did not announce itself: {line:?}");
        Fuser { child, http_addr: http_addr.unwrap(), log: log.to_path_buf() }
    }

    fn kill9(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    fn terminate(mut self) {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("fuse did not stop on SIGTERM; log:\n{}", std::fs::read_to_string(&self.log).unwrap_or_default());
    }
}

impl Drop for Fuser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One message of the stream, as read back.
#[derive(Clone)]
struct Message {
    subject: String,
    id: String,
    payload: bytes::Bytes,
}

async fn read_all(js: &jetstream::Context, stream: &str, filter: &str) -> Vec<Message> {
    let stream = js.get_stream(stream).await.unwrap();
    let consumer = stream
        .create_consumer(consumer::pull::Config {
            deliver_policy: consumer::DeliverPolicy::All,
            filter_subject: filter.into(),
            ack_policy: consumer::AckPolicy::None,
            ..Default::default()
        })
        .await
        .unwrap();
    let mut consumer = consumer;
    let mut out = Vec::new();
    loop {
        let mut batch =
            consumer.batch().max_messages(1000).expires(Duration::from_millis(300)).messages().await.unwrap();
        while let Some(Ok(m)) = batch.next().await {
            let id = m.headers.as_ref().and_then(|h| h.get("Nats-Msg-Id")).map(|v| v.to_string()).unwrap_or_default();
            out.push(Message { subject: m.subject.to_string(), id, payload: m.payload.clone() });
        }
        if consumer.info().await.unwrap().num_pending == 0 {
            return out;
        }
    }
}

/// The fleet updates on `<prefix>.<tenant>.fleet` by the publisher whose
/// id's epoch (`<tenant>/fleet/<epoch>/<n>`) is `keep(epoch)`, in stream
/// order, with their numbers.
fn updates(messages: &[Message], keep: impl Fn(&str) -> bool) -> Vec<(u64, serde_json::Value)> {
    messages
        .iter()
        .filter(|m| m.subject.ends_with(".fleet"))
        .filter_map(|m| {
            let parts: Vec<&str> = m.id.split('/').collect();
            (parts.len() == 4 && keep(parts[2]))
                .then(|| (parts[3].parse().unwrap(), serde_json::from_slice(&m.payload).unwrap()))
        })
        .collect()
}

fn epochs(messages: &[Message]) -> Vec<String> {
    let mut seen: Vec<String> = Vec::new();
    for m in messages.iter().filter(|m| m.subject.ends_with(".fleet")) {
        let epoch = m.id.split('/').nth(2).unwrap_or_default().to_string();
        if !seen.contains(&epoch) {
            seen.push(epoch);
        }
    }
    seen
}

/// The warehouse's robots streamed through the service, every frame sent
/// after the previous one's answer, in robot-time order: the service's own
/// fuser then takes them in the order a fuser on the bus releases them.
async fn stream_warehouse(server: &service::Server, seconds: f64) -> (usize, Vec<String>) {
    let mut scenario = FleetScenario::named("warehouse").unwrap();
    scenario.seconds = seconds;
    scenario.appearance_noise = Some(1.5);
    let run = simulate_fleet(&scenario, 7).unwrap();
    let base = cylindtrack::service::fleet::unix_seconds() - 1000.0;
    let mut client = TrackingServiceClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let mut streams = Vec::new();
    for robot in &run.robots {
        let (tx, rx) = mpsc::channel(4);
        let open = session_open(robot);
        tx.send(pb::TrackRequest { kind: Some(track_request::Kind::Open(open)) }).await.unwrap();
        let answers = client.track(ReceiverStream::new(rx)).await.unwrap().into_inner();
        streams.push((tx, answers));
    }
    let mut order: Vec<(f64, String, usize, usize)> = Vec::new();
    for (k, robot) in run.robots.iter().enumerate() {
        for j in 0..robot.sequence.frames.len() {
            order.push((robot.times[j], robot.name.clone(), k, j));
        }
    }
    order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    for (_, _, k, j) in &order {
        let request = frame_request(&run.robots[*k], *j, base);
        let (tx, answers) = &mut streams[*k];
        tx.send(request).await.unwrap();
        let answer = answers.message().await.unwrap().unwrap();
        assert!(answer.error.is_none(), "{:?}", answer.error);
    }
    for (tx, mut answers) in streams {
        drop(tx);
        while let Ok(Some(_)) = answers.message().await {}
    }
    (order.len(), run.robots.iter().map(|r| r.name.clone()).collect())
}

/// Waits until `count()` reaches `want` (or the time runs out), then
/// answers it.
async fn wait_for(what: &str, want: usize, limit: Duration, mut count: impl AsyncFnMut() -> usize) -> usize {
    let until = Instant::now() + limit;
    loop {
        let n = count().await;
        if n >= want || Instant::now() >= until {
            if n < want {
                eprintln!("{what}: {n} of {want} after {limit:?}");
            }
            return n;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The service's run: the frames and session changes it put on the bus,
/// and the fleet updates its own fuser made of them.
struct Recorded {
    inputs: Vec<Message>,
    reference: Vec<serde_json::Value>,
    frames: usize,
}

async fn record(js: &jetstream::Context, prefix: &str, stream: &str, config: &str) -> Recorded {
    let server = service::start(service_config(config)).await.unwrap();
    let (frames, sessions) = stream_warehouse(&server, 12.0).await;
    // Closing every session: its fleet tracks are given up, an update each.
    for id in sessions {
        let key = cylindtrack::session::SessionKey { tenant: "default".into(), id };
        server.manager.close(&key, false).await.unwrap();
    }
    // The shutdown waits for the bus to acknowledge what was offered.
    server.shutdown().await.unwrap();
    let all = read_all(js, stream, &format!("{prefix}.>")).await;
    // The service's publisher sends a refused publish again after the
    // ones behind it: its updates are in the order of their numbers.
    let mut numbered = updates(&all, |_| true);
    numbered.sort_by_key(|(n, _)| *n);
    let numbers: Vec<u64> = numbered.iter().map(|(n, _)| *n).collect();
    assert_eq!(numbers, (1..=numbered.len() as u64).collect::<Vec<_>>(), "the service's updates, each once");
    let reference: Vec<serde_json::Value> = numbered.into_iter().map(|(_, v)| v).collect();
    let inputs: Vec<Message> = all.iter().filter(|m| !m.subject.ends_with(".fleet")).cloned().collect();
    let frame_messages = inputs.iter().filter(|m| m.subject.ends_with(".frames")).count();
    assert_eq!(frame_messages, frames, "every frame on the bus once");
    assert!(reference.len() > frames / 2, "the service's fuser published {} updates", reference.len());
    Recorded { inputs, reference, frames }
}

async fn create_stream(js: &jetstream::Context, name: &str, prefix: &str) {
    js.create_stream(jetstream::stream::Config {
        name: name.into(),
        subjects: vec![format!("{prefix}.>")],
        duplicate_window: Duration::from_secs(120),
        ..Default::default()
    })
    .await
    .unwrap();
}

/// The inputs again, under another prefix and tenant, each robot's
/// messages delayed by its own constant in [0, 0.9 window): the robots
/// interleave otherwise, each one's frames stay in order.
fn interleaved(inputs: &[Message], from: &str, to: &str, tenant: &str, seed: u64) -> Vec<Message> {
    let mut delays: BTreeMap<String, f64> = BTreeMap::new();
    let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let mut keyed: Vec<(f64, usize, Message)> = Vec::new();
    for (i, m) in inputs.iter().enumerate() {
        let v: serde_json::Value = serde_json::from_slice(&m.payload).unwrap();
        let time = v["fleet_input"]["time"].as_f64().unwrap_or(f64::INFINITY);
        let session = v["session_id"].as_str().unwrap_or_default().to_string();
        let delay = *delays.entry(session).or_insert_with(|| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 * 0.18
        });
        let rest = m.subject.strip_prefix(from).unwrap().splitn(3, '.').nth(2).unwrap();
        let subject = format!("{to}.{tenant}.{rest}");
        keyed.push((
            time + delay,
            i,
            Message { subject, id: format!("{tenant}-{}", m.id), payload: m.payload.clone() },
        ));
    }
    keyed.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    keyed.into_iter().map(|(_, _, m)| m).collect()
}

async fn publish(js: &jetstream::Context, messages: &[Message], per_second: f64) {
    let started = Instant::now();
    for (i, m) in messages.iter().enumerate() {
        let mut headers = async_nats::HeaderMap::new();
        headers.insert("Nats-Msg-Id", m.id.as_str());
        js.publish_with_headers(m.subject.clone(), headers, m.payload.clone()).await.unwrap().await.unwrap();
        let due = Duration::from_secs_f64(i as f64 / per_second);
        if let Some(wait) = due.checked_sub(started.elapsed()) {
            tokio::time::sleep(wait).await;
        }
    }
}

fn write_config(dir: &Path, text: &str) -> PathBuf {
    let path = dir.join("fuse.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The fuser's updates of `tenant`, waited for until they are as many as
/// the reference (and a moment longer, for any extra).
async fn fused(js: &jetstream::Context, stream: &str, prefix: &str, tenant: &str, want: usize) -> Vec<Message> {
    let filter = format!("{prefix}.{tenant}.fleet");
    wait_for(&filter, want, Duration::from_secs(60), async || read_all(js, stream, &filter).await.len()).await;
    tokio::time::sleep(Duration::from_millis(800)).await;
    read_all(js, stream, &filter).await
}

fn assert_same_updates(got: &[Message], reference: &[serde_json::Value], what: &str) {
    let numbered = updates(got, |_| true);
    assert_eq!(epochs(got).len(), 1, "{what}: one epoch across takeovers");
    let brief = |v: &serde_json::Value| {
        let ids: Vec<_> = v["tracks"].as_array().unwrap().iter().map(|t| t["fleet_id"].clone()).collect();
        format!("time {} ids {ids:?} removed {}", v["time"], v["removed"])
    };
    for (i, ((n, got), want)) in numbered.iter().zip(reference).enumerate() {
        assert_eq!(*n, i as u64 + 1, "{what}: each update once, in order");
        assert!(got == want, "{what}: update {} differs:\n got  {}\n want {}", i + 1, brief(got), brief(want));
    }
    let tail: Vec<String> = reference.iter().skip(numbered.len()).take(4).map(brief).collect();
    assert_eq!(
        numbered.len(),
        reference.len(),
        "{what}: as many updates as the service's fuser made; missing {tail:#?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fuser_on_the_bus_gives_the_services_fleet_ids_exactly_once_through_kills_and_takeovers() {
    needs!("fuse_nats", Nats);
    let (prefix, stream, bucket) = (unique("ctfuse"), unique("CTFUSE"), unique("ctfuse"));
    let dir = std::env::temp_dir().join(unique("ct-fuse"));
    std::fs::create_dir_all(&dir).unwrap();
    let js = jetstream::new(async_nats::connect(NATS).await.unwrap());

    // 1. The same frames, in the order the service took them.
    let text = config_text(&prefix, &stream, &bucket, 4);
    let recorded = record(&js, &prefix, &stream, &text).await;
    let config = write_config(&dir, &text);
    let fuser = Fuser::start(&config, &dir.join("fuse-1.log"));
    let got = fused(&js, &stream, &prefix, "default", recorded.reference.len() * 2).await;
    let own: Vec<Message> = {
        let service_epoch = epochs(&got)[0].clone();
        got.iter().filter(|m| m.id.split('/').nth(2) != Some(service_epoch.as_str())).cloned().collect()
    };
    assert_same_updates(&own, &recorded.reference, "fuser beside the service");
    let metrics = reqwest_get(&fuser.http_addr, "/metrics").await;
    // Every frame message carried its fleet input and none came twice.
    let applied = metrics
        .lines()
        .find_map(|l| l.strip_prefix("cylindtrack_fuse_frames_total{outcome=\"applied\"} "))
        .and_then(|v| v.parse::<f64>().ok());
    assert_eq!(applied, Some(recorded.frames as f64), "{metrics}");
    let snapshot: serde_json::Value = serde_json::from_str(&reqwest_get(&fuser.http_addr, "/v1/fleet/tracks").await)
        .expect("the fuser serves the fleet routes");
    assert_eq!(snapshot["kind"], "snapshot");
    fuser.terminate();

    // 2. Otherwise interleaved, streamed while the fuser is killed with
    // SIGKILL three times and started again each time.
    let (prefix2, stream2) = (format!("{prefix}b"), format!("{stream}B"));
    create_stream(&js, &stream2, &prefix2).await;
    let text2 = config_text(&prefix2, &stream2, &format!("{bucket}b"), 4);
    let config2 = write_config(&dir, &text2);
    let messages = interleaved(&recorded.inputs, &prefix, &prefix2, "default", 11);
    let publisher = {
        let (js, messages) = (js.clone(), messages.clone());
        tokio::spawn(async move { publish(&js, &messages, 600.0).await })
    };
    let log2 = dir.join("fuse-2.log");
    for round in 0..3 {
        let fuser = Fuser::start(&config2, &log2);
        tokio::time::sleep(Duration::from_millis(1200 + 500 * round)).await;
        fuser.kill9();
    }
    let last = Fuser::start(&config2, &log2);
    publisher.await.unwrap();
    let got = fused(&js, &stream2, &prefix2, "default", recorded.reference.len()).await;
    assert_same_updates(&got, &recorded.reference, "interleaved, three SIGKILLs");
    last.terminate();

    // 3. Two tenants, two fusers: the one that dies has its tenant taken
    // over by the other, which ends it as if nothing had happened.
    let (prefix3, stream3) = (format!("{prefix}c"), format!("{stream}C"));
    create_stream(&js, &stream3, &prefix3).await;
    let text3 = config_text(&prefix3, &stream3, &format!("{bucket}c"), 2);
    let config3 = write_config(&dir, &text3);
    let shard = |t: &str| cylindtrack::service::fuse::shard_of(t, 2);
    let tenants: Vec<String> = {
        let a = "fleet-a".to_string();
        let b = (0..).map(|i| format!("fleet-b{i}")).find(|t| shard(t) != shard(&a)).unwrap();
        vec![a, b]
    };
    let mut all = Vec::new();
    for (i, t) in tenants.iter().enumerate() {
        all.extend(interleaved(&recorded.inputs, &prefix, &prefix3, t, 20 + i as u64));
    }
    let first = Fuser::start(&config3, &dir.join("fuse-3a.log"));
    let second = Fuser::start(&config3, &dir.join("fuse-3b.log"));
    let publisher = {
        let js = js.clone();
        tokio::spawn(async move { publish(&js, &all, 1200.0).await })
    };
    tokio::time::sleep(Duration::from_millis(1500)).await;
    first.kill9();
    publisher.await.unwrap();
    for t in &tenants {
        let got = fused(&js, &stream3, &prefix3, t, recorded.reference.len()).await;
        assert_same_updates(&got, &recorded.reference, &format!("tenant {t}, one fuser killed"));
    }
    let taken = std::fs::read_to_string(dir.join("fuse-3b.log")).unwrap();
    assert!(taken.contains("shard taken"), "the survivor took a shard:\n{taken}");
    second.terminate();
    eprintln!("{} frames, {} fleet updates", recorded.frames, recorded.reference.len());
    std::fs::remove_dir_all(&dir).ok();
}

/// A TCP relay to NATS that can be cut (every connection closed, new ones
/// refused) and restored: an outage of the bus for one process.
struct Relay {
    port: u16,
    up: std::sync::Arc<std::sync::atomic::AtomicBool>,
    cut: tokio::sync::watch::Sender<u64>,
}

impl Relay {
    async fn start() -> Relay {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let up = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
        let (cut, watch) = tokio::sync::watch::channel(0u64);
        let alive = up.clone();
        tokio::spawn(async move {
            while let Ok((mut client, _)) = listener.accept().await {
                if !alive.load(std::sync::atomic::Ordering::SeqCst) {
                    continue;
                }
                let mut watch = watch.clone();
                // Only a cut after this connection opened ends it.
                watch.borrow_and_update();
                tokio::spawn(async move {
                    let Ok(mut server) = tokio::net::TcpStream::connect("127.0.0.1:4222").await else { return };
                    tokio::select! {
                        _ = tokio::io::copy_bidirectional(&mut client, &mut server) => {}
                        _ = watch.changed() => {}
                    }
                });
            }
        });
        Relay { port, up, cut }
    }

    fn set(&self, up: bool) {
        self.up.store(up, std::sync::atomic::Ordering::SeqCst);
        if !up {
            self.cut.send_modify(|n| *n += 1);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fuser_cut_off_from_the_bus_waits_and_catches_up_with_the_same_updates() {
    needs!("fuse_nats", Nats);
    let (prefix, stream, bucket) = (unique("ctfout"), unique("CTFOUT"), unique("ctfout"));
    let dir = std::env::temp_dir().join(unique("ct-fuse-outage"));
    std::fs::create_dir_all(&dir).unwrap();
    let js = jetstream::new(async_nats::connect(NATS).await.unwrap());
    let recorded = record(&js, &prefix, &stream, &config_text(&prefix, &stream, &bucket, 4)).await;

    let relay = Relay::start().await;
    let (prefix2, stream2) = (format!("{prefix}b"), format!("{stream}B"));
    create_stream(&js, &stream2, &prefix2).await;
    let text = config_text(&prefix2, &stream2, &format!("{bucket}b"), 4)
        .replace(NATS, &format!("nats://127.0.0.1:{}", relay.port));
    let config = write_config(&dir, &text);
    let fuser = Fuser::start(&config, &dir.join("fuse.log"));
    let messages = interleaved(&recorded.inputs, &prefix, &prefix2, "default", 5);
    let half = messages.len() / 2;
    publish(&js, &messages[..half], 2000.0).await;
    tokio::time::sleep(Duration::from_millis(800)).await;
    let ready = |want: bool| readiness(&fuser.http_addr, want);
    let before = ready(true).await;
    assert!(before["components"]["fuse"].as_str().unwrap().starts_with("connected to NATS, holding"), "{before}");
    // The bus goes away for the fuser while the robots' frames go on.
    relay.set(false);
    publish(&js, &messages[half..], 2000.0).await;
    let cut = ready(false).await;
    assert!(cut["components"]["fuse"].as_str().unwrap().starts_with("not connected to NATS"), "{cut}");
    tokio::time::sleep(Duration::from_secs(3)).await;
    let during = read_all(&js, &stream2, &format!("{prefix2}.default.fleet")).await.len();
    relay.set(true);
    ready(true).await;
    let got = fused(&js, &stream2, &prefix2, "default", recorded.reference.len()).await;
    assert!(during < recorded.reference.len(), "the outage held the fuser back ({during} updates during it)");
    assert_same_updates(&got, &recorded.reference, "after an outage of the bus");
    let log = std::fs::read_to_string(dir.join("fuse.log")).unwrap();
    assert_eq!(log.matches("fuser started").count(), 1, "the same process caught up:\n{log}");
    fuser.terminate();
    std::fs::remove_dir_all(&dir).ok();
}

/// `/readyz` once its `ready` is `want` (within 10 s; the fuser looks at
/// its connection every 200 ms).
async fn readiness(addr: &str, want: bool) -> serde_json::Value {
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let body: serde_json::Value = serde_json::from_str(&reqwest_get(addr, "/readyz").await).unwrap();
        if body["ready"] == want {
            return body;
        }
        assert!(std::time::Instant::now() < deadline, "/readyz never became ready={want}: {body}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn reqwest_get(addr: &str, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.0\r\nhost: x\r\n\r\n").as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default()
}
