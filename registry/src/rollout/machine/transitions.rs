//! The decisions of [`super::apply_report`] without the database: which
//! order a report answers ([`match_report`]) and where it moves the cell
//! and its rollout ([`cell_transition`]).

use crate::rollout::FORWARD_STATES;
use vtp_proto::registry::{
    DeploymentOutcome, DeploymentState, ModelVersion, RolloutCellState, RolloutState,
};

/// One copy of an order of a version to a cell in a rollout, as the
/// deployments table holds it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct OrderCopy {
    /// Its row.
    pub id: i64,
    pub state: DeploymentState,
    /// The nonce the cell's report names.
    pub nonce: Vec<u8>,
}

impl OrderCopy {
    /// Not answered yet (a superseded copy can still be answered).
    fn open(&self) -> bool {
        matches!(
            self.state,
            DeploymentState::Ordered | DeploymentState::Superseded
        )
    }
}

/// Which order a report answers.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum ReportMatch {
    /// The order issued last (its row): the report moves the rollout.
    Open(i64),
    /// A failure naming an older copy still open (its row): recorded on
    /// that copy, the order issued last stays open.
    OlderCopy(i64),
    /// A failure naming no open copy: the order issued last stays open.
    OtherCopy,
    /// No order of this version went to this cell in this rollout.
    NoOrder,
    /// The order issued last has its answer already.
    Repeat,
}

/// The newest order of the version to the cell is the one answered (a
/// report of an older copy answers it too); once it has an answer,
/// another report is a repeat. An activation of any copy means the cell
/// runs the version; a failure answers only the copy it names, so a
/// replayed old copy the cell refused cannot fail the order issued since.
/// `orders` is newest first.
pub(crate) fn match_report(
    orders: &[OrderCopy],
    outcome: &DeploymentOutcome,
    nonce: &[u8],
) -> ReportMatch {
    let Some(newest) = orders.first() else {
        return ReportMatch::NoOrder;
    };
    if !newest.open() {
        return ReportMatch::Repeat;
    }
    if matches!(outcome, DeploymentOutcome::Activated) || newest.nonce == nonce {
        return ReportMatch::Open(newest.id);
    }
    match orders
        .iter()
        .find(|copy| copy.nonce == nonce && copy.open())
    {
        Some(copy) => ReportMatch::OlderCopy(copy.id),
        None => ReportMatch::OtherCopy,
    }
}

/// Where a report moves its cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct CellTransition {
    pub next: RolloutCellState,
    /// The rollout aborts (and starts reverting its switched cells).
    pub aborts_rollout: bool,
}

