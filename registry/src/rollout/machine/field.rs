//! A canary released, or rolled back, by its field results
//! ([`RolloutStrategy::CanaryPlaybacks`]): the other cells are told only
//! once the canary has played the new version to the goal N times; once it
//! has played it N times, a success rate below the one it had with the
//! version it replaced aborts the rollout, which puts the canary back.

use super::{abort, finish_if_done};
use crate::rollout::load_rollout;
use crate::store::RegistryError;
use sqlx::sqlite::SqliteConnection;
use vtp_proto::ids::CellId;
use vtp_proto::registry::{
    ModelVersion, RolloutCellState, RolloutId, RolloutState, RolloutStatus, RolloutStrategy,
};

/// Playbacks of one version on one cell, and how many reached the goal.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct Tally {
    pub playbacks: u64,
    pub successes: u64,
}

impl std::fmt::Display for Tally {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(formatter, "{} of {}", self.successes, self.playbacks)
    }
}

/// What the canary's field results say.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Verdict {
    /// Not enough playbacks yet.
    Wait,
    /// Enough successes: tell the other cells.
    Release,
    /// Played enough to tell, and worse than the version it replaced.
    Worse,
}

/// The verdict on a canary that must reach `required` successes with
/// `new` (its playbacks of the new version) beside `old` (of the version
/// it replaced on the same cell). Worse is judged once it has played
/// `required` times, by success rate, and only against a version it has
/// played; it outranks the successes (5 of 9 after 9 of 9 is worse).
pub(crate) fn canary_verdict(required: u32, new: Tally, old: Tally) -> Verdict {
    let required = u64::from(required);
    if new.playbacks >= required
        && old.playbacks > 0
        && new.successes * old.playbacks < old.successes * new.playbacks
    {
        return Verdict::Worse;
    }
    if new.successes >= required {
        Verdict::Release
    } else {
        Verdict::Wait
    }
}

/// `cell`'s playbacks of `model` that started at or after `since_unix_ms`
/// (the cell's clock).
async fn tally(
    connection: &mut SqliteConnection,
    cell: &CellId,
    model: &ModelVersion,
    since_unix_ms: i64,
) -> Result<Tally, RegistryError> {
    let (playbacks, successes): (i64, Option<i64>) = sqlx::query_as(
        "SELECT COUNT(*), SUM(reached_goal) FROM playbacks
         WHERE cell = ? AND model = ? AND version = ? AND started_unix_ms >= ?",
    )
    .bind(cell.as_str())
    .bind(model.name.as_str())
    .bind(i64::from(model.version))
    .bind(since_unix_ms)
    .fetch_one(&mut *connection)
    .await?;
    Ok(Tally {
        playbacks: playbacks as u64,
        successes: successes.unwrap_or(0) as u64,
    })
}

/// What a canary's field results say, and what they are of.
pub(super) struct CanaryField {
    pub verdict: Verdict,
    /// Its playbacks of the new version since it activated it.
    pub new: Tally,
    /// Its playbacks of the version it replaced.
    pub old: Tally,
    /// The new version.
    pub target: ModelVersion,
    /// The version it replaced, if it ran one.
    pub previous: Option<ModelVersion>,
}

/// The verdict on `status`'s canary, with its tallies; `None` unless the
/// rollout is a [`RolloutStrategy::CanaryPlaybacks`] whose canary has
/// activated the new version.
pub(super) async fn verdict(
    connection: &mut SqliteConnection,
    status: &RolloutStatus,
) -> Result<Option<CanaryField>, RegistryError> {
    let RolloutStrategy::CanaryPlaybacks { canary, successes } = &status.strategy else {
        return Ok(None);
    };
    let Some(cell) = status
        .cells
        .iter()
        .find(|cell| &cell.cell == canary && cell.state == RolloutCellState::Activated)
    else {
        return Ok(None);
    };
    // Counted from the activation the cell reported (its own clock, as
    // its playback reports are).
    let activated: Option<i64> = sqlx::query_scalar(
        "SELECT MAX(since_unix_ms) FROM deployments
         WHERE rollout = ? AND cell = ? AND model = ? AND version = ? AND state = 'activated'",
    )
    .bind(status.id.0 as i64)
    .bind(canary.as_str())
    .bind(cell.target.name.as_str())
    .bind(i64::from(cell.target.version))
    .fetch_one(&mut *connection)
    .await?;
    let new = tally(connection, canary, &cell.target, activated.unwrap_or(0)).await?;
    let old = match &cell.previous {
        Some(previous) => tally(connection, canary, previous, 0).await?,
        None => Tally::default(),
    };
    Ok(Some(CanaryField {
        verdict: canary_verdict(*successes, new, old),
        new,
        old,
        target: cell.target.clone(),
        previous: cell.previous.clone(),
    }))
}

