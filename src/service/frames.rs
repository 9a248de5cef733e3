//! What a frame does to a session: the frame-index rules (increasing, a gap
//! is predicted across, the last index again replays, a lower one is
//! refused), the in-flight limit, detect-then-track for image frames, the
//! store's history row and the checkpoint cadence. Both front doors hand
//! their frames to [`SessionManager::answer`].

use super::layers::Caller;
use super::sessions::{Session, SessionManager, SessionState};
use crate::detector::ImageInput;
use crate::map::{CameraInMap, Pose};
use crate::session::InputKind;
use crate::store::Durability;
use crate::tracker::{Detection, StepOutput};
use crate::{Error, Result};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

/// A frame as both front doors hand it over.
#[derive(Debug, Clone)]
pub struct FrameInput {
    pub frame_index: u64,
    pub ego_yaw: Option<f64>,
    /// The robot's pose in the map frame (`crate::map`).
    pub pose: Option<Pose>,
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

/// Where a frame's time went, microseconds: the `Timings` of both wire
/// formats (the detector's part is 0 for a frame of detections).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct Timings {
    pub tracker_us: u64,
    pub server_us: u64,
    pub preprocess_us: u64,
    pub detector_queue_us: u64,
    pub detector_us: u64,
    pub detector_batch: u32,
    pub detections: u32,
}

#[derive(Debug, Clone)]
pub struct FrameResult {
    pub step: Arc<StepOutput>,
    pub tracker_us: u64,
    /// Request decoded to answer ready (durability waited for), in µs.
    pub server_us: u64,
    /// The answer to a retry of the last frame, from the cache.
    pub replayed: bool,
    /// The store's sequence number of this frame's history row, when
    /// `durability = "sync"` asks the response to wait for it.
    pub sync_seq: Option<u64>,
    /// Image frames: the detector's part.
    pub detector: Option<DetectorTiming>,
    /// Detections the tracker was given: the frame's own, or the detector's.
    pub detections: usize,
    /// The frame's pose (a replay: the replayed frame's).
    pub pose: Option<Pose>,
}

impl FrameResult {
    pub fn timings(&self) -> Timings {
        let d = self.detector.as_ref();
        Timings {
            tracker_us: self.tracker_us,
            server_us: self.server_us,
            preprocess_us: d.map_or(0, |d| d.preprocess_us),
            detector_queue_us: d.map_or(0, |d| d.queue_us),
            detector_us: d.map_or(0, |d| d.inference_us),
            detector_batch: d.map_or(0, |d| d.batch_size as u32),
            detections: u32::try_from(self.detections).unwrap_or(u32::MAX),
        }
    }
}

/// What the detector stage made of an image frame.
enum ImageStep {
    Detected(crate::detector::Detected),
    Replayed(Box<FrameResult>),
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
    /// The one entry for a frame from either door: `frame` is the decoded
    /// request (or why it did not decode). Counts the frame or its error
    /// once, waits for durability where asked, and times the whole.
    pub async fn answer(
        &self,
        session: &Session,
        caller: &Caller,
        frame: Result<FrameInput>,
        received: Instant,
    ) -> Result<FrameResult> {
        let result: Result<FrameResult> = async {
            let frame = frame?;
            caller.identity.admit_frame()?;
            let r = self.track_frame(session, frame).await?;
            self.wait_durable(&r).await?;
            Ok(r)
        }
        .await;
        match result {
            Ok(mut r) => {
                let took = received.elapsed();
                self.metrics.frame_seconds.observe(took.as_secs_f64());
                r.server_us = took.as_micros() as u64;
                if !r.replayed {
                    self.metrics.frames.inc();
                    session.note_latency(r.server_us);
                    self.publish(session, &r);
                }
                Ok(r)
            }
            Err(e) => {
                self.metrics.count_error(e.code_name());
                if matches!(e, Error::LeaseLost(_)) {
                    self.forget_lost(session);
                }
                Err(e)
            }
        }
    }

    /// Any frame: an image goes through the detector pool first, under the
    /// session's gate; detections go straight to the tracker.
    async fn track_frame(&self, session: &Session, frame: FrameInput) -> Result<FrameResult> {
        let FramePayload::Image(image) = frame.payload else {
            session.note_input(InputKind::Detections);
            return self.track(session, frame);
        };
        session.note_input(InputKind::Images);
        let _in_order = session.frame_gate.lock().await;
        // Only a watched session keeps its latest image, for `/image`.
        let kept = self.frame_watched(session).then(|| image.clone());
        let detected = match self.detect(session, frame.frame_index, image).await? {
            ImageStep::Detected(detected) => detected,
            ImageStep::Replayed(replay) => return Ok(*replay),
        };
        let timing = DetectorTiming {
            preprocess_us: detected.preprocess_us,
            queue_us: detected.queue_us,
            inference_us: detected.inference_us,
            batch_size: detected.batch_size,
            detections: detected.detections.len(),
        };
        let input = FrameInput { payload: FramePayload::Detections(detected.detections), ..frame };
        let mut result = self.step_frame(session, input, detected.state)?;
        result.detector = Some(timing);
        if let Some(image) = kept {
            session.keep_image(result.step.frame, image);
        }
        Ok(result)
    }

