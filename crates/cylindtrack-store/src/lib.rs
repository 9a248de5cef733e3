//! Persistence through sqlx: sessions with their leases, tracker
//! checkpoints, and track history, on SQLite (embedded, one process) or
//! PostgreSQL (shared by replicas).
//!
//! The frame path never touches the database: it hands history frames to a
//! bounded queue and checkpoints to a per-session slot (a newer checkpoint
//! supersedes an unwritten older one), and one writer task commits them in
//! batches (`writer`). Every write is fenced: it lands only for sessions whose
//! row still names this replica as owner with the epoch it claimed
//! (`lease`), so a replica that lost its lease cannot write. Reads (history,
//! listings) are in `reads`.
//!
//! The store knows sessions (`cylindtrack_api::session`) and nothing of the service:
//! its metrics are handed in as [`StoreMetrics`], as the detector pool's are.

mod checkpoint;
mod claims;
pub mod config;
mod db;
pub mod error;
mod fleet;
pub mod history;
mod lease;
mod queue;
mod reads;
mod writer;

pub use checkpoint::Checkpoint;
pub use claims::{Claim, Lease};
pub use config::{Durability, HistoryMode, StoreSettings, Target};
pub use db::{Backend, Store, StoreHealth, StoreMetrics};
pub use error::{Error, Result};
pub use queue::Release;
pub use reads::StoredSession;
