//! The track-history row format: one row per session and frame, its tracks
//! packed as fixed-size little-endian records. A row per track would cost
//! the database twenty inserts per frame at the benchmark's load; one packed
//! row keeps the write rate at the frame rate.
//!
//! Layout: a version byte (3), then per track: id u64, state u8, then f32
//! box x, y, w, h, theta, theta_velocity, y, a, h, depth (NaN when the track
//! has none), score, then the map position and velocity x, y, vx, vy (NaN
//! when the frame had no pose or the track no depth), then the fleet id u64
//! (0 for none). Version 1 rows (no map fields) and version 2 rows (no
//! fleet id) stay readable. Single precision is sub-millipixel for panoramas up to
//! 8K wide, which is all a history reader needs; the live answer and the
//! checkpoints stay in double precision.

use crate::{Error, Result};
use cylindtrack_core::tracker::{TrackOutput, TrackState};
use serde::Serialize;

const VERSION: u8 = 3;
const RECORD_V1: usize = 8 + 1 + 11 * 4;
const RECORD_V2: usize = RECORD_V1 + 4 * 4;
const RECORD: usize = RECORD_V2 + 8;

/// A stored map position (metres) and velocity (metres per second).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct HistoryMap {
    pub x: f32,
    pub y: f32,
    pub vx: f32,
    pub vy: f32,
}

/// A stored box, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct HistoryBox {
    pub x: f32,
    pub y: f32,
    pub w: f32,
    pub h: f32,
}

/// One track of one stored frame, under the names of the live answer's
/// fields (`TrackOut` in the proto).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct HistoryTrack {
    pub id: u64,
    /// tracked, lost or removed
    #[schema(value_type = String)]
    pub state: TrackState,
    #[serde(rename = "box")]
    pub bbox: HistoryBox,
    pub theta: f32,
    pub theta_velocity: f32,
    pub y_center: f32,
    pub aspect: f32,
    pub height: f32,
    pub depth: Option<f32>,
    pub score: f32,
    pub map: Option<HistoryMap>,
    /// The fleet identity (0 for none, and in rows stored before it existed).
    pub fleet_id: u64,
}

/// One stored frame.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct HistoryFrame {
    pub frame_index: u64,
    pub tracks: Vec<HistoryTrack>,
}

pub fn encode(tracks: &[TrackOutput]) -> Vec<u8> {
    let mut out = Vec::with_capacity(1 + tracks.len() * RECORD);
    out.push(VERSION);
    for t in tracks {
        out.extend_from_slice(&t.id.to_le_bytes());
        out.push(match t.state {
            TrackState::Tracked => 0,
            TrackState::Lost => 1,
            TrackState::Removed => 2,
        });
        for v in [
            t.bbox.x,
            t.bbox.y,
            t.bbox.w,
            t.bbox.h,
            t.theta,
            t.theta_velocity,
            t.y_center,
            t.aspect,
            t.height,
            t.depth.unwrap_or(f64::NAN),
            t.score,
            t.map.map_or(f64::NAN, |m| m.x),
            t.map.map_or(f64::NAN, |m| m.y),
            t.map.map_or(f64::NAN, |m| m.vx),
            t.map.map_or(f64::NAN, |m| m.vy),
        ] {
            out.extend_from_slice(&(v as f32).to_le_bytes());
        }
        out.extend_from_slice(&t.fleet_id.to_le_bytes());
    }
    out
}

