//! The `[store]` section of the service configuration.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Which per-frame track rows are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HistoryMode {
    All,
    None,
}

/// Whether a frame response waits for its history row to be committed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Durability {
    Async,
    Sync,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StoreSettings {
    /// `none` (nothing persisted), `sqlite` (the file `cylindtrack.db` under
    /// `data_dir`), `sqlite://PATH`, or `postgres://...`.
    pub url: String,
    /// Where the embedded SQLite file lives.
    pub data_dir: PathBuf,
    /// A checkpoint of the tracker every this many frames of a session.
    pub checkpoint_every: u64,
    /// Checkpoints kept per session; older ones are deleted.
    pub checkpoints_kept: u32,
    pub history: HistoryMode,
    pub durability: Durability,
    /// History frames buffered for the database; past this they are dropped
    /// and counted.
    pub queue_capacity: usize,
    /// History frames per database transaction at most.
    pub batch_size: usize,
    /// How long a replica's claim on a session lasts without renewal.
    pub lease_secs: f64,
    /// This replica's name in the `owner` column; empty means
    /// `<hostname>-<pid>-<random>`, unique per process start.
    pub replica_id: String,
    pub max_connections: u32,
    /// How long a database connection attempt may take.
    pub connect_timeout_secs: f64,
    /// With `durability = "sync"`: how long a frame waits for its commit.
    pub sync_timeout_secs: f64,
    /// History rows older than this are deleted by the writer; 0 keeps them.
    pub history_max_age_secs: f64,
    /// Past this many bytes of stored track records (the rows' `tracks`
    /// column, all sessions together) the writer deletes the oldest rows;
    /// 0 is no bound. The database's own overhead comes on top.
    pub history_max_bytes: u64,
}

impl Default for StoreSettings {
    fn default() -> Self {
        Self {
            url: "none".into(),
            data_dir: PathBuf::from("./data"),
            checkpoint_every: 30,
            checkpoints_kept: 3,
            history: HistoryMode::All,
            durability: Durability::Async,
            queue_capacity: 65_536,
            batch_size: 2048,
            lease_secs: 10.0,
            replica_id: String::new(),
            max_connections: 4,
            connect_timeout_secs: 3.0,
            sync_timeout_secs: 5.0,
            history_max_age_secs: 0.0,
            history_max_bytes: 0,
        }
    }
}

/// Where the settings point.
#[derive(Debug, Clone, PartialEq)]
pub enum Target {
    Disabled,
    Sqlite(PathBuf),
    Postgres(String),
}

impl StoreSettings {
    pub fn target(&self) -> Result<Target> {
        let url = self.url.trim();
        if url.eq_ignore_ascii_case("none") || url.is_empty() {
            Ok(Target::Disabled)
        } else if url.eq_ignore_ascii_case("sqlite") {
            Ok(Target::Sqlite(self.data_dir.join("cylindtrack.db")))
        } else if let Some(path) = url.strip_prefix("sqlite://") {
            if path.is_empty() {
                return Err(Error::Config("store.url sqlite:// needs a file path".into()));
            }
            Ok(Target::Sqlite(Path::new(path).to_path_buf()))
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Target::Postgres(url.to_string()))
        } else {
            Err(Error::Config(format!("store.url {url:?} is not one of none, sqlite, sqlite://PATH or postgres://...")))
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.target()?;
        for (name, v) in [
            ("store.checkpoint_every", self.checkpoint_every as usize),
            ("store.checkpoints_kept", self.checkpoints_kept as usize),
            ("store.queue_capacity", self.queue_capacity),
            ("store.batch_size", self.batch_size),
            ("store.max_connections", self.max_connections as usize),
        ] {
            if v == 0 {
                return Err(Error::Config(format!("{name} must be at least 1")));
            }
        }
        for (name, v) in [
            ("store.lease_secs", self.lease_secs),
            ("store.connect_timeout_secs", self.connect_timeout_secs),
            ("store.sync_timeout_secs", self.sync_timeout_secs),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::Config(format!("{name} must be a positive number of seconds, got {v}")));
            }
        }
        let age = self.history_max_age_secs;
        if !(age.is_finite() && age >= 0.0) {
            return Err(Error::Config(format!(
                "store.history_max_age_secs must be 0 (keep) or a positive number of seconds, got {age}"
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_name_their_backend_and_bad_ones_are_refused() {
        let mut s = StoreSettings::default();
        assert_eq!(s.target().unwrap(), Target::Disabled);
        s.url = "sqlite".into();
        s.data_dir = "/tmp/x".into();
        assert_eq!(s.target().unwrap(), Target::Sqlite("/tmp/x/cylindtrack.db".into()));
        s.url = "sqlite:///var/a.db".into();
        assert_eq!(s.target().unwrap(), Target::Sqlite("/var/a.db".into()));
        s.url = "postgres://u@h/db".into();
        assert!(matches!(s.target().unwrap(), Target::Postgres(_)));
        s.url = "mysql://h".into();
        assert!(s.validate().unwrap_err().to_string().contains("store.url"));
        s.url = "none".into();
        s.checkpoint_every = 0;
        assert!(s.validate().unwrap_err().to_string().contains("store.checkpoint_every"));
    }
}
