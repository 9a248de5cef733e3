//! What waits for the writer: history frames in order, and one checkpoint
//! slot per session (a newer checkpoint supersedes an unwritten one).

use super::claims::Lease;
use cylindtrack_api::session::SessionKey;
use cylindtrack_core::tracker::StepOutput;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;

pub(super) struct HistoryItem {
    pub(super) lease: Arc<Lease>,
    pub(super) frame: i64,
    pub(super) step: Arc<StepOutput>,
    pub(super) seq: u64,
}

pub(super) struct CheckpointItem {
    pub(super) lease: Arc<Lease>,
    pub(super) frame: i64,
    /// Frames the session has tracked since it was created (its listing's
    /// `frames` while it is only stored).
    pub(super) frames: i64,
    pub(super) reason: &'static str,
    /// `None`: nothing to checkpoint (no frame yet), only the release.
    pub(super) state: Option<String>,
    /// Release the lease after writing (eviction, close, drain).
    pub(super) release: Option<Release>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Release {
    Evicted,
    Closed,
    Drained,
}

#[derive(Default)]
pub(super) struct Queue {
    pub(super) history: VecDeque<HistoryItem>,
    pub(super) checkpoints: HashMap<SessionKey, CheckpointItem>,
    /// History frames the writer has taken but not yet committed; they count
    /// against the bound like queued ones.
    pub(super) inflight: usize,
    /// Sessions whose checkpoint the writer has taken but not yet committed:
    /// until it lands, a claim would read the one before it, and a shutdown
    /// would lose it.
    pub(super) checkpoints_inflight: HashSet<SessionKey>,
}

impl Queue {
    pub(super) fn depth(&self) -> usize {
        self.history.len() + self.inflight + self.checkpoints.len()
    }

    pub(super) fn is_empty(&self) -> bool {
        self.history.is_empty()
            && self.checkpoints.is_empty()
            && self.inflight == 0
            && self.checkpoints_inflight.is_empty()
    }

    pub(super) fn checkpoint_pending(&self, key: &SessionKey) -> bool {
        self.checkpoints.contains_key(key) || self.checkpoints_inflight.contains(key)
    }
}
