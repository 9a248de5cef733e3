//! `cylindtrack fuse`: the fleet fuser beyond one replica, on NATS
//! JetStream (docs/fleet-scale.md).
//!
//! Replicas publish every frame to `<prefix>.<tenant>.<session>.frames`
//! with what the fuser needs (`fleet_input`). Fuser processes share the
//! tenants out: each tenant hashes onto one of `fuse.shards` shards, and a
//! shard is fused by whichever process holds its lease ([`lease`]). Per
//! tenant, a durable consumer reads the tenant's subjects in stream order;
//! the frames go through the same fleet hub as in the service, in robot
//! time within `fuse.reorder_secs`; what changed is published to
//! `<prefix>.<tenant>.fleet`; the state is checkpointed with the stream
//! position it reflects ([`checkpoint`], [`tenant`]).

pub mod checkpoint;
pub mod lease;
pub mod settings;
pub mod tenant;

pub use settings::FuseSettings;

use super::config::ServiceConfig;
use super::fleet::FleetHub;
use super::metrics::Metrics;
use super::nats::NatsSettings;
use crate::{Error, Result};
use async_nats::jetstream;
use futures_util::StreamExt;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

/// FNV-1a, 64 bits: the shard of a tenant must be the same in every
/// process and every build, which `std`'s hasher does not promise.
pub fn stable_hash(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// The shard a tenant is fused in.
pub fn shard_of(tenant: &str, shards: u32) -> u32 {
    (stable_hash(tenant) % shards as u64) as u32
}

pub(crate) enum SubjectKind {
    Frames,
    Sessions,
}

/// What a subject of the tenant's filter carries (its own fleet updates,
/// on the same filter, are none of the fuser's input).
fn subject_kind(prefix: &str, token: &str, subject: &str) -> Option<SubjectKind> {
    let rest = subject.strip_prefix(prefix)?.strip_prefix('.')?.strip_prefix(token)?.strip_prefix('.')?;
    match rest {
        "sessions" => Some(SubjectKind::Sessions),
        _ if rest.ends_with(".frames") && rest.matches('.').count() == 1 => Some(SubjectKind::Frames),
        _ => None,
    }
}

/// An id back from its subject token (`%XX` escapes).
pub fn id_of_token(token: &str) -> Option<String> {
    let bytes = token.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = std::str::from_utf8(bytes.get(i + 1..i + 3)?).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// What every tenant task shares.
pub struct FuseContext {
    pub settings: FuseSettings,
    pub nats: NatsSettings,
    pub js: jetstream::Context,
    pub checkpoints: jetstream::kv::Store,
    pub hub: Arc<FleetHub>,
    pub metrics: Arc<Metrics>,
    /// This process, as a key token.
    pub instance: String,
    /// Per tenant: messages the bus still holds for it, and when the bus
    /// took the last one read (Unix seconds).
    lag: Mutex<HashMap<String, (u64, f64)>>,
}

impl FuseContext {
    fn note_lag(&self, tenant: &str, pending: u64, published: f64) {
        self.lag.lock().expect("lag").insert(tenant.to_owned(), (pending, published));
    }

    fn forget_lag(&self, tenant: &str) {
        self.lag.lock().expect("lag").remove(tenant);
    }

    /// The slowest tenant's lag now, seconds.
    pub fn lag_seconds(&self) -> f64 {
        let now = super::fleet::unix_seconds();
        let lag = self.lag.lock().expect("lag");
        lag.values().filter(|(pending, _)| *pending > 0).map(|(_, at)| (now - at).max(0.0)).fold(0.0, f64::max)
    }

    /// The stream position a tenant with no checkpoint starts after.
    async fn start_sequence(&self) -> std::result::Result<u64, String> {
        if self.settings.start == "all" {
            return Ok(0);
        }
        let mut stream = self.js.get_stream(&self.nats.stream).await.map_err(|e| e.to_string())?;
        Ok(stream.info().await.map_err(|e| e.to_string())?.state.last_sequence)
    }
}

/// A name for this process that is unique among fusers and a key token.
fn instance_name() -> String {
    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
    let host: String =
        host.trim().chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-').take(32).collect::<String>();
    let host = if host.is_empty() { "fuser".to_owned() } else { host };
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    format!("{host}-{}-{:x}", std::process::id(), nanos % (1 << 48))
}

async fn connect(nats: &NatsSettings, settings: &FuseSettings) -> std::result::Result<Connected, String> {
    let client = async_nats::ConnectOptions::new()
        .name("cylindtrack-fuse")
        .connection_timeout(Duration::from_secs(5))
        .connect(nats.url.as_str())
        .await
        .map_err(|e| format!("cannot connect to NATS at {}: {e}", nats.url))?;
    let js = jetstream::new(client.clone());
    if nats.create_stream {
        let config = jetstream::stream::Config {
            name: nats.stream.clone(),
            subjects: vec![format!("{}.>", nats.subject_prefix)],
            max_age: Duration::from_secs_f64(nats.max_age_secs),
            duplicate_window: Duration::from_secs_f64(nats.duplicate_window_secs),
            ..Default::default()
        };
        js.get_or_create_stream(config).await.map_err(|e| format!("cannot create stream {}: {e}", nats.stream))?;
    }
    let leases = open_bucket(&js, &format!("{}_leases", settings.bucket), settings.lease()).await?;
    let checkpoints = open_bucket(&js, &format!("{}_checkpoints", settings.bucket), Duration::ZERO).await?;
    Ok(Connected { client, js, leases, checkpoints })
}

/// A key-value bucket whose keys last `max_age` (zero: for ever), made
/// when missing. Its stream is made here as async-nats's
/// `create_key_value` would make it: that call first reads the account's
/// limits, and cannot read a NATS 2.9 server's answer.
async fn open_bucket(
    js: &jetstream::Context,
    bucket: &str,
    max_age: Duration,
) -> std::result::Result<jetstream::kv::Store, String> {
    let config = jetstream::stream::Config {
        name: format!("KV_{bucket}"),
        description: Some(format!("cylindtrack fuse: {bucket}")),
        subjects: vec![format!("$KV.{bucket}.>")],
        max_messages_per_subject: 1,
        max_age,
        // The server refuses a de-duplication window longer than the age.
        duplicate_window: if max_age.is_zero() {
            Duration::from_secs(120)
        } else {
            max_age.min(Duration::from_secs(120))
        },
        allow_rollup: true,
        deny_delete: true,
        allow_direct: true,
        discard: jetstream::stream::DiscardPolicy::New,
        ..Default::default()
    };
    js.get_or_create_stream(config).await.map_err(|e| format!("cannot open the bucket {bucket}: {e}"))?;
    js.get_key_value(bucket).await.map_err(|e| format!("cannot open the bucket {bucket}: {e}"))
}

struct Connected {
    client: async_nats::Client,
    js: jetstream::Context,
    leases: jetstream::kv::Store,
    checkpoints: jetstream::kv::Store,
}

/// Every tenant on the stream (a subject of one of its frames or session
/// changes is kept there), with those the configuration names.
async fn discover(ctx: &FuseContext) -> std::result::Result<BTreeSet<String>, String> {
    let mut tenants: BTreeSet<String> = ctx.settings.tenants.iter().cloned().collect();
    if !ctx.settings.tenants.is_empty() {
        return Ok(tenants);
    }
    let stream = ctx.js.get_stream(&ctx.nats.stream).await.map_err(|e| e.to_string())?;
    let prefix = &ctx.nats.subject_prefix;
    let mut subjects = stream.info_with_subjects(format!("{prefix}.*.sessions")).await.map_err(|e| e.to_string())?;
    while let Some(entry) = subjects.next().await {
        let (subject, _) = entry.map_err(|e| e.to_string())?;
        if let Some(tenant) = subject.split('.').nth(1).and_then(id_of_token) {
            tenants.insert(tenant);
        }
    }
    let mut subjects = stream.info_with_subjects(format!("{prefix}.*.*.frames")).await.map_err(|e| e.to_string())?;
    while let Some(entry) = subjects.next().await {
        let (subject, _) = entry.map_err(|e| e.to_string())?;
        if let Some(tenant) = subject.split('.').nth(1).and_then(id_of_token) {
            tenants.insert(tenant);
        }
    }
    Ok(tenants)
}

struct Running {
    shard: u32,
    stops: tenant::Stops,
    task: JoinHandle<()>,
}

/// The fuser's rounds: stay a member, keep the leases, take and give up
/// shards to an even share, start and stop the tenants of the shards held.
pub async fn run_engine(config: ServiceConfig, hub: Arc<FleetHub>, metrics: Arc<Metrics>, stop: CancellationToken) {
    let settings = config.fuse.clone();
    let mut backoff = Duration::from_millis(200);
    let connected = loop {
        match connect(&config.nats, &settings).await {
            Ok(c) => break c,
            Err(e) => {
                tracing::warn!(error = %e, "NATS unavailable; the fuser waits for it");
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = stop.cancelled() => return,
                }
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        }
    };
    let instance = instance_name();
    let ctx = Arc::new(FuseContext {
        settings: settings.clone(),
        nats: config.nats.clone(),
        js: connected.js,
        checkpoints: connected.checkpoints,
        hub,
        metrics: metrics.clone(),
        instance: instance.clone(),
        lag: Mutex::new(HashMap::new()),
    });
    // Its own task, ending with `stop`: in an outage the rounds below wait
    // out the bus's timeouts, and readiness must not wait with them.
    let (hub, link_stop, client) = (ctx.hub.clone(), stop.clone(), connected.client);
    tokio::spawn(async move {
        loop {
            hub.fuse_health.set_connected(client.connection_state() == async_nats::connection::State::Connected);
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(200)) => {}
                _ = link_stop.cancelled() => break,
            }
        }
    });
    let mut leases = lease::Leases::new(connected.leases, instance.clone(), settings.shards, settings.lease());
    tracing::info!(instance = %instance, shards = settings.shards, "fuser started");
    let round = (settings.lease() / 4).min(Duration::from_secs(1));
    let mut running: BTreeMap<String, Running> = BTreeMap::new();
    let mut tenants: BTreeSet<String> = BTreeSet::new();
    let mut discovered_at: Option<Instant> = None;
    loop {
        if stop.is_cancelled() {
            break;
        }
        let _ = leases.heartbeat().await;
        for shard in leases.renew().await {
            tracing::warn!(shard, "fuse lease lost: another process fuses its tenants now");
            for (_, r) in running.iter().filter(|(_, r)| r.shard == shard) {
                r.stops.lost.cancel();
            }
        }
        if let Ok(members) = leases.members().await {
            let share = leases.share(members);
            let mut held: Vec<u32> = leases.held().collect();
            while held.len() > share {
                let shard = held.pop().expect("more than the share");
                stop_shard(&mut running, shard).await;
                leases.release(shard).await;
                tracing::info!(shard, members, "shard given up to even the share");
            }
            for shard in leases.candidates() {
                if leases.held().count() >= share {
                    break;
                }
                if !leases.holds(shard) && leases.try_acquire(shard).await {
                    tracing::info!(shard, members, "shard taken");
                }
            }
        }
        metrics.fuse_shards.set(leases.held().count() as i64);
        if discovered_at.is_none_or(|at| at.elapsed().as_secs_f64() >= settings.discover_interval_secs) {
            match discover(&ctx).await {
                Ok(found) => tenants.extend(found),
                Err(e) => tracing::debug!(error = %e, "tenants not listed this round"),
            }
            discovered_at = Some(Instant::now());
        }
        // A tenant that stopped (lost, or its checkpoint failed) starts
        // again once its task has ended, if its shard is still held.
        running.retain(|_, r| !r.task.is_finished());
        for tenant in &tenants {
            let shard = shard_of(tenant, settings.shards);
            if leases.holds(shard) && !running.contains_key(tenant) {
                let stops = tenant::Stops { graceful: CancellationToken::new(), lost: CancellationToken::new() };
                let task = tokio::spawn(tenant::run(ctx.clone(), tenant.clone(), stops.clone()));
                running.insert(tenant.clone(), Running { shard, stops, task });
            }
        }
        metrics.fleet_lag_seconds.set(ctx.lag_seconds());
        tokio::select! {
            _ = tokio::time::sleep(round) => {}
            _ = stop.cancelled() => {}
        }
    }
    // Shutdown: every tenant's last checkpoint, then the leases, so that
    // another process takes over at once rather than after the lease.
    let held: Vec<u32> = leases.held().collect();
    for shard in held {
        stop_shard(&mut running, shard).await;
        leases.release(shard).await;
    }
    leases.leave().await;
    metrics.fuse_shards.set(0);
    tracing::info!(instance = %instance, "fuser stopped");
}

