//! Rollouts and rollbacks: the fleet manager's commands and how a rollout
//! stands. The state machine that reports drive is in [`machine`].
//!
//! A rollout holds its cells while it is active or reverting: no other
//! rollout (nor rollback) may include them, and a request that would is
//! refused with the holder's number and who asked for it. A rollback is a
//! rollout of kind [`RolloutKind::Rollback`], so it is ordered, reported,
//! aborted and recorded exactly like one.

pub(crate) mod machine;

use crate::catalog::version_artifact;
use crate::fleet::running_on;
use crate::store::{
    Registry, RegistryError, audit, model_version, now_unix_ms, optional_model_version, parse,
};
use sqlx::Row;
use sqlx::sqlite::SqliteConnection;
use std::collections::BTreeSet;
use vtp_proto::ids::CellId;
use vtp_proto::registry::{
    ModelVersion, RolloutCellState, RolloutCellStatus, RolloutId, RolloutKind, RolloutState,
    RolloutStatus, RolloutStrategy,
};

pub use machine::{IssuedOrder, ReportEffect, ResumeSummary};

/// One cell of a rollout about to be created.
struct PlannedCell {
    /// The cell to order.
    cell: CellId,
    /// What it is to run.
    target: ModelVersion,
    /// What it runs now: where a revert takes it.
    previous: Option<ModelVersion>,
}

/// The strategy as the `rollouts` row keeps it: name, canary, and the
/// canary's successful playbacks that release the others.
fn strategy_columns(strategy: &RolloutStrategy) -> (&'static str, Option<&str>, Option<i64>) {
    match strategy {
        RolloutStrategy::Single => ("single", None, None),
        RolloutStrategy::List => ("list", None, None),
        RolloutStrategy::Canary { canary } => ("canary", Some(canary.as_str()), None),
        RolloutStrategy::CanaryPlaybacks { canary, successes } => {
            ("canary", Some(canary.as_str()), Some(i64::from(*successes)))
        }
    }
}

fn strategy_from_columns(
    name: &str,
    canary: Option<String>,
    successes: Option<i64>,
) -> Result<RolloutStrategy, RegistryError> {
    match (name, canary, successes) {
        ("single", _, _) => Ok(RolloutStrategy::Single),
        ("list", _, _) => Ok(RolloutStrategy::List),
        ("canary", Some(canary), None) => Ok(RolloutStrategy::Canary {
            canary: parse("cell ID", &canary)?,
        }),
        ("canary", Some(canary), Some(successes)) => Ok(RolloutStrategy::CanaryPlaybacks {
            canary: parse("cell ID", &canary)?,
            successes: successes as u32,
        }),
        (name, canary, successes) => Err(RegistryError::Corrupt {
            what: "rollout strategy",
            reason: format!(
                "{name}, canary {}, successes {}",
                canary.as_deref().unwrap_or("none"),
                successes.map_or("none".to_owned(), |n| n.to_string())
            ),
        }),
    }
}

/// The error for `cell` if a rollout holds it.
async fn refuse_if_held(
    connection: &mut SqliteConnection,
    cell: &CellId,
) -> Result<(), RegistryError> {
    let row = sqlx::query(
        "SELECT r.id, r.state, r.requested_by FROM rollout_cells rc JOIN rollouts r ON r.id = rc.rollout
         WHERE rc.cell = ? AND rc.holds = 1",
    )
    .bind(cell.as_str())
    .fetch_optional(connection)
    .await?;
    match row {
        None => Ok(()),
        Some(row) => Err(RegistryError::CellBusy {
            cell: cell.clone(),
            rollout: RolloutId(row.get::<i64, _>(0) as u64),
            state: parse("rollout state", &row.get::<String, _>(1))?,
            requested_by: row.get(2),
        }),
    }
}

