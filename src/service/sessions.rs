//! Sessions: one tracker per camera stream, keyed by tenant and session id,
//! with the frame-index rules both front doors share.

use super::config::ServiceConfig;
use super::metrics::Metrics;
use crate::detector::{DetectorPool, ImageInput};
use crate::geometry::ErpFrame;
use crate::store::{Checkpoint, Durability, Lease, Release, Store};
use crate::tracker::{Detection, StepOutput, Tracker, TrackerConfig};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant, SystemTime};

/// Sessions are keyed by tenant and id so that per-tenant API keys can come
/// later without changing the API.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SessionKey {
    pub tenant: String,
    pub id: String,
}

impl SessionKey {
    pub fn new(tenant: &str, id: &str) -> Result<Self> {
        if id.is_empty() || id.len() > 256 || id.chars().any(char::is_control) {
            return Err(Error::invalid("session_id", "must be 1-256 characters without control characters"));
        }
        Ok(Self { tenant: tenant.to_string(), id: id.to_string() })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    #[default]
    Detections,
    Images,
}

/// What a client asks for when it opens a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionSpec {
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    pub preset: String,
    pub settings: BTreeMap<String, String>,
    pub input: InputKind,
}

impl SessionSpec {
    /// The defaults a client may leave out (fps 0 means 30, no preset means
    /// `cylindtrack`), filled in once at the edge so every reader of a stored
    /// spec sees the values the tracker runs with.
    pub fn with_defaults(mut self) -> Self {
        if self.fps == 0.0 {
            self.fps = 30.0;
        }
        if self.preset.is_empty() {
            self.preset = "cylindtrack".into();
        }
        self
    }

    fn tracker(&self) -> Result<Tracker> {
        if self.width == 0 {
            return Err(Error::invalid("width", "must be > 0 to create a session"));
        }
        if self.height == 0 {
            return Err(Error::invalid("height", "must be > 0 to create a session"));
        }
        let overrides: Vec<String> = self.settings.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let config = TrackerConfig::named(&self.preset)?.with_overrides(overrides.iter().map(String::as_str))?;
        Tracker::new(config, ErpFrame::new(self.width as f64, self.height as f64)?, self.fps)
    }
}

/// A frame as both front doors hand it over.
#[derive(Debug, Clone)]
pub struct FrameInput {
    pub frame_index: u64,
    pub ego_yaw: Option<f64>,
    pub payload: FramePayload,
}

#[derive(Debug, Clone)]
pub enum FramePayload {
    Detections(Vec<Detection>),
    /// An encoded or raw image, for the detector pool.
    Image(ImageInput),
}

/// Where an image frame's time went in the detector.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorTiming {
    pub preprocess_us: u64,
    pub queue_us: u64,
    pub inference_us: u64,
    pub batch_size: usize,
    pub detections: usize,
}

#[derive(Debug, Clone)]
pub struct FrameResult {
    pub step: Arc<StepOutput>,
    pub tracker_us: u64,
    /// The answer to a retry of the last frame, from the cache.
    pub replayed: bool,
    /// The store's sequence number of this frame's history row, when
    /// `durability = "sync"` asks the response to wait for it.
    pub sync_seq: Option<u64>,
    /// Image frames: the detector's part.
    pub detector: Option<DetectorTiming>,
}

/// Counters a restored session carries on with.
#[derive(Default)]
struct SessionCounters {
    frames: u64,
    last_tracker_us: u64,
}

struct SessionState {
    tracker: Tracker,
    /// Tracker time of the last frame, for a replayed answer. The answer
    /// itself is rebuilt from the tracker (`Tracker::last_output`), so an idle
    /// session holds no copy of it.
    last_tracker_us: u64,
    frames: u64,
    last_active: Instant,
    closed: bool,
    /// Frames stepped since the last queued checkpoint.
    since_checkpoint: u64,
}

pub struct Session {
    pub key: SessionKey,
    pub spec: SessionSpec,
    pub created: SystemTime,
    state: Mutex<SessionState>,
    /// Streams attached now; an attached session is never evicted.
    streams: AtomicUsize,
    /// This replica's claim, when persistence is on.
    lease: Option<Arc<Lease>>,
    /// The checkpoint frame this session was restored from.
    pub resumed_from: Option<u64>,
    /// Held by an image frame from its order check through detection to
    /// its tracker step, so that a session's frames reach the tracker in
    /// order while other sessions' frames share the detector.
    frame_gate: tokio::sync::Mutex<()>,
}

