//! What is published of a session: an answered frame, and a session's
//! open or close. Subscribers (server-sent events) and the bus (NATS) take
//! the same values, serialized once whoever asks first.

use crate::map::Pose;
use crate::service::wire::frame::Timings;
use crate::service::wire::json::{FrameEventJson, TrackJson};
use crate::tracker::StepOutput;
use serde::Serialize;
use std::sync::{Arc, OnceLock};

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
            json: OnceLock::new(),
            sse: OnceLock::new(),
        }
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
