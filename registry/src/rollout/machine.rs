//! The rollout state machine, driven by the edges' reports and presence.
//!
//! ```text
//! rollout:  active --(every cell activated)--> succeeded
//!           active --(a cell failed its health check or refused)--> reverting
//!           active --(a playbacks canary did worse than before)--> reverting
//!           reverting --(every switched cell is back)--> aborted
//! cell:     pending -> ordered -> activated | health_check_failed | refused
//!           on abort: pending -> skipped; activated, ordered -> revert_pending
//!           (no_previous if it ran nothing before)
//!           revert_pending -> reverting -> reverted | revert_failed
//! ```
//!
//! Orders are signed when they are due, never earlier: [`Registry::next_orders`]
//! signs one for each cell that should be told now (the canary alone until
//! it activated; online cells only). An order whose report never came is
//! signed again, with a new nonce and a later issue time, when its cell
//! comes back online or the registry restarts, since it may never have
//! arrived. The edge treats an order for the version it already runs as
//! done and reports `Activated` again.
//!
//! Every step is one transaction with its audit entry, so a registry killed
//! at any point restarts from a state it had recorded
//! ([`Registry::resume_after_restart`]).

pub(crate) mod field;
mod transitions;

use super::load_rollout;
use crate::catalog::version_artifact;
use crate::store::{
    REGISTRY_ACTOR, Registry, RegistryError, audit, cell_actor, model_version, now_unix_ms,
    optional_model_version, parse,
};
use crate::trust::{RegistryKey, new_nonce};
use sqlx::Row;
use sqlx::sqlite::SqliteConnection;
use std::collections::BTreeSet;
use transitions::{OrderCopy, ReportMatch, cell_transition, match_report};
use vtp_proto::ids::CellId;
use vtp_proto::registry::{
    DeploymentOrder, DeploymentOutcome, DeploymentReport, DeploymentState, ModelVersion,
    RolloutCellState, RolloutId, RolloutState, RolloutStrategy, SignedOrder,
};

/// A signed order to publish to its cell.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IssuedOrder {
    /// The cell to send it to (also inside the order).
    pub cell: CellId,
    /// The order, decoded, for logs.
    pub order: DeploymentOrder,
    /// What to send.
    pub signed: SignedOrder,
}

/// What a report did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ReportEffect {
    /// It moved its rollout; the rollout is now in this state. Call
    /// [`Registry::next_orders`]: the canary's success releases the others,
    /// a failure releases revert orders.
    Applied(RolloutState),
    /// The history records it, but it changed nothing in its rollout
    /// (e.g. a late report of an aborted rollout's order), and why.
    RecordedOnly(String),
    /// It matched no order the registry issued (or repeated one already
    /// recorded), and why; the audit history notes it.
    Ignored(String),
    /// The same report (cell, rollout, version, outcome, reason and the
    /// cell's time) is in the history already: a cell sent it again because
    /// it did not hear the acknowledgment. Nothing is written.
    AlreadyRecorded,
}

impl std::fmt::Display for ReportEffect {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReportEffect::Applied(state) => write!(f, "recorded; the rollout is {state}"),
            ReportEffect::RecordedOnly(why) => write!(f, "recorded: {why}"),
            ReportEffect::Ignored(why) => write!(f, "noted and ignored: {why}"),
            ReportEffect::AlreadyRecorded => write!(f, "recorded already (a repeat)"),
        }
    }
}

/// What [`Registry::resume_after_restart`] found.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ResumeSummary {
    /// Rollouts that continue (active or reverting).
    pub continuing: Vec<RolloutId>,
    /// Orders without a report, to be signed again when their cells are
    /// online.
    pub orders_to_reissue: u64,
}

/// Orders sent to `cell` (or every cell) that were never answered become
/// due again: ordered -> pending, reverting -> revert_pending.
pub(crate) async fn reset_outstanding_orders(
    connection: &mut SqliteConnection,
    cell: Option<&CellId>,
) -> Result<u64, RegistryError> {
    let done = sqlx::query(
        "UPDATE rollout_cells SET updated_unix_ms = ?1,
             state = CASE state WHEN 'ordered' THEN 'pending' ELSE 'revert_pending' END
         WHERE holds = 1 AND state IN ('ordered', 'reverting') AND (?2 IS NULL OR cell = ?2)",
    )
    .bind(now_unix_ms() as i64)
    .bind(cell.map(CellId::as_str))
    .execute(connection)
    .await?;
    Ok(done.rows_affected())
}

