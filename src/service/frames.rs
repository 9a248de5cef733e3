//! What a frame does to a session: the frame-index rules (increasing, a gap
//! is predicted across, the last index again replays, a lower one is
//! refused), the in-flight limit, detect-then-track for image frames, the
//! store's history row and the checkpoint cadence. Both front doors hand
//! their frames to [`SessionManager::answer`].

use super::auth::Caller;
use super::decode_budget::{decode_bytes, default_max_image_pixels};
use super::published::FleetInputJson;
use super::sessions::{Session, SessionManager, SessionState, last_answer};
use super::wire::frame::{DetectorTiming, FrameInput, FramePayload, FrameResult};
use crate::detector::ImageInput;
use crate::map::CameraInMap;
use crate::session::InputKind;
use crate::store::Durability;
use crate::tracker::StepOutput;
use crate::{Error, Result};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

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
        let _in_order = session.frame_gate().lock().await;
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
        super::fleet::validate_timestamp(frame.timestamp)?;
        let mut state = session.state().lock().expect("session lock");
        check_live(session, &state)?;
        state.last_active = Instant::now();
        if let Some(replay) = replay_or_reject(session, &state, frame.frame_index)? {
            return Ok(self.with_fleet_ids(session, replay));
        }
        self.metrics.detections.observe(detections.len() as f64);
        let fps = session.spec().fps;
        let mounting = session.spec().mounting.unwrap_or_default();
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
        let arrival = super::fleet::unix_seconds();
        let fleet_time = frame.timestamp.unwrap_or(arrival);
        let camera_xy = camera.map(|c| (c.x, c.y));
        let bus_fuses = self.events.bus.as_ref().is_some_and(|b| b.wants_frames());
        // Read off the tracker now, while it is locked, once for the fuser
        // here and the one on the bus: the event is built after the answer.
        let inputs =
            (bus_fuses || self.fleet.is_some()).then(|| crate::fleet::FleetInput::all_of(&step, &state.tracker));
        let fleet_input = inputs
            .as_deref()
            .filter(|_| bus_fuses)
            .map(|inputs| Arc::new(FleetInputJson::of(inputs, fleet_time, arrival, camera_xy)));
        if let (Some(fleet), Some(inputs)) = (&self.fleet, &inputs) {
            let key = session.key();
            fleet.ingest(&key.tenant, &key.id, (fleet_time, arrival), camera_xy, inputs, &mut step);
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
            fleet_input,
        })
    }

    /// The history row of a stepped frame and, every `checkpoint_every`
    /// frames, a checkpoint. Returns the row's sequence number when the
    /// answer must wait for it (`durability = "sync"`).
    fn persist(&self, session: &Session, state: &mut SessionState, step: &Arc<StepOutput>) -> Option<u64> {
        let (Some(store), Some(lease)) = (&self.store, &session.lease()) else { return None };
        let seq = store.record_frame(lease, step.clone());
        state.since_checkpoint += 1;
        if state.since_checkpoint >= store.settings().checkpoint_every {
            state.since_checkpoint = 0;
            match state.checkpoint() {
                Ok(encoded) => store.checkpoint(lease, step.frame, state.frames, Some(encoded), "periodic", None),
                Err(e) => tracing::warn!(session = %session.key().id, error = %e, "no checkpoint"),
            }
        }
        seq.filter(|_| store.settings().durability == Durability::Sync)
    }

    /// With `durability = "sync"`: waits until the frame's history row is committed.
    async fn wait_durable(&self, result: &FrameResult) -> Result<()> {
        match (&self.store, result.sync_seq) {
            (Some(store), Some(seq)) => Ok(store.wait_committed(seq).await?),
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
            let state = session.state().lock().expect("session lock");
            check_live(session, &state)?;
            if let Some(replay) = replay_or_reject(session, &state, frame_index)? {
                return Ok(ImageStep::Replayed(Box::new(self.with_fleet_ids(session, replay))));
            }
            // A copy of the state, not a loan: a frame that never reaches the
            // tracker (a cancelled stream, a refused step) leaves it as it was.
            pool.spec().stream.as_ref().map(|stream| crate::detector::SequenceStep {
                sequence: session.sequence(),
                frame: frame_index,
                previous: stream.continued(state.detector_state.as_ref(), frame_index),
            })
        };
        let (w, h) = (session.spec().width, session.spec().height);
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
        Ok(pool.detect(image, (w, h), step).await.map(ImageStep::Detected)?)
    }

    /// Whether anyone reads this session's frames now (its own stream, the
    /// tenant's frames stream); the bus does not keep images.
    fn frame_watched(&self, session: &Session) -> bool {
        session.events().watched() || self.events.tenant_frames_wanted()
    }

    /// A tracked frame to its subscribers, the tenant stream and the bus;
    /// nothing is built when none of them wants it.
    fn publish(&self, session: &Session, r: &FrameResult) {
        let watched = session.events().watched();
        let tenant = self.events.tenant_frames_wanted();
        let bus = self.events.bus.as_ref().filter(|b| b.wants_frames());
        if !(watched || tenant || bus.is_some()) {
            return;
        }
        let event = Arc::new(
            session
                .frame_event(r.step.clone(), r.timings(), r.pose, r.detector.is_some())
                .with_fleet_input(r.fleet_input.clone()),
        );
        if watched {
            session.events().send(super::events::SessionEvent::Frame(event.clone()));
        }
        if tenant {
            self.events.send_tenant_frame(&event);
        }
        if let Some(bus) = bus {
            bus.offer(super::nats::BusEvent::Frame(event));
        }
    }

    /// A replayed answer with the fleet ids its tracks have now (the
    /// tracker's replay carries none).
    fn with_fleet_ids(&self, session: &Session, mut replay: FrameResult) -> FrameResult {
        if let Some(fleet) = &self.fleet {
            let key = session.key();
            fleet.fill_ids(&key.tenant, &key.id, Arc::make_mut(&mut replay.step));
        }
        replay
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
        return Err(Error::NotFound(format!("session {:?} was closed", session.key().id)));
    }
    if let Some(lease) = &session.lease()
        && lease.is_lost()
    {
        return Err(Error::LeaseLost(format!(
            "session {:?} was taken over by another replica (epoch {} here is stale); reattach",
            session.key().id,
            lease.epoch
        )));
    }
    Ok(())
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
            fleet_input: None,
        }));
    }
    if frame_index < last {
        return Err(Error::FailedPrecondition(format!(
            "frame_index {frame_index} is below the session's last frame {last}; frame indices must increase"
        )));
    }
    Ok(None)
}
