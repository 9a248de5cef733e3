//! The same events on NATS JetStream, for fleet backends that take them
//! from a bus: every answered frame and every session change, published
//! from a task of its own so that the frame path never waits for the bus.
//!
//! Subjects (docs/events.md has the schema):
//! - `<prefix>.<tenant>.<session>.frames`: one message per answered frame,
//!   the JSON of the `frame` event;
//! - `<prefix>.<tenant>.sessions`: `opened`, `closed`, `evicted`, `lost`.
//!
//! Tenant and session ids are subject tokens with every byte outside
//! `[A-Za-z0-9_-]` written `%XX` (a `.` would split the token, `*` and `>`
//! are wildcards), so `robot-17/cam-0` is `robot-17%2Fcam-0`.
//!
//! Delivery is at least once: a message is sent again until JetStream
//! acknowledges it, and each carries `Nats-Msg-Id`
//! (`<tenant>/<session>/<opened_ms>/<frame>` for frames, each id escaped as
//! its subject token is), so that JetStream drops the copies within its
//! duplicate window. The queue to the publisher is bounded (`nats.queue`
//! events): while the bus is unreachable for longer than it holds, new
//! events are dropped and counted (`cylindtrack_nats_dropped_total`,
//! `reason="queue_full"`) rather than slowing the robots.
//!
//! An event the bus will never take is not retried, since one such event
//! at the head of the window would stop every tenant's publishing: a frame
//! event over the server's announced `max_payload` is sent with its tracks
//! capped to fit (and `tracks_total` saying how many there were); what
//! still does not fit, a subject over `MAX_SUBJECT_BYTES` or a message the
//! server refuses outright is dropped, counted by reason and warned about
//! at most once per `WARN_EVERY`.

use super::metrics::{DropReason, Metrics};
use super::published::{FrameEvent, SessionChange};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NatsSettings {
    /// `nats://host:port`; empty: off.
    pub url: String,
    /// The first subject token.
    pub subject_prefix: String,
    /// The JetStream stream the subjects belong to.
    pub stream: String,
    /// Create the stream (subjects `<prefix>.>`) when it does not exist.
    pub create_stream: bool,
    /// How long the stream keeps messages, seconds (when this service
    /// creates it).
    pub max_age_secs: f64,
    /// JetStream's de-duplication window, seconds (when this service
    /// creates it): a copy sent again within it is dropped.
    pub duplicate_window_secs: f64,
    /// Events waiting for the bus, at most.
    pub queue: usize,
    /// Bytes of the events waiting for the bus, at most (estimated from
    /// their tracks), so that a few frames of thousands of tracks cannot
    /// fill memory while the bus is away.
    pub queue_bytes: usize,
    /// Publishes awaiting their acknowledgement, at most.
    pub in_flight: usize,
    /// Also publish frames (off: session changes only).
    pub frames: bool,
}

impl Default for NatsSettings {
    fn default() -> Self {
        Self {
            url: String::new(),
            subject_prefix: "cylindtrack".into(),
            stream: "CYLINDTRACK".into(),
            create_stream: true,
            max_age_secs: 86_400.0,
            duplicate_window_secs: 120.0,
            queue: 65_536,
            queue_bytes: 256 << 20,
            in_flight: 256,
            frames: true,
        }
    }
}

impl NatsSettings {
    pub fn enabled(&self) -> bool {
        !self.url.is_empty()
    }

    pub fn validate(&self) -> Result<()> {
        if !self.enabled() {
            return Ok(());
        }
        let token_ok =
            |t: &str| !t.is_empty() && t.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        if !token_ok(&self.subject_prefix) || self.subject_prefix.len() > MAX_PREFIX_BYTES {
            return Err(Error::Config(format!(
                "nats.subject_prefix {:?} must be one subject token of at most 64 letters, digits, _ and -",
                self.subject_prefix
            )));
        }
        if !token_ok(&self.stream) {
            return Err(Error::Config(format!(
                "nats.stream {:?} must be letters, digits, _ and - (a JetStream stream name)",
                self.stream
            )));
        }
        for (name, v) in
            [("nats.max_age_secs", self.max_age_secs), ("nats.duplicate_window_secs", self.duplicate_window_secs)]
        {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::Config(format!("{name} must be a positive number of seconds, got {v}")));
            }
        }
        if self.queue == 0 || self.in_flight == 0 || self.queue_bytes == 0 {
            return Err(Error::Config("nats.queue, nats.queue_bytes and nats.in_flight must be at least 1".into()));
        }
        // JetStream refuses such a stream, and the publisher would retry its
        // creation for ever.
        if self.create_stream && self.duplicate_window_secs > self.max_age_secs {
            return Err(Error::Config(format!(
                "nats.duplicate_window_secs ({}) must not exceed nats.max_age_secs ({}): JetStream refuses the stream",
                self.duplicate_window_secs, self.max_age_secs
            )));
        }
        Ok(())
    }
}