    /// Runs one frame of detections under the session rules (the benchmarks
    /// call it directly; the front doors go through [`Self::answer`]).
    pub(crate) fn track(&self, session: &Session, frame: FrameInput) -> Result<FrameResult> {
        self.step_frame(session, frame, None)
    }

    /// [`Self::track`], committing a stateful detector's new state with the
    /// step it fed: a frame the tracker refuses leaves both as they were.
    fn step_frame(
        &self,
        session: &Session,
        frame: FrameInput,
        detector_state: Option<Arc<crate::detector::StreamState>>,
    ) -> Result<FrameResult> {
        let _slot = self.acquire_inflight()?;
        let FramePayload::Detections(detections) = frame.payload else {
            return Err(Error::Internal("image frames are detected before they are tracked".into()));
        };
        let limit = self.config.limits.max_detections_per_frame;
        if detections.len() > limit {
            return Err(Error::ResourceExhausted(format!(
                "frame {} has {} detections; limits.max_detections_per_frame is {limit}",
                frame.frame_index,
                detections.len()
            )));
        }
        if let Some(pose) = &frame.pose {
            pose.validate("frame.pose")?;
        }
        let mut state = session.state.lock().expect("session lock");
        check_live(session, &state)?;
        state.last_active = Instant::now();
        if let Some(replay) = replay_or_reject(session, &state, frame.frame_index)? {
            return Ok(replay);
        }
        self.metrics.detections.observe(detections.len() as f64);
        let fps = session.spec.fps;
        let mounting = session.spec.mounting.unwrap_or_default();
        let camera =
            frame.pose.map(|pose| CameraInMap::new(frame.frame_index, pose, &mounting, state.camera.as_ref(), fps));
        // An explicit ego yaw wins over the poses' (odometry is smooth
        // where a localiser may jump).
        let ego_yaw = frame.ego_yaw.or_else(|| camera.and_then(|c| c.ego_yaw_since(state.camera.as_ref())));
        let start = Instant::now();
        let mut step = state.tracker.step(frame.frame_index, &detections, ego_yaw)?;
        let elapsed = start.elapsed();
        if let Some(camera) = &camera {
            camera.place_all(&mut step, fps);
        }
        state.camera = camera;
        if detector_state.is_some() {
            state.detector_state = detector_state;
        }
        state.rate.tick(start + elapsed);
        let step = Arc::new(step);
        self.metrics.tracker_step_seconds.observe(elapsed.as_secs_f64());
        let tracker_us = elapsed.as_micros() as u64;
        state.last_tracker_us = tracker_us;
        state.last_detections = detections.len();
        state.frames += 1;
        let sync_seq = self.persist(session, &mut state, &step);
        Ok(FrameResult {
            step,
            tracker_us,
            server_us: 0,
            replayed: false,
            sync_seq,
            detector: None,
            detections: detections.len(),
            pose: frame.pose,
        })
    }

    /// The history row of a stepped frame and, every `checkpoint_every`
    /// frames, a checkpoint. Returns the row's sequence number when the
    /// answer must wait for it (`durability = "sync"`).
    fn persist(&self, session: &Session, state: &mut SessionState, step: &Arc<StepOutput>) -> Option<u64> {
        let (Some(store), Some(lease)) = (&self.store, &session.lease) else { return None };
        let seq = store.record_frame(lease, step.clone());
        state.since_checkpoint += 1;
        if state.since_checkpoint >= store.settings().checkpoint_every {
            state.since_checkpoint = 0;
            match state.checkpoint() {
                Ok(encoded) => store.checkpoint(lease, step.frame, state.frames, Some(encoded), "periodic", None),
                Err(e) => tracing::warn!(session = %session.key.id, error = %e, "no checkpoint"),
            }
        }
        seq.filter(|_| store.settings().durability == Durability::Sync)
    }

    /// With `durability = "sync"`: waits until the frame's history row is committed.
    async fn wait_durable(&self, result: &FrameResult) -> Result<()> {
        match (&self.store, result.sync_seq) {
            (Some(store), Some(seq)) => store.wait_committed(seq).await,
            _ => Ok(()),
        }
    }