/// A snapshot of a session for listings.
#[derive(Debug, Clone, Serialize)]
pub struct SessionInfo {
    pub tenant: String,
    pub session_id: String,
    pub spec: SessionSpec,
    pub last_frame: Option<u64>,
    pub frames: u64,
    pub live_tracks: usize,
    pub created_unix: f64,
    pub idle_seconds: f64,
    pub resumed_from_frame: Option<u64>,
}

impl Session {
    pub fn info(&self) -> SessionInfo {
        let state = self.state.lock().expect("session lock");
        SessionInfo {
            tenant: self.key.tenant.clone(),
            session_id: self.key.id.clone(),
            spec: self.spec.clone(),
            last_frame: state.tracker.last_frame(),
            frames: state.frames,
            live_tracks: state.tracker.tracks().count(),
            created_unix: self.created.duration_since(SystemTime::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0),
            idle_seconds: state.last_active.elapsed().as_secs_f64(),
            resumed_from_frame: self.resumed_from,
        }
    }

    /// Counts a stream as attached until the guard drops.
    pub fn attach(self: &Arc<Self>) -> StreamAttachment {
        self.streams.fetch_add(1, Ordering::SeqCst);
        StreamAttachment(self.clone())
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
    config: ServiceConfig,
    metrics: Arc<Metrics>,
    draining: AtomicBool,
    inflight: AtomicUsize,
    store: Option<Arc<Store>>,
    /// Held from the memory check to the insert of a claimed session: a
    /// second claim of the same session would make the first one's epoch stale.
    attach_lock: tokio::sync::Mutex<()>,
    detector: DetectorState,
}

/// What the detector stage made of an image frame.
enum ImageStep {
    Detected(crate::detector::Detected),
    Replayed(Box<FrameResult>),
}

/// The detector as the sessions see it.
pub enum DetectorState {
    /// No model configured.
    Off,
    Running(Arc<DetectorPool>),
    /// Configured but could not be loaded (`detector.required = false`).
    Failed(String),
}

/// Holds one slot of the in-flight frame limit.
struct InflightSlot<'a>(&'a SessionManager);

impl Drop for InflightSlot<'_> {
    fn drop(&mut self) {
        self.0.inflight.fetch_sub(1, Ordering::SeqCst);
        self.0.metrics.inflight_frames.dec();
    }
}

impl SessionManager {
    pub fn new(config: ServiceConfig, metrics: Arc<Metrics>) -> Self {
        Self {
            sessions: RwLock::new(HashMap::new()),
            config,
            metrics,
            draining: AtomicBool::new(false),
            inflight: AtomicUsize::new(0),
            store: None,
            attach_lock: tokio::sync::Mutex::new(()),
            detector: DetectorState::Off,
        }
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
        if let Some(live) = self.live(&key, &spec)? {
            return Ok((live, true));
        }
        let tracker = spec.tracker()?;
        self.insert(key, spec, tracker, None, None, SessionCounters::default())
    }

    /// Like `open`, and with persistence on: a session not in memory is
    /// claimed from the store and restored from its latest checkpoint.
    pub async fn attach(&self, key: SessionKey, spec: SessionSpec) -> Result<(Arc<Session>, bool)> {
        let Some(store) = self.store.clone() else {
            return self.open(key, spec);
        };
        if let Some(live) = self.live(&key, &spec)? {
            return Ok((live, true));
        }
        let _one_claim_at_a_time = self.attach_lock.lock().await;
        if let Some(live) = self.live(&key, &spec)? {
            return Ok((live, true));
        }
        self.check_capacity()?;
        let claim = store.claim(&key, &spec).await?;
        let (tracker, resumed, counters) = match claim.restored {
            Some((frame, c)) => {
                (c.tracker, Some(frame), SessionCounters { frames: c.frames, last_tracker_us: c.last_tracker_us })
            }
            None => (claim.spec.tracker()?, None, SessionCounters::default()),
        };
        self.insert(key, claim.spec, tracker, Some(claim.lease), resumed, counters)
    }