/// The longest subject this service publishes to. Tenants (128 bytes) and
/// session ids (256 bytes) escaped as tokens stay under it; NATS servers
/// close the connection on a control line over `max_control_line` (4 KiB
/// by default), so a longer subject would take every tenant's publishing
/// down with it.
pub const MAX_SUBJECT_BYTES: usize = 1536;
const MAX_PREFIX_BYTES: usize = 64;
/// A refusal of the same reason is warned about at most this often.
const WARN_EVERY: Duration = Duration::from_secs(60);
/// Bytes the publisher's window of unacknowledged publishes may hold
/// (events and payloads), beside its `nats.in_flight` count.
const MAX_IN_FLIGHT_BYTES: usize = 64 << 20;
/// What `Nats-Msg-Id`'s header line adds to a message, beside the id.
const HEADER_OVERHEAD: usize = 64;

/// The bus as `/readyz` reports it.
#[derive(Default)]
pub struct BusHealth {
    connected: AtomicBool,
    /// Unix ms of the last event dropped, 0 for none.
    last_drop_ms: AtomicU64,
    last_drop_reason: std::sync::Mutex<Option<DropReason>>,
    /// Per reason, when it was last warned about.
    warned: std::sync::Mutex<[Option<Instant>; DropReason::ALL.len()]>,
}

impl BusHealth {
    pub fn connected(&self) -> bool {
        self.connected.load(Ordering::SeqCst)
    }

    /// The last drop, if one happened within `within`.
    pub fn recent_drop(&self, within: Duration) -> Option<DropReason> {
        let at = self.last_drop_ms.load(Ordering::SeqCst);
        let recent = at > 0 && unix_ms().saturating_sub(at) <= within.as_millis() as u64;
        if recent { *self.last_drop_reason.lock().expect("bus health") } else { None }
    }

