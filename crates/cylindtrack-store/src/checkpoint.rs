//! A session's checkpoint: its tracker's whole state and the counters that
//! go with it, in the form the store keeps.

use crate::{Error, Result};
use cylindtrack_core::tracker::Tracker;
use serde::{Deserialize, Serialize};

/// What a checkpoint holds: the tracker (its serde form restores a tracker
/// whose outputs continue bit for bit) and the session's counters.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Checkpoint {
    pub tracker: Tracker,
    pub frames: u64,
    pub last_tracker_us: u64,
    /// The camera in the map at the checkpoint's frame, so that the next
    /// frame's ego yaw and map velocities continue as without a restart.
    #[serde(default)]
    pub camera: Option<cylindtrack_core::map::CameraInMap>,
    /// A stateful detector's state after the checkpoint's frame, so that the
    /// frames after it detect as they would have without a restart.
    #[serde(default)]
    pub detector_state: Option<cylindtrack_detector::StreamState>,
}

impl Checkpoint {
    /// A stored checkpoint, read and checked ([`Tracker::check_restored`]).
    pub fn decode(stored: &[u8]) -> Result<Checkpoint> {
        let checkpoint: Checkpoint = serde_json::from_slice(stored).map_err(|e| {
            Error::invalid(
                "checkpoint",
                cylindtrack_core::text::truncate(cylindtrack_core::text::in_api_terms(&e.to_string()), 256),
            )
        })?;
        checkpoint.tracker.check_restored()?;
        if let Some(c) = &checkpoint.camera {
            c.check_restored("checkpoint.camera")?;
        }
        Ok(checkpoint)
    }

    /// The stored form, written from borrowed parts so that the frame path
    /// does not clone the tracker.
    pub fn encode(
        tracker: &Tracker,
        frames: u64,
        last_tracker_us: u64,
        camera: Option<&cylindtrack_core::map::CameraInMap>,
        detector_state: Option<&cylindtrack_detector::StreamState>,
    ) -> Result<String> {
        #[derive(Serialize)]
        struct Parts<'a> {
            tracker: &'a Tracker,
            frames: u64,
            last_tracker_us: u64,
            #[serde(skip_serializing_if = "Option::is_none")]
            camera: Option<&'a cylindtrack_core::map::CameraInMap>,
            #[serde(skip_serializing_if = "Option::is_none")]
            detector_state: Option<&'a cylindtrack_detector::StreamState>,
        }
        serde_json::to_string(&Parts { tracker, frames, last_tracker_us, camera, detector_state })
            .map_err(|e| Error::Internal(format!("checkpoint does not serialize: {e}")))
    }
}
