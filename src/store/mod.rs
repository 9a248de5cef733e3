//! Persistence through sqlx: sessions with their leases, tracker
//! checkpoints, and track history, on SQLite (embedded, one process) or
//! PostgreSQL (shared by replicas).
//!
//! The frame path never touches the database: it hands history frames to a
//! bounded queue and checkpoints to a per-session slot (a newer checkpoint
//! supersedes an unwritten older one), and one writer task commits them in
//! batches. Every write is fenced: it lands only for sessions whose row still
//! names this replica as owner with the epoch it claimed, so a replica that
//! lost its lease cannot write.

pub mod config;
pub mod history;

use crate::service::metrics::Metrics;
use crate::service::sessions::{SessionKey, SessionSpec};
use crate::tracker::{StepOutput, Tracker};
use crate::{Error, Result};
pub use config::{Durability, HistoryMode, StoreSettings, Target};
use serde::{Deserialize, Serialize};
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::{AnyPool, AssertSqlSafe, Row, SqlSafeStr};
use std::borrow::Cow;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tokio::sync::{Notify, watch};
use tracing::{info, warn};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// What a checkpoint holds: the tracker (its serde form restores a tracker
/// whose outputs continue bit for bit) and the session's counters.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Checkpoint {
    pub tracker: Tracker,
    pub frames: u64,
    pub last_tracker_us: u64,
}

/// A replica's claim on one session. `lost` flips when a write or a lease
/// check finds that another replica holds the session now.
#[derive(Debug)]
pub struct Lease {
    pub key: SessionKey,
    pub epoch: i64,
    lost: AtomicBool,
}

impl Checkpoint {
    /// The stored form, written from borrowed parts so that the frame path
    /// does not clone the tracker.
    pub fn encode(tracker: &Tracker, frames: u64, last_tracker_us: u64) -> Result<String> {
        #[derive(Serialize)]
        struct Parts<'a> {
            tracker: &'a Tracker,
            frames: u64,
            last_tracker_us: u64,
        }
        serde_json::to_string(&Parts { tracker, frames, last_tracker_us })
            .map_err(|e| Error::Internal(format!("checkpoint does not serialize: {e}")))
    }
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
}

struct HistoryItem {
    lease: Arc<Lease>,
    frame: i64,
    step: Arc<StepOutput>,
    seq: u64,
}

struct CheckpointItem {
    lease: Arc<Lease>,
    frame: i64,
    reason: &'static str,
    /// `None`: nothing to checkpoint (no frame yet), only the release.
    state: Option<String>,
    /// Release the lease after writing (eviction, close, drain).
    release: Option<Release>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Release {
    Evicted,
    Closed,
    Drained,
}

#[derive(Default)]
struct Queue {
    history: VecDeque<HistoryItem>,
    checkpoints: HashMap<SessionKey, CheckpointItem>,
    /// History frames the writer has taken but not yet committed; they count
    /// against the bound like queued ones.
    inflight: usize,
    /// Sessions whose checkpoint the writer has taken but not yet committed:
    /// until it lands, a claim would read the one before it, and a shutdown
    /// would lose it.
    checkpoints_inflight: HashSet<SessionKey>,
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
    pool: AnyPool,
    backend: Backend,
    settings: StoreSettings,
    replica: String,
    metrics: Arc<Metrics>,
    queue: Mutex<Queue>,
    wake: Notify,
    next_seq: AtomicU64,
    /// The highest history sequence number the writer has finished with.
    committed: watch::Sender<u64>,
    degraded: AtomicBool,
    last_error: Mutex<Option<String>>,
    leases: Mutex<HashMap<SessionKey, Weak<Lease>>>,
    /// Serializes claims, so that two attaches of one new session on this
    /// replica cannot both bump its epoch.
    claims: tokio::sync::Mutex<()>,
    stopping: AtomicBool,
    dropped_logged: AtomicUsize,
    /// Held for the process's life with SQLite: one process per data file.
    _lock: Option<std::fs::File>,
}

fn now_ms() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

fn db_err(what: &str) -> impl Fn(sqlx::Error) -> Error + '_ {
    move |e| Error::Unavailable(format!("database: {what}: {e}"))
}

