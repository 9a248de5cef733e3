//! The JSON API's types for the tracker's and a session's values, under
//! the proto's names, each with its one conversion. The service adds the
//! types that carry its own values (frame answers, history, readiness).

use crate::session::{InputKind, SessionInfo, SessionSpec};
use cylindtrack_core::geometry::BBox;
use cylindtrack_core::map::{MapMotion, Mounting, Pose};
use cylindtrack_core::tracker::{Detection, TrackOutput, TrackState};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use utoipa::ToSchema;

/// The robot's pose in the map frame (`map::Pose` on the wire): metres,
/// and radians counter-clockwise from the map's `+x`. The tracker's crate
/// knows nothing of OpenAPI, so the document describes the type here; a
/// test holds the two to the same fields.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct PoseJson {
    x: f64,
    y: f64,
    yaw: f64,
}

/// Where the camera sits on the robot (`map::Mounting` on the wire): the
/// yaw of the image centre from the robot's forward axis and the camera's
/// position in the body frame; each absent field is 0.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct MountingJson {
    #[schema(default = 0.0)]
    yaw: f64,
    #[schema(default = 0.0)]
    x: f64,
    #[schema(default = 0.0)]
    y: f64,
}

/// A box in pixels: left and top edges, width and height.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BoxJson {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionJson {
    pub session_id: String,
    pub tenant: String,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    pub preset: String,
    pub settings: BTreeMap<String, String>,
    /// `detections` or `images`: the kind of frames fed last (declared before any).
    pub input: String,
    /// `active` (in memory here) or `stored` (resumes on the next attach).
    pub status: String,
    pub last_frame: Option<u64>,
    pub frames: u64,
    pub live_tracks: u64,
    pub created_unix: f64,
    pub idle_seconds: f64,
    pub resumed_from_frame: Option<u64>,
    #[schema(value_type = Option<MountingJson>)]
    pub mounting: Option<Mounting>,
    /// The robot's pose at the last frame, when it had one.
    #[schema(value_type = Option<PoseJson>)]
    pub pose: Option<Pose>,
    /// Frames per second over the last few seconds.
    pub frame_rate: f64,
    /// Server time of the last frame, µs.
    pub latency_us: u64,
    /// What the fleet fuser refused of this session, by reason (`late`,
    /// `clock`, `pose_jump`, `gate`); empty when fleet fusion is off.
    #[serde(default)]
    pub fleet_rejected: BTreeMap<String, u64>,
}

impl From<SessionInfo> for SessionJson {
    fn from(s: SessionInfo) -> Self {
        Self {
            session_id: s.session_id,
            tenant: s.tenant,
            width: s.spec.width,
            height: s.spec.height,
            fps: s.spec.fps,
            preset: s.spec.preset,
            settings: s.spec.settings,
            input: s.input.name().into(),
            status: s.status.name().into(),
            last_frame: s.last_frame,
            frames: s.frames,
            live_tracks: s.live_tracks as u64,
            created_unix: s.created_unix,
            idle_seconds: s.idle_seconds,
            resumed_from_frame: s.resumed_from_frame,
            mounting: s.spec.mounting,
            pose: s.pose,
            frame_rate: s.frame_rate,
            latency_us: s.latency_us,
            fleet_rejected: s.fleet_rejected,
        }
    }
}

/// The gRPC `SessionOpen`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateSessionJson {
    pub session_id: String,
    /// Pixels. 0 or absent: whatever an existing session has (an attach);
    /// a new session needs both.
    #[serde(default)]
    pub width: u32,
    #[serde(default)]
    pub height: u32,
    /// Frames per second; 0 or absent: 30.
    #[serde(default)]
    pub fps: f64,
    /// Absent: `gated` (the default preset).
    #[serde(default)]
    pub preset: String,
    /// Tracker settings by name; values are strings, numbers or booleans
    /// (`"lambda_z": 0.3` and `"lambda_z": "0.3"` are the same).
    #[serde(default, deserialize_with = "setting_values")]
    #[schema(value_type = BTreeMap<String, Object>)]
    pub settings: BTreeMap<String, String>,
    /// `detections` (default) or `images`.
    #[serde(default)]
    #[schema(value_type = Option<String>)]
    pub input: InputKind,
    /// Where the camera sits on the robot (map-frame positions).
    #[serde(default)]
    #[schema(value_type = Option<MountingJson>)]
    pub mounting: Option<Mounting>,
}