async fn require_known_cell(
    connection: &mut SqliteConnection,
    cell: &CellId,
) -> Result<(), RegistryError> {
    let known: Option<i64> = sqlx::query_scalar("SELECT 1 FROM cells WHERE id = ?")
        .bind(cell.as_str())
        .fetch_optional(connection)
        .await?;
    known
        .map(|_| ())
        .ok_or_else(|| RegistryError::UnknownCell(cell.clone()))
}

/// Records a new rollout holding `cells` (in telling order), with its
/// audit entry.
#[allow(clippy::too_many_arguments)]
async fn create_rollout(
    connection: &mut SqliteConnection,
    kind: RolloutKind,
    target: Option<&ModelVersion>,
    strategy: &RolloutStrategy,
    cells: &[PlannedCell],
    requested_by: &str,
    undoes: Option<RolloutId>,
    action: &str,
) -> Result<RolloutId, RegistryError> {
    for planned in cells {
        refuse_if_held(connection, &planned.cell).await?;
    }
    let now = now_unix_ms() as i64;
    let (strategy_name, canary, canary_successes) = strategy_columns(strategy);
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO rollouts (kind, target_model, target_version, strategy, canary, state,
                               requested_by, created_unix_ms, undoes, canary_successes)
         VALUES (?, ?, ?, ?, ?, 'active', ?, ?, ?, ?) RETURNING id",
    )
    .bind(kind.as_str())
    .bind(target.map(|t| t.name.as_str()))
    .bind(target.map(|t| i64::from(t.version)))
    .bind(strategy_name)
    .bind(canary)
    .bind(requested_by)
    .bind(now)
    .bind(undoes.map(|u| u.0 as i64))
    .bind(canary_successes)
    .fetch_one(&mut *connection)
    .await?;
    for (position, planned) in cells.iter().enumerate() {
        let inserted = sqlx::query(
            "INSERT INTO rollout_cells (rollout, cell, position, target_model, target_version,
                 previous_model, previous_version, state, updated_unix_ms, holds)
             VALUES (?, ?, ?, ?, ?, ?, ?, 'pending', ?, 1)",
        )
        .bind(id)
        .bind(planned.cell.as_str())
        .bind(position as i64)
        .bind(planned.target.name.as_str())
        .bind(i64::from(planned.target.version))
        .bind(planned.previous.as_ref().map(|p| p.name.as_str()))
        .bind(planned.previous.as_ref().map(|p| i64::from(p.version)))
        .bind(now)
        .execute(&mut *connection)
        .await;
        if let Err(sqlx::Error::Database(error)) = &inserted
            && error.is_unique_violation()
        {
            // Another process took the cell between the check and here.
            return Err(RegistryError::BadRollout(format!(
                "cell {} was taken by another rollout at the same moment; try again",
                planned.cell
            )));
        }
        inserted?;
    }
    let rollout = RolloutId(id as u64);
    let detail = cells
        .iter()
        .map(|planned| match &planned.previous {
            Some(previous) => format!("{}: {previous} -> {}", planned.cell, planned.target),
            None => format!("{}: nothing -> {}", planned.cell, planned.target),
        })
        .collect::<Vec<_>>()
        .join(", ");
    let detail = match strategy {
        RolloutStrategy::Canary { canary } => format!("{detail} (canary {canary})"),
        RolloutStrategy::CanaryPlaybacks { canary, successes } => {
            format!("{detail} (canary {canary} until {successes} successful playbacks)")
        }
        RolloutStrategy::Single | RolloutStrategy::List => detail,
    };
    audit(
        connection,
        requested_by,
        action,
        &rollout.to_string(),
        &detail,
    )
    .await?;
    Ok(rollout)
}