/// The transition table of a cell in a rollout: a report about the
/// rollout's `target` while the cell goes forward (pending, ordered)
/// activates it or fails it, and a failure aborts an active rollout; a
/// report about the cell's `previous` version while it reverts reverts it
/// or fails the revert. Anything else moves nothing (`None`).
pub(crate) fn cell_transition(
    cell: RolloutCellState,
    rollout: RolloutState,
    target: &ModelVersion,
    previous: Option<&ModelVersion>,
    reported: &ModelVersion,
    outcome: &DeploymentOutcome,
) -> Option<CellTransition> {
    let forward = FORWARD_STATES.contains(&cell) && reported == target;
    let back = matches!(
        cell,
        RolloutCellState::RevertPending | RolloutCellState::Reverting
    ) && previous == Some(reported);
    let next = match (outcome, forward, back) {
        (DeploymentOutcome::Activated, true, _) => RolloutCellState::Activated,
        (DeploymentOutcome::HealthCheckFailed(_), true, _) => RolloutCellState::HealthCheckFailed,
        (DeploymentOutcome::Refused(_), true, _) => RolloutCellState::Refused,
        (DeploymentOutcome::Activated, false, true) => RolloutCellState::Reverted,
        (_, false, true) => RolloutCellState::RevertFailed,
        _ => return None,
    };
    Some(CellTransition {
        next,
        aborts_rollout: rollout == RolloutState::Active
            && matches!(
                next,
                RolloutCellState::HealthCheckFailed | RolloutCellState::Refused
            ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use DeploymentState::{Activated, Ordered, Refused, Superseded};

    fn copy(id: i64, state: DeploymentState, nonce: u8) -> OrderCopy {
        OrderCopy {
            id,
            state,
            nonce: vec![nonce; 16],
        }
    }

    fn failed() -> DeploymentOutcome {
        DeploymentOutcome::HealthCheckFailed("probe 2 off".into())
    }

    #[test]
    fn a_report_answers_the_newest_copy_and_a_failure_only_the_copy_it_names() {
        let orders = [copy(9, Ordered, 2), copy(4, Superseded, 1)];
        let activated = DeploymentOutcome::Activated;
        // An activation of either copy answers the newest.
        assert_eq!(
            match_report(&orders, &activated, &[1; 16]),
            ReportMatch::Open(9)
        );
        assert_eq!(
            match_report(&orders, &activated, &[2; 16]),
            ReportMatch::Open(9)
        );
        // A failure of the newest answers it; of the older copy, only that.
        assert_eq!(
            match_report(&orders, &failed(), &[2; 16]),
            ReportMatch::Open(9)
        );
        assert_eq!(
            match_report(&orders, &failed(), &[1; 16]),
            ReportMatch::OlderCopy(4)
        );
        // A failure naming a nonce the registry never signed moves nothing.
        assert_eq!(
            match_report(&orders, &failed(), &[7; 16]),
            ReportMatch::OtherCopy
        );
        // An older copy already answered is not open.
        let answered = [copy(9, Ordered, 2), copy(4, Refused, 1)];
        assert_eq!(
            match_report(&answered, &failed(), &[1; 16]),
            ReportMatch::OtherCopy
        );
        // Once the newest has its answer, any report is a repeat.
        let done = [copy(9, Activated, 2), copy(4, Superseded, 1)];
        assert_eq!(
            match_report(&done, &activated, &[2; 16]),
            ReportMatch::Repeat
        );
        assert_eq!(
            match_report(&[], &activated, &[2; 16]),
            ReportMatch::NoOrder
        );
    }

    #[test]
    fn the_transition_table() {
        use RolloutCellState as Cell;
        let v1: ModelVersion = "push@1".parse().unwrap();
        let v2: ModelVersion = "push@2".parse().unwrap();
        let refused = DeploymentOutcome::Refused("stale order".into());
        let activated = DeploymentOutcome::Activated;
        let moved = |next, aborts_rollout| {
            Some(CellTransition {
                next,
                aborts_rollout,
            })
        };
        // (cell, rollout, reported version, outcome) -> transition; the
        // rollout targets v2, the cell ran v1 before.
        let table: [(
            Cell,
            RolloutState,
            &ModelVersion,
            &DeploymentOutcome,
            Option<CellTransition>,
        ); 10] = [
            (
                Cell::Ordered,
                RolloutState::Active,
                &v2,
                &activated,
                moved(Cell::Activated, false),
            ),
            (
                Cell::Pending,
                RolloutState::Active,
                &v2,
                &activated,
                moved(Cell::Activated, false),
            ),
            (
                Cell::Ordered,
                RolloutState::Active,
                &v2,
                &failed(),
                moved(Cell::HealthCheckFailed, true),
            ),
            (
                Cell::Ordered,
                RolloutState::Active,
                &v2,
                &refused,
                moved(Cell::Refused, true),
            ),
            // A failure in a rollout already reverting aborts nothing more.
            (
                Cell::Ordered,
                RolloutState::Reverting,
                &v2,
                &refused,
                moved(Cell::Refused, false),
            ),
            (
                Cell::RevertPending,
                RolloutState::Reverting,
                &v1,
                &activated,
                moved(Cell::Reverted, false),
            ),
            (
                Cell::Reverting,
                RolloutState::Reverting,
                &v1,
                &failed(),
                moved(Cell::RevertFailed, false),
            ),
            // Reports that do not fit the cell's state move nothing.
            (Cell::Activated, RolloutState::Active, &v2, &activated, None),
            (Cell::Ordered, RolloutState::Active, &v1, &activated, None),
            (
                Cell::Reverting,
                RolloutState::Reverting,
                &v2,
                &activated,
                None,
            ),
        ];
        for (cell, rollout, reported, outcome, expected) in table {
            assert_eq!(
                cell_transition(cell, rollout, &v2, Some(&v1), reported, outcome),
                expected,
                "{cell} in a {rollout} rollout, {reported} reported"
            );
        }
        // A cell that ran nothing before has no version to revert to.
        assert_eq!(
            cell_transition(
                Cell::Reverting,
                RolloutState::Reverting,
                &v2,
                None,
                &v1,
                &activated
            ),
            None
        );
    }
}