    /// The detector's part of an image frame; a retried last frame is
    /// answered from the tracker without running the detector again.
    async fn detect(&self, session: &Session, frame_index: u64, image: ImageInput) -> Result<ImageStep> {
        use super::sessions::DetectorState;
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
        let step = {
            let state = session.state.lock().expect("session lock");
            check_live(session, &state)?;
            if let Some(replay) = replay_or_reject(session, &state, frame_index)? {
                return Ok(ImageStep::Replayed(Box::new(replay)));
            }
            // A copy of the state, not a loan: a frame that never reaches the
            // tracker (a cancelled stream, a refused step) leaves it as it was.
            pool.spec().stream.as_ref().map(|stream| crate::detector::SequenceStep {
                sequence: session.sequence,
                frame: frame_index,
                previous: stream.continued(state.detector_state.as_ref(), frame_index),
            })
        };
        let (w, h) = (session.spec.width, session.spec.height);
        let max_pixels = self.config.limits.max_image_pixels.unwrap_or_else(|| default_max_image_pixels(pool.spec()));
        if u64::from(w) * u64::from(h) > max_pixels {
            return Err(Error::invalid(
                "frame.image",
                format!(
                    "the session's frame is {w}x{h} = {} pixels; image sessions may have at most {max_pixels} \
                     (limits.max_image_pixels; the default is 16 times the model's input, at least 3840x1920)",
                    u64::from(w) * u64::from(h)
                ),
            ));
        }
        let _slot = self.acquire_inflight()?;
        let _room = self.decode_budget.reserve(decode_bytes(&image, (w, h), pool.spec()), &self.metrics).await?;
        pool.detect(image, (w, h), step).await.map(ImageStep::Detected)
    }

    /// Whether anyone reads this session's frames now (its own stream, the
    /// tenant's frames stream); the bus does not keep images.
    fn frame_watched(&self, session: &Session) -> bool {
        session.events.watched() || self.events.tenant_frames_wanted()
    }

    /// A tracked frame to its subscribers, the tenant stream and the bus;
    /// nothing is built when none of them wants it.
    fn publish(&self, session: &Session, r: &FrameResult) {
        let watched = session.events.watched();
        let tenant = self.events.tenant_frames_wanted();
        let bus = self.events.bus.as_ref().filter(|b| b.wants_frames());
        if !(watched || tenant || bus.is_some()) {
            return;
        }
        let event = Arc::new(session.frame_event(r.step.clone(), r.timings(), r.pose, r.detector.is_some()));
        if watched {
            session.events.send(super::events::SessionEvent::Frame(event.clone()));
        }
        if tenant {
            self.events.send_tenant_frame(&event);
        }
        if let Some(bus) = bus {
            bus.offer(super::nats::BusEvent::Frame(event));
        }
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

/// The session's last answer, rebuilt from the tracker and the camera's
/// place at that frame (an idle session holds no copy of it).
pub(super) fn last_answer(session: &Session, state: &SessionState) -> Option<StepOutput> {
    let mut step = state.tracker.last_output()?;
    if let Some(camera) = &state.camera {
        camera.place_all(&mut step, session.spec.fps);
    }
    Some(step)
}

/// The frame-index rules: the last frame again is answered from the
/// tracker (`Some`), a lower one is refused.
fn replay_or_reject(session: &Session, state: &SessionState, frame_index: u64) -> Result<Option<FrameResult>> {
    let Some(last) = state.tracker.last_frame() else { return Ok(None) };
    if frame_index == last {
        let step = Arc::new(last_answer(session, state).expect("a last frame has an output"));
        return Ok(Some(FrameResult {
            step,
            tracker_us: state.last_tracker_us,
            server_us: 0,
            replayed: true,
            sync_seq: None,
            detector: None,
            detections: state.last_detections,
            pose: state.camera.map(|c| c.pose),
        }));
    }
    if frame_index < last {
        return Err(Error::FailedPrecondition(format!(
            "frame_index {frame_index} is below the session's last frame {last}; frame indices must increase"
        )));
    }
    Ok(None)
}

/// The pixels an image session may have when `limits.max_image_pixels` is
/// unset: a detector sees the model's input, so a frame far larger only
/// costs memory; 3840x1920 (a 4K panorama) is always allowed.
pub fn default_max_image_pixels(spec: &crate::detector::ModelSpec) -> u64 {
    let model = spec.input_len() as u64 / 3;
    (16 * model).max(3840 * 1920)
}

/// What one image frame holds at its peak: the bytes as sent, the decoder's
/// pixels (RGBA before the RGB8 copy: 4 + 3 bytes a pixel) and the model's
/// input tensor.
pub fn decode_bytes(image: &crate::detector::ImageInput, (w, h): (u32, u32), spec: &crate::detector::ModelSpec) -> u64 {
    image.data.len() as u64 + u64::from(w) * u64::from(h) * 7 + spec.input_len() as u64 * 4
}

/// One memory budget for every image being decoded and preprocessed, all
/// sessions together (`limits.decode_memory_bytes`): a frame waits for room
/// up to `limits.decode_wait_secs`, then is refused. Counted in KiB, the
/// semaphore's permits being u32 a request.
pub struct DecodeBudget {
    room: Arc<tokio::sync::Semaphore>,
    total_kib: u32,
    wait: std::time::Duration,
}

/// Held while a frame's decode memory is in use.
pub struct DecodeRoom {
    _permit: tokio::sync::OwnedSemaphorePermit,
    bytes: i64,
    gauge: prometheus::IntGauge,
}

impl Drop for DecodeRoom {
    fn drop(&mut self) {
        self.gauge.sub(self.bytes);
    }
}

fn in_mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / f64::from(1u32 << 20))
}