/// After a playback report of `cell` was recorded: the rollout it moved,
/// if it released or aborted one (the caller then signs the orders that
/// became due).
pub(crate) async fn after_playback(
    connection: &mut SqliteConnection,
    cell: &CellId,
) -> Result<Option<RolloutId>, RegistryError> {
    let holding: Option<i64> = sqlx::query_scalar(
        "SELECT rc.rollout FROM rollout_cells rc JOIN rollouts r ON r.id = rc.rollout
         WHERE rc.cell = ? AND rc.holds = 1 AND r.state = 'active'
           AND r.canary = rc.cell AND r.canary_successes IS NOT NULL",
    )
    .bind(cell.as_str())
    .fetch_optional(&mut *connection)
    .await?;
    let Some(rollout) = holding.map(|id| RolloutId(id as u64)) else {
        return Ok(None);
    };
    let status = load_rollout(connection, rollout).await?;
    let Some(field) = verdict(connection, &status).await? else {
        return Ok(None);
    };
    match field.verdict {
        Verdict::Wait => Ok(None),
        Verdict::Release => Ok(Some(rollout)),
        Verdict::Worse => {
            let previous = field
                .previous
                .as_ref()
                .map_or("nothing".into(), ModelVersion::to_string);
            let why = format!(
                "the canary {cell} did worse with {} ({} playbacks reached the goal) than with {previous} ({})",
                field.target, field.new, field.old
            );
            abort(connection, rollout, &why).await?;
            if finish_if_done(connection, rollout).await? != RolloutState::Reverting {
                return Ok(None);
            }
            Ok(Some(rollout))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tally(successes: u64, playbacks: u64) -> Tally {
        Tally {
            playbacks,
            successes,
        }
    }

    #[test]
    fn the_canary_waits_for_its_successes_then_releases() {
        assert_eq!(canary_verdict(3, tally(0, 0), tally(5, 5)), Verdict::Wait);
        assert_eq!(canary_verdict(3, tally(2, 2), tally(5, 5)), Verdict::Wait);
        assert_eq!(
            canary_verdict(3, tally(3, 3), tally(5, 5)),
            Verdict::Release
        );
        // No earlier version played on the cell: nothing to be worse than.
        assert_eq!(
            canary_verdict(3, tally(3, 7), Tally::default()),
            Verdict::Release
        );
        assert_eq!(
            canary_verdict(3, tally(1, 7), Tally::default()),
            Verdict::Wait
        );
    }

    #[test]
    fn a_canary_worse_than_the_version_it_replaced_is_judged_once_it_played_enough() {
        // Two failures in two: too few to judge.
        assert_eq!(canary_verdict(3, tally(0, 2), tally(9, 10)), Verdict::Wait);
        // One of three against nine of ten: worse.
        assert_eq!(canary_verdict(3, tally(1, 3), tally(9, 10)), Verdict::Worse);
        // Enough successes do not hide a lower rate.
        assert_eq!(canary_verdict(3, tally(5, 9), tally(9, 9)), Verdict::Worse);
        // The same rate is not worse.
        assert_eq!(
            canary_verdict(2, tally(4, 5), tally(8, 10)),
            Verdict::Release
        );
        assert_eq!(canary_verdict(3, tally(2, 3), tally(2, 3)), Verdict::Wait);
    }
}