    fn dropped(&self, metrics: &Metrics, reason: DropReason, what: &dyn std::fmt::Display) {
        metrics.nats_dropped.with_label_values(&[reason.name()]).inc();
        self.last_drop_ms.store(unix_ms(), Ordering::SeqCst);
        *self.last_drop_reason.lock().expect("bus health") = Some(reason);
        let mut warned = self.warned.lock().expect("bus health");
        let slot = &mut warned[reason as usize];
        if slot.is_none_or(|at| at.elapsed() >= WARN_EVERY) {
            *slot = Some(Instant::now());
            tracing::warn!(reason = reason.name(), event = %what,
                "NATS event dropped, not retried; further drops of this kind are counted in cylindtrack_nats_dropped_total and warned about once a minute");
        }
    }
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// What goes on the bus.
#[derive(Clone)]
pub enum BusEvent {
    Frame(Arc<FrameEvent>),
    Session(Arc<SessionChange>),
    /// What one frame changed in a tenant's fleet (`<prefix>.<tenant>.fleet`).
    Fleet(Arc<super::fleet::FleetUpdate>),
}

/// A subject token for an id: bytes outside `[A-Za-z0-9_-]` as `%XX`.
pub fn subject_token(id: &str) -> String {
    let mut out = String::with_capacity(id.len());
    for b in id.bytes() {
        if b.is_ascii_alphanumeric() || b == b'_' || b == b'-' {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

impl BusEvent {
    /// What the event holds in memory, about: its JSON is ~200 bytes a
    /// track, the tracks themselves about as much.
    fn estimated_bytes(&self) -> usize {
        match self {
            BusEvent::Frame(e) => 512 + 256 * e.step.tracks.len(),
            BusEvent::Session(_) => 256,
            BusEvent::Fleet(u) => 256 + 256 * u.body.tracks.len(),
        }
    }

    fn subject(&self, prefix: &str) -> String {
        match self {
            BusEvent::Frame(e) => {
                format!("{prefix}.{}.{}.frames", subject_token(&e.tenant), subject_token(&e.session_id))
            }
            BusEvent::Session(c) => format!("{prefix}.{}.sessions", subject_token(&c.tenant)),
            BusEvent::Fleet(u) => format!("{prefix}.{}.fleet", subject_token(&u.tenant)),
        }
    }

    /// Escaped like subject tokens, so that `/` inside an id cannot make
    /// two events' ids equal (tenant `a/b` + session `c` against tenant `a`
    /// + session `b/c`), which JetStream would take for one message.
    fn message_id(&self) -> String {
        match self {
            BusEvent::Frame(e) => format!(
                "{}/{}/{}/{}",
                subject_token(&e.tenant),
                subject_token(&e.session_id),
                e.opened_ms,
                e.step.frame
            ),
            BusEvent::Session(c) => {
                format!("{}/{}/{}/{}", subject_token(&c.tenant), subject_token(&c.session_id), c.kind, c.unix_ms)
            }
            BusEvent::Fleet(u) => format!("{}/fleet/{}/{}", subject_token(&u.tenant), u.started_ms, u.seq),
        }
    }

    /// The message, within `max_bytes` where a frame's tracks can be capped
    /// to fit; `None` when it cannot be made to fit.
    fn payload(&self, max_bytes: usize) -> Option<bytes::Bytes> {
        let bytes: bytes::Bytes = match self {
            BusEvent::Frame(e) if e.json().len() > max_bytes => e.json_within(max_bytes)?.into(),
            BusEvent::Frame(e) => bytes::Bytes::copy_from_slice(e.json().as_bytes()),
            BusEvent::Session(c) => c.json().into(),
            BusEvent::Fleet(u) => bytes::Bytes::copy_from_slice(u.json().as_bytes()),
        };
        (bytes.len() <= max_bytes).then_some(bytes)
    }

    fn describe(&self) -> String {
        match self {
            BusEvent::Frame(e) => format!(
                "frame {} of session {:?} of tenant {:?} ({} tracks)",
                e.step.frame,
                e.session_id,
                &*e.tenant,
                e.step.tracks.len()
            ),
            BusEvent::Session(c) => format!("{} of session {:?} of tenant {:?}", c.kind, c.session_id, &*c.tenant),
            BusEvent::Fleet(u) => {
                format!("fleet update {} of tenant {:?} ({} tracks)", u.seq, &*u.tenant, u.body.tracks.len())
            }
        }
    }
}

/// The frame path's handle: `offer` never waits.
#[derive(Clone)]
pub struct NatsPublisher {
    tx: mpsc::Sender<BusEvent>,
    /// Estimated bytes of the events in the queue, under `queue_bytes`.
    queued_bytes: Arc<std::sync::atomic::AtomicUsize>,
    queue_bytes: usize,
    metrics: Arc<Metrics>,
    frames: bool,
    /// Events offered and not yet acknowledged, for the flush at shutdown.
    outstanding: Arc<std::sync::atomic::AtomicUsize>,
    health: Arc<BusHealth>,
}

impl NatsPublisher {
    /// Starts the publisher task; the connection is made (and remade) in
    /// the background, so a bus that is down does not stop the service.
    pub fn start(settings: &NatsSettings, metrics: Arc<Metrics>) -> Result<(Self, JoinHandle<()>)> {
        let (tx, rx) = mpsc::channel(settings.queue);
        let outstanding = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let queued_bytes = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let health = Arc::new(BusHealth::default());
        let queue = Queue { rx, bytes: queued_bytes.clone(), metrics: metrics.clone() };
        let task =
            tokio::spawn(publish_loop(settings.clone(), queue, metrics.clone(), outstanding.clone(), health.clone()));
        let publisher = Self {
            tx,
            queued_bytes,
            queue_bytes: settings.queue_bytes,
            metrics,
            frames: settings.frames,
            outstanding,
            health,
        };
        Ok((publisher, task))
    }

    pub fn wants_frames(&self) -> bool {
        self.frames
    }

    pub fn offer(&self, event: BusEvent) {
        let bytes = event.estimated_bytes();
        let within_bytes = self.queued_bytes.fetch_add(bytes, Ordering::SeqCst) + bytes <= self.queue_bytes;
        if within_bytes && self.tx.try_send(event).is_ok() {
            self.outstanding.fetch_add(1, Ordering::SeqCst);
            self.metrics.nats_queue_depth.inc();
        } else {
            self.queued_bytes.fetch_sub(bytes, Ordering::SeqCst);
            self.metrics.nats_dropped.with_label_values(&[DropReason::QueueFull.name()]).inc();
        }
    }

    pub fn health(&self) -> &BusHealth {
        &self.health
    }

    /// Waits until every offered event is acknowledged, at most `limit`
    /// (shutdown: the last frames and session changes reach the bus when it
    /// is there, and a bus that is down does not hold the exit).
    pub async fn flush(&self, limit: Duration) {
        let until = tokio::time::Instant::now() + limit;
        while self.outstanding.load(std::sync::atomic::Ordering::SeqCst) > 0 && tokio::time::Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
}

async fn connect(
    settings: &NatsSettings,
    health: &Arc<BusHealth>,
) -> std::result::Result<async_nats::jetstream::Context, String> {
    let watched = health.clone();
    let client = async_nats::ConnectOptions::new()
        .name("cylindtrack")
        .connection_timeout(Duration::from_secs(5))
        .event_callback(move |event| {
            let watched = watched.clone();
            async move {
                match event {
                    async_nats::Event::Connected => watched.connected.store(true, Ordering::SeqCst),
                    async_nats::Event::Disconnected => watched.connected.store(false, Ordering::SeqCst),
                    _ => {}
                }
            }
        })
        .connect(settings.url.as_str())
        .await
        .map_err(|e| format!("cannot connect to NATS at {}: {e}", settings.url))?;
    health.connected.store(true, Ordering::SeqCst);
    let js = async_nats::jetstream::new(client);
    if settings.create_stream {
        let config = async_nats::jetstream::stream::Config {
            name: settings.stream.clone(),
            subjects: vec![format!("{}.>", settings.subject_prefix)],
            max_age: Duration::from_secs_f64(settings.max_age_secs),
            duplicate_window: Duration::from_secs_f64(settings.duplicate_window_secs),
            ..Default::default()
        };
        js.get_or_create_stream(config)
            .await
            .map_err(|e| format!("cannot create JetStream stream {}: {e}", settings.stream))?;
    }
    Ok(js)
}

/// Sends the queue's events, at most `in_flight` awaiting their acks, each
/// sent again (same `Nats-Msg-Id`) until acknowledged, unless the bus will
/// never take it.
/// The publisher's end of the queue: taking an event gives its bytes back.
struct Queue {
    rx: mpsc::Receiver<BusEvent>,
    bytes: Arc<std::sync::atomic::AtomicUsize>,
    metrics: Arc<Metrics>,
}

impl Queue {
    fn taken(&self, event: BusEvent) -> BusEvent {
        self.bytes.fetch_sub(event.estimated_bytes(), Ordering::SeqCst);
        self.metrics.nats_queue_depth.dec();
        event
    }

    async fn recv(&mut self) -> Option<BusEvent> {
        let event = self.rx.recv().await?;
        Some(self.taken(event))
    }

    fn try_recv(&mut self) -> Option<BusEvent> {
        let event = self.rx.try_recv().ok()?;
        Some(self.taken(event))
    }
}

async fn publish_loop(
    settings: NatsSettings,
    mut rx: Queue,
    metrics: Arc<Metrics>,
    outstanding: Arc<std::sync::atomic::AtomicUsize>,
    health: Arc<BusHealth>,
) {
    let done = |outstanding: &std::sync::atomic::AtomicUsize| outstanding.fetch_sub(1, Ordering::SeqCst);
    let mut backoff = Duration::from_millis(100);
    let mut js = loop {
        match connect(&settings, &health).await {
            Ok(js) => break js,
            Err(e) => {
                tracing::warn!(error = %e, "NATS unavailable; events queue until it is back");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        }
    };
    tracing::info!(url = %settings.url, stream = %settings.stream, "publishing events to NATS JetStream");
    let mut retry: VecDeque<BusEvent> = VecDeque::new();
    let mut pending: VecDeque<(BusEvent, async_nats::jetstream::context::PublishAckFuture, usize)> = VecDeque::new();
    // What the window holds: its events and their payloads in the client's
    // buffer. Bounded in bytes as well as in count, so that a window of
    // capped 1 MiB events does not hold hundreds of megabytes.
    let mut pending_bytes = 0usize;
    loop {
        // Fill the window: events to send again first, then new ones.
        while pending.len() < settings.in_flight && (pending.is_empty() || pending_bytes < MAX_IN_FLIGHT_BYTES) {
            let event = match retry.pop_front() {
                Some(e) => e,
                None if pending.is_empty() => match rx.recv().await {
                    Some(e) => e,
                    None => return,
                },
                None => match rx.try_recv() {
                    Some(e) => e,
                    None => break,
                },
            };
            let subject = event.subject(&settings.subject_prefix);
            let id = event.message_id();
            if subject.len() > MAX_SUBJECT_BYTES || id.len() > MAX_SUBJECT_BYTES {
                health.dropped(&metrics, DropReason::SubjectTooLong, &event.describe());
                done(&outstanding);
                continue;
            }
            // Announced by the server at each connect (1 MiB by default).
            let max_payload = js.client().server_info().max_payload.saturating_sub(id.len() + HEADER_OVERHEAD);
            let Some(payload) = event.payload(max_payload) else {
                health.dropped(&metrics, DropReason::TooLarge, &event.describe());
                done(&outstanding);
                continue;
            };
            let mut headers = async_nats::HeaderMap::new();
            headers.insert("Nats-Msg-Id", id.as_str());
            let held = event.estimated_bytes() + payload.len();
            match js.publish_with_headers(subject, headers, payload).await {
                Ok(ack) => {
                    pending_bytes += held;
                    pending.push_back((event, ack, held));
                }
                Err(e) if matches!(e.kind(), async_nats::jetstream::context::PublishErrorKind::MaxPayloadExceeded) => {
                    health.dropped(&metrics, DropReason::TooLarge, &event.describe());
                    done(&outstanding);
                }
                Err(e) => {
                    tracing::debug!(error = %e, "NATS publish failed; sending again");
                    metrics.nats_retries.inc();
                    retry.push_back(event);
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                    break;
                }
            }
        }
        let Some((event, ack, held)) = pending.pop_front() else { continue };
        pending_bytes -= held;
        match ack.await {
            Ok(_) => {
                metrics.nats_published.inc();
                done(&outstanding);
                backoff = Duration::from_millis(100);
            }
            // JetStream answered, and said no for this message: sending it
            // again would get the same answer.
            Err(e) if refused_for_good(&e) => {
                health.dropped(&metrics, DropReason::Refused, &format!("{} ({e})", event.describe()));
                done(&outstanding);
            }
            Err(e) => {
                tracing::debug!(error = %e, "no JetStream ack; sending again");
                metrics.nats_retries.inc();
                retry.push_back(event);
                if matches!(e.kind(), async_nats::jetstream::context::PublishErrorKind::StreamNotFound)
                    && settings.create_stream
                    && let Ok(again) = connect(&settings, &health).await
                {
                    js = again;
                }
            }
        }
    }
}

/// An acknowledgement that refuses the message itself, not one lost with
/// the link (time-outs, a broken pipe) or a missing stream (remade).
fn refused_for_good(e: &async_nats::jetstream::context::PublishError) -> bool {
    use async_nats::jetstream::context::PublishErrorKind as Kind;
    matches!(e.kind(), Kind::MaxPayloadExceeded | Kind::WrongLastMessageId | Kind::WrongLastSequence)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_become_single_subject_tokens() {
        assert_eq!(subject_token("robot-17/cam-0"), "robot-17%2Fcam-0");
        assert_eq!(subject_token("a.b*c>d e"), "a%2Eb%2Ac%3Ed%20e");
        assert_eq!(subject_token("ü"), "%C3%BC");
        for id in ["x.y", "*", ">", "a b", "tab\tx"] {
            let t = subject_token(id);
            assert!(!t.contains(['.', '*', '>', ' ', '\t']), "{t}");
        }
    }

    #[test]
    fn message_ids_of_different_tenant_and_session_pairs_differ() {
        let change = |tenant: &str, session: &str| {
            BusEvent::Session(Arc::new(SessionChange {
                kind: "opened",
                tenant: tenant.into(),
                session_id: session.into(),
                unix_ms: 7,
            }))
        };
        let a = change("a/robot-17", "cam-0").message_id();
        let b = change("a", "robot-17/cam-0").message_id();
        assert_ne!(a, b);
        assert_eq!(a.matches('/').count(), 3, "{a}");
    }

    #[test]
    fn a_bad_prefix_or_stream_is_refused_only_when_enabled() {
        let mut s = NatsSettings { subject_prefix: "a.b".into(), ..Default::default() };
        assert!(s.validate().is_ok(), "off");
        s.url = "nats://127.0.0.1:4222".into();
        assert!(s.validate().unwrap_err().to_string().contains("nats.subject_prefix"));
        s.subject_prefix = "ok".into();
        s.stream = "has space".into();
        assert!(s.validate().unwrap_err().to_string().contains("nats.stream"));
        s.stream = "OK".into();
        s.max_age_secs = 60.0;
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("nats.duplicate_window_secs") && e.contains("nats.max_age_secs"), "{e}");
        s.create_stream = false;
        assert!(s.validate().is_ok(), "a stream made by someone else has its own windows");
    }
}
