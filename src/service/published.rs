//! What is published of a session: an answered frame, and a session's
//! open or close; and of a tenant's fleet, what a frame changed in it. Subscribers (server-sent events) and the bus (NATS) take
//! the same values, serialized once whoever asks first.

use crate::fleet::FleetView;
use crate::map::Pose;
pub use crate::service::wire::frame::FleetInputJson;
use crate::service::wire::frame::Timings;
use crate::service::wire::json::{FrameEventJson, TrackJson};
use crate::tracker::StepOutput;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, OnceLock};
use utoipa::ToSchema;

/// One answered frame as subscribers and the bus see it.
pub struct FrameEvent {
    pub tenant: Arc<str>,
    pub session_id: String,
    /// When the session was opened on this replica, Unix ms: with the frame
    /// index, the bus's de-duplication key (a reopened id starts again).
    pub opened_ms: u64,
    pub step: Arc<StepOutput>,
    pub timings: Timings,
    pub pose: Option<Pose>,
    pub has_image: bool,
    pub width: u32,
    pub height: u32,
    /// What a fleet fuser elsewhere (`cylindtrack fuse`) needs beyond the
    /// tracks: present on stepped frames when the bus publishes frames.
    pub fleet_input: Option<Arc<FleetInputJson>>,
    json: OnceLock<String>,
    sse: OnceLock<bytes::Bytes>,
}

impl FrameEvent {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        tenant: Arc<str>,
        session_id: String,
        opened_ms: u64,
        step: Arc<StepOutput>,
        timings: Timings,
        pose: Option<Pose>,
        has_image: bool,
        (width, height): (u32, u32),
    ) -> Self {
        Self {
            tenant,
            session_id,
            opened_ms,
            step,
            timings,
            pose,
            has_image,
            width,
            height,
            fleet_input: None,
            json: OnceLock::new(),
            sse: OnceLock::new(),
        }
    }

    /// The same event carrying what a fleet fuser on the bus needs.
    pub fn with_fleet_input(self, fleet_input: Option<Arc<FleetInputJson>>) -> Self {
        Self { fleet_input, ..self }
    }

    /// The JSON of the event (the HTTP frame answer's fields, with the
    /// frame size and whether `/image` has this frame), made once.
    pub fn json(&self) -> &str {
        self.json.get_or_init(|| self.json_of(self.step.tracks.len()))
    }

    /// The JSON with the first `kept` tracks only (`tracks_total` says how
    /// many there were when that is fewer).
    fn json_of(&self, kept: usize) -> String {
        let total = self.step.tracks.len();
        let body = FrameEventJson {
            session_id: &self.session_id,
            frame_index: self.step.frame,
            tracks: self.step.tracks.iter().take(kept).map(TrackJson::from).collect(),
            tracks_total: (kept < total).then_some(total),
            removed: &self.step.removed,
            timings: self.timings,
            pose: self.pose,
            has_image: self.has_image,
            width: self.width,
            height: self.height,
            fleet_input: self.fleet_input.as_deref(),
        };
        serde_json::to_string(&body).expect("a frame event serializes")
    }

    /// The JSON with as many of the first tracks as fit in `max_bytes`, if
    /// the event fits at all (for a bus that takes messages of a bounded
    /// size). A binary search over the count: a track's JSON varies in size.
    pub fn json_within(&self, max_bytes: usize) -> Option<String> {
        if self.json().len() <= max_bytes {
            return Some(self.json().to_string());
        }
        let (mut fits, mut over) = (0usize, self.step.tracks.len());
        let mut best = Some(self.json_of(0)).filter(|j| j.len() <= max_bytes)?;
        while over - fits > 1 {
            let mid = fits + (over - fits) / 2;
            let candidate = self.json_of(mid);
            if candidate.len() <= max_bytes {
                (fits, best) = (mid, candidate);
            } else {
                over = mid;
            }
        }
        Some(best)
    }

    /// The whole SSE record of the event (compact JSON holds no newline, so
    /// one `data:` line), made once and shared by every subscriber.
    pub fn sse(&self) -> &bytes::Bytes {
        self.sse.get_or_init(|| {
            bytes::Bytes::from(format!("event: frame\nid: {}\ndata: {}\n\n", self.step.frame, self.json()))
        })
    }
}

/// A session opened, closed, evicted or lost to another replica.
#[derive(Debug, Clone, Serialize)]
pub struct SessionChange {
    pub kind: &'static str,
    pub tenant: String,
    pub session_id: String,
    pub unix_ms: u64,
}

impl SessionChange {
    pub fn json(&self) -> String {
        serde_json::to_string(self).expect("a session change serializes")
    }
}

/// A session track bound to a fleet track.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetFeedJson {
    pub session_id: String,
    pub track_id: u64,
}

/// A fleet track as `/v1/fleet/tracks`, its events and `WatchFleet` show it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetTrackJson {
    pub fleet_id: u64,
    /// Map frame, metres.
    pub x: f64,
    pub y: f64,
    /// Metres per second.
    pub vx: f64,
    pub vy: f64,
    /// The position's covariance `[xx, xy, yy]`, square metres.
    pub covariance: [f64; 3],
    /// Fed by a live session track now; a lost one is kept for
    /// `fleet.fuser.lost_seconds`, at its coasted position.
    pub active: bool,
    /// Seconds (Unix time) of the latest frame that fed it.
    pub last_seen: f64,
    pub feeds: Vec<FleetFeedJson>,
}

impl From<&FleetView> for FleetTrackJson {
    fn from(v: &FleetView) -> Self {
        let e = &v.estimate;
        FleetTrackJson {
            fleet_id: v.id,
            x: e.x,
            y: e.y,
            vx: e.vx,
            vy: e.vy,
            covariance: [e.cov.xx, e.cov.xy, e.cov.yy],
            active: v.active,
            last_seen: v.last_seen,
            feeds: v.feeds.iter().map(|(s, t)| FleetFeedJson { session_id: s.clone(), track_id: *t }).collect(),
        }
    }
}

/// The tenant's fleet at one time, or what one frame changed in it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetUpdateJson {
    /// Seconds (Unix time) the positions are given at.
    pub time: f64,
    /// `snapshot`: every fleet track; `update`: those a frame changed.
    pub kind: String,
    pub tracks: Vec<FleetTrackJson>,
    /// Fleet ids gone (merged into another, or forgotten).
    pub removed: Vec<u64>,
}

/// An update as subscribers and the bus take it, serialized once.
pub struct FleetUpdate {
    pub tenant: Arc<str>,
    /// Per tenant and replica, from 1: the bus's de-duplication key with
    /// the replica's start time.
    pub seq: u64,
    pub started_ms: u64,
    pub body: FleetUpdateJson,
    json: OnceLock<String>,
}

impl FleetUpdate {
    pub fn new(tenant: Arc<str>, seq: u64, started_ms: u64, body: FleetUpdateJson) -> Self {
        Self { tenant, seq, started_ms, body, json: OnceLock::new() }
    }

    pub fn json(&self) -> &str {
        self.json.get_or_init(|| serde_json::to_string(&self.body).expect("fleet updates serialize"))
    }
}