async fn set_cell_state(
    connection: &mut SqliteConnection,
    rollout: RolloutId,
    cell: &CellId,
    state: RolloutCellState,
    reason: Option<&str>,
) -> Result<(), RegistryError> {
    sqlx::query(
        "UPDATE rollout_cells SET state = ?, reason = COALESCE(?, reason), updated_unix_ms = ?
         WHERE rollout = ? AND cell = ?",
    )
    .bind(state.as_str())
    .bind(reason)
    .bind(now_unix_ms() as i64)
    .bind(rollout.0 as i64)
    .bind(cell.as_str())
    .execute(connection)
    .await?;
    Ok(())
}

/// Signs and records one order.
async fn issue_order(
    connection: &mut SqliteConnection,
    key: &RegistryKey,
    rollout: RolloutId,
    cell: &CellId,
    model: &ModelVersion,
) -> Result<IssuedOrder, RegistryError> {
    let artifact = version_artifact(connection, model).await?;
    let last: i64 = sqlx::query_scalar("SELECT last_order_unix_ms FROM cells WHERE id = ?")
        .bind(cell.as_str())
        .fetch_one(&mut *connection)
        .await?;
    // Strictly later than any earlier order to this cell, whatever the
    // clock did: the edge refuses older orders.
    let issued = now_unix_ms().max(last as u64 + 1);
    let order = DeploymentOrder {
        cell: cell.clone(),
        model: model.clone(),
        artifact_hash: artifact.hash,
        artifact_bytes: artifact.bytes,
        rollout,
        issued_unix_ms: issued,
        nonce: new_nonce()?,
    };
    let signed = key.sign_order(&order);
    sqlx::query("UPDATE cells SET last_order_unix_ms = ? WHERE id = ?")
        .bind(issued as i64)
        .bind(cell.as_str())
        .execute(&mut *connection)
        .await?;
    sqlx::query(
        "UPDATE deployments SET state = 'superseded', since_unix_ms = ?
         WHERE cell = ? AND state = 'ordered'",
    )
    .bind(issued as i64)
    .bind(cell.as_str())
    .execute(&mut *connection)
    .await?;
    sqlx::query(
        "INSERT INTO deployments (cell, model, version, rollout, nonce, ordered_unix_ms, state,
                                  since_unix_ms)
         VALUES (?, ?, ?, ?, ?, ?, 'ordered', ?)",
    )
    .bind(cell.as_str())
    .bind(model.name.as_str())
    .bind(i64::from(model.version))
    .bind(rollout.0 as i64)
    .bind(order.nonce.to_vec())
    .bind(issued as i64)
    .bind(issued as i64)
    .execute(&mut *connection)
    .await?;
    audit(
        connection,
        REGISTRY_ACTOR,
        "order.issue",
        &rollout.to_string(),
        &format!("{cell}: {model} (artifact {})", artifact.hash),
    )
    .await?;
    Ok(IssuedOrder {
        cell: cell.clone(),
        order,
        signed,
    })
}

/// Signs the orders of `rollout` that are due now.
async fn issue_due_orders(
    connection: &mut SqliteConnection,
    key: &RegistryKey,
    rollout: RolloutId,
) -> Result<Vec<IssuedOrder>, RegistryError> {
    let status = load_rollout(connection, rollout).await?;
    let online: BTreeSet<String> = sqlx::query_scalar(
        "SELECT rc.cell FROM rollout_cells rc JOIN cells c ON c.id = rc.cell
         WHERE rc.rollout = ? AND c.online = 1",
    )
    .bind(rollout.0 as i64)
    .fetch_all(&mut *connection)
    .await?
    .into_iter()
    .collect();
    let canary = status.strategy.canary();
    let canary_activated = canary.is_none_or(|canary| {
        status
            .cells
            .iter()
            .any(|cell| &cell.cell == canary && cell.state == RolloutCellState::Activated)
    });
    // A canary released by its field results also needs its successes.
    let canary_passed = canary_activated
        && match status.strategy {
            RolloutStrategy::CanaryPlaybacks { .. } => matches!(
                field::verdict(connection, &status).await?,
                Some(field::CanaryField {
                    verdict: field::Verdict::Release,
                    ..
                })
            ),
            _ => true,
        };
    let mut orders = Vec::new();
    for cell in &status.cells {
        if !online.contains(cell.cell.as_str()) {
            continue;
        }
        let (model, next) = match (status.state, cell.state) {
            (RolloutState::Active, RolloutCellState::Pending)
                if canary_passed || canary == Some(&cell.cell) =>
            {
                (cell.target.clone(), RolloutCellState::Ordered)
            }
            (RolloutState::Reverting, RolloutCellState::RevertPending) => {
                let previous = cell.previous.clone().ok_or(RegistryError::Corrupt {
                    what: "rollout cell",
                    reason: format!("{rollout} {} reverts with no previous version", cell.cell),
                })?;
                (previous, RolloutCellState::Reverting)
            }
            _ => continue,
        };
        orders.push(issue_order(connection, key, rollout, &cell.cell, &model).await?);
        set_cell_state(connection, rollout, &cell.cell, next, None).await?;
    }
    Ok(orders)
}