/// A rollout as stored.
pub(crate) async fn load_rollout(
    connection: &mut SqliteConnection,
    id: RolloutId,
) -> Result<RolloutStatus, RegistryError> {
    let row = sqlx::query(
        "SELECT kind, target_model, target_version, strategy, canary, state, requested_by,
                created_unix_ms, finished_unix_ms, reason, undoes, canary_successes
         FROM rollouts WHERE id = ?",
    )
    .bind(id.0 as i64)
    .fetch_optional(&mut *connection)
    .await?
    .ok_or(RegistryError::NoSuchRollout(id))?;
    let cell_rows = sqlx::query(
        "SELECT cell, target_model, target_version, previous_model, previous_version, state,
                reason, updated_unix_ms
         FROM rollout_cells WHERE rollout = ? ORDER BY position",
    )
    .bind(id.0 as i64)
    .fetch_all(&mut *connection)
    .await?;
    let cells = cell_rows
        .iter()
        .map(|cell| {
            Ok(RolloutCellStatus {
                cell: parse("cell ID", &cell.get::<String, _>(0))?,
                target: model_version(&cell.get::<String, _>(1), cell.get(2))?,
                previous: optional_model_version(cell.get(3), cell.get(4))?,
                state: parse("rollout cell state", &cell.get::<String, _>(5))?,
                reason: cell.get(6),
                updated_unix_ms: cell.get::<i64, _>(7) as u64,
            })
        })
        .collect::<Result<Vec<_>, RegistryError>>()?;
    Ok(RolloutStatus {
        id,
        kind: parse("rollout kind", &row.get::<String, _>(0))?,
        target: optional_model_version(row.get(1), row.get(2))?,
        strategy: strategy_from_columns(&row.get::<String, _>(3), row.get(4), row.get(11))?,
        state: parse("rollout state", &row.get::<String, _>(5))?,
        requested_by: row.get(6),
        created_unix_ms: row.get::<i64, _>(7) as u64,
        finished_unix_ms: row.get::<Option<i64>, _>(8).map(|t| t as u64),
        reason: row.get(9),
        undoes: row.get::<Option<i64>, _>(10).map(|u| RolloutId(u as u64)),
        cells,
    })
}

/// Checks the shape of a rollout request: cells named once, a single
/// rollout has one, a canary is among them (and is put first).
fn telling_order(
    cells: &[CellId],
    strategy: &RolloutStrategy,
) -> Result<Vec<CellId>, RegistryError> {
    if cells.is_empty() {
        return Err(RegistryError::BadRollout("name at least one cell".into()));
    }
    let mut seen = BTreeSet::new();
    if let Some(twice) = cells.iter().find(|cell| !seen.insert(*cell)) {
        return Err(RegistryError::BadRollout(format!(
            "cell {twice} is named twice"
        )));
    }
    match strategy {
        RolloutStrategy::Single if cells.len() != 1 => Err(RegistryError::BadRollout(format!(
            "a single-cell rollout names one cell, not {}",
            cells.len()
        ))),
        RolloutStrategy::CanaryPlaybacks { successes: 0, .. } => Err(RegistryError::BadRollout(
            "a canary released by its playbacks needs at least one success".into(),
        )),
        RolloutStrategy::Canary { canary } | RolloutStrategy::CanaryPlaybacks { canary, .. } => {
            if !cells.contains(canary) {
                return Err(RegistryError::BadRollout(format!(
                    "the canary {canary} is not among the rollout's cells"
                )));
            }
            let mut ordered = vec![canary.clone()];
            ordered.extend(cells.iter().filter(|cell| *cell != canary).cloned());
            Ok(ordered)
        }
        RolloutStrategy::Single | RolloutStrategy::List => Ok(cells.to_vec()),
    }
}

/// Whether an activation was a step back (a rollback, or a revert inside
/// an aborted rollout) rather than a step forward.
struct Activation {
    /// What ran from then on.
    version: ModelVersion,
    /// It was a step back.
    going_back: bool,
}

