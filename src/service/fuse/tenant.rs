//! One tenant's fusion off the bus: read its frames and session changes in
//! stream order, put them in robot-time order within the reorder window,
//! run them through the same fleet hub the service uses, publish what
//! changed, and checkpoint the whole with the stream position it reflects.
//!
//! Exactly once, as seen from outside: everything the fuser does is a
//! function of the stream's messages in stream order (the reorder buffer
//! releases on the robots' times, never on this process's clock, but for
//! the idle flush, checkpointed at once). A successor that resumes from
//! the checkpoint and reads what followed therefore publishes the same
//! updates under the same `Nats-Msg-Id`s (`<tenant>/fleet/<epoch>/<n>`,
//! `n` counted in the checkpoint), and JetStream drops the copies.

use super::checkpoint::{self, CheckpointError, Position};
use super::{FuseContext, subject_kind};
use crate::fleet::{FleetFrame, FleetFuser, FleetInput};
use crate::service::fleet::FleetUpdateJson;
use crate::service::nats::subject_token;
use crate::service::published::FleetInputJson;
use crate::tracker::{MapMotion, TrackState};
use async_nats::jetstream::consumer::{self, pull};
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;

/// What of a frame message the fuser reads (the rest is the session's).
#[derive(Deserialize)]
struct BusFrame {
    session_id: String,
    frame_index: u64,
    tracks: Vec<BusTrack>,
    #[serde(default)]
    fleet_input: Option<FleetInputJson>,
}

#[derive(Deserialize)]
struct BusTrack {
    id: u64,
    state: TrackState,
    hits: u64,
    #[serde(default)]
    map: Option<MapMotion>,
}

#[derive(Deserialize)]
struct BusSessionChange {
    kind: String,
    session_id: String,
    unix_ms: u64,
}

