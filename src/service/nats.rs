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
//! (`<tenant>/<session>/<opened_ms>/<frame>` for frames), so that JetStream
//! drops the copies within its duplicate window. The queue to the publisher
//! is bounded (`nats.queue` events): while the bus is unreachable for
//! longer than it holds, new events are dropped and counted
//! (`cylindtrack_nats_dropped_total`) rather than slowing the robots.

use super::events::{FrameEvent, SessionChange};
use super::metrics::Metrics;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;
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
        if !token_ok(&self.subject_prefix) {
            return Err(Error::Config(format!(
                "nats.subject_prefix {:?} must be one subject token of letters, digits, _ and -",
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
        if self.queue == 0 || self.in_flight == 0 {
            return Err(Error::Config("nats.queue and nats.in_flight must be at least 1".into()));
        }
        Ok(())
    }
}

/// What goes on the bus.
#[derive(Clone)]
pub enum BusEvent {
    Frame(Arc<FrameEvent>),
    Session(Arc<SessionChange>),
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
    fn subject(&self, prefix: &str) -> String {
        match self {
            BusEvent::Frame(e) => {
                format!("{prefix}.{}.{}.frames", subject_token(&e.tenant), subject_token(&e.session_id))
            }
            BusEvent::Session(c) => format!("{prefix}.{}.sessions", subject_token(&c.tenant)),
        }
    }

    fn message_id(&self) -> String {
        match self {
            BusEvent::Frame(e) => format!("{}/{}/{}/{}", e.tenant, e.session_id, e.opened_ms, e.step.frame),
            BusEvent::Session(c) => format!("{}/{}/{}/{}", c.tenant, c.session_id, c.kind, c.unix_ms),
        }
    }

    fn payload(&self) -> bytes::Bytes {
        match self {
            BusEvent::Frame(e) => bytes::Bytes::copy_from_slice(e.json().as_bytes()),
            BusEvent::Session(c) => c.json().into(),
        }
    }
}

/// The frame path's handle: `offer` never waits.
#[derive(Clone)]
pub struct NatsPublisher {
    tx: mpsc::Sender<BusEvent>,
    metrics: Arc<Metrics>,
    frames: bool,
    /// Events offered and not yet acknowledged, for the flush at shutdown.
    outstanding: Arc<std::sync::atomic::AtomicUsize>,
}

impl NatsPublisher {
    /// Starts the publisher task; the connection is made (and remade) in
    /// the background, so a bus that is down does not stop the service.
    pub fn start(settings: &NatsSettings, metrics: Arc<Metrics>) -> Result<(Self, JoinHandle<()>)> {
        let (tx, rx) = mpsc::channel(settings.queue);
        let outstanding = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let task = tokio::spawn(publish_loop(settings.clone(), rx, metrics.clone(), outstanding.clone()));
        Ok((Self { tx, metrics, frames: settings.frames, outstanding }, task))
    }

    pub fn wants_frames(&self) -> bool {
        self.frames
    }

    pub fn offer(&self, event: BusEvent) {
        match self.tx.try_send(event) {
            Ok(()) => {
                self.outstanding.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                self.metrics.nats_queue_depth.inc();
            }
            Err(_) => self.metrics.nats_dropped.inc(),
        }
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

async fn connect(settings: &NatsSettings) -> std::result::Result<async_nats::jetstream::Context, String> {
    let client = async_nats::ConnectOptions::new()
        .name("cylindtrack")
        .connection_timeout(Duration::from_secs(5))
        .connect(settings.url.as_str())
        .await
        .map_err(|e| format!("cannot connect to NATS at {}: {e}", settings.url))?;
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
/// sent again (same `Nats-Msg-Id`) until acknowledged.
async fn publish_loop(
    settings: NatsSettings,
    mut rx: mpsc::Receiver<BusEvent>,
    metrics: Arc<Metrics>,
    outstanding: Arc<std::sync::atomic::AtomicUsize>,
) {
    let mut backoff = Duration::from_millis(100);
    let mut js = loop {
        match connect(&settings).await {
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
    let mut pending: VecDeque<(BusEvent, async_nats::jetstream::context::PublishAckFuture)> = VecDeque::new();
    loop {
        // Fill the window: events to send again first, then new ones.
        while pending.len() < settings.in_flight {
            let event = match retry.pop_front() {
                Some(e) => e,
                None if pending.is_empty() => match rx.recv().await {
                    Some(e) => {
                        metrics.nats_queue_depth.dec();
                        e
                    }
                    None => return,
                },
                None => match rx.try_recv() {
                    Ok(e) => {
                        metrics.nats_queue_depth.dec();
                        e
                    }
                    Err(_) => break,
                },
            };
            let mut headers = async_nats::HeaderMap::new();
            headers.insert("Nats-Msg-Id", event.message_id().as_str());
            match js.publish_with_headers(event.subject(&settings.subject_prefix), headers, event.payload()).await {
                Ok(ack) => pending.push_back((event, ack)),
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
        let Some((event, ack)) = pending.pop_front() else { continue };
        match ack.await {
            Ok(_) => {
                metrics.nats_published.inc();
                outstanding.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
                backoff = Duration::from_millis(100);
            }
            Err(e) => {
                tracing::debug!(error = %e, "no JetStream ack; sending again");
                metrics.nats_retries.inc();
                retry.push_back(event);
                if matches!(e.kind(), async_nats::jetstream::context::PublishErrorKind::StreamNotFound)
                    && settings.create_stream
                    && let Ok(again) = connect(&settings).await
                {
                    js = again;
                }
            }
        }
    }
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
    fn a_bad_prefix_or_stream_is_refused_only_when_enabled() {
        let mut s = NatsSettings { subject_prefix: "a.b".into(), ..Default::default() };
        assert!(s.validate().is_ok(), "off");
        s.url = "nats://127.0.0.1:4222".into();
        assert!(s.validate().unwrap_err().to_string().contains("nats.subject_prefix"));
        s.subject_prefix = "ok".into();
        s.stream = "has space".into();
        assert!(s.validate().unwrap_err().to_string().contains("nats.stream"));
    }
}