/// The version before the current one in `cell`'s history, where rolling
/// back goes: activations are a stack; a step forward pushes, a step back
/// to the version below the top pops. So repeated rollbacks walk back
/// (v1 v2 v3 -> v2 -> v1) instead of flipping between two versions.
async fn previous_in_history(
    connection: &mut SqliteConnection,
    cell: &CellId,
) -> Result<Option<ModelVersion>, RegistryError> {
    let rows = sqlx::query(
        "SELECT d.model, d.version,
                r.kind = 'rollback' OR d.model != rc.target_model OR d.version != rc.target_version
         FROM deployments d
         JOIN rollouts r ON r.id = d.rollout
         JOIN rollout_cells rc ON rc.rollout = d.rollout AND rc.cell = d.cell
         WHERE d.cell = ? AND d.state = 'activated'
         ORDER BY d.since_unix_ms, d.id",
    )
    .bind(cell.as_str())
    .fetch_all(connection)
    .await?;
    let activations = rows
        .iter()
        .map(|row| {
            Ok(Activation {
                version: model_version(&row.get::<String, _>(0), row.get(1))?,
                going_back: row.get(2),
            })
        })
        .collect::<Result<Vec<_>, RegistryError>>()?;
    let mut stack: Vec<ModelVersion> = Vec::new();
    for activation in activations {
        let below_top = stack.len().checked_sub(2).map(|index| &stack[index]);
        if activation.going_back && below_top == Some(&activation.version) {
            stack.pop();
        } else if stack.last() != Some(&activation.version) {
            stack.push(activation.version);
        }
    }
    Ok(stack.len().checked_sub(2).map(|index| stack[index].clone()))
}

impl Registry {
    /// Starts a rollout of `target` to `cells`. Refused, with the reason,
    /// if the version does not exist, a cell was never seen, or a cell is
    /// already in an active rollout. Then call [`Registry::next_orders`].
    pub async fn start_rollout(
        &self,
        target: &ModelVersion,
        cells: &[CellId],
        strategy: &RolloutStrategy,
        requested_by: &str,
    ) -> Result<RolloutId, RegistryError> {
        let ordered = telling_order(cells, strategy)?;
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        version_artifact(&mut transaction, target).await?;
        let mut planned = Vec::with_capacity(ordered.len());
        for cell in ordered {
            require_known_cell(&mut transaction, &cell).await?;
            planned.push(PlannedCell {
                previous: running_on(&mut transaction, &cell).await?,
                cell,
                target: target.clone(),
            });
        }
        let rollout = create_rollout(
            &mut transaction,
            RolloutKind::Rollout,
            Some(target),
            strategy,
            &planned,
            requested_by,
            None,
            "rollout.start",
        )
        .await?;
        transaction.commit().await?;
        Ok(rollout)
    }

    /// Puts `cell` back on `to`, or on the version before its current one
    /// (see [`previous_in_history`]). Then call [`Registry::next_orders`].
    pub async fn rollback_cell(
        &self,
        cell: &CellId,
        to: Option<&ModelVersion>,
        requested_by: &str,
    ) -> Result<RolloutId, RegistryError> {
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        require_known_cell(&mut transaction, cell).await?;
        refuse_if_held(&mut transaction, cell).await?;
        let running = running_on(&mut transaction, cell).await?;
        let target = match to {
            Some(to) => to.clone(),
            None => previous_in_history(&mut transaction, cell)
                .await?
                .ok_or_else(|| {
                    RegistryError::NothingToRollBack(format!(
                        "cell {cell} has no earlier version in its history"
                    ))
                })?,
        };
        version_artifact(&mut transaction, &target).await?;
        if running.as_ref() == Some(&target) {
            return Err(RegistryError::NothingToRollBack(format!(
                "cell {cell} runs {target} already"
            )));
        }
        let rollout = create_rollout(
            &mut transaction,
            RolloutKind::Rollback,
            Some(&target),
            &RolloutStrategy::Single,
            &[PlannedCell {
                cell: cell.clone(),
                target: target.clone(),
                previous: running,
            }],
            requested_by,
            None,
            "rollback.cell",
        )
        .await?;
        transaction.commit().await?;
        Ok(rollout)
    }

