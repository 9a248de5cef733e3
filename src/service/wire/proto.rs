//! Conversions between the gRPC types and the service's own values (frame
//! answers, images, history); the tracker's and a session's are the api
//! crate's (`cylindtrack_api::proto_wire`), re-exported here.

use super::frame::{FrameInput, FramePayload, FrameResult};
use crate::detector::{ImageFormat, ImageInput};
use crate::service::proto as pb;
use crate::store::history::HistoryFrame;
use crate::{Error, Result};
use cylindtrack_api::proto_wire::{
    detection_from_proto, pose_from_proto, pose_to_proto, state_to_proto, track_to_proto,
};

pub use cylindtrack_api::proto_wire::{session_to_proto, spec_from_open};

pub fn frame_from_proto(frame: pb::Frame) -> Result<FrameInput> {
    let payload = match frame.input {
        Some(pb::frame::Input::Image(image)) => FramePayload::Image(image_from_proto(image)?),
        Some(pb::frame::Input::Detections(d)) => FramePayload::Detections(
            d.items
                .into_iter()
                .enumerate()
                .map(|(i, d)| detection_from_proto(i, d).map_err(Error::from))
                .collect::<Result<_>>()?,
        ),
        None => FramePayload::Detections(Vec::new()),
    };
    let pose = frame.pose.map(pose_from_proto);
    Ok(FrameInput { frame_index: frame.frame_index, ego_yaw: frame.ego_yaw, pose, timestamp: frame.timestamp, payload })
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