    fn check_capacity(&self) -> Result<()> {
        if self.len() >= self.config.limits.max_sessions {
            return Err(Error::ResourceExhausted(format!(
                "limits.max_sessions ({}) reached",
                self.config.limits.max_sessions
            )));
        }
        Ok(())
    }

    /// The live session with this key, checked against the requested geometry.
    fn live(&self, key: &SessionKey, spec: &SessionSpec) -> Result<Option<Arc<Session>>> {
        if self.is_draining() {
            return Err(Error::Unavailable("the server is draining and accepts no new sessions".into()));
        }
        if let Some(existing) = self.sessions.read().expect("sessions lock").get(key) {
            let (w, h) = (existing.spec.width, existing.spec.height);
            if (spec.width != 0 && spec.width != w) || (spec.height != 0 && spec.height != h) {
                return Err(Error::FailedPrecondition(format!(
                    "session {:?} exists with a {w}x{h} frame; the request asks for {}x{}",
                    key.id, spec.width, spec.height
                )));
            }
            return Ok(Some(existing.clone()));
        }
        Ok(None)
    }

    fn insert(
        &self,
        key: SessionKey,
        spec: SessionSpec,
        tracker: Tracker,
        lease: Option<Arc<Lease>>,
        resumed_from: Option<u64>,
        counters: SessionCounters,
    ) -> Result<(Arc<Session>, bool)> {
        let mut sessions = self.sessions.write().expect("sessions lock");
        if let Some(existing) = sessions.get(&key) {
            return Ok((existing.clone(), true));
        }
        if sessions.len() >= self.config.limits.max_sessions {
            return Err(Error::ResourceExhausted(format!(
                "limits.max_sessions ({}) reached",
                self.config.limits.max_sessions
            )));
        }
        let session = Arc::new(Session {
            key: key.clone(),
            spec,
            created: SystemTime::now(),
            state: Mutex::new(SessionState {
                tracker,
                last_tracker_us: counters.last_tracker_us,
                frames: counters.frames,
                last_active: Instant::now(),
                closed: false,
                since_checkpoint: 0,
            }),
            streams: AtomicUsize::new(0),
            lease,
            resumed_from,
            frame_gate: tokio::sync::Mutex::new(()),
        });
        sessions.insert(key, session.clone());
        self.metrics.active_sessions.set(sessions.len() as i64);
        Ok((session, false))
    }

    pub fn get(&self, key: &SessionKey) -> Result<Arc<Session>> {
        self.sessions
            .read()
            .expect("sessions lock")
            .get(key)
            .cloned()
            .ok_or_else(|| Error::NotFound(format!("no session {:?}", key.id)))
    }

    pub fn list(&self, tenant: &str) -> Vec<SessionInfo> {
        let sessions: Vec<Arc<Session>> =
            self.sessions.read().expect("sessions lock").values().filter(|s| s.key.tenant == tenant).cloned().collect();
        let mut infos: Vec<SessionInfo> = sessions.iter().map(|s| s.info()).collect();
        infos.sort_by(|a, b| a.session_id.cmp(&b.session_id));
        infos
    }

    pub fn close(&self, key: &SessionKey) -> Result<()> {
        let session = {
            let mut sessions = self.sessions.write().expect("sessions lock");
            let s = sessions.remove(key).ok_or_else(|| Error::NotFound(format!("no session {:?}", key.id)))?;
            self.metrics.active_sessions.set(sessions.len() as i64);
            s
        };
        let mut state = session.state.lock().expect("session lock");
        state.closed = true;
        self.final_checkpoint(&session, &state, "close", Release::Closed);
        Ok(())
    }