    /// Puts every cell of the succeeded rollout `id` back on what it ran
    /// before it, all at once, as a new rollout (its id returned). Refused
    /// if a cell has moved on since, ran nothing before, or the rollout was
    /// undone already. A rollout still under way is stopped instead: it
    /// is aborted, its switched cells go back, and its own id is returned.
    pub async fn rollback_rollout(
        &self,
        id: RolloutId,
        requested_by: &str,
    ) -> Result<RolloutId, RegistryError> {
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        let original = load_rollout(&mut transaction, id).await?;
        match original.state {
            RolloutState::Succeeded => {}
            RolloutState::Active => {
                // Still under way: stopping it is the way back (its cells
                // not told yet stay where they are).
                machine::stop_by_request(&mut transaction, id, requested_by).await?;
                transaction.commit().await?;
                return Ok(id);
            }
            RolloutState::Reverting => {
                return Err(RegistryError::NothingToRollBack(format!(
                    "{id} is being put back already"
                )));
            }
            RolloutState::Aborted => {
                return Err(RegistryError::NothingToRollBack(format!(
                    "{id} was aborted and its cells were put back already"
                )));
            }
        }
        let undone_by: Option<i64> = sqlx::query_scalar(
            "SELECT id FROM rollouts WHERE undoes = ? AND state != 'aborted' LIMIT 1",
        )
        .bind(id.0 as i64)
        .fetch_optional(&mut *transaction)
        .await?;
        if let Some(undone_by) = undone_by {
            return Err(RegistryError::NothingToRollBack(format!(
                "{id} is undone already by rollout {undone_by}"
            )));
        }
        let mut planned = Vec::with_capacity(original.cells.len());
        for cell in &original.cells {
            let Some(previous) = cell.previous.clone() else {
                return Err(RegistryError::NothingToRollBack(format!(
                    "cell {} ran nothing before {id}",
                    cell.cell
                )));
            };
            let running = running_on(&mut transaction, &cell.cell).await?;
            if running.as_ref() != Some(&cell.target) {
                return Err(RegistryError::NothingToRollBack(format!(
                    "cell {} no longer runs {} of {id} (it runs {}); roll the cell back by itself",
                    cell.cell,
                    cell.target,
                    running.map_or("nothing".to_owned(), |r| r.to_string())
                )));
            }
            planned.push(PlannedCell {
                cell: cell.cell.clone(),
                target: previous.clone(),
                previous: Some(cell.target.clone()),
            });
        }
        let common_target = planned
            .first()
            .map(|first| first.target.clone())
            .filter(|first| planned.iter().all(|p| &p.target == first));
        let rollout = create_rollout(
            &mut transaction,
            RolloutKind::Rollback,
            common_target.as_ref(),
            &RolloutStrategy::List,
            &planned,
            requested_by,
            Some(id),
            "rollback.rollout",
        )
        .await?;
        transaction.commit().await?;
        Ok(rollout)
    }

    /// One rollout and its cells.
    pub async fn rollout(&self, id: RolloutId) -> Result<RolloutStatus, RegistryError> {
        let mut connection = self.pool().acquire().await?;
        load_rollout(&mut connection, id).await
    }

    /// Rollouts, newest first; only those holding cells if `active_only`.
    pub async fn rollouts(&self, active_only: bool) -> Result<Vec<RolloutStatus>, RegistryError> {
        let mut connection = self.pool().acquire().await?;
        let ids: Vec<i64> = sqlx::query_scalar(
            "SELECT id FROM rollouts WHERE NOT ? OR state IN ('active', 'reverting')
             ORDER BY id DESC",
        )
        .bind(active_only)
        .fetch_all(&mut *connection)
        .await?;
        let mut rollouts = Vec::with_capacity(ids.len());
        for id in ids {
            rollouts.push(load_rollout(&mut connection, RolloutId(id as u64)).await?);
        }
        Ok(rollouts)
    }
}

/// Cell states from which a report about the target is a step forward.
pub(crate) const FORWARD_STATES: [RolloutCellState; 2] =
    [RolloutCellState::Pending, RolloutCellState::Ordered];
