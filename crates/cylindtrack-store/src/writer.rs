//! The write-behind writer: the frame path queues history frames and
//! checkpoints without waiting; one task commits them in batches, fenced by
//! the sessions' leases, and enforces the history retention settings.

use super::claims::Lease;
use super::db::{Backend, Store, db_err, frame_i64, now_ms};
use super::history;
use super::queue::{CheckpointItem, HistoryItem, Queue, Release};
use crate::{Error, Result};
use cylindtrack_api::session::SessionKey;
use cylindtrack_core::tracker::StepOutput;
use sqlx::{AssertSqlSafe, Row};
use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use tracing::{info, warn};

use super::config::HistoryMode;

/// How often the writer applies the retention settings.
const RETENTION_EVERY: Duration = Duration::from_secs(5);
/// History rows deleted per statement, so that one retention pass never
/// holds the database for long.
const RETENTION_CHUNK: i64 = 5000;

impl Store {
    /// Waits (bounded) until no checkpoint of `key` is queued or being written.
    pub async fn wait_for_pending_checkpoint(&self, key: &SessionKey) {
        // A checkpoint of this session still queued or being written (an
        // eviction or close just before this attach) is newer than anything
        // in the database: reading before it lands would resume a closed
        // session, and the claim would then fence the close's own write.
        self.wait_until(Duration::from_secs(2), |q| !q.checkpoint_pending(key)).await;
    }