impl DecodeBudget {
    pub fn new(limits: &super::config::Limits) -> Self {
        let total_kib = u32::try_from(limits.decode_memory_bytes.div_ceil(1024)).unwrap_or(u32::MAX);
        Self {
            room: Arc::new(tokio::sync::Semaphore::new(total_kib as usize)),
            total_kib,
            wait: std::time::Duration::from_secs_f64(limits.decode_wait_secs),
        }
    }

    pub async fn reserve(&self, bytes: u64, metrics: &super::metrics::Metrics) -> Result<DecodeRoom> {
        let kib = bytes.div_ceil(1024).max(1);
        let refuse = |why: String| {
            metrics.quota_refusals.with_label_values(&["decode_memory", "service"]).inc();
            Err(Error::ResourceExhausted(why))
        };
        if kib > u64::from(self.total_kib) {
            return refuse(format!(
                "this image needs about {} to decode; limits.decode_memory_bytes is {}",
                in_mib(bytes),
                in_mib(u64::from(self.total_kib) * 1024)
            ));
        }
        let acquired = tokio::time::timeout(self.wait, self.room.clone().acquire_many_owned(kib as u32)).await;
        match acquired {
            Ok(Ok(permit)) => {
                let gauge = metrics.decode_memory_bytes.clone();
                gauge.add(bytes as i64);
                Ok(DecodeRoom { _permit: permit, bytes: bytes as i64, gauge })
            }
            Ok(Err(_)) => Err(Error::Unavailable("the decode budget is closed".into())),
            Err(_) => refuse(format!(
                "no decode memory free within limits.decode_wait_secs ({} s): the images in flight hold \
                 limits.decode_memory_bytes ({})",
                self.wait.as_secs_f64(),
                in_mib(u64::from(self.total_kib) * 1024)
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::config::Limits;

    fn budget(kib: usize, wait_secs: f64) -> DecodeBudget {
        DecodeBudget::new(&Limits {
            decode_memory_bytes: kib * 1024,
            decode_wait_secs: wait_secs,
            ..Default::default()
        })
    }

    #[tokio::test]
    async fn frames_share_one_budget_wait_for_room_and_give_it_back() {
        let metrics = crate::service::metrics::Metrics::new();
        let budget = budget(10, 0.2);
        let first = budget.reserve(6 * 1024, &metrics).await.unwrap();
        assert_eq!(metrics.decode_memory_bytes.get(), 6 * 1024);
        // A second frame does not fit beside the first: it waits, then is
        // refused naming the setting.
        let refused = budget.reserve(6 * 1024, &metrics).await.err().expect("no room");
        assert_eq!(refused.code_name(), "RESOURCE_EXHAUSTED");
        assert!(refused.to_string().contains("limits.decode_memory_bytes"), "{refused}");
        // One that fits beside it goes in at once.
        let small = budget.reserve(3 * 1024, &metrics).await.unwrap();
        drop((first, small));
        assert_eq!(metrics.decode_memory_bytes.get(), 0);
        // A waiting frame takes the room as soon as it is given back.
        let held = budget.reserve(8 * 1024, &metrics).await.unwrap();
        let waiting = {
            let budget = &budget;
            let metrics = &metrics;
            async move { budget.reserve(8 * 1024, metrics).await }
        };
        let (got, ()) = tokio::join!(waiting, async {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            drop(held);
        });
        assert!(got.is_ok());
    }

    #[test]
    fn a_frame_larger_than_the_whole_budget_is_refused_at_once() {
        use futures_util::FutureExt;
        let metrics = crate::service::metrics::Metrics::new();
        let budget = budget(4, 30.0);
        // Answered on the first poll: it does not wait for room that cannot come.
        let answer = budget.reserve(5 * 1024 * 1024, &metrics).now_or_never().expect("answered without waiting");
        let e = answer.err().expect("refused");
        assert!(e.to_string().contains("limits.decode_memory_bytes"), "{e}");
    }
}
