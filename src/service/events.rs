//! Event streams: every answered frame of a session, to any number of
//! subscribers, whoever feeds the session; and a tenant-wide stream of
//! session opens and closes (optionally with every frame of every session,
//! for a map of the whole fleet).
//!
//! Each subscriber reads from a bounded ring (`tokio::sync::broadcast`, of
//! `events.buffer` frames): the frame path only puts the event in the ring
//! and never waits; a subscriber that falls a whole ring behind skips the
//! frames it missed, which is counted and marked in its stream. An event is
//! serialized once, by the first subscriber (or the bus) that needs it, not
//! on the frame path. Nothing is allocated for a session nobody watches.
//!
//! Server-sent events rather than WebSockets: the stream is one-way, SSE is
//! plain HTTP (through the same request layer, credentials and proxies as
//! every other route), `id:` carries the frame index for a client that
//! reconnects, and it needs no extra protocol crate.

use crate::service::auth::Caller;
use crate::service::auth::Identity;
use crate::service::metrics::Metrics;
use crate::service::published::{FrameEvent, SessionChange};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EventSettings {
    /// Frames a subscriber may fall behind before it skips (about two
    /// seconds of a 30 fps session).
    pub buffer: usize,
    /// Seconds between keep-alive comments on a quiet stream.
    pub keepalive_secs: f64,
    /// Subscribers held at once, all streams together.
    pub max_subscribers: usize,
    /// Subscribers one tenant holds at once, under `max_subscribers`, so
    /// that one tenant's readers cannot lock the others out.
    pub max_subscribers_per_tenant: usize,
    /// Subscribers one identity (key or certificate) holds at once, under
    /// its tenant's share. Without credentials every caller is the one
    /// anonymous identity, and only the tenant's share applies.
    pub max_subscribers_per_identity: usize,
}

impl Default for EventSettings {
    fn default() -> Self {
        Self {
            buffer: 64,
            keepalive_secs: 15.0,
            max_subscribers: 4096,
            max_subscribers_per_tenant: 1024,
            max_subscribers_per_identity: 256,
        }
    }
}