    /// Queues a session's last checkpoint and the release of its lease.
    fn final_checkpoint(&self, session: &Session, state: &SessionState, reason: &'static str, release: Release) {
        let (Some(store), Some(lease)) = (&self.store, &session.lease) else { return };
        if lease.is_lost() {
            return;
        }
        match state.tracker.last_frame() {
            Some(frame) => match Checkpoint::encode(&state.tracker, state.frames, state.last_tracker_us) {
                Ok(encoded) => store.checkpoint(lease, frame, Some(encoded), reason, Some(release)),
                Err(e) => tracing::warn!(session = %session.key.id, error = %e, "no final checkpoint"),
            },
            None => store.checkpoint(lease, 0, None, reason, Some(release)),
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
        sessions.retain(|_, s| {
            let keep = s.streams.load(Ordering::SeqCst) > 0
                || s.state.lock().map(|st| st.last_active.elapsed() < limit).unwrap_or(true);
            if !keep && let Ok(st) = s.state.lock() {
                // An evicted session is restored from this on its next attach.
                self.final_checkpoint(s, &st, "evict", Release::Evicted);
            }
            keep
        });
        let evicted = before - sessions.len();
        self.metrics.active_sessions.set(sessions.len() as i64);
        self.metrics.sessions_evicted.inc_by(evicted as u64);
        drop(sessions);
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

    /// Runs one frame under the session rules: indices increase, a gap is
    /// predicted across, the last index again replays the cached answer, a
    /// lower one is refused naming both.
    pub fn track(&self, session: &Session, frame: FrameInput) -> Result<FrameResult> {
        let result = self.track_inner(session, frame);
        match &result {
            Ok(r) if !r.replayed => self.metrics.frames.inc(),
            Ok(_) => {}
            Err(e) => {
                self.metrics.count_error(e.code_name());
                if matches!(e, Error::LeaseLost(_)) {
                    // Out of memory here, so that the next attach claims it anew.
                    let mut sessions = self.sessions.write().expect("sessions lock");
                    if sessions.get(&session.key).is_some_and(|s| std::ptr::eq(Arc::as_ptr(s), session)) {
                        sessions.remove(&session.key);
                        self.metrics.active_sessions.set(sessions.len() as i64);
                    }
                }
            }
        }
        result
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
            return Err(Error::invalid("from", format!("{from} is above to ({to})")));
        }
        let limit = match limit {
            0 => 1000,
            l if l > 10_000 => return Err(Error::invalid("limit", format!("{l} is above the maximum of 10000"))),
            l => l,
        };
        let mut frames = store.history(key, from, to, limit + 1).await?;
        if frames.is_empty() && !store.session_exists(key).await? {
            return Err(Error::NotFound(format!("no session {:?}", key.id)));
        }
        let next = (frames.len() > limit as usize).then(|| frames.pop().map(|f| f.frame_index)).flatten();
        Ok((frames, next))
    }

    /// With `durability = "sync"`: waits until the frame's history row is committed.
    pub async fn wait_durable(&self, result: &FrameResult) -> Result<()> {
        match (&self.store, result.sync_seq) {
            (Some(store), Some(seq)) => store.wait_committed(seq).await,
            _ => Ok(()),
        }
    }

    fn track_inner(&self, session: &Session, frame: FrameInput) -> Result<FrameResult> {
        let _slot = self.acquire_inflight()?;
        let detections = match frame.payload {
            FramePayload::Detections(d) => d,
            FramePayload::Image(_) => {
                return Err(Error::Internal("image frames go through track_frame, which detects first".into()));
            }
        };
        let limit = self.config.limits.max_detections_per_frame;
        if detections.len() > limit {
            return Err(Error::ResourceExhausted(format!(
                "frame {} has {} detections; limits.max_detections_per_frame is {limit}",
                frame.frame_index,
                detections.len()
            )));
        }
        let mut state = session.state.lock().expect("session lock");
        Self::check_live(session, &state)?;
        state.last_active = Instant::now();
        if let Some(replay) = Self::replay_or_reject(&state, frame.frame_index)? {
            return Ok(replay);
        }
        self.metrics.detections.observe(detections.len() as f64);
        let start = Instant::now();
        let step = Arc::new(state.tracker.step(frame.frame_index, &detections, frame.ego_yaw)?);
        let elapsed = start.elapsed();
        self.metrics.tracker_step_seconds.observe(elapsed.as_secs_f64());
        let tracker_us = elapsed.as_micros() as u64;
        state.last_tracker_us = tracker_us;
        state.frames += 1;
        let mut sync_seq = None;
        if let (Some(store), Some(lease)) = (&self.store, &session.lease) {
            let seq = store.record_frame(lease, step.clone());
            if store.settings().durability == Durability::Sync {
                sync_seq = seq;
            }
            state.since_checkpoint += 1;
            if state.since_checkpoint >= store.settings().checkpoint_every {
                state.since_checkpoint = 0;
                match Checkpoint::encode(&state.tracker, state.frames, tracker_us) {
                    Ok(encoded) => store.checkpoint(lease, frame.frame_index, Some(encoded), "periodic", None),
                    Err(e) => tracing::warn!(session = %session.key.id, error = %e, "no checkpoint"),
                }
            }
        }
        Ok(FrameResult { step, tracker_us, replayed: false, sync_seq, detector: None })
    }

    fn check_live(session: &Session, state: &SessionState) -> Result<()> {
        if state.closed {
            return Err(Error::NotFound(format!("session {:?} was closed", session.key.id)));
        }
        if let Some(lease) = &session.lease
            && lease.is_lost()
        {
            return Err(Error::LeaseLost(format!(
                "session {:?} was taken over by another replica (epoch {} here is stale); reattach",
                session.key.id, lease.epoch
            )));
        }
        Ok(())
    }

    /// The frame-index rules: the last frame again is answered from the
    /// tracker (`Some`), a lower one is refused.
    fn replay_or_reject(state: &SessionState, frame_index: u64) -> Result<Option<FrameResult>> {
        let Some(last) = state.tracker.last_frame() else { return Ok(None) };
        if frame_index == last {
            let step = Arc::new(state.tracker.last_output().expect("a last frame has an output"));
            return Ok(Some(FrameResult {
                step,
                tracker_us: state.last_tracker_us,
                replayed: true,
                sync_seq: None,
                detector: None,
            }));
        }
        if frame_index < last {
            return Err(Error::FailedPrecondition(format!(
                "frame_index {frame_index} is below the session's last frame {last}; frame indices must increase"
            )));
        }
        Ok(None)
    }

    /// Any frame: an image goes through the detector pool first, under the
    /// session's gate; detections go straight to [`Self::track`].
    pub async fn track_frame(&self, session: &Session, frame: FrameInput) -> Result<FrameResult> {
        let FramePayload::Image(image) = frame.payload else {
            return self.track(session, frame);
        };
        let _in_order = session.frame_gate.lock().await;
        let detected = match self.detect(session, frame.frame_index, image).await {
            Ok(ImageStep::Detected(detected)) => detected,
            Ok(ImageStep::Replayed(replay)) => return Ok(*replay),
            Err(e) => {
                self.metrics.count_error(e.code_name());
                return Err(e);
            }
        };
        let timing = DetectorTiming {
            preprocess_us: detected.preprocess_us,
            queue_us: detected.queue_us,
            inference_us: detected.inference_us,
            batch_size: detected.batch_size,
            detections: detected.detections.len(),
        };
        let input = FrameInput { payload: FramePayload::Detections(detected.detections), ..frame };
        let mut result = self.track(session, input)?;
        result.detector = Some(timing);
        Ok(result)
    }

    /// The detector's part of an image frame; a retried last frame is
    /// answered from the tracker without running the detector again.
    async fn detect(&self, session: &Session, frame_index: u64, image: ImageInput) -> Result<ImageStep> {
        let pool = match &self.detector {
            DetectorState::Running(pool) => pool,
            DetectorState::Off => {
                return Err(Error::FailedPrecondition(
                    "this frame carries an image, but no detector model is configured (detector.model); send detections".into(),
                ));
            }
            DetectorState::Failed(reason) => {
                return Err(Error::FailedPrecondition(format!(
                    "this frame carries an image, but the detector could not be loaded: {reason}"
                )));
            }
        };
        {
            let state = session.state.lock().expect("session lock");
            Self::check_live(session, &state)?;
            if let Some(replay) = Self::replay_or_reject(&state, frame_index)? {
                return Ok(ImageStep::Replayed(Box::new(replay)));
            }
        }
        let _slot = self.acquire_inflight()?;
        pool.detect(image, (session.spec.width, session.spec.height)).await.map(ImageStep::Detected)
    }

    fn acquire_inflight(&self) -> Result<InflightSlot<'_>> {
        let limit = self.config.limits.max_inflight_frames;
        let previous = self.inflight.fetch_add(1, Ordering::SeqCst);
        let slot = InflightSlot(self);
        self.metrics.inflight_frames.inc();
        if previous >= limit {
            return Err(Error::ResourceExhausted(format!("limits.max_inflight_frames ({limit}) reached")));
        }
        Ok(slot)
    }
}