/// A frame or a session's end waiting in the reorder buffer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Pending {
    Frame {
        session: String,
        frame: u64,
        time: f64,
        arrival: f64,
        camera: Option<[f64; 2]>,
        tracks: Vec<PendingTrack>,
    },
    /// The session closed or was evicted: it stops feeding.
    Close {
        session: String,
        time: f64,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PendingTrack {
    id: u64,
    observed: bool,
    hits: u64,
    map: Option<MapMotion>,
    look: Option<Vec<f32>>,
}

/// The reorder buffer's order: robot time, then frames before closes, then
/// session and frame, none of which depends on how the robots' messages
/// interleaved on the bus.
type Key = (i64, u8, String, u64);

/// `f64::total_cmp`'s order as an integer.
fn time_key(t: f64) -> i64 {
    let bits = t.to_bits() as i64;
    bits ^ (((bits >> 63) as u64) >> 1) as i64
}

impl Pending {
    fn key(&self) -> Key {
        match self {
            Pending::Frame { session, frame, time, .. } => (time_key(*time), 0, session.clone(), *frame),
            Pending::Close { session, time } => (time_key(*time), 1, session.clone(), 0),
        }
    }

    fn time(&self) -> f64 {
        match self {
            Pending::Frame { time, .. } | Pending::Close { time, .. } => *time,
        }
    }
}

/// What a tenant's checkpoint holds.
#[derive(Serialize, Deserialize)]
pub struct TenantState {
    /// The stream the positions are in.
    pub stream: String,
    /// The last stream sequence read: everything up to it is in this state.
    pub stream_seq: u64,
    /// Fleet updates published so far: the next one is `update_seq + 1`.
    pub update_seq: u64,
    /// When this tenant's fusion began (Unix ms): with `update_seq`, the
    /// updates' `Nats-Msg-Id`, the same across takeovers.
    pub epoch_ms: u64,
    /// The newest robot time read.
    pub watermark: Option<f64>,
    /// Each live session's newest frame index read: a replica that took a
    /// session over sends its last frames again, with the same content.
    pub last_frames: BTreeMap<String, u64>,
    /// Read and not yet released, in release order.
    pub pending: Vec<Pending>,
    pub fuser: Option<FleetFuser>,
}

/// What the tenant task keeps.
struct Tenant {
    ctx: Arc<FuseContext>,
    tenant: String,
    token: String,
    state: TenantState,
    pending: BTreeMap<Key, Pending>,
    at: Position,
    /// Read since the last checkpoint.
    dirty: bool,
}

/// How a tenant task ends.
#[derive(Clone)]
pub struct Stops {
    /// Give the tenant up in order: its last checkpoint first.
    pub graceful: CancellationToken,
    /// The shard was lost: stop at once, writing nothing more.
    pub lost: CancellationToken,
}

/// The name of the tenant's durable consumer: a hash, since a tenant id
/// may hold what consumer names may not.
pub fn consumer_name(tenant: &str) -> String {
    format!("fuse-{:016x}", super::stable_hash(tenant))
}

/// Runs one tenant until one of `stops` fires.
pub async fn run(ctx: Arc<FuseContext>, tenant: String, stops: Stops) {
    let Some(mut t) = Tenant::start(ctx, tenant, &stops).await else { return };
    t.ctx.metrics.fuse_tenants.inc();
    let end = t.fuse(&stops).await;
    t.ctx.metrics.fuse_tenants.dec();
    if let Err(e) = end {
        tracing::warn!(tenant = %t.tenant, error = %e, "fusion stopped");
    }
    t.ctx.hub.release(&t.tenant);
    t.ctx.forget_lag(&t.tenant);
}

/// Sleeps for `d` unless a stop comes first (then false).
async fn pause(d: Duration, stops: &Stops) -> bool {
    tokio::select! {
        _ = tokio::time::sleep(d) => true,
        _ = stops.graceful.cancelled() => false,
        _ = stops.lost.cancelled() => false,
    }
}

impl Tenant {
    /// Reads the checkpoint (or begins one) and takes the tenant up.
    async fn start(ctx: Arc<FuseContext>, tenant: String, stops: &Stops) -> Option<Self> {
        let mut backoff = Duration::from_millis(200);
        loop {
            match Self::open(ctx.clone(), tenant.clone()).await {
                Ok(t) => return Some(t),
                Err(e) => {
                    tracing::warn!(tenant = %tenant, error = %e, "cannot take the tenant up yet; retrying");
                    if !pause(backoff, stops).await {
                        return None;
                    }
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                }
            }
        }
    }

    async fn open(ctx: Arc<FuseContext>, tenant: String) -> Result<Self, String> {
        let token = subject_token(&tenant);
        let loaded = checkpoint::load(&ctx.checkpoints, &tenant).await.map_err(|e| e.to_string())?;
        let (mut state, at, fresh) = match loaded {
            Some((bytes, at)) => {
                let state: TenantState = serde_json::from_slice(&bytes)
                    .map_err(|e| format!("the checkpoint of tenant {tenant:?} is unreadable: {e}"))?;
                if state.stream != ctx.nats.stream {
                    return Err(format!(
                        "the checkpoint of tenant {tenant:?} in bucket {:?} is of stream {:?}, not {:?}: give each \
                         stream its own fuse.bucket",
                        ctx.settings.bucket, state.stream, ctx.nats.stream
                    ));
                }
                (state, at, false)
            }
            None => {
                let start = ctx.start_sequence().await?;
                let state = TenantState {
                    stream: ctx.nats.stream.clone(),
                    stream_seq: start,
                    update_seq: 0,
                    epoch_ms: crate::service::events::unix_ms(std::time::SystemTime::now()),
                    watermark: None,
                    last_frames: BTreeMap::new(),
                    pending: Vec::new(),
                    fuser: None,
                };
                (state, Position::default(), true)
            }
        };
        ctx.hub.hold(&tenant, state.fuser.take()).map_err(|e| e.to_string())?;
        let pending = std::mem::take(&mut state.pending).into_iter().map(|p| (p.key(), p)).collect();
        let mut t = Tenant { ctx, tenant, token, state, pending, at, dirty: fresh };
        if fresh {
            // The epoch is only the same across takeovers once it is stored.
            if let Err(e) = t.checkpoint().await {
                t.ctx.hub.release(&t.tenant);
                return Err(e.to_string());
            }
        }
        tracing::info!(tenant = %t.tenant, stream_seq = t.state.stream_seq, updates = t.state.update_seq,
            pending = t.pending.len(), resumed = !fresh, "fusing tenant");
        Ok(t)
    }

    /// Reads, fuses and publishes until stopped; errors of the bus are
    /// waited out, reading again from the last message read.
    async fn fuse(&mut self, stops: &Stops) -> Result<(), CheckpointError> {
        let mut backoff = Duration::from_millis(200);
        loop {
            let consumer = match self.consumer().await {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!(tenant = %self.tenant, error = %e, "no consumer yet; retrying");
                    if !pause(backoff, stops).await {
                        return self.stop(stops).await;
                    }
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                    continue;
                }
            };
            backoff = Duration::from_millis(200);
            let mut last_checkpoint = Instant::now();
            let mut idle_since: Option<Instant> = None;
            loop {
                let batch = tokio::select! {
                    _ = stops.graceful.cancelled() => return self.stop(stops).await,
                    _ = stops.lost.cancelled() => return Ok(()),
                    batch = self.read(&consumer) => batch,
                };
                let Ok(messages) = batch else { break };
                let mut updates = Vec::new();
                for (subject, payload, seq) in &messages {
                    self.take(subject, payload, *seq, &mut updates);
                }
                if messages.is_empty() {
                    let since = *idle_since.get_or_insert_with(Instant::now);
                    if !self.pending.is_empty() && since.elapsed() >= self.ctx.settings.idle_flush() {
                        // Nothing came for a while: whatever waits is the
                        // newest there is. Written at once, so that a
                        // successor does not release it another way.
                        self.release(f64::INFINITY, &mut updates);
                        if !self.publish(updates, stops).await {
                            return Ok(());
                        }
                        self.checkpoint().await?;
                        last_checkpoint = Instant::now();
                        continue;
                    }
                } else {
                    idle_since = None;
                }
                if !self.publish(updates, stops).await {
                    return Ok(());
                }
                if self.dirty && last_checkpoint.elapsed() >= self.ctx.settings.checkpoint_interval() {
                    self.checkpoint().await?;
                    last_checkpoint = Instant::now();
                }
            }
            if !pause(backoff, stops).await {
                return self.stop(stops).await;
            }
        }
    }

    /// The tenant given up in order: the last checkpoint, unless the shard
    /// is lost (then another process may have written one already).
    async fn stop(&mut self, stops: &Stops) -> Result<(), CheckpointError> {
        if stops.lost.is_cancelled() || !self.dirty {
            return Ok(());
        }
        self.checkpoint().await
    }

    /// The tenant's durable consumer, made again to start just after the
    /// last message read: at takeover the checkpoint's position, after an
    /// outage the last message this process read.
    async fn consumer(&self) -> Result<consumer::Consumer<pull::Config>, String> {
        let stream = self.ctx.js.get_stream(&self.ctx.nats.stream).await.map_err(|e| e.to_string())?;
        let name = consumer_name(&self.tenant);
        let _ = stream.delete_consumer(&name).await;
        let deliver_policy = match self.state.stream_seq {
            0 => consumer::DeliverPolicy::All,
            seq => consumer::DeliverPolicy::ByStartSequence { start_sequence: seq + 1 },
        };
        stream
            .create_consumer(pull::Config {
                durable_name: Some(name),
                description: Some(format!("cylindtrack fuse: tenant {:?}", self.tenant)),
                filter_subject: format!("{}.{}.>", self.ctx.nats.subject_prefix, self.token),
                deliver_policy,
                // The checkpoint holds the position and the consumer is
                // made again from it: acknowledgements would cost a round
                // trip per batch and decide nothing.
                ack_policy: consumer::AckPolicy::None,
                ..Default::default()
            })
            .await
            .map_err(|e| e.to_string())
    }

    /// The next batch: (subject, payload, stream sequence) in stream order,
    /// empty when nothing came within a fraction of the idle flush.
    async fn read(&self, consumer: &consumer::Consumer<pull::Config>) -> Result<Vec<(String, bytes::Bytes, u64)>, ()> {
        let wait = (self.ctx.settings.idle_flush() / 4).clamp(Duration::from_millis(20), Duration::from_millis(500));
        let mut batch = consumer
            .batch()
            .max_messages(self.ctx.settings.batch)
            .expires(wait)
            .messages()
            .await
            .map_err(|e| tracing::debug!(error = %e, "fetch failed"))?;
        let mut out = Vec::new();
        let mut last = None;
        while let Some(message) = batch.next().await {
            let message = message.map_err(|e| tracing::debug!(error = %e, "fetch failed"))?;
            let Ok(info) = message.info() else { continue };
            let (seq, pending, published) = (info.stream_sequence, info.pending, info.published);
            last = Some((pending, published.unix_timestamp_nanos() as f64 / 1e9));
            out.push((message.subject.to_string(), message.payload.clone(), seq));
        }
        match last {
            Some((pending, published)) => self.ctx.note_lag(&self.tenant, pending, published),
            None => self.ctx.note_lag(&self.tenant, 0, 0.0),
        }
        Ok(out)
    }

    /// One message read: into the buffer, and what it lets go through the
    /// fuser, in order.
    fn take(&mut self, subject: &str, payload: &[u8], seq: u64, updates: &mut Vec<FleetUpdateJson>) {
        if seq <= self.state.stream_seq {
            return;
        }
        self.state.stream_seq = seq;
        self.dirty = true;
        let outcome = |o: &str| self.ctx.metrics.fuse_frames.with_label_values(&[o]).inc();
        match subject_kind(&self.ctx.nats.subject_prefix, &self.token, subject) {
            Some(super::SubjectKind::Frames) => {
                let Ok(frame) = serde_json::from_slice::<BusFrame>(payload) else {
                    outcome("unreadable");
                    return;
                };
                let Some(input) = frame.fleet_input else {
                    outcome("without_input");
                    return;
                };
                // A time outside what the fuser takes would move the
                // buffer's watermark for every robot.
                if crate::fleet::validate_time("time", input.time).is_err() {
                    outcome("unreadable");
                    return;
                }
                if self.state.last_frames.get(&frame.session_id).is_some_and(|&last| frame.frame_index <= last) {
                    outcome("duplicate");
                    return;
                }
                self.state.last_frames.insert(frame.session_id.clone(), frame.frame_index);
                let mut looks = input.looks;
                let tracks = frame
                    .tracks
                    .into_iter()
                    .map(|t| PendingTrack {
                        id: t.id,
                        observed: t.state == TrackState::Tracked,
                        hits: t.hits,
                        map: t.map,
                        look: looks.remove(&t.id),
                    })
                    .collect();
                self.push(Pending::Frame {
                    session: frame.session_id,
                    frame: frame.frame_index,
                    time: input.time,
                    arrival: input.arrival,
                    camera: input.camera,
                    tracks,
                });
            }
            Some(super::SubjectKind::Sessions) => {
                let Ok(change) = serde_json::from_slice::<BusSessionChange>(payload) else { return };
                // `lost`: the session goes on at another replica.
                if matches!(change.kind.as_str(), "closed" | "evicted") {
                    self.state.last_frames.remove(&change.session_id);
                    self.push(Pending::Close { session: change.session_id, time: change.unix_ms as f64 / 1000.0 });
                }
            }
            None => {}
        }
        let until = self.state.watermark.unwrap_or(f64::NEG_INFINITY) - self.ctx.settings.reorder_secs;
        self.release(until, updates);
    }

    fn push(&mut self, item: Pending) {
        let time = item.time();
        // A robot clock the fuser will refuse (`clock`) must not move the
        // window for every other robot.
        let believable = match &item {
            Pending::Frame { arrival, .. } => (time - arrival).abs() <= self.ctx.hub.fuser_config().max_clock_skew,
            Pending::Close { .. } => true,
        };
        if believable {
            self.state.watermark = Some(self.state.watermark.map_or(time, |w| w.max(time)));
        }
        self.pending.insert(item.key(), item);
    }

    /// Everything in the buffer at or before `until`, through the fuser.
    fn release(&mut self, until: f64, updates: &mut Vec<FleetUpdateJson>) {
        while let Some(entry) = self.pending.first_entry() {
            if entry.get().time() > until {
                break;
            }
            let item = entry.remove();
            if let Some(update) = self.apply(item) {
                updates.push(update);
            }
        }
    }

    fn apply(&mut self, item: Pending) -> Option<FleetUpdateJson> {
        match item {
            Pending::Frame { session, time, arrival, camera, tracks, .. } => {
                let inputs: Vec<FleetInput> = tracks
                    .into_iter()
                    .map(|t| FleetInput {
                        track: t.id,
                        observed: t.observed,
                        map: t.map,
                        hits: t.hits,
                        appearance: t.look.map(Arc::from),
                    })
                    .collect();
                let frame = FleetFrame {
                    session: &session,
                    time,
                    arrival,
                    camera: camera.map(|c| (c[0], c[1])),
                    tracks: &inputs,
                };
                match self.ctx.hub.ingest_frame(&self.tenant, &frame) {
                    Ok((_, update)) => {
                        self.ctx.metrics.fuse_frames.with_label_values(&["applied"]).inc();
                        update
                    }
                    // Numbers the fuser refuses (the service checked them
                    // before publishing; someone else's message may not be).
                    Err(e) => {
                        self.ctx.metrics.fuse_frames.with_label_values(&["unreadable"]).inc();
                        tracing::debug!(tenant = %self.tenant, session = %session, error = %e, "frame not fused");
                        None
                    }
                }
            }
            Pending::Close { session, .. } => self.ctx.hub.close_session(&self.tenant, &session),
        }
    }

    /// Publishes `updates` in order, each sent again under its id until
    /// JetStream acknowledges it. False when stopped first.
    async fn publish(&mut self, updates: Vec<FleetUpdateJson>, stops: &Stops) -> bool {
        let subject = format!("{}.{}.fleet", self.ctx.nats.subject_prefix, self.token);
        let mut messages = Vec::with_capacity(updates.len());
        for update in updates {
            self.state.update_seq += 1;
            let id = format!("{}/fleet/{}/{}", self.token, self.state.epoch_ms, self.state.update_seq);
            let payload: bytes::Bytes = serde_json::to_vec(&update).expect("fleet updates serialize").into();
            messages.push((id, payload));
        }
        let mut acks = Vec::with_capacity(messages.len());
        for (id, payload) in &messages {
            acks.push(self.send(&subject, id, payload.clone()).await);
        }
        let mut backoff = Duration::from_millis(100);
        for ((id, payload), ack) in messages.iter().zip(acks) {
            let mut ack = ack;
            loop {
                let acked = match ack {
                    Some(future) => future.await.is_ok(),
                    None => false,
                };
                if acked {
                    self.ctx.metrics.fuse_published.inc();
                    break;
                }
                // Not checkpointed: a successor publishes it again.
                if stops.lost.is_cancelled() || stops.graceful.is_cancelled() {
                    return false;
                }
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(2));
                ack = self.send(&subject, id, payload.clone()).await;
            }
        }
        true
    }

    async fn send(
        &self,
        subject: &str,
        id: &str,
        payload: bytes::Bytes,
    ) -> Option<async_nats::jetstream::context::PublishAckFuture> {
        let mut headers = async_nats::HeaderMap::new();
        headers.insert("Nats-Msg-Id", id);
        self.ctx
            .js
            .publish_with_headers(subject.to_owned(), headers, payload)
            .await
            .map_err(|e| tracing::debug!(error = %e, "fleet update not sent; sending again"))
            .ok()
    }

    /// Writes the state with the stream position it reflects.
    async fn checkpoint(&mut self) -> Result<(), CheckpointError> {
        self.state.fuser = self.ctx.hub.copy_of(&self.tenant);
        self.state.pending = self.pending.values().cloned().collect();
        let bytes = serde_json::to_vec(&self.state).expect("a tenant's state serializes");
        self.state.fuser = None;
        self.state.pending.clear();
        let mut backoff = Duration::from_millis(100);
        loop {
            match checkpoint::store(&self.ctx.checkpoints, &self.tenant, &self.ctx.instance, &bytes, &self.at).await {
                Ok(at) => {
                    self.at = at;
                    self.dirty = false;
                    self.ctx.metrics.fuse_checkpoints.inc();
                    return Ok(());
                }
                Err(CheckpointError::Fenced(t)) => return Err(CheckpointError::Fenced(t)),
                Err(e) if backoff >= Duration::from_secs(2) => return Err(e),
                Err(e) => {
                    tracing::debug!(error = %e, "checkpoint not written; again");
                    tokio::time::sleep(backoff).await;
                    backoff *= 2;
                }
            }
        }
    }
}