/// Aborts an active rollout: untold cells are skipped, switched (or
/// possibly switched) cells are to go back.
async fn abort(
    connection: &mut SqliteConnection,
    rollout: RolloutId,
    reason: &str,
) -> Result<(), RegistryError> {
    let now = now_unix_ms() as i64;
    sqlx::query("UPDATE rollouts SET state = 'reverting', reason = ? WHERE id = ?")
        .bind(reason)
        .bind(rollout.0 as i64)
        .execute(&mut *connection)
        .await?;
    sqlx::query(
        "UPDATE rollout_cells SET state = 'skipped', updated_unix_ms = ?
         WHERE rollout = ? AND state = 'pending'",
    )
    .bind(now)
    .bind(rollout.0 as i64)
    .execute(&mut *connection)
    .await?;
    sqlx::query(
        "UPDATE rollout_cells SET updated_unix_ms = ?,
             state = CASE WHEN previous_model IS NULL THEN 'no_previous' ELSE 'revert_pending' END
         WHERE rollout = ? AND state IN ('activated', 'ordered')",
    )
    .bind(now)
    .bind(rollout.0 as i64)
    .execute(&mut *connection)
    .await?;
    audit(
        connection,
        REGISTRY_ACTOR,
        "rollout.abort",
        &rollout.to_string(),
        reason,
    )
    .await
}

/// Stops the active `rollout` on a person's word (`vtp rollback
/// --rollout` of a rollout still under way, e.g. a canary that never
/// reaches its successes): it is aborted exactly as a failing cell aborts
/// it (cells not told yet are skipped; cells that switched, or were
/// ordered to, go back), and the audit history names who stopped it.
/// Returns the state it is left in (reverting while cells go back).
pub(crate) async fn stop_by_request(
    connection: &mut SqliteConnection,
    rollout: RolloutId,
    requested_by: &str,
) -> Result<RolloutState, RegistryError> {
    let why = format!("stopped by {requested_by} before it finished");
    abort(connection, rollout, &why).await?;
    audit(
        connection,
        requested_by,
        "rollout.stop",
        &rollout.to_string(),
        "asked to put its cells back while it was under way",
    )
    .await?;
    finish_if_done(connection, rollout).await
}

/// Ends `rollout` if nothing is left to do, releasing its cells.
async fn finish_if_done(
    connection: &mut SqliteConnection,
    rollout: RolloutId,
) -> Result<RolloutState, RegistryError> {
    let status = load_rollout(connection, rollout).await?;
    let all =
        |states: &[RolloutCellState]| status.cells.iter().all(|cell| states.contains(&cell.state));
    let finished = match status.state {
        RolloutState::Active if all(&[RolloutCellState::Activated]) => RolloutState::Succeeded,
        RolloutState::Reverting
            if !status.cells.iter().any(|cell| {
                matches!(
                    cell.state,
                    RolloutCellState::RevertPending | RolloutCellState::Reverting
                )
            }) =>
        {
            RolloutState::Aborted
        }
        state => return Ok(state),
    };
    sqlx::query("UPDATE rollouts SET state = ?, finished_unix_ms = ? WHERE id = ?")
        .bind(finished.as_str())
        .bind(now_unix_ms() as i64)
        .bind(rollout.0 as i64)
        .execute(&mut *connection)
        .await?;
    sqlx::query("UPDATE rollout_cells SET holds = NULL WHERE rollout = ?")
        .bind(rollout.0 as i64)
        .execute(&mut *connection)
        .await?;
    let detail = status
        .cells
        .iter()
        .map(|cell| format!("{}: {}", cell.cell, cell.state))
        .collect::<Vec<_>>()
        .join(", ");
    audit(
        connection,
        REGISTRY_ACTOR,
        &format!("rollout.{finished}"),
        &rollout.to_string(),
        &detail,
    )
    .await?;
    Ok(finished)
}

