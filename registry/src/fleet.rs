//! Cells, their presence, the history of what ran where, and the audit
//! history.

use crate::store::{
    REGISTRY_ACTOR, Registry, RegistryError, audit, model_version, now_unix_ms, parse,
};
use sqlx::Row;
use sqlx::sqlite::{SqliteConnection, SqliteRow};
use vtp_proto::ids::CellId;
use vtp_proto::registry::{AuditEntry, CellStatus, DeploymentRecord, ModelVersion, RolloutId};

/// The version `cell` last activated: the activated deployment with the
/// latest activation time (the cell's clock, consistent per cell).
pub(crate) async fn running_on(
    connection: &mut SqliteConnection,
    cell: &CellId,
) -> Result<Option<ModelVersion>, RegistryError> {
    let row = sqlx::query(
        "SELECT model, version FROM deployments WHERE cell = ? AND state = 'activated'
         ORDER BY since_unix_ms DESC, id DESC LIMIT 1",
    )
    .bind(cell.as_str())
    .fetch_optional(connection)
    .await?;
    row.map(|row| model_version(&row.get::<String, _>(0), row.get(1)))
        .transpose()
}

const DEPLOYMENT_SELECT: &str = "SELECT d.cell, d.model, d.version, d.rollout, r.requested_by,
        d.state, d.ordered_unix_ms, d.since_unix_ms, d.reason
    FROM deployments d JOIN rollouts r ON r.id = d.rollout";

fn deployment_record(row: &SqliteRow) -> Result<DeploymentRecord, RegistryError> {
    Ok(DeploymentRecord {
        cell: parse("cell ID", &row.get::<String, _>(0))?,
        model: model_version(&row.get::<String, _>(1), row.get(2))?,
        rollout: RolloutId(row.get::<i64, _>(3) as u64),
        requested_by: row.get(4),
        state: parse("deployment state", &row.get::<String, _>(5))?,
        ordered_unix_ms: row.get::<i64, _>(6) as u64,
        since_unix_ms: row.get::<i64, _>(7) as u64,
        reason: row.get(8),
    })
}

impl Registry {
    /// Records that `cell` is present (its liveliness token appeared) or
    /// gone. Returns true when it came online: orders it may have missed
    /// are then due again, so call [`Registry::pending_orders`].
    pub async fn upsert_cell_seen(
        &self,
        cell: &CellId,
        online: bool,
    ) -> Result<bool, RegistryError> {
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        let was_online: Option<bool> = sqlx::query_scalar("SELECT online FROM cells WHERE id = ?")
            .bind(cell.as_str())
            .fetch_optional(&mut *transaction)
            .await?;
        sqlx::query(
            "INSERT INTO cells (id, online, last_seen_unix_ms) VALUES (?1, ?2, ?3)
             ON CONFLICT (id) DO UPDATE SET online = ?2, last_seen_unix_ms = ?3",
        )
        .bind(cell.as_str())
        .bind(online)
        .bind(now_unix_ms() as i64)
        .execute(&mut *transaction)
        .await?;
        let came_online = online && was_online != Some(true);
        if was_online != Some(online) {
            let action = if online {
                "cell.online"
            } else {
                "cell.offline"
            };
            let detail = if was_online.is_none() {
                "first seen"
            } else {
                ""
            };
            audit(
                &mut transaction,
                REGISTRY_ACTOR,
                action,
                cell.as_str(),
                detail,
            )
            .await?;
        }
        if came_online {
            // It may have missed orders while away: they are signed afresh.
            crate::rollout::machine::reset_outstanding_orders(&mut transaction, Some(cell)).await?;
        }
        transaction.commit().await?;
        Ok(came_online)
    }

    /// Every cell the registry has seen, by ID.
    pub async fn cells(&self) -> Result<Vec<CellStatus>, RegistryError> {
        let mut connection = self.pool().acquire().await?;
        let rows = sqlx::query(
            "SELECT c.id, c.online, c.last_seen_unix_ms,
                    (SELECT rollout FROM rollout_cells WHERE cell = c.id AND holds = 1)
             FROM cells c ORDER BY c.id",
        )
        .fetch_all(&mut *connection)
        .await?;
        let mut cells = Vec::with_capacity(rows.len());
        for row in rows {
            let cell: CellId = parse("cell ID", &row.get::<String, _>(0))?;
            cells.push(CellStatus {
                running: running_on(&mut connection, &cell).await?,
                cell,
                online: row.get(1),
                last_seen_unix_ms: row.get::<i64, _>(2) as u64,
                active_rollout: row.get::<Option<i64>, _>(3).map(|id| RolloutId(id as u64)),
            });
        }
        Ok(cells)
    }

    /// The version `cell` runs, as far as its reports tell.
    pub async fn running(&self, cell: &CellId) -> Result<Option<ModelVersion>, RegistryError> {
        let mut connection = self.pool().acquire().await?;
        running_on(&mut connection, cell).await
    }

    /// Deployment orders and what became of them, oldest first: of `cell`
    /// or of every cell. With `at_unix_ms`, only what ran at that moment:
    /// per cell, the deployment activated last at or before it.
    pub async fn history(
        &self,
        cell: Option<&CellId>,
        at_unix_ms: Option<u64>,
    ) -> Result<Vec<DeploymentRecord>, RegistryError> {
        let rows = match at_unix_ms {
            None => {
                sqlx::query(&format!(
                    "{DEPLOYMENT_SELECT} WHERE ?1 IS NULL OR d.cell = ?1 ORDER BY d.id"
                ))
                .bind(cell.map(CellId::as_str))
                .fetch_all(self.pool())
                .await?
            }
            Some(at) => {
                sqlx::query(&format!(
                    "{DEPLOYMENT_SELECT} WHERE d.id IN (
                         SELECT (SELECT latest.id FROM deployments latest
                                 WHERE latest.cell = c.id AND latest.state = 'activated'
                                   AND latest.since_unix_ms <= ?2
                                 ORDER BY latest.since_unix_ms DESC, latest.id DESC LIMIT 1)
                         FROM cells c WHERE ?1 IS NULL OR c.id = ?1)
                     ORDER BY d.cell"
                ))
                .bind(cell.map(CellId::as_str))
                .bind(at.min(i64::MAX as u64) as i64)
                .fetch_all(self.pool())
                .await?
            }
        };
        rows.iter().map(deployment_record).collect()
    }

    /// Audit entries after `after` (an entry ID; 0 for the start), oldest
    /// first, at most `limit`.
    pub async fn audit_entries(
        &self,
        after: u64,
        limit: u32,
    ) -> Result<Vec<AuditEntry>, RegistryError> {
        let rows = sqlx::query(
            "SELECT id, at_unix_ms, actor, action, subject, detail FROM audit
             WHERE id > ? ORDER BY id LIMIT ?",
        )
        .bind(after.min(i64::MAX as u64) as i64)
        .bind(i64::from(limit))
        .fetch_all(self.pool())
        .await?;
        Ok(rows
            .iter()
            .map(|row| AuditEntry {
                id: row.get::<i64, _>(0) as u64,
                at_unix_ms: row.get::<i64, _>(1) as u64,
                actor: row.get(2),
                action: row.get(3),
                subject: row.get(4),
                detail: row.get(5),
            })
            .collect())
    }
}
