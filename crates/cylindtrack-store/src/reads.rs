//! Reads: stored track history and the sessions the store holds.

use super::db::{Store, db_err, frame_i64, now_ms};
use super::history;
use crate::Result;
use cylindtrack_api::session::{SessionKey, SessionSpec};
use sqlx::Row;
use sqlx::any::AnyRow;

/// A session as its row stands (it may be in memory on some replica or not).
#[derive(Debug, Clone)]
pub struct StoredSession {
    pub key: SessionKey,
    /// `None` when the stored spec does not parse (a row written by an older
    /// build): the session can still be listed and closed.
    pub spec: Option<SessionSpec>,
    pub created_ms: i64,
    /// The last checkpointed frame.
    pub last_frame: Option<u64>,
    /// Frames tracked since the session was created, at that checkpoint.
    pub frames: u64,
    /// The replica whose lease runs now, if any.
    pub held_by: Option<String>,
}

/// The columns `stored_session` reads, before a literal `WHERE` clause.
macro_rules! select_open_sessions {
    ($filter:literal) => {
        concat!(
            "SELECT tenant, session_id, spec, created_ms, last_frame, frames, owner, lease_until_ms FROM sessions ",
            $filter
        )
    };
}

impl Store {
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

    /// The tenant's open (not closed) sessions, by id.
    pub async fn list_sessions(&self, tenant: &str) -> Result<Vec<StoredSession>> {
        let rows = sqlx::query(select_open_sessions!("WHERE tenant = $1 AND closed_ms IS NULL ORDER BY session_id"))
            .bind(tenant)
            .fetch_all(&self.pool)
            .await
            .map_err(db_err("session list"))?;
        let now = now_ms();
        rows.iter().map(|r| stored_session(r, now)).collect()
    }

    /// One open session's row.
    pub async fn stored_session(&self, key: &SessionKey) -> Result<Option<StoredSession>> {
        let row = sqlx::query(select_open_sessions!("WHERE tenant = $1 AND session_id = $2 AND closed_ms IS NULL"))
            .bind(&key.tenant)
            .bind(&key.id)
            .fetch_optional(&self.pool)
            .await
            .map_err(db_err("session read"))?;
        row.map(|r| stored_session(&r, now_ms())).transpose()
    }
}

fn stored_session(r: &AnyRow, now: i64) -> Result<StoredSession> {
    let get_err = db_err("session read");
    let tenant: String = r.try_get("tenant").map_err(&get_err)?;
    let id: String = r.try_get("session_id").map_err(&get_err)?;
    let spec: String = r.try_get("spec").map_err(&get_err)?;
    let created_ms: i64 = r.try_get("created_ms").map_err(&get_err)?;
    let last_frame: Option<i64> = r.try_get("last_frame").map_err(&get_err)?;
    let frames: Option<i64> = r.try_get("frames").map_err(&get_err)?;
    let owner: String = r.try_get("owner").map_err(&get_err)?;
    let until: i64 = r.try_get("lease_until_ms").map_err(&get_err)?;
    Ok(StoredSession {
        key: SessionKey { tenant, id },
        spec: serde_json::from_str(&spec).ok(),
        created_ms,
        last_frame: last_frame.map(|f| f as u64),
        frames: frames.and_then(|f| u64::try_from(f).ok()).unwrap_or(0),
        held_by: (!owner.is_empty() && until >= now).then_some(owner),
    })
}