fn outcome_text(outcome: &DeploymentOutcome) -> (DeploymentState, Option<&str>, String) {
    match outcome {
        DeploymentOutcome::Activated => (DeploymentState::Activated, None, "activated".into()),
        DeploymentOutcome::HealthCheckFailed(reason) => (
            DeploymentState::HealthCheckFailed,
            Some(reason),
            format!("health check failed: {reason}"),
        ),
        DeploymentOutcome::Refused(reason) => (
            DeploymentState::Refused,
            Some(reason),
            format!("refused: {reason}"),
        ),
    }
}

impl Registry {
    /// Signs the orders of `rollout` due now: the canary alone until it
    /// activated, then the others; revert orders once it is aborted; only
    /// for online cells (the others' orders wait for them).
    pub async fn next_orders(&self, rollout: RolloutId) -> Result<Vec<IssuedOrder>, RegistryError> {
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        let orders = issue_due_orders(&mut transaction, &self.inner.key, rollout).await?;
        transaction.commit().await?;
        Ok(orders)
    }

    /// [`Registry::next_orders`] of every rollout that holds cells (after
    /// a cell came online, after a restart).
    pub async fn pending_orders(&self) -> Result<Vec<IssuedOrder>, RegistryError> {
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        let active: Vec<i64> = sqlx::query_scalar(
            "SELECT id FROM rollouts WHERE state IN ('active', 'reverting') ORDER BY id",
        )
        .fetch_all(&mut *transaction)
        .await?;
        let mut orders = Vec::new();
        for id in active {
            orders.extend(
                issue_due_orders(&mut transaction, &self.inner.key, RolloutId(id as u64)).await?,
            );
        }
        transaction.commit().await?;
        Ok(orders)
    }

    /// Records an edge's report: the deployment's outcome in the history,
    /// and the step it means for its rollout (a failure aborts the rollout
    /// and puts its switched cells back).
    pub async fn record_report(
        &self,
        report: &DeploymentReport,
    ) -> Result<ReportEffect, RegistryError> {
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        let effect = apply_report(&mut transaction, report).await?;
        transaction.commit().await?;
        Ok(effect)
    }

    /// Continues after a restart, whether the last run ended cleanly or
    /// was killed: every cell counts as offline until its liveliness token
    /// is seen again, and orders without a report are signed again when
    /// their cells are back (they may never have been sent).
    pub async fn resume_after_restart(&self) -> Result<ResumeSummary, RegistryError> {
        let _writer = self.inner.writer.lock().await;
        let mut transaction = self.begin_write().await?;
        sqlx::query("UPDATE cells SET online = 0")
            .execute(&mut *transaction)
            .await?;
        let orders_to_reissue = reset_outstanding_orders(&mut transaction, None).await?;
        let active: Vec<i64> = sqlx::query_scalar(
            "SELECT id FROM rollouts WHERE state IN ('active', 'reverting') ORDER BY id",
        )
        .fetch_all(&mut *transaction)
        .await?;
        let mut continuing = Vec::new();
        for id in active {
            let rollout = RolloutId(id as u64);
            if finish_if_done(&mut transaction, rollout)
                .await?
                .holds_cells()
            {
                continuing.push(rollout);
            }
        }
        audit(
            &mut transaction,
            REGISTRY_ACTOR,
            "registry.resume",
            "",
            &format!(
                "{} rollouts continue, {orders_to_reissue} orders to sign again",
                continuing.len()
            ),
        )
        .await?;
        transaction.commit().await?;
        Ok(ResumeSummary {
            continuing,
            orders_to_reissue,
        })
    }
}

