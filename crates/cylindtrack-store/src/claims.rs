//! A replica's claim on a session, and what claiming it gives back.

use super::checkpoint::Checkpoint;
use cylindtrack_api::session::{SessionKey, SessionSpec};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A replica's claim on one session. `lost` flips when a write or a lease
/// check finds that another replica holds the session now.
#[derive(Debug)]
pub struct Lease {
    pub key: SessionKey,
    pub epoch: i64,
    pub(super) lost: AtomicBool,
}

impl Lease {
    pub fn is_lost(&self) -> bool {
        self.lost.load(Ordering::SeqCst)
    }
}

/// The outcome of claiming a session.
pub struct Claim {
    pub lease: Arc<Lease>,
    /// The latest checkpoint's frame and contents, when there is one.
    pub restored: Option<(u64, Checkpoint)>,
    /// The spec stored with the session (the request's, for a new session).
    pub spec: SessionSpec,
    /// The replica that held the session before (its lease had run out, or
    /// with SQLite its process was gone), when the claim took it over.
    pub taken_from: Option<String>,
    /// When the session was first created (Unix ms); now for a new or
    /// reopened one.
    pub created_ms: i64,
}