    /// Waits until `done` holds for the queue, or `within` passes; re-checks
    /// after each batch the writer finishes. Returns whether it held.
    async fn wait_until(&self, within: Duration, done: impl Fn(&Queue) -> bool) -> bool {
        let deadline = tokio::time::Instant::now() + within;
        loop {
            let batch = self.batch_done.notified();
            tokio::pin!(batch);
            batch.as_mut().enable();
            if done(&self.queue.lock().expect("store queue")) {
                return true;
            }
            self.wake.notify_one();
            if tokio::time::timeout_at(deadline, batch).await.is_err() {
                return done(&self.queue.lock().expect("store queue"));
            }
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
        self.metrics.queue_depth.set((q.history.len() + q.inflight) as i64);
        let wake = q.history.len() >= self.settings.batch_size;
        drop(q);
        if wake {
            self.wake.notify_one();
        }
        Some(seq)
    }

    fn count_dropped(&self, n: u64, why: &str) {
        self.metrics.dropped.inc_by(n);
        // Every drop is counted; the log says so at the first and then at
        // every thousandth, so that an outage does not flood it.
        let before = self.dropped_logged.fetch_add(n as usize, Ordering::SeqCst);
        if before == 0 || before / 1000 != (before + n as usize) / 1000 {
            warn!(dropped_total = before + n as usize, reason = why, "track history dropped");
        }
    }

    /// Queues a checkpoint (`state` from [`super::checkpoint::Checkpoint::encode`]; `None`
    /// with `frame` 0 for a session without frames) and, with `release`, gives
    /// the lease up after it is written. A newer checkpoint of the same
    /// session replaces an unwritten one.
    pub fn checkpoint(
        &self,
        lease: &Arc<Lease>,
        frame: u64,
        frames: u64,
        state: Option<String>,
        reason: &'static str,
        release: Option<Release>,
    ) {
        let frames = i64::try_from(frames).unwrap_or(i64::MAX);
        let Some(frame) = frame_i64(frame) else {
            warn!(session = %lease.key.id, "frame index beyond 2^63: no checkpoint");
            return;
        };
        let mut q = self.queue.lock().expect("store queue");
        // A release must not be lost to a later checkpoint of the same lease.
        let release = release.or_else(|| {
            q.checkpoints.get(&lease.key).filter(|old| Arc::ptr_eq(&old.lease, lease)).and_then(|old| old.release)
        });
        q.checkpoints
            .insert(lease.key.clone(), CheckpointItem { lease: lease.clone(), frame, frames, reason, state, release });
        drop(q);
        self.wake.notify_one();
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

    /// Returns once everything queued is written, or after `within`.
    pub async fn flush_and_stop(&self, within: Duration) {
        if !self.wait_until(within, Queue::is_empty).await {
            let health = self.health();
            warn!(
                queue_depth = health.queue_depth,
                last_error = health.last_error.as_deref(),
                "store not flushed before shutdown"
            );
        }
    }

    async fn writer(&self) {
        let mut backoff = Duration::from_millis(50);
        let mut last_retention = Instant::now();
        loop {
            if last_retention.elapsed() >= RETENTION_EVERY {
                last_retention = Instant::now();
                self.apply_retention().await;
            }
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
                self.batch_done.notify_waiters();
                // Batches form while the writer waits; a short wait bounds the
                // delay of a quiet session's rows.
                let _ = tokio::time::timeout(Duration::from_millis(20), self.wake.notified()).await;
                continue;
            }
            let start = Instant::now();
            match self.write_batch(&history, &checkpoints).await {
                Ok(()) => {
                    self.metrics.batch_seconds.observe(start.elapsed().as_secs_f64());
                    if self.degraded.swap(false, Ordering::SeqCst) {
                        info!("store writes resumed");
                    }
                    self.metrics.degraded.set(0);
                    backoff = Duration::from_millis(50);
                    let top = history.iter().map(|h| h.seq).max();
                    {
                        let mut q = self.queue.lock().expect("store queue");
                        q.inflight -= history.len();
                        for c in &checkpoints {
                            q.checkpoints_inflight.remove(&c.lease.key);
                        }
                        self.metrics.queue_depth.set((q.history.len() + q.inflight) as i64);
                    }
                    self.batch_done.notify_waiters();
                    if let Some(top) = top {
                        self.committed.send_if_modified(|c| {
                            let newer = top > *c;
                            *c = (*c).max(top);
                            newer
                        });
                    }
                }
                Err(e) => {
                    self.metrics.write_errors.inc();
                    if !self.degraded.swap(true, Ordering::SeqCst) {
                        warn!(error = %e, "store writes failing; buffering");
                    }
                    self.metrics.degraded.set(1);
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
        self.metrics.queue_depth.set((q.history.len() + q.inflight) as i64);
    }

    async fn write_batch(&self, history: &[HistoryItem], checkpoints: &[CheckpointItem]) -> Result<()> {
        let mut tx = self.begin_write("begin").await?;
        let keys: HashSet<&SessionKey> =
            history.iter().map(|h| &h.lease.key).chain(checkpoints.iter().map(|c| &c.lease.key)).collect();
        let holders = self.holders(&mut tx, &keys, true).await?;
        let holds = |l: &Lease| self.holds(&holders, l);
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
        let written_ms = now_ms();
        let mut written_rows = 0u64;
        let mut written_tracks = 0u64;
        for chunk in statement_chunks(&rows) {
            let mut query = sqlx::query(AssertSqlSafe(history_insert_sql(chunk.len())));
            for h in chunk {
                query = query
                    .bind(&h.lease.key.tenant)
                    .bind(&h.lease.key.id)
                    .bind(h.frame)
                    .bind(h.lease.epoch)
                    .bind(h.step.tracks.len() as i64)
                    .bind(history::encode(&h.step.tracks))
                    .bind(written_ms);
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
            sqlx::query("UPDATE sessions SET last_frame = $3, frames = $4 WHERE tenant = $1 AND session_id = $2")
                .bind(&k.tenant)
                .bind(&k.id)
                .bind(c.frame)
                .bind(c.frames)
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
            self.fence(l, holders.get(&l.key));
        }
        self.metrics.history_rows.inc_by(written_rows);
        self.metrics.history_tracks.inc_by(written_tracks);
        self.metrics.checkpoints.inc_by(written_checkpoints);
        Ok(())
    }

    /// Deletes history rows older than `history_max_age_secs`, then the
    /// oldest rows while the stored track records exceed `history_max_bytes`.
    async fn apply_retention(&self) {
        match self.enforce_retention().await {
            Ok(0) => {}
            Ok(deleted) => {
                self.metrics.retention_deleted.inc_by(deleted);
                info!(deleted, "history retention deleted the oldest rows");
                if self.backend == Backend::Sqlite {
                    // Hand the freed pages back and truncate the WAL, so that
                    // the files shrink rather than only stop growing.
                    for pragma in ["PRAGMA incremental_vacuum", "PRAGMA wal_checkpoint(TRUNCATE)"] {
                        if let Err(e) = sqlx::query(pragma).execute(&self.pool).await {
                            warn!(error = %e, pragma, "SQLite space not reclaimed");
                        }
                    }
                }
            }
            Err(e) => warn!(error = %e, "history retention failed; retried later"),
        }
    }

    /// One retention pass; returns the rows it deleted.
    pub async fn enforce_retention(&self) -> Result<u64> {
        let mut deleted = 0;
        if self.settings.history_max_age_secs > 0.0 {
            let cutoff = now_ms() - (self.settings.history_max_age_secs * 1000.0) as i64;
            loop {
                let n = self.delete_oldest_history(RETENTION_CHUNK, Some(cutoff)).await?;
                deleted += n;
                if n < RETENTION_CHUNK as u64 {
                    break;
                }
            }
        }
        if self.settings.history_max_bytes > 0 {
            let max = i64::try_from(self.settings.history_max_bytes).unwrap_or(i64::MAX);
            loop {
                let row = sqlx::query(
                    "SELECT CAST(COUNT(*) AS BIGINT) AS n, CAST(COALESCE(SUM(LENGTH(tracks)), 0) AS BIGINT) AS bytes
                     FROM track_history",
                )
                .fetch_one(&self.pool)
                .await
                .map_err(db_err("history retention"))?;
                let rows: i64 = row.try_get("n").map_err(db_err("history retention"))?;
                let bytes: i64 = row.try_get("bytes").map_err(db_err("history retention"))?;
                if bytes <= max || rows == 0 {
                    break;
                }
                // Rows differ in size (tracks per frame): delete the expected
                // excess and measure again rather than trust the average.
                let average = (bytes / rows).max(1);
                let excess_rows = ((bytes - max) + average - 1) / average;
                let n = self.delete_oldest_history(excess_rows.clamp(1, RETENTION_CHUNK), None).await?;
                deleted += n;
                if n == 0 {
                    break;
                }
            }
        }
        Ok(deleted)
    }

    async fn delete_oldest_history(&self, limit: i64, older_than_ms: Option<i64>) -> Result<u64> {
        let filter = if older_than_ms.is_some() { "WHERE written_ms < $2" } else { "" };
        let sql = format!(
            "DELETE FROM track_history WHERE (tenant, session_id, frame) IN (
               SELECT tenant, session_id, frame FROM track_history {filter} ORDER BY written_ms, frame LIMIT $1)"
        );
        let mut tx = self.begin_write("history retention").await?;
        let mut query = sqlx::query(AssertSqlSafe(sql)).bind(limit);
        if let Some(cutoff) = older_than_ms {
            query = query.bind(cutoff);
        }
        let done = query.execute(&mut *tx).await.map_err(db_err("history retention"))?;
        tx.commit().await.map_err(db_err("history retention"))?;
        Ok(done.rows_affected())
    }
}

/// A multi-row history INSERT of `rows` rows. Built by hand rather than with
/// `sqlx::QueryBuilder`: over the `Any` driver the builder writes `?`
/// placeholders (`AnyArguments` keeps the trait's default), which
/// PostgreSQL refuses, and the fixed sizes of [`statement_chunks`] keep one
/// cached statement per size either way.
fn history_insert_sql(rows: usize) -> String {
    const COLUMNS: usize = 7;
    let values: Vec<String> = (0..rows)
        .map(|i| {
            let params: Vec<String> = (1..=COLUMNS).map(|c| format!("${}", i * COLUMNS + c)).collect();
            format!("({})", params.join(", "))
        })
        .collect();
    format!(
        "INSERT INTO track_history (tenant, session_id, frame, epoch, track_count, tracks, written_ms) VALUES {}
         ON CONFLICT (tenant, session_id, frame) DO UPDATE
         SET epoch = excluded.epoch, track_count = excluded.track_count, tracks = excluded.tracks,
             written_ms = excluded.written_ms",
        values.join(", ")
    )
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
    fn the_insert_numbers_every_parameter_once() {
        let sql = history_insert_sql(3);
        assert!(sql.contains("($1, $2, $3, $4, $5, $6, $7), ($8, $9"), "{sql}");
        assert!(sql.contains("$21)") && !sql.contains("$22"), "{sql}");
    }
}