async fn apply_report(
    connection: &mut SqliteConnection,
    report: &DeploymentReport,
) -> Result<ReportEffect, RegistryError> {
    let (deployment_state, reason, text) = outcome_text(&report.outcome);
    // A report sent again (its acknowledgment lost, or sent both ways) is
    // the same answer: recorded once.
    let recorded: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM deployments
         WHERE rollout = ? AND cell = ? AND model = ? AND version = ?
           AND state = ? AND since_unix_ms = ? AND reason IS ?",
    )
    .bind(report.rollout.0 as i64)
    .bind(report.cell.as_str())
    .bind(report.model.name.as_str())
    .bind(i64::from(report.model.version))
    .bind(deployment_state.as_str())
    .bind(report.at_unix_ms.min(i64::MAX as u64) as i64)
    .bind(reason)
    .fetch_one(&mut *connection)
    .await?;
    if recorded > 0 {
        return Ok(ReportEffect::AlreadyRecorded);
    }
    let subject = report.rollout.to_string();
    let actor = cell_actor(&report.cell);
    let orders = sqlx::query(
        "SELECT id, state, nonce FROM deployments
         WHERE rollout = ? AND cell = ? AND model = ? AND version = ? ORDER BY id DESC",
    )
    .bind(report.rollout.0 as i64)
    .bind(report.cell.as_str())
    .bind(report.model.name.as_str())
    .bind(i64::from(report.model.version))
    .fetch_all(&mut *connection)
    .await?;
    let copies = orders
        .iter()
        .map(|row| {
            Ok(OrderCopy {
                id: row.get(0),
                state: parse("deployment state", &row.get::<String, _>(1))?,
                nonce: row.get(2),
            })
        })
        .collect::<Result<Vec<_>, RegistryError>>()?;
    let deployment = match match_report(&copies, &report.outcome, &report.order_nonce) {
        ReportMatch::Open(deployment) => deployment,
        // A failure of an older copy (an order signed again after a
        // restart or a reconnect) is still an answer the cell gave: the
        // history keeps it on that copy's row, though it moves nothing.
        ReportMatch::OlderCopy(copy) => {
            sqlx::query(
                "UPDATE deployments SET state = ?, since_unix_ms = ?, reason = ? WHERE id = ?",
            )
            .bind(deployment_state.as_str())
            .bind(report.at_unix_ms.min(i64::MAX as u64) as i64)
            .bind(reason)
            .bind(copy)
            .execute(&mut *connection)
            .await?;
            let why = format!(
                "a failure report for another copy of the order for {}: recorded on that copy; the order issued last stays open",
                report.model
            );
            audit(
                connection,
                &actor,
                "report",
                &subject,
                &format!("{}: {text}; {why}", report.model),
            )
            .await?;
            return Ok(ReportEffect::RecordedOnly(why));
        }
        unanswerable => {
            let why = match unanswerable {
                ReportMatch::OtherCopy => format!(
                    "a failure report for another copy of the order for {}: the order issued last stays open",
                    report.model
                ),
                ReportMatch::NoOrder => format!(
                    "no order for {} to {} was issued in {subject}",
                    report.model, report.cell
                ),
                _ => format!(
                    "a repeated report: the order for {} was answered already",
                    report.model
                ),
            };
            audit(
                connection,
                &actor,
                "report.ignored",
                &subject,
                &format!("{text}; {why}"),
            )
            .await?;
            return Ok(ReportEffect::Ignored(why));
        }
    };
    sqlx::query("UPDATE deployments SET state = ?, since_unix_ms = ?, reason = ? WHERE id = ?")
        .bind(deployment_state.as_str())
        .bind(report.at_unix_ms.min(i64::MAX as u64) as i64)
        .bind(reason)
        .bind(deployment)
        .execute(&mut *connection)
        .await?;
    sqlx::query("UPDATE cells SET last_seen_unix_ms = ? WHERE id = ?")
        .bind(now_unix_ms() as i64)
        .bind(report.cell.as_str())
        .execute(&mut *connection)
        .await?;
    audit(
        connection,
        &actor,
        "report",
        &subject,
        &format!("{}: {text}", report.model),
    )
    .await?;

    let row = sqlx::query(
        "SELECT rc.state, rc.target_model, rc.target_version, rc.previous_model,
                rc.previous_version, r.state
         FROM rollout_cells rc JOIN rollouts r ON r.id = rc.rollout
         WHERE rc.rollout = ? AND rc.cell = ?",
    )
    .bind(report.rollout.0 as i64)
    .bind(report.cell.as_str())
    .fetch_one(&mut *connection)
    .await?;
    let cell_state: RolloutCellState = parse("rollout cell state", &row.get::<String, _>(0))?;
    let target = model_version(&row.get::<String, _>(1), row.get(2))?;
    let previous = optional_model_version(row.get(3), row.get(4))?;
    let rollout_state: RolloutState = parse("rollout state", &row.get::<String, _>(5))?;
    let Some(transition) = cell_transition(
        cell_state,
        rollout_state,
        &target,
        previous.as_ref(),
        &report.model,
        &report.outcome,
    ) else {
        return Ok(ReportEffect::RecordedOnly(format!(
            "cell {} is {cell_state} in {subject}: the report does not move it",
            report.cell
        )));
    };
    set_cell_state(
        connection,
        report.rollout,
        &report.cell,
        transition.next,
        reason,
    )
    .await?;
    if transition.aborts_rollout {
        let why = format!("cell {} {text} for {}", report.cell, report.model);
        abort(connection, report.rollout, &why).await?;
    }
    Ok(ReportEffect::Applied(
        finish_if_done(connection, report.rollout).await?,
    ))
}