impl EventSettings {
    pub fn validate(&self) -> Result<()> {
        if !(1..=65_536).contains(&self.buffer) {
            return Err(Error::Config(format!("events.buffer must be 1-65536 frames, got {}", self.buffer)));
        }
        if !(self.keepalive_secs.is_finite() && self.keepalive_secs > 0.0) {
            return Err(Error::Config(format!(
                "events.keepalive_secs must be a positive number of seconds, got {}",
                self.keepalive_secs
            )));
        }
        if self.max_subscribers == 0 || self.max_subscribers_per_tenant == 0 || self.max_subscribers_per_identity == 0 {
            return Err(Error::Config(
                "events.max_subscribers, max_subscribers_per_tenant and max_subscribers_per_identity must be at least 1"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// What a session's subscribers get.
#[derive(Clone)]
pub enum SessionEvent {
    Frame(Arc<FrameEvent>),
    /// The session is gone from this replica (closed, evicted, lost): the
    /// stream ends after this.
    Closed(&'static str),
}

/// A session's ring, made on its first subscriber.
#[derive(Default)]
pub struct SessionEvents(OnceLock<broadcast::Sender<SessionEvent>>);

impl SessionEvents {
    /// True when someone reads this session's frames now.
    pub fn watched(&self) -> bool {
        self.0.get().is_some_and(|tx| tx.receiver_count() > 0)
    }

    pub fn send(&self, event: SessionEvent) {
        if let Some(tx) = self.0.get() {
            // An error only says nobody listens.
            let _ = tx.send(event);
        }
    }

    fn subscribe(&self, buffer: usize) -> broadcast::Receiver<SessionEvent> {
        self.0.get_or_init(|| broadcast::channel(buffer).0).subscribe()
    }
}

/// A tenant's two rings: session changes (every tenant subscriber) and
/// frames (only the subscribers that asked for them).
struct TenantChannels {
    changes: broadcast::Sender<Arc<SessionChange>>,
    frames: broadcast::Sender<Arc<FrameEvent>>,
}

/// The service's event hub: tenant rings, subscriber accounting, the bus.
pub struct EventHub {
    settings: EventSettings,
    metrics: Arc<Metrics>,
    tenants: Mutex<HashMap<Arc<str>, TenantChannels>>,
    /// Tenant subscribers that want frames: the frame path looks at the
    /// tenant map only when there are any.
    frame_subscribers: AtomicUsize,
    /// Subscribers held: all of them, and per tenant and per identity.
    places: Mutex<Places>,
    /// Ends every stream at shutdown (SSE streams never end by themselves).
    pub shutdown: CancellationToken,
    pub bus: Option<super::nats::NatsPublisher>,
}

#[derive(Default)]
struct Places {
    all: usize,
    tenants: HashMap<Arc<str>, usize>,
    /// By (tenant, identity name).
    identities: HashMap<(Arc<str>, String), usize>,
}

/// Takes one from a count, forgetting keys that reach zero (so the maps
/// hold only who subscribes now).
fn release<K: std::hash::Hash + Eq>(counts: &mut HashMap<K, usize>, key: &K) {
    if let Some(n) = counts.get_mut(key) {
        *n -= 1;
        if *n == 0 {
            counts.remove(key);
        }
    }
}

/// Holds one subscriber's place until its stream is dropped.
pub struct Subscription {
    hub: Arc<EventHub>,
    wants_frames: bool,
    tenant: Arc<str>,
    /// Whose place it is: its stream ends when a reload revokes it.
    identity: Arc<Identity>,
    counted_identity: bool,
}

impl Drop for Subscription {
    fn drop(&mut self) {
        {
            let mut places = self.hub.places.lock().expect("subscriber places");
            places.all -= 1;
            release(&mut places.tenants, &self.tenant);
            if self.counted_identity {
                release(&mut places.identities, &(self.tenant.clone(), self.identity.name.clone()));
            }
        }
        if self.wants_frames {
            self.hub.frame_subscribers.fetch_sub(1, Ordering::SeqCst);
        }
        self.hub.metrics.event_subscribers.dec();
    }
}

/// A tenant subscriber's receivers.
pub struct TenantReceivers {
    pub changes: broadcast::Receiver<Arc<SessionChange>>,
    pub frames: Option<broadcast::Receiver<Arc<FrameEvent>>>,
}

impl EventHub {
    pub fn new(settings: EventSettings, metrics: Arc<Metrics>) -> Self {
        Self {
            settings,
            metrics,
            tenants: Mutex::new(HashMap::new()),
            frame_subscribers: AtomicUsize::new(0),
            places: Mutex::new(Places::default()),
            shutdown: CancellationToken::new(),
            bus: None,
        }
    }

    pub fn settings(&self) -> &EventSettings {
        &self.settings
    }

    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }

    /// A place for `caller`'s subscriber, under the service's, the tenant's
    /// and the identity's caps (checked and taken in one step).
    fn admit(self: &Arc<Self>, caller: &Caller, wants_frames: bool) -> Result<Subscription> {
        let s = &self.settings;
        let counted_identity = caller.identity.is_keyed();
        let identity_key = (caller.tenant.clone(), caller.identity.name.clone());
        {
            let mut places = self.places.lock().expect("subscriber places");
            let tenant_n = places.tenants.get(&caller.tenant).copied().unwrap_or(0);
            let identity_n =
                if counted_identity { places.identities.get(&identity_key).copied().unwrap_or(0) } else { 0 };
            let refused = if identity_n >= s.max_subscribers_per_identity {
                Some((
                    "identity",
                    format!(
                        "identity {:?} holds events.max_subscribers_per_identity ({}) streams",
                        caller.identity.name, s.max_subscribers_per_identity
                    ),
                ))
            } else if tenant_n >= s.max_subscribers_per_tenant {
                Some((
                    "tenant",
                    format!(
                        "tenant {:?} holds events.max_subscribers_per_tenant ({}) streams",
                        &*caller.tenant, s.max_subscribers_per_tenant
                    ),
                ))
            } else if places.all >= s.max_subscribers {
                Some(("service", format!("events.max_subscribers ({}) reached", s.max_subscribers)))
            } else {
                None
            };
            if let Some((scope, why)) = refused {
                self.metrics.quota_refusals.with_label_values(&["subscribers", scope]).inc();
                return Err(Error::ResourceExhausted(why));
            }
            places.all += 1;
            *places.tenants.entry(caller.tenant.clone()).or_default() += 1;
            if counted_identity {
                *places.identities.entry(identity_key).or_default() += 1;
            }
        }
        if wants_frames {
            self.frame_subscribers.fetch_add(1, Ordering::SeqCst);
        }
        self.metrics.event_subscribers.inc();
        Ok(Subscription {
            hub: self.clone(),
            wants_frames,
            tenant: caller.tenant.clone(),
            identity: caller.identity.clone(),
            counted_identity,
        })
    }

    /// A subscriber to one session's frames.
    pub fn subscribe_session(
        self: &Arc<Self>,
        events: &SessionEvents,
        caller: &Caller,
    ) -> Result<(Subscription, broadcast::Receiver<SessionEvent>)> {
        let place = self.admit(caller, false)?;
        Ok((place, events.subscribe(self.settings.buffer)))
    }

    /// A place for a subscriber to the caller's tenant's fleet (under the
    /// same caps as every stream).
    pub fn subscribe_fleet(self: &Arc<Self>, caller: &Caller) -> Result<Subscription> {
        self.admit(caller, false)
    }

    /// A subscriber to a tenant's session changes, and its frames if asked.
    pub fn subscribe_tenant(
        self: &Arc<Self>,
        caller: &Caller,
        frames: bool,
    ) -> Result<(Subscription, TenantReceivers)> {
        let place = self.admit(caller, frames)?;
        let mut tenants = self.tenants.lock().expect("tenants lock");
        let channels = tenants.entry(caller.tenant.clone()).or_insert_with(|| TenantChannels {
            changes: broadcast::channel(self.settings.buffer).0,
            frames: broadcast::channel(self.settings.buffer).0,
        });
        let receivers = TenantReceivers {
            changes: channels.changes.subscribe(),
            frames: frames.then(|| channels.frames.subscribe()),
        };
        Ok((place, receivers))
    }

    /// Whether a frame event must be built for the tenant stream.
    pub fn tenant_frames_wanted(&self) -> bool {
        self.frame_subscribers.load(Ordering::Relaxed) > 0
    }

    pub fn send_tenant_frame(&self, event: &Arc<FrameEvent>) {
        let tenants = self.tenants.lock().expect("tenants lock");
        if let Some(c) = tenants.get(&event.tenant) {
            let _ = c.frames.send(event.clone());
        }
    }

    /// A session change to the tenant's subscribers and the bus.
    pub fn session_changed(&self, kind: &'static str, tenant: &str, session_id: &str) {
        let change = Arc::new(SessionChange {
            kind,
            tenant: tenant.to_string(),
            session_id: session_id.to_string(),
            unix_ms: unix_ms(std::time::SystemTime::now()),
        });
        {
            let mut tenants = self.tenants.lock().expect("tenants lock");
            if let Some(c) = tenants.get(tenant) {
                let _ = c.changes.send(change.clone());
                // A tenant nobody watches any more gives its rings back.
                if c.changes.receiver_count() == 0 && c.frames.receiver_count() == 0 {
                    tenants.remove(tenant);
                }
            }
        }
        if let Some(bus) = &self.bus {
            bus.offer(super::nats::BusEvent::Session(change));
        }
    }

    /// Counts frames a subscriber skipped.
    pub fn skipped(&self, frames: u64) {
        self.metrics.event_frames_skipped.inc_by(frames);
    }
}

pub fn unix_ms(t: std::time::SystemTime) -> u64 {
    t.duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// The server-sent-events streams of one session or a tenant, ended at
/// shutdown, by a `closed` event, or when the client goes.
///
/// Written as `Bytes` rather than through axum's `Sse`: a frame's whole SSE
/// record is formatted once (`FrameEvent::sse`) and every subscriber sends
/// the same buffer, where `Sse` copies and re-scans the JSON for each one
/// and resets a keep-alive timer per event (50 subscribers of a 30 fps
/// session cost the streaming sessions 15 % of their throughput that way).
pub mod sse {
    use super::*;
    use bytes::Bytes;
    use futures_util::Stream;
    use std::convert::Infallible;
    use std::time::Duration;
    use tokio::sync::broadcast::error::RecvError;

    const KEEP_ALIVE: &[u8] = b":\n\n";

    /// The last record of a stream whose credential a reload revoked.
    fn revoked_record() -> Bytes {
        Bytes::from_static(
            b"event: error\ndata: {\"code\":\"UNAUTHENTICATED\",\"message\":\"the credential of this stream was revoked\"}\n\n",
        )
    }

    fn skipped_record(hub: &EventHub, n: u64) -> Bytes {
        hub.skipped(n);
        Bytes::from(format!("event: skipped\ndata: {{\"skipped\":{n}}}\n\n"))
    }

    /// What waiting for the next event gave.
    enum Next<T> {
        Event(std::result::Result<T, RecvError>),
        Quiet,
        Stop,
        Revoked,
    }

    /// A keep-alive tick every `events.keepalive_secs`, whether or not
    /// frames flow: a comment among frames costs nothing, and one timer per
    /// subscriber replaces a timer set and cancelled per event.
    fn keepalive(hub: &EventHub) -> tokio::time::Interval {
        let every = Duration::from_secs_f64(hub.settings.keepalive_secs);
        let mut interval = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        interval
    }

    async fn next<T: Clone>(
        rx: &mut broadcast::Receiver<T>,
        place: &Subscription,
        keepalive: &mut tokio::time::Interval,
    ) -> Next<T> {
        tokio::select! {
            _ = place.hub.shutdown.cancelled() => Next::Stop,
            _ = place.identity.revoked() => Next::Revoked,
            _ = keepalive.tick() => Next::Quiet,
            event = rx.recv() => Next::Event(event),
        }
    }

    /// One session's frames; `first` (the latest frame, if any) comes first.
    pub fn session_stream(
        place: Subscription,
        rx: broadcast::Receiver<SessionEvent>,
        session_id: String,
        first: Option<Arc<FrameEvent>>,
    ) -> impl Stream<Item = std::result::Result<Bytes, Infallible>> {
        struct State {
            place: Subscription,
            rx: broadcast::Receiver<SessionEvent>,
            first: Option<Arc<FrameEvent>>,
            session_id: String,
            done: bool,
            keepalive: tokio::time::Interval,
        }
        let keepalive = keepalive(&place.hub);
        let state = State { place, rx, first, session_id, done: false, keepalive };
        futures_util::stream::unfold(state, |mut s| async move {
            if s.done {
                return None;
            }
            if let Some(first) = s.first.take() {
                return Some((Ok(first.sse().clone()), s));
            }
            let hub = s.place.hub.clone();
            let out = match next(&mut s.rx, &s.place, &mut s.keepalive).await {
                Next::Stop => return None,
                Next::Revoked => {
                    s.done = true;
                    revoked_record()
                }
                Next::Quiet => Bytes::from_static(KEEP_ALIVE),
                Next::Event(Ok(SessionEvent::Frame(e))) => e.sse().clone(),
                Next::Event(Ok(SessionEvent::Closed(reason))) => {
                    s.done = true;
                    let data = serde_json::json!({ "session_id": s.session_id, "reason": reason });
                    Bytes::from(format!("event: closed\ndata: {data}\n\n"))
                }
                Next::Event(Err(RecvError::Lagged(n))) => skipped_record(&hub, n),
                Next::Event(Err(RecvError::Closed)) => return None,
            };
            Some((Ok(out), s))
        })
    }

    /// A tenant's fleet: a `snapshot` of every fleet track, then an `update`
    /// for each frame that changed some; a subscriber that falls behind
    /// gets `skipped` and a new `snapshot`.
    pub fn fleet_stream(
        place: Subscription,
        fleet: Arc<crate::service::fleet::FleetHub>,
        tenant: String,
        snapshot: crate::service::fleet::FleetUpdateJson,
        rx: broadcast::Receiver<Arc<crate::service::fleet::FleetUpdate>>,
    ) -> impl Stream<Item = std::result::Result<Bytes, Infallible>> {
        let record = |kind: &str, json: &str| Bytes::from(format!("event: {kind}\ndata: {json}\n\n"));
        let first = record("snapshot", &serde_json::to_string(&snapshot).expect("fleet snapshots serialize"));
        let ticks = keepalive(&place.hub);
        futures_util::stream::unfold(
            (place, rx, ticks, Some(first), false),
            move |(place, mut rx, mut ticks, first, done)| {
                let fleet = fleet.clone();
                let tenant = tenant.clone();
                async move {
                    if done {
                        return None;
                    }
                    if let Some(first) = first {
                        return Some((Ok(first), (place, rx, ticks, None, false)));
                    }
                    let hub = place.hub.clone();
                    let (out, done) = match next(&mut rx, &place, &mut ticks).await {
                        Next::Stop => return None,
                        Next::Revoked => (revoked_record(), true),
                        Next::Quiet => (Bytes::from_static(KEEP_ALIVE), false),
                        Next::Event(Ok(u)) => (record("update", u.json()), false),
                        Next::Event(Err(RecvError::Lagged(n))) => {
                            let mut out = skipped_record(&hub, n).to_vec();
                            // A fuser that gave the tenant up ends its streams.
                            let Ok(snapshot) = fleet.snapshot(&tenant) else { return None };
                            let snapshot = serde_json::to_string(&snapshot).expect("serializes");
                            out.extend_from_slice(&record("snapshot", &snapshot));
                            (Bytes::from(out), false)
                        }
                        Next::Event(Err(RecvError::Closed)) => return None,
                    };
                    Some((Ok(out), (place, rx, ticks, None, done)))
                }
            },
        )
    }

    /// A tenant's session changes, and its frames when asked.
    pub fn tenant_stream(
        place: Subscription,
        receivers: TenantReceivers,
    ) -> impl Stream<Item = std::result::Result<Bytes, Infallible>> {
        let ticks = keepalive(&place.hub);
        futures_util::stream::unfold((place, receivers, ticks, false), |(place, mut r, mut ticks, done)| async move {
            if done {
                return None;
            }
            let hub = place.hub.clone();
            let mut revoked = false;
            let out = loop {
                let frame = async {
                    match r.frames.as_mut() {
                        Some(frames) => frames.recv().await,
                        None => std::future::pending().await,
                    }
                };
                tokio::select! {
                    _ = hub.shutdown.cancelled() => return None,
                    _ = place.identity.revoked() => {
                        revoked = true;
                        break revoked_record();
                    }
                    _ = ticks.tick() => break Bytes::from_static(KEEP_ALIVE),
                    change = r.changes.recv() => match change {
                        Ok(c) => break Bytes::from(format!("event: session\ndata: {}\n\n", c.json())),
                        Err(RecvError::Lagged(n)) => break skipped_record(&hub, n),
                        Err(RecvError::Closed) => return None,
                    },
                    frame = frame => match frame {
                        Ok(e) => break e.sse().clone(),
                        Err(RecvError::Lagged(n)) => break skipped_record(&hub, n),
                        Err(RecvError::Closed) => {
                            r.frames = None;
                            continue;
                        }
                    },
                }
            };
            Some((Ok(out), (place, r, ticks, revoked)))
        })
    }
}
