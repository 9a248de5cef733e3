//! Leases: a replica's claim on a session (an epoch that fences every later
//! write), its renewal, its release, and closing or purging a session's rows.

use super::checkpoint::Checkpoint;
use super::claims::{Claim, Lease};
use super::db::{Backend, Store, db_err, now_ms};
use crate::{Error, Result};
use cylindtrack_api::session::{SessionKey, SessionSpec};
use sqlx::any::AnyRow;
use sqlx::{AssertSqlSafe, Row};
use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Weak};
use std::time::Duration;
use tracing::{debug, warn};

impl Store {
    /// Claims the session for this replica (creating its row if new) and
    /// loads its latest checkpoint. Refused while another replica's lease
    /// on it runs. A closed session is started afresh. With `create`, `spec`
    /// is valid (`SessionSpec::tracker` succeeded) and is written as it is
    /// for a new or reopened session; without, nothing is written for a
    /// session that has no open row, and the claim is `NotFound`.
    ///
    /// `spec` is what a new session is created with, `requested` the request
    /// as sent, which an existing session must agree with.
    pub async fn claim(
        &self,
        key: &SessionKey,
        spec: &SessionSpec,
        requested: &SessionSpec,
        create: bool,
    ) -> Result<Claim> {
        let _one_at_a_time = self.claims.lock().await;
        self.wait_for_pending_checkpoint(key).await;
        let now = now_ms();
        let lease_until = now + (self.settings.lease_secs * 1000.0) as i64;
        // SQLite is one process (the file lock): a lease left by a process
        // that died is ours to take at once.
        let force = i64::from(self.backend == Backend::Sqlite);
        let spec_json = serde_json::to_string(spec).map_err(|e| Error::Internal(e.to_string()))?;
        let mut tx = self.begin_write("claim").await?;
        if self.backend == Backend::Postgres {
            // A stalled owner in the middle of a batch holds the row; the
            // claim fails (and the client retries) rather than hang on it.
            sqlx::query("SET LOCAL lock_timeout = '2s'").execute(&mut *tx).await.map_err(db_err("claim"))?;
        }
        if create {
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
        } else {
            let open = sqlx::query(
                "SELECT 1 AS one FROM sessions WHERE tenant = $1 AND session_id = $2 AND closed_ms IS NULL",
            )
            .bind(&key.tenant)
            .bind(&key.id)
            .fetch_optional(&mut *tx)
            .await
            .map_err(db_err("claim"))?;
            if open.is_none() {
                return Err(Error::NotFound(format!("no session {:?}", key.id)));
            }
        }
        let previous: Option<String> =
            sqlx::query("SELECT owner FROM sessions WHERE tenant = $1 AND session_id = $2 AND closed_ms IS NULL")
                .bind(&key.tenant)
                .bind(&key.id)
                .fetch_optional(&mut *tx)
                .await
                .map_err(db_err("claim"))?
                .map(|r| r.try_get("owner"))
                .transpose()
                .map_err(db_err("claim"))?;
        let taken_from = previous.filter(|owner| !owner.is_empty() && *owner != self.replica);
        let row: Option<AnyRow> = sqlx::query(
            "UPDATE sessions SET owner = $3, epoch = epoch + 1, lease_until_ms = $4
             WHERE tenant = $1 AND session_id = $2
               AND (owner = $3 OR owner = '' OR lease_until_ms < $5 OR $6 = 1)
             RETURNING epoch, spec, closed_ms, created_ms",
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
            return Err(held_elsewhere(key, &owner, until - now));
        };
        let epoch: i64 = row.try_get("epoch").map_err(db_err("claim"))?;
        let stored_spec: String = row.try_get("spec").map_err(db_err("claim"))?;
        let closed: Option<i64> = row.try_get("closed_ms").map_err(db_err("claim"))?;
        let mut created_ms: i64 = row.try_get("created_ms").map_err(db_err("claim"))?;
        let (restored, spec) = if closed.is_some() {
            created_ms = now;
            // Reopening a closed session id begins a new session.
            delete_rows(&mut tx, key, &["checkpoints", "track_history"]).await?;
            sqlx::query(
                "UPDATE sessions SET closed_ms = NULL, last_frame = NULL, frames = NULL, spec = $3, created_ms = $4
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
            let stored: SessionSpec = serde_json::from_str(&stored_spec).map_err(|e| {
                Error::Internal(format!(
                    "session {:?} has an unreadable stored spec ({e}); close it (DELETE or CloseSession) to reuse the id",
                    key.id
                ))
            })?;
            stored.check_attach(&key.id, requested)?;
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
                    let checkpoint = Checkpoint::decode(state.as_bytes()).map_err(|e| {
                        Error::Internal(format!(
                            "checkpoint {frame} of session {:?} is unreadable ({e}); close it with purge \
                             (DELETE ?purge=true or CloseSession with purge) to reuse the id",
                            key.id
                        ))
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
        Ok(Claim { lease, restored, spec, taken_from, created_ms })
    }

    /// Closes a session that is not in memory here: marks its row closed (its
    /// history stays readable until the id is reopened) or, with `purge`,
    /// deletes its rows, checkpoints and history. Refused while another
    /// replica's lease on it runs; works on a row whose spec does not parse.
    pub async fn close_stored(&self, key: &SessionKey, purge: bool) -> Result<()> {
        let _one_at_a_time = self.claims.lock().await;
        self.wait_for_pending_checkpoint(key).await;
        let now = now_ms();
        let force = i64::from(self.backend == Backend::Sqlite);
        let mut tx = self.begin_write("close").await?;
        let row =
            sqlx::query("SELECT owner, lease_until_ms, closed_ms FROM sessions WHERE tenant = $1 AND session_id = $2")
                .bind(&key.tenant)
                .bind(&key.id)
                .fetch_optional(&mut *tx)
                .await
                .map_err(db_err("close"))?;
        let Some(row) = row else { return Err(Error::NotFound(format!("no session {:?}", key.id))) };
        let owner: String = row.try_get("owner").map_err(db_err("close"))?;
        let until: i64 = row.try_get("lease_until_ms").map_err(db_err("close"))?;
        let closed: Option<i64> = row.try_get("closed_ms").map_err(db_err("close"))?;
        if closed.is_some() && !purge {
            return Err(Error::NotFound(format!("no session {:?}", key.id)));
        }
        if !owner.is_empty() && owner != self.replica && until >= now && force == 0 {
            return Err(held_elsewhere(key, &owner, until - now));
        }
        if purge {
            delete_rows(&mut tx, key, &["checkpoints", "track_history", "sessions"]).await?;
        } else {
            sqlx::query(
                "UPDATE sessions SET owner = '', lease_until_ms = 0, closed_ms = $3 WHERE tenant = $1 AND session_id = $2",
            )
            .bind(&key.tenant)
            .bind(&key.id)
            .bind(now)
            .execute(&mut *tx)
            .await
            .map_err(db_err("close"))?;
        }
        tx.commit().await.map_err(db_err("close"))
    }

    /// Releases a lease with nothing to checkpoint (a session with no frames).
    pub async fn release_now(&self, lease: &Lease, release: super::queue::Release) -> Result<()> {
        let mut tx = self.begin_write("release").await?;
        self.release_in(&mut tx, lease, release).await?;
        tx.commit().await.map_err(db_err("release"))
    }

    pub(super) async fn release_in(
        &self,
        tx: &mut sqlx::Transaction<'_, sqlx::Any>,
        lease: &Lease,
        release: super::queue::Release,
    ) -> Result<()> {
        let closed = (release == super::queue::Release::Closed).then(now_ms);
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

    /// Who holds each of `keys` as its row stands: the owner (empty when
    /// released) and the epoch. A key without a row is absent.
    pub(super) async fn holders(
        &self,
        tx: &mut sqlx::Transaction<'_, sqlx::Any>,
        keys: &HashSet<&SessionKey>,
        lock: bool,
    ) -> Result<HashMap<SessionKey, Holder>> {
        let mut holders = HashMap::new();
        let ids: Vec<&SessionKey> = keys.iter().copied().collect();
        for chunk in ids.chunks(500) {
            let placeholders: Vec<String> = (0..chunk.len()).map(|i| format!("${}", i + 1)).collect();
            // FOR SHARE holds a takeover's UPDATE until this batch commits, so
            // a write checked here cannot land after the session moved.
            let lock = if lock && self.backend == Backend::Postgres { " FOR SHARE" } else { "" };
            let sql = format!(
                "SELECT tenant, session_id, owner, epoch FROM sessions WHERE session_id IN ({}){lock}",
                placeholders.join(", ")
            );
            let mut query = sqlx::query(AssertSqlSafe(sql));
            for k in chunk {
                query = query.bind(&k.id);
            }
            for row in query.fetch_all(&mut **tx).await.map_err(db_err("lease check"))? {
                let tenant: String = row.try_get("tenant").map_err(db_err("lease check"))?;
                let id: String = row.try_get("session_id").map_err(db_err("lease check"))?;
                let owner: String = row.try_get("owner").map_err(db_err("lease check"))?;
                let epoch: i64 = row.try_get("epoch").map_err(db_err("lease check"))?;
                holders.insert(SessionKey { tenant, id }, Holder { owner, epoch });
            }
        }
        Ok(holders)
    }

    /// Whether `lease` still holds its session, as `holders` found it.
    pub(super) fn holds(&self, holders: &HashMap<SessionKey, Holder>, lease: &Lease) -> bool {
        holders.get(&lease.key).is_some_and(|h| h.owner == self.replica && h.epoch == lease.epoch)
    }

    /// Marks a lease lost. Only a session that another replica holds now, or
    /// claimed after this one, is lost to another replica: a row this
    /// replica released itself (a close, an eviction or a drain whose
    /// release committed while the lease was still referenced) or one
    /// purged is not, and is not reported as such.
    pub(super) fn fence(&self, lease: &Lease, holder: Option<&Holder>) {
        let released_here = match holder {
            None => true,
            Some(h) => h.owner.is_empty() && h.epoch == lease.epoch,
        };
        let first = !lease.lost.swap(true, Ordering::SeqCst);
        if released_here {
            if first {
                debug!(session = %lease.key.id, epoch = lease.epoch, "lease released here; no more writes for it");
            }
            return;
        }
        self.metrics.fenced.inc();
        if first {
            let owner = holder.map_or("", |h| h.owner.as_str());
            warn!(session = %lease.key.id, epoch = lease.epoch, owner, "lease lost to another replica; this replica no longer writes the session");
        }
    }

    /// Renews this replica's leases and finds the ones it lost.
    pub(super) async fn renewer(&self) {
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
        let mut tx = self.begin_write("lease renewal").await?;
        sqlx::query("UPDATE sessions SET lease_until_ms = $1 WHERE owner = $2 AND closed_ms IS NULL")
            .bind(until)
            .bind(&self.replica)
            .execute(&mut *tx)
            .await
            .map_err(db_err("lease renewal"))?;
        let keys: HashSet<&SessionKey> = live.iter().map(|l| &l.key).collect();
        let holders = self.holders(&mut tx, &keys, false).await?;
        tx.commit().await.map_err(db_err("lease check"))?;
        for l in &live {
            if !self.holds(&holders, l) {
                self.fence(l, holders.get(&l.key));
            }
        }
        Ok(())
    }
}

/// A session row's holder: its owner (empty when released) and epoch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Holder {
    pub owner: String,
    pub epoch: i64,
}

fn held_elsewhere(key: &SessionKey, owner: &str, remaining_ms: i64) -> Error {
    Error::Unavailable(format!(
        "session {:?} is held by replica {owner} for another {:.1} s; retry after its lease expires",
        key.id,
        remaining_ms.max(0) as f64 / 1000.0
    ))
}

async fn delete_rows(tx: &mut sqlx::Transaction<'_, sqlx::Any>, key: &SessionKey, tables: &[&str]) -> Result<()> {
    for table in tables {
        let sql = format!("DELETE FROM {table} WHERE tenant = $1 AND session_id = $2");
        sqlx::query(AssertSqlSafe(sql))
            .bind(&key.tenant)
            .bind(&key.id)
            .execute(&mut **tx)
            .await
            .map_err(db_err("delete"))?;
    }
    Ok(())
}