/// Stops a shard's tenants in order (each writes its last checkpoint).
async fn stop_shard(running: &mut BTreeMap<String, Running>, shard: u32) {
    let names: Vec<String> = running.iter().filter(|(_, r)| r.shard == shard).map(|(t, _)| t.clone()).collect();
    for name in names {
        if let Some(r) = running.remove(&name) {
            r.stops.graceful.cancel();
            let _ = r.task.await;
        }
    }
}

/// `cylindtrack fuse`: the doors (fleet routes, metrics, health) and the
/// fuser, until SIGTERM or Ctrl-C.
pub async fn run(config: ServiceConfig) -> Result<()> {
    if !config.nats.enabled() {
        return Err(Error::Config("cylindtrack fuse reads the frames from NATS: set --nats or nats.url".into()));
    }
    config.fuse.check_against(&config.nats)?;
    let server = super::start_fuser(config.clone()).await?;
    println!("cylindtrack fusing grpc={} http={}", server.grpc_addr, server.http_addr);
    let hub = server.manager.fleet().cloned().expect("a fuser's doors have a fleet hub");
    let stop = CancellationToken::new();
    let engine = tokio::spawn(run_engine(config, hub, server.manager.metrics().clone(), stop.clone()));
    super::wait_for_signal().await;
    stop.cancel();
    let _ = engine.await;
    server.shutdown().await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_read_back_into_ids() {
        for id in ["fleet-a", "robot-17/cam.0", "ü x", "%41"] {
            let token = crate::service::nats::subject_token(id);
            assert_eq!(id_of_token(&token).as_deref(), Some(id));
        }
        assert_eq!(id_of_token("%4"), None);
        assert_eq!(id_of_token("%ZZ"), None);
    }

    #[test]
    fn subjects_are_told_apart() {
        let kind = |s| subject_kind("ct", "fleet-a", s);
        assert!(matches!(kind("ct.fleet-a.cam-1.frames"), Some(SubjectKind::Frames)));
        assert!(matches!(kind("ct.fleet-a.sessions"), Some(SubjectKind::Sessions)));
        assert!(kind("ct.fleet-a.fleet").is_none());
        assert!(kind("ct.fleet-b.cam-1.frames").is_none());
        assert!(kind("ct.fleet-ab.cam-1.frames").is_none());
        assert!(kind("ct.fleet-a.x.y.frames").is_none());
    }

    #[test]
    fn shards_are_stable_and_spread() {
        // FNV-1a's published test vector: the hash may not change between
        // builds, or a new process would look for tenants on other shards.
        assert_eq!(stable_hash("a"), 0xaf63_dc4c_8601_ec8c);
        let mut counts = [0usize; 4];
        for i in 0..4000 {
            counts[shard_of(&format!("tenant-{i}"), 4) as usize] += 1;
        }
        assert!(counts.iter().all(|&n| (800..1200).contains(&n)), "{counts:?}");
    }

    #[test]
    fn a_checkpoint_interval_beyond_the_duplicate_window_is_refused() {
        let nats = NatsSettings { duplicate_window_secs: 2.0, ..Default::default() };
        let s = FuseSettings { checkpoint_interval_secs: 1.0, ..Default::default() };
        let e = s.check_against(&nats).unwrap_err().to_string();
        assert!(e.contains("fuse.checkpoint_interval_secs") && e.contains("duplicate_window"), "{e}");
        assert!(s.validate().is_ok(), "serve, which runs no fuser, is not held to the window");
        assert!(FuseSettings::default().check_against(&NatsSettings::default()).is_ok());
        let e = FuseSettings { start: "first".into(), ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("fuse.start"));
    }
}
