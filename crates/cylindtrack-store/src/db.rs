//! The database: its connection, migrations and the writer's shared state
//! (`Store`); what `lease`, `reads` and `writer` do with it is theirs.

use super::claims::Lease;
use super::config::{StoreSettings, Target};
use super::queue::Queue;
use crate::{Error, Result};
use cylindtrack_api::session::SessionKey;
use serde::Serialize;
use sqlx::any::AnyPoolOptions;
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::{AnyPool, SqlSafeStr};
use std::borrow::Cow;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Mutex, Weak};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use tokio::sync::{Notify, watch};
use tracing::info;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Sqlite => "sqlite",
            Backend::Postgres => "postgres",
        }
    }
}

/// The store's metric handles, registered by whoever owns the registry.
#[derive(Clone)]
pub struct StoreMetrics {
    pub queue_depth: prometheus::IntGauge,
    pub history_rows: prometheus::IntCounter,
    pub history_tracks: prometheus::IntCounter,
    pub checkpoints: prometheus::IntCounter,
    pub dropped: prometheus::IntCounter,
    pub fenced: prometheus::IntCounter,
    pub write_errors: prometheus::IntCounter,
    pub degraded: prometheus::IntGauge,
    pub batch_seconds: prometheus::Histogram,
    pub sessions_restored: prometheus::IntCounter,
    /// History rows deleted by the retention settings.
    pub retention_deleted: prometheus::IntCounter,
}

/// Readiness as `/readyz` reports it.
#[derive(Debug, Clone, Serialize)]
pub struct StoreHealth {
    pub backend: &'static str,
    pub degraded: bool,
    pub queue_depth: usize,
    pub last_error: Option<String>,
}

pub struct Store {
    pub(super) pool: AnyPool,
    pub(super) backend: Backend,
    pub(super) settings: StoreSettings,
    pub(super) replica: String,
    pub(super) metrics: StoreMetrics,
    pub(super) queue: Mutex<Queue>,
    /// Wakes the writer (work queued, or a flush asked for).
    pub(super) wake: Notify,
    /// Signalled after every batch the writer finishes, so that waiters for a
    /// pending checkpoint or an empty queue re-check without polling.
    pub(super) batch_done: Notify,
    pub(super) next_seq: AtomicU64,
    /// The highest history sequence number the writer has finished with.
    pub(super) committed: watch::Sender<u64>,
    pub(super) degraded: AtomicBool,
    pub(super) last_error: Mutex<Option<String>>,
    pub(super) leases: Mutex<HashMap<SessionKey, Weak<Lease>>>,
    /// Serializes claims, so that two attaches of one new session on this
    /// replica cannot both bump its epoch.
    pub(super) claims: tokio::sync::Mutex<()>,
    pub(super) dropped_logged: AtomicUsize,
    /// Held for the process's life with SQLite: one process per data file.
    pub(super) _lock: Option<std::fs::File>,
}

pub(super) fn now_ms() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

pub(super) fn db_err(what: &str) -> impl Fn(sqlx::Error) -> Error + '_ {
    move |e| Error::Unavailable(format!("database: {what}: {e}"))
}

pub(super) fn frame_i64(frame: u64) -> Option<i64> {
    i64::try_from(frame).ok()
}

fn migrator(backend: Backend) -> Migrator {
    let sqls: [&'static str; 4] = match backend {
        Backend::Sqlite => [
            include_str!("../../../migrations/sqlite/0001_sessions_checkpoints_history.sql"),
            include_str!("../../../migrations/sqlite/0002_history_retention.sql"),
            include_str!("../../../migrations/sqlite/0003_session_frames.sql"),
            include_str!("../../../migrations/sqlite/0004_fleet_state.sql"),
        ],
        Backend::Postgres => [
            include_str!("../../../migrations/postgres/0001_sessions_checkpoints_history.sql"),
            include_str!("../../../migrations/postgres/0002_history_retention.sql"),
            include_str!("../../../migrations/postgres/0003_session_frames.sql"),
            include_str!("../../../migrations/postgres/0004_fleet_state.sql"),
        ],
    };
    let names = ["sessions checkpoints history", "history retention", "session frames", "fleet state"];
    Migrator::with_migrations(
        sqls.into_iter()
            .zip(names)
            .zip(1..)
            .map(|((sql, name), version)| {
                Migration::new(version, Cow::Borrowed(name), MigrationType::Simple, sql.into_sql_str(), false)
            })
            .collect(),
    )
}

fn default_replica_id() -> String {
    let host = std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "replica".into());
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    format!("{host}-{}-{nanos:08x}", std::process::id())
}

