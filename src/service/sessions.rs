//! The session registry: one tracker per camera stream, keyed by tenant and
//! session id; open / attach / get / list / close / sweep. What a frame does
//! to a session is in `frames`.

use super::auth::Caller;
use super::config::ServiceConfig;
use super::events::{EventHub, SessionEvent, SessionEvents};
use super::metrics::Metrics;
use super::published::FrameEvent;
use crate::detector::{DetectorPool, ImageInput, StreamState};
use crate::map::{CameraInMap, Pose};
use crate::session::{InputKind, SessionInfo, SessionKey, SessionSpec, SessionStatus};
use crate::store::{Checkpoint, Lease, Release, Store, StoredSession};
use crate::tracker::{StepOutput, Tracker};
use crate::{Error, Result};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Counters a restored session carries on with.
#[derive(Default)]
struct SessionCounters {
    frames: u64,
    last_tracker_us: u64,
    camera: Option<CameraInMap>,
    detector_state: Option<Arc<StreamState>>,
}

/// Where a session being inserted comes from.
#[derive(Default)]
struct Origin {
    /// This replica's claim, with persistence.
    lease: Option<Arc<Lease>>,
    /// The checkpoint it was restored from, and the counters it carried.
    resumed_from: Option<u64>,
    counters: SessionCounters,
    opened_by: Option<Quota>,
    /// When the session was first created, as stored (a restored session
    /// keeps it); `None`: now.
    created: Option<SystemTime>,
}

pub(super) struct SessionState {
    pub(super) tracker: Tracker,
    /// Tracker time of the last frame, for a replayed answer. The answer
    /// itself is rebuilt from the tracker (`Tracker::last_output`), so an idle
    /// session holds no copy of it.
    pub(super) last_tracker_us: u64,
    /// Detections given to the tracker at the last frame, for a replay.
    pub(super) last_detections: usize,
    pub(super) frames: u64,
    pub(super) last_active: Instant,
    pub(super) closed: bool,
    /// Frames stepped since the last queued checkpoint.
    pub(super) since_checkpoint: u64,
    /// The camera in the map at the last frame, when it had a pose: the
    /// previous pose for the next frame's ego yaw and camera velocity.
    pub(super) camera: Option<CameraInMap>,
    pub(super) rate: RateMeter,
    /// A stateful detector's state after this session's last detected
    /// frame; committed with the tracker step it fed, so the two never
    /// disagree (and a checkpoint holds both at one frame).
    pub(super) detector_state: Option<Arc<StreamState>>,
}

impl SessionState {
    /// The stored form of this session at its last frame: tracker,
    /// counters, camera and detector state, all at one frame.
    pub(super) fn checkpoint(&self) -> Result<String> {
        Ok(Checkpoint::encode(
            &self.tracker,
            self.frames,
            self.last_tracker_us,
            self.camera.as_ref(),
            self.detector_state.as_deref(),
        )?)
    }
}

/// Frames per second over windows of about two seconds, for listings.
#[derive(Debug, Clone, Copy)]
pub(super) struct RateMeter {
    window_start: Instant,
    in_window: u32,
    last_rate: f64,
}

impl RateMeter {
    const WINDOW: Duration = Duration::from_secs(2);

    fn new() -> Self {
        Self { window_start: Instant::now(), in_window: 0, last_rate: 0.0 }
    }

    pub(super) fn tick(&mut self, now: Instant) {
        self.in_window += 1;
        let elapsed = now.saturating_duration_since(self.window_start);
        if elapsed >= Self::WINDOW {
            self.last_rate = self.in_window as f64 / elapsed.as_secs_f64();
            self.window_start = now;
            self.in_window = 0;
        }
    }

    /// The last full window's rate; a session that stopped reads 0 after
    /// two windows without a frame.
    fn rate(&self, now: Instant) -> f64 {
        let elapsed = now.saturating_duration_since(self.window_start);
        if elapsed >= Self::WINDOW * 2 {
            return 0.0;
        }
        if self.last_rate == 0.0 && elapsed.as_secs_f64() > 0.2 {
            return self.in_window as f64 / elapsed.as_secs_f64();
        }
        self.last_rate
    }
}

/// The latest image of a watched session fed images.
pub struct LastImage {
    pub frame: u64,
    pub image: ImageInput,
}

/// Who opens a session, for the identity's `max_sessions`.
pub(super) struct Quota {
    pub identity: Arc<str>,
    pub max_sessions: Option<usize>,
}