fn frame_i64(frame: u64) -> Option<i64> {
    i64::try_from(frame).ok()
}

fn migrator(backend: Backend) -> Migrator {
    let sql = match backend {
        Backend::Sqlite => include_str!("../../migrations/sqlite/0001_sessions_checkpoints_history.sql"),
        Backend::Postgres => include_str!("../../migrations/postgres/0001_sessions_checkpoints_history.sql"),
    };
    Migrator::with_migrations(vec![Migration::new(
        1,
        Cow::Borrowed("sessions checkpoints history"),
        MigrationType::Simple,
        sql.into_sql_str(),
        false,
    )])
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
    pub async fn open(settings: &StoreSettings, metrics: Arc<Metrics>) -> Result<Option<Arc<Store>>> {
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
                    sqlx::query("PRAGMA journal_mode = WAL").execute(&mut *conn).await?;
                    sqlx::query("PRAGMA synchronous = NORMAL").execute(&mut *conn).await?;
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
        info!(backend = ?backend, replica = %replica, "store ready");
        Ok(Some(Arc::new(Store {
            pool,
            backend,
            settings: settings.clone(),
            replica,
            metrics,
            queue: Mutex::new(Queue::default()),
            wake: Notify::new(),
            next_seq: AtomicU64::new(1),
            committed: watch::channel(0).0,
            degraded: AtomicBool::new(false),
            last_error: Mutex::new(None),
            leases: Mutex::new(HashMap::new()),
            claims: tokio::sync::Mutex::new(()),
            stopping: AtomicBool::new(false),
            dropped_logged: AtomicUsize::new(0),
            _lock: lock,
        })))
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
        let q = self.queue.lock().expect("store queue");
        StoreHealth {
            backend: match self.backend {
                Backend::Sqlite => "sqlite",
                Backend::Postgres => "postgres",
            },
            degraded: self.degraded.load(Ordering::SeqCst),
            queue_depth: q.history.len() + q.inflight + q.checkpoints.len(),
            last_error: self.last_error.lock().expect("store error").clone(),
        }
    }

    /// Claims the session for this replica (creating its row if new) and
    /// loads its latest checkpoint. Refused while another replica's lease
    /// on it runs. A closed session is started afresh.
    pub async fn claim(&self, key: &SessionKey, spec: &SessionSpec) -> Result<Claim> {
        let _one_at_a_time = self.claims.lock().await;
        self.wait_for_pending_checkpoint(key).await;
        let now = now_ms();
        let lease_until = now + (self.settings.lease_secs * 1000.0) as i64;
        // SQLite is one process (the file lock): a lease left by a process
        // that died is ours to take at once.
        let force = i64::from(self.backend == Backend::Sqlite);
        let spec_json = serde_json::to_string(spec).map_err(|e| Error::Internal(e.to_string()))?;
        let mut tx = self.pool.begin().await.map_err(db_err("claim"))?;
        if self.backend == Backend::Postgres {
            // A stalled owner in the middle of a batch holds the row; the
            // claim fails (and the client retries) rather than hang on it.
            sqlx::query("SET LOCAL lock_timeout = '2s'").execute(&mut *tx).await.map_err(db_err("claim"))?;
        }
        sqlx::query(
            "INSERT INTO sessions (tenant, session_id, spec, created_ms) VALUES ($1, $2, $3, $4)
             ON CONFLICT (tenant, session_id) DO NOTHING",
        )
        .bind(&key.tenant)
        .bind(&key.id)
        .bind(&spec_json)
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(db_err("claim"))?;
        let row: Option<AnyRow> = sqlx::query(
            "UPDATE sessions SET owner = $3, epoch = epoch + 1, lease_until_ms = $4
             WHERE tenant = $1 AND session_id = $2
               AND (owner = $3 OR owner = '' OR lease_until_ms < $5 OR $6 = 1)
             RETURNING epoch, spec, closed_ms",
        )
        .bind(&key.tenant)
        .bind(&key.id)
        .bind(&self.replica)
        .bind(lease_until)
        .bind(now)
        .bind(force)
        .fetch_optional(&mut *tx)
        .await
        .map_err(db_err("claim"))?;
        let Some(row) = row else {
            let holder =
                sqlx::query("SELECT owner, lease_until_ms FROM sessions WHERE tenant = $1 AND session_id = $2")
                    .bind(&key.tenant)
                    .bind(&key.id)
                    .fetch_one(&mut *tx)
                    .await
                    .map_err(db_err("claim"))?;
            let owner: String = holder.try_get("owner").map_err(db_err("claim"))?;
            let until: i64 = holder.try_get("lease_until_ms").map_err(db_err("claim"))?;
            return Err(Error::Unavailable(format!(
                "session {:?} is held by replica {owner} for another {:.1} s; retry after its lease expires",
                key.id,
                (until - now).max(0) as f64 / 1000.0
            )));
        };
        let epoch: i64 = row.try_get("epoch").map_err(db_err("claim"))?;
        let stored_spec: String = row.try_get("spec").map_err(db_err("claim"))?;
        let closed: Option<i64> = row.try_get("closed_ms").map_err(db_err("claim"))?;
        let (restored, spec) = if closed.is_some() {
            // Reopening a closed session id begins a new session.
            for sql in [
                "DELETE FROM checkpoints WHERE tenant = $1 AND session_id = $2",
                "DELETE FROM track_history WHERE tenant = $1 AND session_id = $2",
            ] {
                sqlx::query(sql).bind(&key.tenant).bind(&key.id).execute(&mut *tx).await.map_err(db_err("claim"))?;
            }
            sqlx::query(
                "UPDATE sessions SET closed_ms = NULL, last_frame = NULL, spec = $3, created_ms = $4
                 WHERE tenant = $1 AND session_id = $2",
            )
            .bind(&key.tenant)
            .bind(&key.id)
            .bind(&spec_json)
            .bind(now)
            .execute(&mut *tx)
            .await
            .map_err(db_err("claim"))?;
            (None, spec.clone())
        } else {
            let stored: SessionSpec = serde_json::from_str(&stored_spec)
                .map_err(|e| Error::Internal(format!("session {:?} has an unreadable stored spec: {e}", key.id)))?;
            let (w, h) = (stored.width, stored.height);
            if (spec.width != 0 && spec.width != w) || (spec.height != 0 && spec.height != h) {
                return Err(Error::FailedPrecondition(format!(
                    "session {:?} exists with a {w}x{h} frame; the request asks for {}x{}",
                    key.id, spec.width, spec.height
                )));
            }
            let latest = sqlx::query(
                "SELECT frame, state FROM checkpoints WHERE tenant = $1 AND session_id = $2
                 ORDER BY frame DESC LIMIT 1",
            )
            .bind(&key.tenant)
            .bind(&key.id)
            .fetch_optional(&mut *tx)
            .await
            .map_err(db_err("claim"))?;
            let restored = match latest {
                None => None,
                Some(r) => {
                    let frame: i64 = r.try_get("frame").map_err(db_err("claim"))?;
                    let state: String = r.try_get("state").map_err(db_err("claim"))?;
                    let checkpoint: Checkpoint = serde_json::from_str(&state).map_err(|e| {
                        Error::Internal(format!("checkpoint {frame} of session {:?} is unreadable: {e}", key.id))
                    })?;
                    Some((frame as u64, checkpoint))
                }
            };
            (restored, stored)
        };
        tx.commit().await.map_err(db_err("claim"))?;
        let lease = Arc::new(Lease { key: key.clone(), epoch, lost: AtomicBool::new(false) });
        self.leases.lock().expect("leases").insert(key.clone(), Arc::downgrade(&lease));
        if restored.is_some() {
            self.metrics.sessions_restored.inc();
        }
        Ok(Claim { lease, restored, spec })
    }

    async fn wait_for_pending_checkpoint(&self, key: &SessionKey) {
        // A checkpoint of this session still queued or being written (an
        // eviction or close just before this attach) is newer than anything
        // in the database: reading before it lands would resume a closed
        // session, and the claim would then fence the close's own write.
        for _ in 0..200 {
            let pending = {
                let q = self.queue.lock().expect("store queue");
                q.checkpoints.contains_key(key) || q.checkpoints_inflight.contains(key)
            };
            if !pending {
                return;
            }
            self.wake.notify_one();
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    /// Queues one frame's tracks for the history table; never blocks. Returns
    /// the sequence number a sync-durability caller waits for, or `None`
    /// when the frame was dropped (buffer full, counted and logged).
    pub fn record_frame(&self, lease: &Arc<Lease>, step: Arc<StepOutput>) -> Option<u64> {
        if self.settings.history == HistoryMode::None {
            return None;
        }
        let Some(frame) = frame_i64(step.frame) else {
            self.count_dropped(1, "a frame index beyond 2^63 cannot be stored");
            return None;
        };
        let mut q = self.queue.lock().expect("store queue");
        if q.history.len() + q.inflight >= self.settings.queue_capacity {
            drop(q);
            self.count_dropped(1, "the store queue is full");
            return None;
        }
        let seq = self.next_seq.fetch_add(1, Ordering::SeqCst);
        q.history.push_back(HistoryItem { lease: lease.clone(), frame, step, seq });
        self.metrics.store_queue_depth.set((q.history.len() + q.inflight) as i64);
        let wake = q.history.len() >= self.settings.batch_size;
        drop(q);
        if wake {
            self.wake.notify_one();
        }
        Some(seq)
    }

    fn count_dropped(&self, n: u64, why: &str) {
        self.metrics.store_dropped.inc_by(n);
        // Every drop is counted; the log says so at the first and then at
        // every thousandth, so that an outage does not flood it.
        let before = self.dropped_logged.fetch_add(n as usize, Ordering::SeqCst);
        if before == 0 || before / 1000 != (before + n as usize) / 1000 {
            warn!(dropped_total = before + n as usize, reason = why, "track history dropped");
        }
    }

    /// Queues a checkpoint (`state` from [`Checkpoint::encode`]; `None` with
    /// `frame` 0 for a session without frames) and, with `release`, gives the
    /// lease up after it is written. A newer checkpoint of the same session
    /// replaces an unwritten one.
    pub fn checkpoint(
        &self,
        lease: &Arc<Lease>,
        frame: u64,
        state: Option<String>,
        reason: &'static str,
        release: Option<Release>,
    ) {
        let Some(frame) = frame_i64(frame) else {
            warn!(session = %lease.key.id, "frame index beyond 2^63: no checkpoint");
            return;
        };
        let mut q = self.queue.lock().expect("store queue");
        // A release must not be lost to a later checkpoint of the same lease.
        let release = release.or_else(|| {
            q.checkpoints.get(&lease.key).filter(|old| Arc::ptr_eq(&old.lease, lease)).and_then(|old| old.release)
        });
        q.checkpoints.insert(lease.key.clone(), CheckpointItem { lease: lease.clone(), frame, reason, state, release });
        drop(q);
        self.wake.notify_one();
    }

    /// Releases a lease with nothing to checkpoint (a session with no frames).
    pub async fn release_now(&self, lease: &Lease, release: Release) -> Result<()> {
        let mut tx = self.pool.begin().await.map_err(db_err("release"))?;
        self.release_in(&mut tx, lease, release).await?;
        tx.commit().await.map_err(db_err("release"))
    }

    async fn release_in(
        &self,
        tx: &mut sqlx::Transaction<'_, sqlx::Any>,
        lease: &Lease,
        release: Release,
    ) -> Result<()> {
        let closed = (release == Release::Closed).then(now_ms);
        sqlx::query(
            "UPDATE sessions SET owner = '', lease_until_ms = 0, closed_ms = COALESCE($5, closed_ms)
             WHERE tenant = $1 AND session_id = $2 AND owner = $3 AND epoch = $4",
        )
        .bind(&lease.key.tenant)
        .bind(&lease.key.id)
        .bind(&self.replica)
        .bind(lease.epoch)
        .bind(closed)
        .execute(&mut **tx)
        .await
        .map_err(db_err("release"))?;
        Ok(())
    }

    /// Waits until the history frame `seq` has been committed (or fenced).
    pub async fn wait_committed(&self, seq: u64) -> Result<()> {
        let mut rx = self.committed.subscribe();
        let timeout = Duration::from_secs_f64(self.settings.sync_timeout_secs);
        match tokio::time::timeout(timeout, rx.wait_for(|c| *c >= seq)).await {
            Ok(Ok(_)) => Ok(()),
            _ => Err(Error::Unavailable(format!(
                "store.durability is sync and the frame was not committed within {} s: {}",
                self.settings.sync_timeout_secs,
                self.last_error.lock().expect("store error").clone().unwrap_or_else(|| "queue busy".into())
            ))),
        }
    }

    /// Starts the writer and the lease renewer.
    pub fn spawn(self: &Arc<Self>) -> Vec<tokio::task::JoinHandle<()>> {
        let writer = {
            let store = self.clone();
            tokio::spawn(async move { store.writer().await })
        };
        let renewer = {
            let store = self.clone();
            tokio::spawn(async move { store.renewer().await })
        };
        vec![writer, renewer]
    }

    /// Stops the writer once everything queued is written, or after `within`.
    pub async fn flush_and_stop(&self, within: Duration) {
        self.stopping.store(true, Ordering::SeqCst);
        let deadline = Instant::now() + within;
        loop {
            self.wake.notify_one();
            let empty = {
                let q = self.queue.lock().expect("store queue");
                q.history.is_empty() && q.checkpoints.is_empty() && q.inflight == 0 && q.checkpoints_inflight.is_empty()
            };
            if empty || Instant::now() >= deadline {
                if !empty {
                    warn!(health = ?self.health(), "store not flushed before shutdown");
                }
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    async fn writer(&self) {
        let mut backoff = Duration::from_millis(50);
        loop {
            let (history, checkpoints) = {
                let mut q = self.queue.lock().expect("store queue");
                let n = q.history.len().min(self.settings.batch_size);
                let history: Vec<HistoryItem> = q.history.drain(..n).collect();
                q.inflight += history.len();
                let checkpoints: Vec<CheckpointItem> = q.checkpoints.drain().map(|(_, c)| c).collect();
                q.checkpoints_inflight.extend(checkpoints.iter().map(|c| c.lease.key.clone()));
                (history, checkpoints)
            };
            if history.is_empty() && checkpoints.is_empty() {
                // Batches form while the writer waits; a short wait bounds the
                // delay of a quiet session's rows.
                let _ = tokio::time::timeout(Duration::from_millis(20), self.wake.notified()).await;
                continue;
            }
            let start = Instant::now();
            match self.write_batch(&history, &checkpoints).await {
                Ok(()) => {
                    self.metrics.store_batch_seconds.observe(start.elapsed().as_secs_f64());
                    if self.degraded.swap(false, Ordering::SeqCst) {
                        info!("store writes resumed");
                    }
                    self.metrics.store_degraded.set(0);
                    backoff = Duration::from_millis(50);
                    let top = history.iter().map(|h| h.seq).max();
                    {
                        let mut q = self.queue.lock().expect("store queue");
                        q.inflight -= history.len();
                        for c in &checkpoints {
                            q.checkpoints_inflight.remove(&c.lease.key);
                        }
                        self.metrics.store_queue_depth.set((q.history.len() + q.inflight) as i64);
                    }
                    if let Some(top) = top {
                        self.committed.send_if_modified(|c| {
                            let newer = top > *c;
                            *c = (*c).max(top);
                            newer
                        });
                    }
                }
                Err(e) => {
                    self.metrics.store_write_errors.inc();
                    if !self.degraded.swap(true, Ordering::SeqCst) {
                        warn!(error = %e, "store writes failing; buffering");
                    }
                    self.metrics.store_degraded.set(1);
                    *self.last_error.lock().expect("store error") = Some(e.to_string());
                    self.put_back(history, checkpoints);
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(1));
                }
            }
        }
    }

    /// A failed batch goes back to the front of the queue, in order.
    fn put_back(&self, history: Vec<HistoryItem>, checkpoints: Vec<CheckpointItem>) {
        let mut q = self.queue.lock().expect("store queue");
        q.inflight -= history.len();
        for item in history.into_iter().rev() {
            q.history.push_front(item);
        }
        for c in checkpoints {
            q.checkpoints_inflight.remove(&c.lease.key);
            // A checkpoint queued meanwhile is newer; keep that one.
            q.checkpoints.entry(c.lease.key.clone()).or_insert(c);
        }
        self.metrics.store_queue_depth.set((q.history.len() + q.inflight) as i64);
    }

    /// The sessions among `keys` whose rows name this replica, with their epochs.
    async fn owned(
        &self,
        tx: &mut sqlx::Transaction<'_, sqlx::Any>,
        keys: &HashSet<&SessionKey>,
        lock: bool,
    ) -> Result<HashMap<SessionKey, i64>> {
        let mut owned = HashMap::new();
        let ids: Vec<&SessionKey> = keys.iter().copied().collect();
        for chunk in ids.chunks(500) {
            let placeholders: Vec<String> = (0..chunk.len()).map(|i| format!("${}", i + 2)).collect();
            // FOR SHARE holds a takeover's UPDATE until this batch commits, so
            // a write checked here cannot land after the session moved.
            let lock = if lock && self.backend == Backend::Postgres { " FOR SHARE" } else { "" };
            let sql = format!(
                "SELECT tenant, session_id, epoch FROM sessions WHERE owner = $1 AND session_id IN ({}){lock}",
                placeholders.join(", ")
            );
            let mut query = sqlx::query(AssertSqlSafe(sql)).bind(&self.replica);
            for k in chunk {
                query = query.bind(&k.id);
            }
            for row in query.fetch_all(&mut **tx).await.map_err(db_err("lease check"))? {
                let tenant: String = row.try_get("tenant").map_err(db_err("lease check"))?;
                let id: String = row.try_get("session_id").map_err(db_err("lease check"))?;
                let epoch: i64 = row.try_get("epoch").map_err(db_err("lease check"))?;
                owned.insert(SessionKey { tenant, id }, epoch);
            }
        }
        Ok(owned)
    }

    fn fence(&self, lease: &Lease) {
        self.metrics.store_fenced.inc();
        if !lease.lost.swap(true, Ordering::SeqCst) {
            warn!(session = %lease.key.id, epoch = lease.epoch, "lease lost to another replica; this replica no longer writes the session");
        }
    }

    async fn write_batch(&self, history: &[HistoryItem], checkpoints: &[CheckpointItem]) -> Result<()> {
        let mut tx = self.pool.begin().await.map_err(db_err("begin"))?;
        let keys: HashSet<&SessionKey> =
            history.iter().map(|h| &h.lease.key).chain(checkpoints.iter().map(|c| &c.lease.key)).collect();
        let owned = self.owned(&mut tx, &keys, true).await?;
        let holds = |l: &Lease| owned.get(&l.key) == Some(&l.epoch);
        let mut fenced: Vec<&Lease> = Vec::new();
        let rows: Vec<&HistoryItem> = history
            .iter()
            .filter(|h| {
                let ok = holds(&h.lease);
                if !ok {
                    fenced.push(&h.lease);
                }
                ok
            })
            .collect();
        let mut written_rows = 0u64;
        let mut written_tracks = 0u64;
        for chunk in statement_chunks(&rows) {
            let values: Vec<String> = (0..chunk.len())
                .map(|i| {
                    let b = i * 6;
                    format!("(${}, ${}, ${}, ${}, ${}, ${})", b + 1, b + 2, b + 3, b + 4, b + 5, b + 6)
                })
                .collect();
            let sql = format!(
                "INSERT INTO track_history (tenant, session_id, frame, epoch, track_count, tracks) VALUES {}
                 ON CONFLICT (tenant, session_id, frame) DO UPDATE
                 SET epoch = excluded.epoch, track_count = excluded.track_count, tracks = excluded.tracks",
                values.join(", ")
            );
            let mut query = sqlx::query(AssertSqlSafe(sql));
            for h in chunk {
                query = query
                    .bind(&h.lease.key.tenant)
                    .bind(&h.lease.key.id)
                    .bind(h.frame)
                    .bind(h.lease.epoch)
                    .bind(h.step.tracks.len() as i64)
                    .bind(history::encode(&h.step.tracks));
                written_tracks += h.step.tracks.len() as u64;
            }
            query.execute(&mut *tx).await.map_err(db_err("history insert"))?;
            written_rows += chunk.len() as u64;
        }
        let mut written_checkpoints = 0u64;
        for c in checkpoints {
            if !holds(&c.lease) {
                fenced.push(&c.lease);
                continue;
            }
            let k = &c.lease.key;
            let Some(state) = &c.state else {
                if let Some(r) = c.release {
                    self.release_in(&mut tx, &c.lease, r).await?;
                }
                continue;
            };
            sqlx::query(
                "INSERT INTO checkpoints (tenant, session_id, frame, epoch, owner, reason, created_ms, state)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8)
                 ON CONFLICT (tenant, session_id, frame) DO UPDATE
                 SET epoch = excluded.epoch, owner = excluded.owner, reason = excluded.reason,
                     created_ms = excluded.created_ms, state = excluded.state",
            )
            .bind(&k.tenant)
            .bind(&k.id)
            .bind(c.frame)
            .bind(c.lease.epoch)
            .bind(&self.replica)
            .bind(c.reason)
            .bind(now_ms())
            .bind(state)
            .execute(&mut *tx)
            .await
            .map_err(db_err("checkpoint insert"))?;
            sqlx::query(
                "DELETE FROM checkpoints WHERE tenant = $1 AND session_id = $2 AND frame < (
                   SELECT MIN(frame) FROM (SELECT frame FROM checkpoints WHERE tenant = $1 AND session_id = $2
                                           ORDER BY frame DESC LIMIT $3) AS kept)",
            )
            .bind(&k.tenant)
            .bind(&k.id)
            .bind(i64::from(self.settings.checkpoints_kept))
            .execute(&mut *tx)
            .await
            .map_err(db_err("checkpoint retention"))?;
            sqlx::query("UPDATE sessions SET last_frame = $3 WHERE tenant = $1 AND session_id = $2")
                .bind(&k.tenant)
                .bind(&k.id)
                .bind(c.frame)
                .execute(&mut *tx)
                .await
                .map_err(db_err("session update"))?;
            if let Some(r) = c.release {
                self.release_in(&mut tx, &c.lease, r).await?;
            }
            written_checkpoints += 1;
        }
        tx.commit().await.map_err(db_err("commit"))?;
        for l in fenced {
            self.fence(l);
        }
        self.metrics.store_history_rows.inc_by(written_rows);
        self.metrics.store_history_tracks.inc_by(written_tracks);
        self.metrics.store_checkpoints.inc_by(written_checkpoints);
        Ok(())
    }

    /// Renews this replica's leases and finds the ones it lost.
    async fn renewer(&self) {
        let every = Duration::from_secs_f64(self.settings.lease_secs / 3.0);
        loop {
            tokio::time::sleep(every).await;
            if let Err(e) = self.renew_once().await {
                warn!(error = %e, "lease renewal failed");
                *self.last_error.lock().expect("store error") = Some(e.to_string());
            }
        }
    }

    pub async fn renew_once(&self) -> Result<()> {
        let live: Vec<Arc<Lease>> = {
            let mut leases = self.leases.lock().expect("leases");
            leases.retain(|_, l| l.strong_count() > 0);
            leases.values().filter_map(Weak::upgrade).filter(|l| !l.is_lost()).collect()
        };
        if live.is_empty() {
            return Ok(());
        }
        let until = now_ms() + (self.settings.lease_secs * 1000.0) as i64;
        sqlx::query("UPDATE sessions SET lease_until_ms = $1 WHERE owner = $2 AND closed_ms IS NULL")
            .bind(until)
            .bind(&self.replica)
            .execute(&self.pool)
            .await
            .map_err(db_err("lease renewal"))?;
        let mut tx = self.pool.begin().await.map_err(db_err("lease check"))?;
        let keys: HashSet<&SessionKey> = live.iter().map(|l| &l.key).collect();
        let owned = self.owned(&mut tx, &keys, false).await?;
        tx.commit().await.map_err(db_err("lease check"))?;
        for l in &live {
            if owned.get(&l.key) != Some(&l.epoch) {
                self.fence(l);
            }
        }
        Ok(())
    }

    /// Stored history of a session, frames `from..=to`, at most `limit` frames.
    pub async fn history(
        &self,
        key: &SessionKey,
        from: u64,
        to: u64,
        limit: u32,
    ) -> Result<Vec<history::HistoryFrame>> {
        let from = frame_i64(from).unwrap_or(i64::MAX);
        let to = frame_i64(to).unwrap_or(i64::MAX);
        let rows = sqlx::query(
            "SELECT frame, tracks FROM track_history WHERE tenant = $1 AND session_id = $2 AND frame >= $3 AND frame <= $4
             ORDER BY frame LIMIT $5",
        )
        .bind(&key.tenant)
        .bind(&key.id)
        .bind(from)
        .bind(to)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await
        .map_err(db_err("history read"))?;
        rows.iter()
            .map(|r| {
                let frame: i64 = r.try_get("frame").map_err(db_err("history read"))?;
                let tracks: Vec<u8> = r.try_get("tracks").map_err(db_err("history read"))?;
                history::decode(frame as u64, &tracks)
            })
            .collect()
    }

    /// Whether the session has a row (for a history read's 404).
    pub async fn session_exists(&self, key: &SessionKey) -> Result<bool> {
        let row = sqlx::query("SELECT 1 AS one FROM sessions WHERE tenant = $1 AND session_id = $2")
            .bind(&key.tenant)
            .bind(&key.id)
            .fetch_optional(&self.pool)
            .await
            .map_err(db_err("session read"))?;
        Ok(row.is_some())
    }
}

/// Splits rows into statements of 256, 128, ..., 1 rows. Both drivers
/// prepare and cache a statement per distinct SQL text: a handful of fixed
/// sizes are prepared once, where any-length batches would be prepared anew
/// each time (and preparing a many-row INSERT costs more than running it).
fn statement_chunks<T>(rows: &[T]) -> Vec<&[T]> {
    let mut out = Vec::new();
    let mut rest = rows;
    while !rest.is_empty() {
        let n = if rest.len() >= 256 { 256 } else { 1 << (usize::BITS - 1 - rest.len().leading_zeros()) };
        let (head, tail) = rest.split_at(n);
        out.push(head);
        rest = tail;
    }
    out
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
    fn statements_come_in_a_few_fixed_sizes() {
        let rows: Vec<u32> = (0..600).collect();
        let sizes: Vec<usize> = statement_chunks(&rows).iter().map(|c| c.len()).collect();
        assert_eq!(sizes, [256, 256, 64, 16, 8]);
        assert_eq!(statement_chunks(&rows[..1]).len(), 1);
        assert!(statement_chunks::<u32>(&[]).is_empty());
    }

    #[test]
    fn passwords_never_reach_messages() {
        assert_eq!(redact("postgres://u:secret@h:5432/db"), "postgres://u:***@h:5432/db");
        assert_eq!(redact("postgres://u@h/db"), "postgres://u@h/db");
        assert_eq!(redact("sqlite://./data/x.db?mode=rwc"), "sqlite://./data/x.db?mode=rwc");
    }
}
