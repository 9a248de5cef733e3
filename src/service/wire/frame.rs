//! A frame and its answer as both doors hand them to the session manager
//! and take them back: the types the proto and the JSON conversions turn
//! into their wire forms.

use crate::detector::ImageInput;
use crate::map::Pose;
use crate::tracker::{Detection, StepOutput};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;
use utoipa::ToSchema;

/// A frame as both front doors hand it over.
#[derive(Debug, Clone)]
pub struct FrameInput {
    pub frame_index: u64,
    pub ego_yaw: Option<f64>,
    /// The robot's pose in the map frame (`crate::map`).
    pub pose: Option<Pose>,
    /// Seconds on the robot's clock (Unix time), for the fleet fuser.
    pub timestamp: Option<f64>,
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
    /// What a fleet fuser on the bus takes of the frame (stepped frames
    /// with a pose, when the bus publishes frames).
    pub fleet_input: Option<Arc<FleetInputJson>>,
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

/// The fleet fuser's view of a frame beyond its tracks, on the bus: with the
/// tracks' `id`, `state`, `hits` and `map`, exactly what the service's own
/// fuser takes (docs/method.md §13), so that a fuser reading the bus gives
/// the same answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetInputJson {
    /// Seconds: the frame's `timestamp`, or its arrival when it has none.
    pub time: f64,
    /// Seconds (Unix time, the service's clock) the frame arrived.
    pub arrival: f64,
    /// The camera's map position `[x, y]`, metres (`null` without a pose:
    /// the frame still says which tracks the session has now).
    pub camera: Option<[f64; 2]>,
    /// The look (running-mean embedding) of each tracked track whose
    /// detections carry embeddings, by track id.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub looks: BTreeMap<u64, Vec<f32>>,
}

impl FleetInputJson {
    /// The fleet input of a step whose tracks the fuser takes as `inputs`
    /// (their looks included).
    pub fn of(inputs: &[crate::fleet::FleetInput], time: f64, arrival: f64, camera: Option<(f64, f64)>) -> Self {
        let looks =
            inputs.iter().filter_map(|input| Some((input.track, input.appearance.as_deref()?.to_vec()))).collect();
        Self { time, arrival, camera: camera.map(|(x, y)| [x, y]), looks }
    }
}