pub struct Session {
    key: SessionKey,
    spec: SessionSpec,
    /// When it was opened on this replica (the bus's message ids).
    created: SystemTime,
    /// When it was first created, across restarts and takeovers.
    first_created: SystemTime,
    state: Mutex<SessionState>,
    /// Streams attached now; an attached session is never evicted.
    streams: AtomicUsize,
    /// The kind of the last frame (an `InputKind` as u8), so that a session
    /// declared for detections and fed images says so.
    last_input: AtomicU8,
    /// This replica's claim, when persistence is on.
    lease: Option<Arc<Lease>>,
    /// The checkpoint frame this session was restored from.
    resumed_from: Option<u64>,
    /// Whether an HTTP frame answer has told the caller `resumed_from` yet:
    /// the first answer after a resume carries it, as the first answer of a
    /// gRPC stream does.
    resume_reported: AtomicBool,
    /// The identity that opened it here, for `max_sessions`.
    opened_by: Option<Arc<str>>,
    /// Held by an image frame from its order check through detection to
    /// its tracker step, so that a session's frames reach the tracker in
    /// order while other sessions' frames share the detector.
    frame_gate: tokio::sync::Mutex<()>,
    /// Its subscribers' ring (made on the first).
    events: SessionEvents,
    last_image: Mutex<Option<LastImage>>,
    /// Server time of the last frame, µs.
    latency_us: AtomicU64,
    /// This session object's sequence for a stateful detector: unique for
    /// the process, so a closed and reopened id is a new sequence.
    sequence: u64,
}

/// The next [`Session::sequence`].
static NEXT_SEQUENCE: AtomicU64 = AtomicU64::new(1);