impl Store {
    /// Connects, runs the migrations, and returns the store; `None` when
    /// persistence is off.
    pub async fn open(settings: &StoreSettings, metrics: StoreMetrics) -> Result<Option<std::sync::Arc<Store>>> {
        settings.validate()?;
        sqlx::any::install_default_drivers();
        let (backend, url, lock) = match settings.target()? {
            Target::Disabled => return Ok(None),
            Target::Sqlite(path) => {
                let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
                let lock_path = path.with_extension("lock");
                let lock = std::fs::File::create(&lock_path).map_err(|e| Error::io(&lock_path, e))?;
                // SQLite has no leases between processes: two servers on one
                // file would both claim every session.
                lock.try_lock().map_err(|_| {
                    Error::Unavailable(format!(
                        "{} is in use by another cylindtrack process (lock {})",
                        path.display(),
                        lock_path.display()
                    ))
                })?;
                (Backend::Sqlite, format!("sqlite://{}?mode=rwc", path.display()), Some(lock))
            }
            Target::Postgres(url) => (Backend::Postgres, url, None),
        };
        let mut options = AnyPoolOptions::new()
            .max_connections(settings.max_connections)
            .acquire_timeout(Duration::from_secs_f64(settings.connect_timeout_secs));
        if backend == Backend::Sqlite {
            options = options.after_connect(|conn, _| {
                Box::pin(async move {
                    // WAL: readers (the history API) never block the writer;
                    // NORMAL: a power cut may lose the last commits, never corrupt.
                    // Pages freed by the history retention go back to the
                    // file system (`writer::apply_retention`); SQLite takes
                    // this only before the first table exists, so a file made
                    // by an older build keeps reusing its free pages instead.
                    sqlx::query("PRAGMA auto_vacuum = INCREMENTAL").execute(&mut *conn).await?;
                    sqlx::query("PRAGMA journal_mode = WAL").execute(&mut *conn).await?;
                    sqlx::query("PRAGMA synchronous = NORMAL").execute(&mut *conn).await?;
                    // A second writer (a claim, the lease renewer) waits for
                    // the lock instead of failing with "database is locked";
                    // write transactions begin IMMEDIATE (`Store::begin_write`)
                    // so that the wait happens here and not at a read's upgrade.
                    sqlx::query("PRAGMA busy_timeout = 10000").execute(&mut *conn).await?;
                    Ok(())
                })
            });
        }
        let pool = options
            .connect(&url)
            .await
            .map_err(|e| Error::Unavailable(format!("cannot connect to the store at {}: {e}", redact(&url))))?;
        migrator(backend)
            .run(&pool)
            .await
            .map_err(|e| Error::Unavailable(format!("store migrations failed on {}: {e}", redact(&url))))?;
        let replica = if settings.replica_id.is_empty() { default_replica_id() } else { settings.replica_id.clone() };
        info!(backend = backend.name(), replica = %replica, "store ready");
        Ok(Some(std::sync::Arc::new(Store {
            pool,
            backend,
            settings: settings.clone(),
            replica,
            metrics,
            queue: Mutex::new(Queue::default()),
            wake: Notify::new(),
            batch_done: Notify::new(),
            next_seq: AtomicU64::new(1),
            committed: watch::channel(0).0,
            degraded: AtomicBool::new(false),
            last_error: Mutex::new(None),
            leases: Mutex::new(HashMap::new()),
            claims: tokio::sync::Mutex::new(()),
            dropped_logged: AtomicUsize::new(0),
            _lock: lock,
        })))
    }

    /// A transaction that writes. On SQLite it takes the write lock at once
    /// (`BEGIN IMMEDIATE`): a deferred transaction that reads first and then
    /// writes cannot wait for the lock at its upgrade and fails with
    /// "database is locked" when another connection wrote in between.
    pub(super) async fn begin_write(&self, what: &str) -> Result<sqlx::Transaction<'static, sqlx::Any>> {
        match self.backend {
            Backend::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await.map_err(db_err(what)),
            Backend::Postgres => self.pool.begin().await.map_err(db_err(what)),
        }
    }

    pub fn settings(&self) -> &StoreSettings {
        &self.settings
    }

    pub fn replica_id(&self) -> &str {
        &self.replica
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub fn health(&self) -> StoreHealth {
        let queue_depth = self.queue.lock().expect("store queue").depth();
        StoreHealth {
            backend: self.backend.name(),
            degraded: self.degraded.load(Ordering::SeqCst),
            queue_depth,
            last_error: self.last_error.lock().expect("store error").clone(),
        }
    }
}

/// A URL without its password, for messages and logs.
fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => {
            let creds = &url[s + 3..at];
            match creds.split_once(':') {
                Some((user, _)) => format!("{}{user}:***{}", &url[..s + 3], &url[at..]),
                None => url.to_string(),
            }
        }
        _ => url.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_never_reach_messages() {
        assert_eq!(redact("postgres://u:secret@h:5432/db"), "postgres://u:***@h:5432/db");
        assert_eq!(redact("postgres://u@h/db"), "postgres://u@h/db");
        assert_eq!(redact("sqlite://./data/x.db?mode=rwc"), "sqlite://./data/x.db?mode=rwc");
    }
}