pub fn decode(frame_index: u64, bytes: &[u8]) -> Result<HistoryFrame> {
    let corrupt = |why: &str| Error::Internal(format!("track history of frame {frame_index} is unreadable: {why}"));
    let (&version, body) = bytes.split_first().ok_or_else(|| corrupt("empty row"))?;
    let record = match version {
        1 => RECORD_V1,
        2 => RECORD_V2,
        VERSION => RECORD,
        _ => return Err(corrupt(&format!("format version {version}, this build reads 1 to {VERSION}"))),
    };
    if body.len() % record != 0 {
        return Err(corrupt(&format!("{} bytes is not a whole number of {record}-byte records", body.len())));
    }
    let tracks = body
        .chunks_exact(record)
        .map(|r| {
            let f = |i: usize| f32::from_le_bytes(r[9 + 4 * i..13 + 4 * i].try_into().expect("4 bytes"));
            let depth = f(9);
            HistoryTrack {
                id: u64::from_le_bytes(r[..8].try_into().expect("8 bytes")),
                state: match r[8] {
                    0 => TrackState::Tracked,
                    1 => TrackState::Lost,
                    _ => TrackState::Removed,
                },
                bbox: HistoryBox { x: f(0), y: f(1), w: f(2), h: f(3) },
                theta: f(4),
                theta_velocity: f(5),
                y_center: f(6),
                aspect: f(7),
                height: f(8),
                depth: (!depth.is_nan()).then_some(depth),
                score: f(10),
                map: (record >= RECORD_V2 && !f(11).is_nan()).then(|| HistoryMap {
                    x: f(11),
                    y: f(12),
                    vx: f(13),
                    vy: f(14),
                }),
                fleet_id: if record == RECORD {
                    u64::from_le_bytes(r[RECORD_V2..RECORD].try_into().expect("8 bytes"))
                } else {
                    0
                },
            }
        })
        .collect();
    Ok(HistoryFrame { frame_index, tracks })
}

#[cfg(test)]
mod tests {
    use super::*;
    use cylindtrack_core::geometry::BBox;

    #[test]
    fn tracks_survive_the_round_trip_in_single_precision() {
        let t = TrackOutput {
            id: 7,
            bbox: BBox::new(2040.5, 100.25, 40.0, 100.0),
            theta: -3.1,
            theta_velocity: 0.01,
            y_center: 150.0,
            aspect: 0.4,
            height: 100.0,
            y_center_velocity: 0.0,
            aspect_velocity: 0.0,
            height_velocity: 0.0,
            depth: None,
            depth_velocity: None,
            observed_depth: None,
            score: 0.9,
            class: None,
            state: TrackState::Lost,
            age: 3,
            hits: 2,
            detection: None,
            map: None,
            fleet_id: 0,
        };
        let placed = cylindtrack_core::map::MapMotion { x: 1.5e4, y: -2.25, vx: 0.5, vy: -1.0 };
        let with_depth = TrackOutput {
            id: 8,
            depth: Some(3.5),
            state: TrackState::Tracked,
            map: Some(placed),
            fleet_id: u64::MAX - 3,
            ..t.clone()
        };
        let frame = decode(12, &encode(&[t.clone(), with_depth.clone()])).unwrap();
        assert_eq!(frame.tracks[0].map, None);
        assert_eq!(frame.tracks[1].map, Some(HistoryMap { x: 1.5e4, y: -2.25, vx: 0.5, vy: -1.0 }));
        assert_eq!(frame.frame_index, 12);
        assert_eq!(frame.tracks.len(), 2);
        assert_eq!((frame.tracks[0].id, frame.tracks[0].state, frame.tracks[0].depth), (7, TrackState::Lost, None));
        assert_eq!(frame.tracks[0].bbox.x, 2040.5);
        assert_eq!((frame.tracks[1].depth, frame.tracks[1].state), (Some(3.5), TrackState::Tracked));
        assert_eq!((frame.tracks[0].fleet_id, frame.tracks[1].fleet_id), (0, u64::MAX - 3));
        assert!(decode(1, &[]).is_err());
        assert!(decode(1, &[9]).unwrap_err().to_string().contains("version 9"));
        assert!(decode(1, &[1, 0, 0]).is_err());
        // Rows written before the map fields and before the fleet id: the
        // same records cut short.
        let v3 = encode(std::slice::from_ref(&with_depth));
        let mut v1 = vec![1u8];
        v1.extend_from_slice(&v3[1..1 + RECORD_V1]);
        let old = decode(3, &v1).unwrap();
        assert_eq!((old.tracks[0].id, old.tracks[0].depth, old.tracks[0].map), (8, Some(3.5), None));
        let mut v2 = vec![2u8];
        v2.extend_from_slice(&v3[1..1 + RECORD_V2]);
        let old = decode(3, &v2).unwrap();
        assert_eq!((old.tracks[0].map, old.tracks[0].fleet_id), (frame.tracks[1].map, 0));
    }
}
