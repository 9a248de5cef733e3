//! Conversions between the gRPC types (`service::proto`) and the service's.

use super::frame::{FrameInput, FramePayload, FrameResult};
use crate::detector::{ImageFormat, ImageInput};
use crate::geometry::BBox;
use crate::service::proto as pb;
use crate::session::{InputKind, SessionInfo, SessionSpec, SessionStatus};
use crate::store::history::HistoryFrame;
use crate::tracker::{Detection, TrackOutput, TrackState};
use crate::{Error, Result};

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
        mounting: open.mounting.map(|m| crate::map::Mounting { yaw: m.yaw, x: m.x, y: m.y }),
    }
}

fn pose_to_proto(p: crate::map::Pose) -> pb::Pose {
    pb::Pose { x: p.x, y: p.y, yaw: p.yaw }
}

fn map_to_proto(m: crate::map::MapMotion) -> pb::MapMotion {
    pb::MapMotion { x: m.x, y: m.y, vx: m.vx, vy: m.vy }
}

pub fn frame_from_proto(frame: pb::Frame) -> Result<FrameInput> {
    let payload = match frame.input {
        Some(pb::frame::Input::Image(image)) => FramePayload::Image(image_from_proto(image)?),
        Some(pb::frame::Input::Detections(d)) => FramePayload::Detections(
            d.items.into_iter().enumerate().map(|(i, d)| detection_from_proto(i, d)).collect::<Result<_>>()?,
        ),
        None => FramePayload::Detections(Vec::new()),
    };
    let pose = frame.pose.map(|p| crate::map::Pose { x: p.x, y: p.y, yaw: p.yaw });
    Ok(FrameInput { frame_index: frame.frame_index, ego_yaw: frame.ego_yaw, pose, payload })
}

fn image_from_proto(image: pb::Image) -> Result<ImageInput> {
    let format = match pb::ImageFormat::try_from(image.format) {
        Ok(pb::ImageFormat::Jpeg) => ImageFormat::Jpeg,
        Ok(pb::ImageFormat::Png) => ImageFormat::Png,
        Ok(pb::ImageFormat::Rgb8) => ImageFormat::Rgb8,
        _ => {
            return Err(Error::invalid(
                "frame.image.format",
                format!("must be IMAGE_FORMAT_JPEG, IMAGE_FORMAT_PNG or IMAGE_FORMAT_RGB8, got {}", image.format),
            ));
        }
    };
    let size = |v: u32| (v != 0).then_some(v);
    Ok(ImageInput { format, data: image.data, width: size(image.width), height: size(image.height) })
}

fn detection_from_proto(index: usize, d: pb::Detection) -> Result<Detection> {
    let b = d.r#box.ok_or_else(|| Error::invalid(format!("detections[{index}].box"), "is required"))?;
    Ok(Detection {
        bbox: BBox::new(b.x, b.y, b.w, b.h),
        score: d.score,
        depth: d.depth,
        class: d.class_id,
        embedding: (!d.embedding.is_empty()).then_some(d.embedding),
    })
}

fn state_to_proto(state: TrackState) -> pb::TrackState {
    match state {
        TrackState::Tracked => pb::TrackState::Tracked,
        TrackState::Lost => pb::TrackState::Lost,
        TrackState::Removed => pb::TrackState::Removed,
    }
}

fn track_to_proto(t: &TrackOutput) -> pb::TrackOut {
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
    }
}

pub fn response_from_result(session_id: &str, r: &FrameResult) -> pb::TrackResponse {
    let t = r.timings();
    pb::TrackResponse {
        frame_index: r.step.frame,
        tracks: r.step.tracks.iter().map(track_to_proto).collect(),
        removed: r.step.removed.clone(),
        timings: Some(pb::Timings {
            tracker_us: t.tracker_us,
            server_us: t.server_us,
            preprocess_us: t.preprocess_us,
            detector_queue_us: t.detector_queue_us,
            detector_us: t.detector_us,
            detector_batch: t.detector_batch,
            detections: t.detections,
        }),
        error: None,
        replayed: r.replayed,
        session_id: session_id.to_string(),
        resumed_from_frame: None,
        pose: r.pose.map(pose_to_proto),
    }
}

/// A rejected frame inside a stream: answered in-band, the stream goes on.
pub fn response_from_error(session_id: &str, frame_index: u64, e: &Error) -> pb::TrackResponse {
    pb::TrackResponse {
        frame_index,
        error: Some(pb::FrameError { code: e.code_name().to_string(), message: e.wire_message() }),
        session_id: session_id.to_string(),
        ..Default::default()
    }
}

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
    }
}

pub fn history_to_proto(frames: Vec<HistoryFrame>, next: Option<u64>) -> pb::TrackHistoryResponse {
    let frames = frames
        .into_iter()
        .map(|f| pb::HistoryFrame {
            frame_index: f.frame_index,
            tracks: f
                .tracks
                .into_iter()
                .map(|t| pb::HistoryTrack {
                    id: t.id,
                    state: state_to_proto(t.state) as i32,
                    r#box: Some(pb::Box {
                        x: f64::from(t.bbox.x),
                        y: f64::from(t.bbox.y),
                        w: f64::from(t.bbox.w),
                        h: f64::from(t.bbox.h),
                    }),
                    theta: t.theta,
                    theta_velocity: t.theta_velocity,
                    y_center: t.y_center,
                    aspect: t.aspect,
                    height: t.height,
                    depth: t.depth,
                    score: t.score,
                    map: t.map.map(|m| pb::MapMotion {
                        x: f64::from(m.x),
                        y: f64::from(m.y),
                        vx: f64::from(m.vx),
                        vy: f64::from(m.vy),
                    }),
                })
                .collect(),
        })
        .collect();
    pb::TrackHistoryResponse { frames, next_from_frame: next }
}