/// Settings as the tracker takes them (text), from JSON strings, numbers
/// or booleans; a JSON number keeps the digits the client wrote.
fn setting_values<'de, D: serde::Deserializer<'de>>(d: D) -> Result<BTreeMap<String, String>, D::Error> {
    let raw = BTreeMap::<String, serde_json::Value>::deserialize(d)?;
    raw.into_iter()
        .map(|(name, value)| match value {
            serde_json::Value::String(s) => Ok((name, s)),
            serde_json::Value::Number(n) => Ok((name, n.to_string())),
            serde_json::Value::Bool(b) => Ok((name, b.to_string())),
            _ => Err(serde::de::Error::custom(format!("settings.{name} must be a string, a number or a boolean"))),
        })
        .collect()
}

impl From<CreateSessionJson> for SessionSpec {
    fn from(body: CreateSessionJson) -> Self {
        SessionSpec {
            width: body.width,
            height: body.height,
            fps: body.fps,
            preset: body.preset,
            settings: body.settings,
            input: body.input,
            mounting: body.mounting,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DetectionJson {
    #[serde(rename = "box")]
    pub bbox: BoxJson,
    pub score: f64,
    /// Metres.
    #[serde(default)]
    pub depth: Option<f64>,
    #[serde(default)]
    pub class_id: Option<i64>,
    #[serde(default)]
    pub embedding: Option<Vec<f32>>,
}

impl From<DetectionJson> for Detection {
    fn from(d: DetectionJson) -> Self {
        Detection {
            bbox: BBox::new(d.bbox.x, d.bbox.y, d.bbox.w, d.bbox.h),
            score: d.score,
            depth: d.depth,
            class: d.class_id,
            embedding: d.embedding.filter(|e| !e.is_empty()),
        }
    }
}

/// The gRPC `TrackOut`, field for field.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct TrackJson {
    pub id: u64,
    #[serde(rename = "box")]
    pub bbox: BoxJson,
    pub theta: f64,
    pub theta_velocity: f64,
    pub y_center: f64,
    pub aspect: f64,
    pub height: f64,
    pub y_center_velocity: f64,
    pub aspect_velocity: f64,
    pub height_velocity: f64,
    pub depth: Option<f64>,
    pub depth_velocity: Option<f64>,
    pub observed_depth: Option<f64>,
    pub score: f64,
    pub class_id: Option<i64>,
    /// `tracked`, `lost` or `removed`.
    #[schema(value_type = String)]
    pub state: TrackState,
    pub age: u64,
    pub hits: u64,
    pub ground_x: Option<f64>,
    pub ground_z: Option<f64>,
    /// In the fleet's map frame: `{x, y, vx, vy}`, metres and metres per second.
    #[schema(value_type = Option<Object>)]
    pub map: Option<MapMotion>,
    /// The person's identity across the tenant's fleet; 0 for none.
    #[serde(default)]
    pub fleet_id: u64,
}

impl From<&TrackOutput> for TrackJson {
    fn from(t: &TrackOutput) -> Self {
        let ground = t.ground_position();
        Self {
            id: t.id,
            bbox: BoxJson { x: t.bbox.x, y: t.bbox.y, w: t.bbox.w, h: t.bbox.h },
            theta: t.theta,
            theta_velocity: t.theta_velocity,
            y_center: t.y_center,
            aspect: t.aspect,
            height: t.height,
            y_center_velocity: t.y_center_velocity,
            aspect_velocity: t.aspect_velocity,
            height_velocity: t.height_velocity,
            depth: t.depth,
            depth_velocity: t.depth_velocity,
            observed_depth: t.observed_depth,
            score: t.score,
            class_id: t.class,
            state: t.state,
            age: t.age,
            hits: t.hits,
            ground_x: ground.map(|g| g.0),
            ground_z: ground.map(|g| g.1),
            map: t.map,
            fleet_id: t.fleet_id,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The property names an OpenAPI schema documents.
    fn documented_fields(schema: utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>) -> Vec<String> {
        let value = serde_json::to_value(schema).unwrap();
        let mut names: Vec<String> = value["properties"].as_object().unwrap().keys().cloned().collect();
        names.sort();
        names
    }

    fn serialized_fields(value: impl Serialize) -> Vec<String> {
        let mut names: Vec<String> =
            serde_json::to_value(value).unwrap().as_object().unwrap().keys().cloned().collect();
        names.sort();
        names
    }

    #[test]
    fn the_documented_pose_and_mounting_are_the_served_ones() {
        let pose = Pose { x: 1.0, y: 2.0, yaw: 0.5 };
        assert_eq!(documented_fields(<PoseJson as utoipa::PartialSchema>::schema()), serialized_fields(pose));
        assert_eq!(
            documented_fields(<MountingJson as utoipa::PartialSchema>::schema()),
            serialized_fields(Mounting::default())
        );
        // Each mounting field may be left out, as the schema's defaults say.
        let empty: Mounting = serde_json::from_str("{}").unwrap();
        assert_eq!(empty, Mounting::default());
    }
}
