//! The field results: how each playback on each cell ended, as the cells
//! report it, counted per version and cell.

use crate::store::{Registry, RegistryError, now_unix_ms, parse};
use sqlx::Row;
use vtp_proto::ids::{CellId, ModelName};
use vtp_proto::registry::{
    FieldResults, MAX_PLAYBACKS_LISTED, ModelVersion, PlaybackReport, RolloutId,
};

/// What recording a playback report did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlaybackRecorded {
    /// Kept.
    Recorded,
    /// The cell had reported this playback before: kept once.
    AlreadyRecorded,
}

impl std::fmt::Display for PlaybackRecorded {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter.write_str(match self {
            PlaybackRecorded::Recorded => "playback recorded",
            PlaybackRecorded::AlreadyRecorded => "playback already recorded",
        })
    }
}

impl Registry {
    /// Keeps `report` (once per cell and start time); with it, the
    /// rollout it released or aborted, if the cell is the canary of a
    /// rollout released by its playbacks (then sign the orders that became
    /// due: [`Registry::next_orders`]).
    pub async fn record_playback(
        &self,
        report: &PlaybackReport,
    ) -> Result<(PlaybackRecorded, Option<RolloutId>), RegistryError> {
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        let inserted = sqlx::query(
            "INSERT INTO playbacks (cell, started_unix_ms, model, version, steps, duration_ms,
                 reached_goal, stop_kind, stop_reason, true_error_mm, corrected, recorded_unix_ms)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
             ON CONFLICT (cell, started_unix_ms) DO NOTHING",
        )
        .bind(report.cell.as_str())
        .bind(report.started_unix_ms as i64)
        .bind(report.model.name.as_str())
        .bind(i64::from(report.model.version))
        .bind(report.steps as i64)
        .bind(report.duration_ms as i64)
        .bind(report.reached_goal)
        .bind(&report.stop_kind)
        .bind(&report.stop_reason)
        .bind(report.true_error_mm.map(f64::from))
        .bind(report.corrected)
        .bind(now_unix_ms() as i64)
        .execute(&mut *transaction)
        .await?;
        if inserted.rows_affected() == 0 {
            return Ok((PlaybackRecorded::AlreadyRecorded, None));
        }
        let moved =
            crate::rollout::machine::field::after_playback(&mut transaction, &report.cell).await?;
        transaction.commit().await?;
        Ok((PlaybackRecorded::Recorded, moved))
    }

    /// Every version's playbacks of `model`, per cell, by version then
    /// cell.
    pub async fn field_results(
        &self,
        model: &ModelName,
    ) -> Result<Vec<FieldResults>, RegistryError> {
        let rows = sqlx::query(
            "SELECT version, cell, COUNT(*), SUM(reached_goal), SUM(corrected),
                    MAX(started_unix_ms)
             FROM playbacks WHERE model = ? GROUP BY version, cell ORDER BY version, cell",
        )
        .bind(model.as_str())
        .fetch_all(self.pool())
        .await?;
        rows.iter()
            .map(|row| {
                Ok(FieldResults {
                    version: row.get::<i64, _>(0) as u32,
                    cell: parse("cell ID", &row.get::<String, _>(1))?,
                    playbacks: row.get::<i64, _>(2) as u64,
                    reached_goal: row.get::<i64, _>(3) as u64,
                    corrected: row.get::<i64, _>(4) as u64,
                    last_unix_ms: row.get::<i64, _>(5) as u64,
                })
            })
            .collect()
    }

    /// The newest `limit` playbacks (at most [`MAX_PLAYBACKS_LISTED`]), of
    /// `cell` or of every cell, newest first by when the registry recorded
    /// them (cells' clocks differ; each report is recorded once).
    pub async fn playbacks(
        &self,
        cell: Option<&CellId>,
        limit: u32,
    ) -> Result<Vec<PlaybackReport>, RegistryError> {
        let rows = sqlx::query(
            "SELECT cell, model, version, started_unix_ms, steps, duration_ms, reached_goal,
                    stop_kind, stop_reason, true_error_mm, corrected
             FROM playbacks WHERE (?1 IS NULL OR cell = ?1)
             ORDER BY recorded_unix_ms DESC, started_unix_ms DESC LIMIT ?2",
        )
        .bind(cell.map(|c| c.as_str().to_owned()))
        .bind(i64::from(limit.min(MAX_PLAYBACKS_LISTED)))
        .fetch_all(self.pool())
        .await?;
        rows.iter()
            .map(|row| {
                Ok(PlaybackReport {
                    cell: parse("cell ID", &row.get::<String, _>(0))?,
                    model: ModelVersion::new(
                        parse("model name", &row.get::<String, _>(1))?,
                        row.get::<i64, _>(2) as u32,
                    ),
                    started_unix_ms: row.get::<i64, _>(3) as u64,
                    steps: row.get::<i64, _>(4) as u64,
                    duration_ms: row.get::<i64, _>(5) as u64,
                    reached_goal: row.get(6),
                    stop_kind: row.get(7),
                    stop_reason: row.get(8),
                    true_error_mm: row.get::<Option<f64>, _>(9).map(|e| e as f32),
                    corrected: row.get(10),
                })
            })
            .collect()
    }
}
