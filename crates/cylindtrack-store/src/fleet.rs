//! Each tenant's fleet fuser, stored whole (one row per tenant), so that a
//! restart resumes the same fleet ids.

use super::db::{Store, db_err, now_ms};
use crate::Result;
use sqlx::Row;

impl Store {
    /// Writes (or replaces) a tenant's fleet.
    pub async fn save_fleet(&self, tenant: &str, state: &str) -> Result<()> {
        sqlx::query(
            "INSERT INTO fleet_state (tenant, state, updated_ms) VALUES ($1, $2, $3)
             ON CONFLICT (tenant) DO UPDATE SET state = excluded.state, updated_ms = excluded.updated_ms",
        )
        .bind(tenant)
        .bind(state)
        .bind(now_ms())
        .execute(&self.pool)
        .await
        .map_err(db_err("fleet write"))?;
        Ok(())
    }

    /// Every stored fleet, `(tenant, state)`, by tenant.
    pub async fn load_fleets(&self) -> Result<Vec<(String, String)>> {
        let rows = sqlx::query("SELECT tenant, state FROM fleet_state ORDER BY tenant")
            .fetch_all(&self.pool)
            .await
            .map_err(db_err("fleet read"))?;
        rows.iter()
            .map(|r| {
                let tenant: String = r.try_get("tenant").map_err(db_err("fleet read"))?;
                let state: String = r.try_get("state").map_err(db_err("fleet read"))?;
                Ok((tenant, state))
            })
            .collect()
    }
}
