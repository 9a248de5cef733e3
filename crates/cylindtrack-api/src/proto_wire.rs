//! Conversions between the generated gRPC types ([`crate::proto`]) and the
//! tracker's and a session's: one function per type and direction. The
//! service adds those of its own values (frame answers, images, history).

use crate::proto as pb;
use crate::session::{InputKind, SessionInfo, SessionSpec, SessionStatus};
use cylindtrack_core::geometry::BBox;
use cylindtrack_core::map::{MapMotion, Mounting, Pose};
use cylindtrack_core::tracker::{Detection, TrackOutput, TrackState};
use cylindtrack_core::{Error, Result};

/// A session's spec as `SessionOpen` asks for it.
pub fn spec_from_open(open: &pb::SessionOpen) -> SessionSpec {
    SessionSpec {
        width: open.width,
        height: open.height,
        fps: open.fps,
        preset: open.preset.clone(),
        settings: open.settings.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
        input: match pb::InputKind::try_from(open.input).unwrap_or_default() {
            pb::InputKind::Images => InputKind::Images,
            _ => InputKind::Detections,
        },
        mounting: open.mounting.map(|m| Mounting { yaw: m.yaw, x: m.x, y: m.y }),
    }
}

/// The robot's pose on the wire.
pub fn pose_to_proto(p: Pose) -> pb::Pose {
    pb::Pose { x: p.x, y: p.y, yaw: p.yaw }
}

/// A track's map position and velocity on the wire.
pub fn map_to_proto(m: MapMotion) -> pb::MapMotion {
    pb::MapMotion { x: m.x, y: m.y, vx: m.vx, vy: m.vy }
}

/// A detection from the wire; `index` names it in the error.
pub fn detection_from_proto(index: usize, d: pb::Detection) -> Result<Detection> {
    let b = d.r#box.ok_or_else(|| Error::invalid(format!("detections[{index}].box"), "is required"))?;
    Ok(Detection {
        bbox: BBox::new(b.x, b.y, b.w, b.h),
        score: d.score,
        depth: d.depth,
        class: d.class_id,
        embedding: (!d.embedding.is_empty()).then_some(d.embedding),
    })
}

/// A track state on the wire.
pub fn state_to_proto(state: TrackState) -> pb::TrackState {
    match state {
        TrackState::Tracked => pb::TrackState::Tracked,
        TrackState::Lost => pb::TrackState::Lost,
        TrackState::Removed => pb::TrackState::Removed,
    }
}

/// A track on the wire, `TrackOut` field for field.
pub fn track_to_proto(t: &TrackOutput) -> pb::TrackOut {
    let ground = t.ground_position();
    pb::TrackOut {
        id: t.id,
        r#box: Some(pb::Box { x: t.bbox.x, y: t.bbox.y, w: t.bbox.w, h: t.bbox.h }),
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
        state: state_to_proto(t.state) as i32,
        age: t.age,
        hits: t.hits,
        ground_x: ground.map(|g| g.0),
        ground_z: ground.map(|g| g.1),
        map: t.map.map(map_to_proto),
        fleet_id: t.fleet_id,
    }
}

/// A session's description on the wire.
pub fn session_to_proto(s: &SessionInfo) -> pb::Session {
    pb::Session {
        session_id: s.session_id.clone(),
        tenant: s.tenant.clone(),
        width: s.spec.width,
        height: s.spec.height,
        fps: s.spec.fps,
        preset: s.spec.preset.clone(),
        settings: s.spec.settings.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
        input: match s.input {
            InputKind::Detections => pb::InputKind::Detections,
            InputKind::Images => pb::InputKind::Images,
        } as i32,
        last_frame: s.last_frame,
        frames: s.frames,
        live_tracks: s.live_tracks as u64,
        created_unix: s.created_unix,
        idle_seconds: s.idle_seconds,
        resumed_from_frame: s.resumed_from_frame,
        status: match s.status {
            SessionStatus::Active => pb::SessionStatus::Active,
            SessionStatus::Stored => pb::SessionStatus::Stored,
        } as i32,
        mounting: s.spec.mounting.map(|m| pb::Mounting { yaw: m.yaw, x: m.x, y: m.y }),
        pose: s.pose.map(pose_to_proto),
        frame_rate: s.frame_rate,
        latency_us: s.latency_us,
        fleet_rejected: s.fleet_rejected.iter().map(|(k, v)| (k.clone(), *v)).collect(),
    }
}

/// The robot's pose from the wire.
pub fn pose_from_proto(p: pb::Pose) -> Pose {
    Pose { x: p.x, y: p.y, yaw: p.yaw }
}
