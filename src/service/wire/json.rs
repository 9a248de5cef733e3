//! The JSON API's types and their conversions, under the proto's names:
//! the tracker's and a session's from the api crate, and those that carry
//! the service's own values (frame answers, history, readiness).

use super::frame::{FrameInput, FramePayload, FrameResult};
use crate::map::Pose;
use crate::store::history::HistoryFrame;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use utoipa::ToSchema;

pub use cylindtrack_api::json::{
    BoxJson, CreateSessionJson, DetectionJson, MountingJson, PoseJson, SessionJson, TrackJson,
};

#[derive(Debug, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameJson {
    pub frame_index: u64,
    /// Camera yaw change since the last frame, radians.
    #[serde(default)]
    pub ego_yaw: Option<f64>,
    #[serde(default)]
    pub detections: Vec<DetectionJson>,
    /// The robot's pose in the map frame; an explicit `ego_yaw` wins over
    /// the one two poses give.
    #[serde(default)]
    #[schema(value_type = Option<PoseJson>)]
    pub pose: Option<Pose>,
    /// Seconds, Unix time on the robot's clock: the fleet fuser's time for
    /// this frame (its arrival time when left out).
    #[serde(default)]
    pub timestamp: Option<f64>,
}

impl From<FrameJson> for FrameInput {
    fn from(body: FrameJson) -> Self {
        let detections = body.detections.into_iter().map(Into::into).collect();
        FrameInput {
            frame_index: body.frame_index,
            ego_yaw: body.ego_yaw,
            pose: body.pose,
            timestamp: body.timestamp,
            payload: FramePayload::Detections(detections),
        }
    }
}

/// The gRPC `Timings`, microseconds.
pub use super::frame::Timings as TimingsJson;

/// The gRPC `TrackResponse` (errors are the HTTP status with an [`ErrorBody`]).
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TrackResponseJson {
    pub session_id: String,
    pub frame_index: u64,
    pub tracks: Vec<TrackJson>,
    pub removed: Vec<u64>,
    pub timings: TimingsJson,
    pub replayed: bool,
    pub resumed_from_frame: Option<u64>,
    /// The frame's pose, as sent.
    #[schema(value_type = Option<PoseJson>)]
    pub pose: Option<Pose>,
}

/// A `frame` event of the event streams (and a NATS frame message): the
/// frame answer's fields, the frame size and whether
/// `/v1/sessions/{id}/image` holds this frame's image.
#[derive(Debug, Serialize, ToSchema)]
pub struct FrameEventJson<'a> {
    pub session_id: &'a str,
    pub frame_index: u64,
    pub tracks: Vec<TrackJson>,
    /// Only where `tracks` was capped to fit the bus's message size: how
    /// many tracks the frame had (`tracks` holds the first ones).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracks_total: Option<usize>,
    pub removed: &'a [u64],
    pub timings: TimingsJson,
    #[schema(value_type = Option<PoseJson>)]
    pub pose: Option<Pose>,
    pub has_image: bool,
    pub width: u32,
    pub height: u32,
    /// When the service publishes frames to NATS: what a fleet fuser
    /// reading the bus takes beyond the tracks (docs/events.md).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fleet_input: Option<&'a super::frame::FleetInputJson>,
}

pub fn response_from_result(session_id: String, r: &FrameResult, resumed_from_frame: Option<u64>) -> TrackResponseJson {
    TrackResponseJson {
        session_id,
        frame_index: r.step.frame,
        tracks: r.step.tracks.iter().map(TrackJson::from).collect(),
        removed: r.step.removed.clone(),
        timings: r.timings(),
        replayed: r.replayed,
        resumed_from_frame,
        pose: r.pose,
    }
}

/// The gRPC `TrackHistoryResponse`.
#[derive(Debug, Serialize, ToSchema)]
pub struct TracksJson {
    pub session_id: String,
    pub frames: Vec<HistoryFrame>,
    /// Set when the page is full: ask again with `from_frame` = this.
    pub next_from_frame: Option<u64>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ReadyJson {
    pub ready: bool,
    pub draining: bool,
    /// Serving, but the database is not taking writes: tracking goes on and
    /// history is buffered (then dropped and counted).
    pub degraded: bool,
    pub components: BTreeMap<String, String>,
}