fn unix_secs(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

impl Session {
    /// Its tenant and id.
    pub fn key(&self) -> &SessionKey {
        &self.key
    }

    /// What it was opened with (defaults filled in).
    pub fn spec(&self) -> &SessionSpec {
        &self.spec
    }

    /// When it was opened on this replica (the bus's message ids).
    pub fn created(&self) -> SystemTime {
        self.created
    }

    /// When it was first created, across restarts and takeovers.
    pub fn first_created(&self) -> SystemTime {
        self.first_created
    }

    /// The checkpoint frame it was restored from, if it was.
    pub fn resumed_from(&self) -> Option<u64> {
        self.resumed_from
    }

    /// Its tracker and counters, for the frame path.
    pub(super) fn state(&self) -> &Mutex<SessionState> {
        &self.state
    }

    /// This replica's claim, when persistence is on.
    pub(super) fn lease(&self) -> Option<&Arc<Lease>> {
        self.lease.as_ref()
    }

    /// Held by an image frame from its order check to its tracker step.
    pub(super) fn frame_gate(&self) -> &tokio::sync::Mutex<()> {
        &self.frame_gate
    }

    /// Its subscribers' ring.
    pub(super) fn events(&self) -> &SessionEvents {
        &self.events
    }

    /// Its sequence for a stateful detector (unique in the process).
    pub(super) fn sequence(&self) -> u64 {
        self.sequence
    }
    pub fn info(&self) -> SessionInfo {
        let state = self.state.lock().expect("session lock");
        SessionInfo {
            tenant: self.key.tenant.clone(),
            session_id: self.key.id.clone(),
            spec: self.spec.clone(),
            status: SessionStatus::Active,
            input: self.input(),
            last_frame: state.tracker.last_frame(),
            frames: state.frames,
            live_tracks: state.tracker.tracks().count(),
            created_unix: unix_secs(self.first_created),
            idle_seconds: state.last_active.elapsed().as_secs_f64(),
            resumed_from_frame: self.resumed_from,
            pose: state.camera.map(|c| c.pose),
            frame_rate: state.rate.rate(Instant::now()),
            latency_us: self.latency_us.load(Ordering::Relaxed),
            fleet_rejected: Default::default(),
        }
    }

    pub(super) fn note_latency(&self, us: u64) {
        self.latency_us.store(us, Ordering::Relaxed);
    }

    pub(super) fn keep_image(&self, frame: u64, image: ImageInput) {
        *self.last_image.lock().expect("image lock") = Some(LastImage { frame, image });
    }

    /// The latest image kept for `/image`, if any.
    pub fn last_image(&self) -> Option<(u64, ImageInput)> {
        self.last_image.lock().expect("image lock").as_ref().map(|l| (l.frame, l.image.clone()))
    }

    /// A frame event of this session.
    pub(super) fn frame_event(
        &self,
        step: Arc<StepOutput>,
        timings: super::wire::frame::Timings,
        pose: Option<Pose>,
        has_image: bool,
    ) -> FrameEvent {
        FrameEvent::new(
            self.key.tenant.as_str().into(),
            self.key.id.clone(),
            super::events::unix_ms(self.created),
            step,
            timings,
            pose,
            has_image,
            (self.spec.width, self.spec.height),
        )
    }

    /// The session's latest frame as an event, for a new subscriber.
    pub fn latest_event(&self) -> Option<Arc<FrameEvent>> {
        let state = self.state.lock().expect("session lock");
        let step = last_answer(self, &state)?;
        let has_image = self.last_image.lock().expect("image lock").as_ref().is_some_and(|l| l.frame == step.frame);
        let timings = super::wire::frame::Timings { tracker_us: state.last_tracker_us, ..Default::default() };
        let pose = state.camera.map(|c| c.pose);
        drop(state);
        Some(Arc::new(self.frame_event(Arc::new(step), timings, pose, has_image)))
    }

    /// A subscriber to this session's frames.
    pub fn subscribe(
        &self,
        hub: &Arc<EventHub>,
        caller: &super::auth::Caller,
    ) -> Result<(super::events::Subscription, tokio::sync::broadcast::Receiver<SessionEvent>)> {
        hub.subscribe_session(&self.events, caller)
    }

    /// The kind of frames the session was fed last, or its declared kind.
    pub fn input(&self) -> InputKind {
        match self.last_input.load(Ordering::Relaxed) {
            1 => InputKind::Detections,
            2 => InputKind::Images,
            _ => self.spec.input,
        }
    }

    pub(super) fn note_input(&self, kind: InputKind) {
        let code = match kind {
            InputKind::Detections => 1,
            InputKind::Images => 2,
        };
        self.last_input.store(code, Ordering::Relaxed);
    }

    /// The checkpoint frame to report with an HTTP frame answer: the
    /// first answer after a resume carries it, later ones do not.
    pub fn report_resume_once(&self) -> Option<u64> {
        self.resumed_from.filter(|_| !self.resume_reported.swap(true, Ordering::Relaxed))
    }

    /// Counts a stream as attached until the guard drops.
    pub fn attach(self: &Arc<Self>) -> StreamAttachment {
        self.streams.fetch_add(1, Ordering::SeqCst);
        StreamAttachment(self.clone())
    }
}

fn stored_info(s: &StoredSession) -> SessionInfo {
    let spec = s.spec.clone().unwrap_or_else(SessionSpec::unspecified);
    SessionInfo {
        tenant: s.key.tenant.clone(),
        session_id: s.key.id.clone(),
        input: spec.input,
        spec,
        status: SessionStatus::Stored,
        last_frame: s.last_frame,
        frames: s.frames,
        live_tracks: 0,
        created_unix: s.created_ms as f64 / 1000.0,
        idle_seconds: 0.0,
        resumed_from_frame: None,
        pose: None,
        frame_rate: 0.0,
        latency_us: 0,
        fleet_rejected: Default::default(),
    }
}

pub struct StreamAttachment(Arc<Session>);

impl Drop for StreamAttachment {
    fn drop(&mut self) {
        self.0.streams.fetch_sub(1, Ordering::SeqCst);
        if let Ok(mut s) = self.0.state.lock() {
            s.last_active = Instant::now();
        }
    }
}

pub struct SessionManager {
    sessions: RwLock<HashMap<SessionKey, Arc<Session>>>,
    pub(super) config: ServiceConfig,
    pub(super) metrics: Arc<Metrics>,
    draining: AtomicBool,
    pub(super) inflight: AtomicUsize,
    /// `limits.decode_memory_bytes`, shared by every image frame in flight.
    pub(super) decode_budget: super::decode_budget::DecodeBudget,
    pub(super) store: Option<Arc<Store>>,
    /// Held from the memory check to the insert of a claimed session: a
    /// second claim of the same session would make the first one's epoch stale.
    attach_lock: tokio::sync::Mutex<()>,
    pub(super) detector: DetectorState,
    pub(super) events: Arc<EventHub>,
    /// Each tenant's fleet fuser (`[fleet] enabled`).
    pub(super) fleet: Option<Arc<super::fleet::FleetHub>>,
    /// False in a fuser process, which opens no session.
    tracks_sessions: bool,
}

/// The detector as the sessions see it.
pub enum DetectorState {
    /// No model configured.
    Off,
    Running(Arc<DetectorPool>),
    /// Configured but could not be loaded (`detector.required = false`).
    Failed(String),
}

impl SessionManager {
    pub fn new(config: ServiceConfig, metrics: Arc<Metrics>) -> Self {
        Self {
            sessions: RwLock::new(HashMap::new()),
            draining: AtomicBool::new(false),
            inflight: AtomicUsize::new(0),
            decode_budget: super::decode_budget::DecodeBudget::new(&config.limits),
            store: None,
            attach_lock: tokio::sync::Mutex::new(()),
            detector: DetectorState::Off,
            events: Arc::new(EventHub::new(config.events.clone(), metrics.clone())),
            fleet: config.fleet.enabled.then(|| {
                Arc::new(super::fleet::FleetHub::new(config.fleet.clone(), metrics.clone(), config.events.buffer))
            }),
            tracks_sessions: true,
            config,
            metrics,
        }
    }

    /// The same manager with its event hub (the bus set) replaced.
    pub fn with_events(self, events: Arc<EventHub>) -> Self {
        Self { events, ..self }
    }

    pub fn events(&self) -> &Arc<EventHub> {
        &self.events
    }

    /// The same manager, refusing every session when `tracks` is false (a
    /// fuser process's doors).
    pub fn tracking_sessions(self, tracks: bool) -> Self {
        Self { tracks_sessions: tracks, ..self }
    }

    /// The same manager with its fleet hub (the bus set) replaced.
    pub fn with_fleet(self, fleet: Option<Arc<super::fleet::FleetHub>>) -> Self {
        Self { fleet, ..self }
    }

    /// Each tenant's fleet, when `[fleet] enabled`.
    pub fn fleet(&self) -> Option<&Arc<super::fleet::FleetHub>> {
        self.fleet.as_ref()
    }

    /// The fleet hub, or the error the fleet doors answer without one.
    pub fn fleet_or_refuse(&self) -> Result<&Arc<super::fleet::FleetHub>> {
        self.fleet.as_ref().ok_or_else(|| {
            Error::FailedPrecondition("fleet fusion is off on this server ([fleet] enabled = false)".into())
        })
    }

    /// A session's description with what the fleet refused of it.
    fn with_fleet_rejections(&self, mut info: SessionInfo) -> SessionInfo {
        if let Some(fleet) = &self.fleet {
            info.fleet_rejected = fleet.rejections(&info.tenant, &info.session_id);
        }
        info
    }

    /// The same manager with image frames served by `detector`.
    pub fn with_detector(self, detector: DetectorState) -> Self {
        Self { detector, ..self }
    }

    pub fn detector(&self) -> &DetectorState {
        &self.detector
    }

    /// A manager whose sessions are persisted in `store`.
    pub fn with_store(config: ServiceConfig, metrics: Arc<Metrics>, store: Option<Arc<Store>>) -> Self {
        Self { store, ..Self::new(config, metrics) }
    }

    pub fn store(&self) -> Option<&Arc<Store>> {
        self.store.as_ref()
    }

    pub fn config(&self) -> &ServiceConfig {
        &self.config
    }

    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }

    pub fn start_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    pub fn len(&self) -> usize {
        self.sessions.read().expect("sessions lock").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Creates the session, or attaches to the live one with that key. A
    /// spec that names a different geometry than the live session's is
    /// refused; zeros mean "whatever the session has".
    pub fn open(&self, key: SessionKey, spec: SessionSpec) -> Result<(Arc<Session>, bool)> {
        self.open_by(None, key, spec)
    }

    /// `open`, recording who opened it.
    fn open_by(
        &self,
        opened_by: Option<Quota>,
        key: SessionKey,
        requested: SessionSpec,
    ) -> Result<(Arc<Session>, bool)> {
        if let Some(live) = self.live(&key, &requested)? {
            return Ok((live, true));
        }
        let spec = requested.with_defaults();
        let tracker = spec.tracker()?;
        self.insert(key, spec, tracker, Origin { opened_by, ..Default::default() })
    }

    /// Like `open`, and with persistence on: a session not in memory is
    /// claimed from the store and restored from its latest checkpoint. A
    /// spec that cannot make a session is refused before anything is
    /// written; it may still attach to a stored session (width 0: "whatever
    /// it has"). On behalf of a caller: its `max_sessions` holds, and
    /// the audit trail gets a line with its identity and tenant.
    pub async fn attach_for(
        &self,
        caller: &Caller,
        key: SessionKey,
        spec: SessionSpec,
    ) -> Result<(Arc<Session>, bool)> {
        let identity = &caller.identity;
        let quota = Quota { identity: identity.name.as_str().into(), max_sessions: identity.limits.max_sessions };
        let (session, attached, taken_from) = self.attach_by(Some(quota), key, spec).await?;
        tracing::info!(target: "audit", event = "session_open", identity = %identity.name, tenant = %session.key.tenant,
            session = %session.key.id, attached, resumed_from = session.resumed_from,
            taken_over_from = taken_from.as_deref(), "session opened");
        if let Some(previous) = &taken_from {
            self.metrics.sessions_taken_over.inc();
            tracing::warn!(target: "audit", event = "session_takeover", identity = %identity.name,
                tenant = %session.key.tenant, session = %session.key.id, from = %previous,
                "session taken over from a replica whose lease had expired");
        }
        Ok((session, attached))
    }

    /// Closes a session on behalf of a caller, with its audit line.
    pub async fn close_for(&self, caller: &Caller, key: &SessionKey, purge: bool) -> Result<()> {
        self.close(key, purge).await?;
        tracing::info!(target: "audit", event = "session_close", identity = %caller.identity.name,
            tenant = %key.tenant, session = %key.id, purge, "session closed");
        Ok(())
    }

    /// Attach, with who opens it; also returns the replica a claim took the
    /// session over from.
    async fn attach_by(
        &self,
        opened_by: Option<Quota>,
        key: SessionKey,
        requested: SessionSpec,
    ) -> Result<(Arc<Session>, bool, Option<String>)> {
        let Some(store) = self.store.clone() else {
            return self.open_by(opened_by, key, requested).map(|(s, attached)| (s, attached, None));
        };
        if let Some(live) = self.live(&key, &requested)? {
            return Ok((live, true, None));
        }
        let spec = requested.clone().with_defaults();
        let fresh = spec.tracker();
        // Every new session of the store path is inserted under this lock,
        // so the quotas checked here still hold at the insert: the check
        // and the claim are one step, and nothing is claimed in the store
        // that the quotas then refuse.
        let _one_claim_at_a_time = self.attach_lock.lock().await;
        if let Some(live) = self.live(&key, &requested)? {
            return Ok((live, true, None));
        }
        self.check_capacity(&self.sessions.read().expect("sessions lock"), &key, opened_by.as_ref())?;
        let claim = match store.claim(&key, &spec, &requested, fresh.is_ok()).await {
            Ok(claim) => claim,
            // Nothing to attach to, and the spec cannot create a session: its
            // own error says why.
            Err(cylindtrack_store::Error::NotFound(_)) if fresh.is_err() => {
                return Err(fresh.expect_err("checked").into());
            }
            Err(e) => return Err(e.into()),
        };
        let (tracker, resumed, counters) = match claim.restored {
            Some((frame, c)) => (
                c.tracker,
                Some(frame),
                SessionCounters {
                    frames: c.frames,
                    last_tracker_us: c.last_tracker_us,
                    camera: c.camera,
                    detector_state: c.detector_state.map(Arc::new),
                },
            ),
            None if claim.spec == spec => (fresh?, None, SessionCounters::default()),
            None => (claim.spec.tracker()?, None, SessionCounters::default()),
        };
        let (s, attached) = self.insert(
            key,
            claim.spec,
            tracker,
            Origin {
                lease: Some(claim.lease),
                resumed_from: resumed,
                counters,
                opened_by,
                created: u64::try_from(claim.created_ms).ok().map(|ms| UNIX_EPOCH + Duration::from_millis(ms)),
            },
        )?;
        Ok((s, attached, claim.taken_from))
    }

    /// The capacity rules for a new session `key` opened by `opener`: the
    /// service's `max_sessions`, the tenant's share and the identity's
    /// `max_sessions`. Called with the registry locked, so that the check
    /// and the insert are one step.
    fn check_capacity(
        &self,
        sessions: &HashMap<SessionKey, Arc<Session>>,
        key: &SessionKey,
        opener: Option<&Quota>,
    ) -> Result<()> {
        let l = &self.config.limits;
        let refuse = |scope: &str, why: String| {
            self.metrics.quota_refusals.with_label_values(&["sessions", scope]).inc();
            Err(Error::ResourceExhausted(why))
        };
        if let Some(Quota { identity, max_sessions: Some(max) }) = opener {
            let held = sessions.values().filter(|s| s.opened_by.as_deref() == Some(&**identity)).count();
            if held >= *max {
                return refuse(
                    "identity",
                    format!("identity {identity:?} holds {held} sessions; its max_sessions is {max}"),
                );
            }
        }
        let tenant_max = l.tenant_max_sessions.get(&key.tenant).copied().or(l.max_sessions_per_tenant);
        if let Some(max) = tenant_max {
            let held = sessions.keys().filter(|k| k.tenant == key.tenant).count();
            if held >= max {
                return refuse(
                    "tenant",
                    format!(
                        "tenant {:?} holds {held} sessions; its share (limits.max_sessions_per_tenant or limits.tenant_max_sessions) is {max}",
                        key.tenant
                    ),
                );
            }
        }
        if sessions.len() >= l.max_sessions {
            return refuse("service", format!("limits.max_sessions ({}) reached", l.max_sessions));
        }
        Ok(())
    }

    /// The live session with this key, checked against the request as sent.
    fn live(&self, key: &SessionKey, requested: &SessionSpec) -> Result<Option<Arc<Session>>> {
        if self.is_draining() {
            return Err(Error::Unavailable("the server is draining and accepts no new sessions".into()));
        }
        if let Some(existing) = self.sessions.read().expect("sessions lock").get(key) {
            existing.spec.check_attach(&key.id, requested)?;
            return Ok(Some(existing.clone()));
        }
        Ok(None)
    }

    fn insert(
        &self,
        key: SessionKey,
        spec: SessionSpec,
        tracker: Tracker,
        origin: Origin,
    ) -> Result<(Arc<Session>, bool)> {
        let Origin { lease, resumed_from, counters, opened_by, created } = origin;
        if !self.tracks_sessions {
            return Err(Error::FailedPrecondition(
                "this process is a fleet fuser (cylindtrack fuse) and tracks no sessions: send frames to \
                 cylindtrack serve"
                    .into(),
            ));
        }
        let mut sessions = self.sessions.write().expect("sessions lock");
        if let Some(existing) = sessions.get(&key) {
            return Ok((existing.clone(), true));
        }
        self.check_capacity(&sessions, &key, opened_by.as_ref())?;
        let opened_by = opened_by.map(|q| q.identity);
        let session = Arc::new(Session {
            key: key.clone(),
            spec,
            created: SystemTime::now(),
            first_created: created.unwrap_or_else(SystemTime::now),
            state: Mutex::new(SessionState {
                tracker,
                last_tracker_us: counters.last_tracker_us,
                last_detections: 0,
                frames: counters.frames,
                last_active: Instant::now(),
                closed: false,
                since_checkpoint: 0,
                camera: counters.camera,
                rate: RateMeter::new(),
                detector_state: counters.detector_state,
            }),
            streams: AtomicUsize::new(0),
            last_input: AtomicU8::new(0),
            lease,
            resumed_from,
            resume_reported: AtomicBool::new(false),
            opened_by,
            frame_gate: tokio::sync::Mutex::new(()),
            events: SessionEvents::default(),
            last_image: Mutex::new(None),
            latency_us: AtomicU64::new(0),
            sequence: NEXT_SEQUENCE.fetch_add(1, Ordering::Relaxed),
        });
        sessions.insert(key.clone(), session.clone());
        self.metrics.active_sessions.set(sessions.len() as i64);
        drop(sessions);
        self.events.session_changed("opened", &key.tenant, &key.id);
        Ok((session, false))
    }

    /// The live session (frames go to live sessions only).
    pub fn get(&self, key: &SessionKey) -> Result<Arc<Session>> {
        self.sessions.read().expect("sessions lock").get(key).cloned().ok_or_else(|| not_found(key))
    }

    /// The live session for a frame; a session that is only stored (after a
    /// restart, an eviction, or on another replica whose lease ran out) is
    /// attached on this first use as it is, exactly as an attach that leaves
    /// everything out would, with the caller's quotas and audit line.
    pub async fn live_or_stored(&self, caller: &Caller, key: &SessionKey) -> Result<Arc<Session>> {
        if let Ok(live) = self.get(key) {
            return Ok(live);
        }
        let Some(store) = &self.store else { return Err(not_found(key)) };
        if store.stored_session(key).await?.is_none() {
            return Err(not_found(key));
        }
        self.attach_for(caller, key.clone(), SessionSpec::unspecified()).await.map(|(session, _)| session)
    }

    /// The live session for a reader (an event stream), which does not
    /// attach: a stored one is named as such, with the way to attach it.
    pub async fn live_or_hint(&self, key: &SessionKey) -> Result<Arc<Session>> {
        if let Ok(live) = self.get(key) {
            return Ok(live);
        }
        match &self.store {
            Some(store) if store.stored_session(key).await?.is_some() => Err(Error::NotFound(format!(
                "session {:?} is stored, not live on this replica: attach it first (CreateSession or POST \
                 /v1/sessions with its id) or send it a frame",
                key.id
            ))),
            _ => Err(not_found(key)),
        }
    }

    /// A session in memory here or in the store.
    pub async fn info(&self, key: &SessionKey) -> Result<SessionInfo> {
        if let Ok(live) = self.get(key) {
            return Ok(self.with_fleet_rejections(live.info()));
        }
        let Some(store) = &self.store else { return Err(not_found(key)) };
        match store.stored_session(key).await? {
            Some(stored) => Ok(stored_info(&stored)),
            None => Err(not_found(key)),
        }
    }

    /// The tenant's sessions, in memory here and in the store, by id.
    pub async fn list(&self, tenant: &str) -> Result<Vec<SessionInfo>> {
        let live: Vec<Arc<Session>> =
            self.sessions.read().expect("sessions lock").values().filter(|s| s.key.tenant == tenant).cloned().collect();
        let mut infos: Vec<SessionInfo> = live.iter().map(|s| self.with_fleet_rejections(s.info())).collect();
        if let Some(store) = &self.store {
            let held: std::collections::HashSet<&str> = live.iter().map(|s| s.key.id.as_str()).collect();
            let stored = store.list_sessions(tenant).await?;
            infos.extend(stored.iter().filter(|s| !held.contains(s.key.id.as_str())).map(stored_info));
        }
        infos.sort_by(|a, b| a.session_id.cmp(&b.session_id));
        Ok(infos)
    }

    /// Closes a session, in memory or only in the store. Its history stays
    /// readable until the id is reopened; `purge` deletes its stored rows.
    pub async fn close(&self, key: &SessionKey, purge: bool) -> Result<()> {
        let removed = {
            let mut sessions = self.sessions.write().expect("sessions lock");
            let s = sessions.remove(key);
            self.metrics.active_sessions.set(sessions.len() as i64);
            s
        };
        match (removed, &self.store) {
            (Some(session), store) => {
                {
                    let mut state = session.state.lock().expect("session lock");
                    state.closed = true;
                    self.final_checkpoint(&session, &state, "close", Release::Closed);
                }
                self.gone(&session, "closed");
                // The close's checkpoint and release land before the answer,
                // so that a listing right after it does not show the session
                // as stored (a purge waits for them itself).
                match (store, purge) {
                    (Some(store), true) => store.close_stored(key, true).await?,
                    (Some(store), false) => store.wait_for_pending_checkpoint(key).await,
                    (None, _) => {}
                }
                Ok(())
            }
            (None, Some(store)) => Ok(store.close_stored(key, purge).await?),
            (None, None) => Err(not_found(key)),
        }
    }

    /// Takes a session whose lease was lost out of memory, so that the next
    /// attach claims it anew.
    pub(super) fn forget_lost(&self, session: &Session) {
        let mut sessions = self.sessions.write().expect("sessions lock");
        if sessions.get(&session.key).is_some_and(|s| std::ptr::eq(Arc::as_ptr(s), session)) {
            sessions.remove(&session.key);
            self.metrics.active_sessions.set(sessions.len() as i64);
            drop(sessions);
            self.gone(session, "lost");
        }
    }

    /// A session left this replica: its subscribers' streams end, the
    /// tenant stream and the bus hear why.
    fn gone(&self, session: &Session, reason: &'static str) {
        if let Some(fleet) = &self.fleet {
            fleet.close_session(&session.key.tenant, &session.key.id);
        }
        session.events.send(SessionEvent::Closed(reason));
        self.events.session_changed(reason, &session.key.tenant, &session.key.id);
    }

    /// Queues a session's last checkpoint and the release of its lease.
    fn final_checkpoint(&self, session: &Session, state: &SessionState, reason: &'static str, release: Release) {
        let (Some(store), Some(lease)) = (&self.store, &session.lease) else { return };
        if lease.is_lost() {
            return;
        }
        match state.tracker.last_frame() {
            Some(frame) => match state.checkpoint() {
                Ok(encoded) => store.checkpoint(lease, frame, state.frames, Some(encoded), reason, Some(release)),
                Err(e) => tracing::warn!(session = %session.key.id, error = %e, "no final checkpoint"),
            },
            None => store.checkpoint(lease, 0, 0, None, reason, Some(release)),
        }
    }

    /// Checkpoints every session and gives up their leases (drain).
    pub fn checkpoint_all(&self) {
        let sessions: Vec<Arc<Session>> = self.sessions.read().expect("sessions lock").values().cloned().collect();
        for s in sessions {
            let state = s.state.lock().expect("session lock");
            self.final_checkpoint(&s, &state, "drain", Release::Drained);
        }
    }

    /// Evicts sessions idle for longer than the configured time and not
    /// attached to a stream. Returns how many went.
    pub fn sweep_idle(&self) -> usize {
        let limit = Duration::from_secs_f64(self.config.sessions.idle_timeout_secs);
        let mut sessions = self.sessions.write().expect("sessions lock");
        let before = sessions.len();
        let mut evicted_now = Vec::new();
        sessions.retain(|_, s| {
            let keep = s.streams.load(Ordering::SeqCst) > 0
                || s.state.lock().map(|st| st.last_active.elapsed() < limit).unwrap_or(true);
            if !keep {
                if let Ok(st) = s.state.lock() {
                    // An evicted session is restored from this on its next attach.
                    self.final_checkpoint(s, &st, "evict", Release::Evicted);
                }
                evicted_now.push(s.clone());
            }
            keep
        });
        let evicted = before - sessions.len();
        self.metrics.active_sessions.set(sessions.len() as i64);
        self.metrics.sessions_evicted.inc_by(evicted as u64);
        drop(sessions);
        for s in evicted_now {
            self.gone(&s, "evicted");
        }
        self.compact_idle_for(limit / 10);
        evicted
    }

    /// Sessions without a frame for `idle` give back their spare capacity.
    fn compact_idle_for(&self, idle: Duration) {
        for s in self.sessions.read().expect("sessions lock").values() {
            if let Ok(mut st) = s.state.try_lock()
                && st.last_active.elapsed() >= idle
            {
                st.tracker.shrink_to_fit();
            }
        }
    }

    /// Compacts every session now (benchmarks, and before a memory report).
    pub fn compact_idle(&self) {
        self.compact_idle_for(Duration::ZERO);
    }

    /// Stored history, frames `from..=to` (`to` absent: no bound), a page of
    /// at most `limit` frames (0: 1000) and where the next page starts.
    pub async fn history(
        &self,
        key: &SessionKey,
        from: u64,
        to: Option<u64>,
        limit: u32,
    ) -> Result<(Vec<crate::store::history::HistoryFrame>, Option<u64>)> {
        let Some(store) = &self.store else {
            return Err(Error::FailedPrecondition(
                "persistence is off (store.url = \"none\"): this server keeps no track history".into(),
            ));
        };
        let to = to.unwrap_or(u64::MAX);
        if from > to {
            return Err(Error::invalid("from_frame", format!("{from} is above to_frame ({to})")));
        }
        let limit = match limit {
            0 => 1000,
            l if l > 10_000 => return Err(Error::invalid("limit", format!("{l} is above the maximum of 10000"))),
            l => l,
        };
        let mut frames = store.history(key, from, to, limit + 1).await?;
        if frames.is_empty() && !store.session_exists(key).await? {
            return Err(not_found(key));
        }
        let next = (frames.len() > limit as usize).then(|| frames.pop().map(|f| f.frame_index)).flatten();
        Ok((frames, next))
    }
}

fn not_found(key: &SessionKey) -> Error {
    Error::NotFound(format!("no session {:?}", key.id))
}

/// The session's last answer, rebuilt from the tracker and the camera's
/// place at that frame (an idle session holds no copy of it).
pub(super) fn last_answer(session: &Session, state: &SessionState) -> Option<StepOutput> {
    let mut step = state.tracker.last_output()?;
    if let Some(camera) = &state.camera {
        camera.place_all(&mut step, session.spec.fps);
    }
    Some(step)
}
