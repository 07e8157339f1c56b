use super::*;
use crate::{RegistryError, ReportEffect};
use vtp_proto::registry::{
    DeploymentState, RolloutCellState, RolloutKind, RolloutState, RolloutStrategy,
};

const CELLS: [&str; 3] = ["cell-a", "cell-b", "cell-c"];

/// Three online cells on push@1 (activated at t = 1000), push@2 registered.
async fn fleet_on_v1(dir: &tempfile::TempDir) -> (Registry, Vec<SimEdge>) {
    let registry = registry_with(dir, 2, &CELLS).await;
    let mut edges: Vec<SimEdge> = CELLS
        .iter()
        .map(|name| SimEdge::new(&registry, name))
        .collect();
    deploy_everywhere(&registry, &mut edges, &push(1), 1000).await;
    (registry, edges)
}

async fn running_everywhere(registry: &Registry) -> Vec<Option<ModelVersion>> {
    let mut running = Vec::new();
    for name in CELLS {
        running.push(registry.running(&cell(name)).await.unwrap());
    }
    running
}

fn canary_a() -> RolloutStrategy {
    RolloutStrategy::Canary {
        canary: cell("cell-a"),
    }
}

fn all_cells() -> Vec<CellId> {
    CELLS.iter().map(|name| cell(name)).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_canary_aborts_the_rollout_and_every_cell_stays_on_its_version() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, mut edges) = fleet_on_v1(&dir).await;
    let rollout = registry
        .start_rollout(&push(2), &all_cells(), &canary_a(), "ada")
        .await
        .unwrap();
    let orders = registry.next_orders(rollout).await.unwrap();
    assert_eq!(orders.len(), 1, "the canary alone is told first");
    let order = edges[0]
        .accept(&registry, order_for(&orders, "cell-a"))
        .await;
    assert_eq!(order.model, push(2));
    // The injected failure.
    let failed = DeploymentOutcome::HealthCheckFailed("termination never reached".into());
    let effect = registry
        .record_report(&report(&order, failed, 2000))
        .await
        .unwrap();
    assert_eq!(effect, ReportEffect::Applied(RolloutState::Aborted));
    assert!(registry.next_orders(rollout).await.unwrap().is_empty());

    let status = registry.rollout(rollout).await.unwrap();
    let states: Vec<RolloutCellState> = status.cells.iter().map(|c| c.state).collect();
    assert_eq!(
        states,
        [
            RolloutCellState::HealthCheckFailed,
            RolloutCellState::Skipped,
            RolloutCellState::Skipped
        ]
    );
    assert!(
        status
            .reason
            .unwrap()
            .contains("cell-a health check failed: termination never reached")
    );
    assert_eq!(running_everywhere(&registry).await, vec![Some(push(1)); 3]);
    let now = registry.history(None, Some(u64::MAX)).await.unwrap();
    assert!(now.iter().all(|record| record.model == push(1)), "{now:?}");
    // The cells are free again.
    assert!(
        registry
            .cells()
            .await
            .unwrap()
            .iter()
            .all(|c| c.active_rollout.is_none())
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failure_after_the_canary_rolls_back_every_switched_cell_automatically() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, mut edges) = fleet_on_v1(&dir).await;
    let rollout = registry
        .start_rollout(&push(2), &all_cells(), &canary_a(), "ada")
        .await
        .unwrap();
    let orders = registry.next_orders(rollout).await.unwrap();
    let canary = edges[0].accept(&registry, &orders[0]).await;
    let effect = registry
        .record_report(&report(&canary, DeploymentOutcome::Activated, 2000))
        .await
        .unwrap();
    assert_eq!(effect, ReportEffect::Applied(RolloutState::Active));
    let rest = registry.next_orders(rollout).await.unwrap();
    assert_eq!(rest.len(), 2, "the canary passed: the others are told");
    let b = edges[1].accept(&registry, order_for(&rest, "cell-b")).await;
    let c = edges[2].accept(&registry, order_for(&rest, "cell-c")).await;
    let refused = DeploymentOutcome::Refused("artifact fetch failed".into());
    let effect = registry
        .record_report(&report(&b, refused, 2100))
        .await
        .unwrap();
    assert_eq!(effect, ReportEffect::Applied(RolloutState::Reverting));
    // cell-c switched after the abort: it goes back too.
    let late = registry
        .record_report(&report(&c, DeploymentOutcome::Activated, 2200))
        .await
        .unwrap();
    assert!(matches!(late, ReportEffect::RecordedOnly(_)), "{late:?}");

    let reverts = registry.next_orders(rollout).await.unwrap();
    assert_eq!(reverts.len(), 2);
    for (index, at) in [(0, 3000), (2, 3100)] {
        let edge = &mut edges[index];
        let revert = edge
            .accept(&registry, order_for(&reverts, edge.cell.as_str()))
            .await;
        assert_eq!((revert.model.clone(), revert.rollout), (push(1), rollout));
        registry
            .record_report(&report(&revert, DeploymentOutcome::Activated, at))
            .await
            .unwrap();
    }
    let status = registry.rollout(rollout).await.unwrap();
    assert_eq!(status.state, RolloutState::Aborted);
    let states: Vec<RolloutCellState> = status.cells.iter().map(|c| c.state).collect();
    assert_eq!(
        states,
        [
            RolloutCellState::Reverted,
            RolloutCellState::Refused,
            RolloutCellState::Reverted
        ]
    );
    assert_eq!(running_everywhere(&registry).await, vec![Some(push(1)); 3]);
    // What ran on cell-a at 2500: the canary's push@2; at 3500 push@1 again.
    let at = |t| registry.history(Some(&edges[0].cell), Some(t));
    assert_eq!(at(2500).await.unwrap()[0].model, push(2));
    assert_eq!(at(3500).await.unwrap()[0].model, push(1));
    let audit = registry.audit_entries(0, 1000).await.unwrap();
    assert!(
        audit
            .iter()
            .any(|e| e.action == "rollout.abort" && e.actor == "registry")
    );
    assert!(
        audit
            .iter()
            .any(|e| e.action == "report" && e.actor == "cell:cell-b")
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rollout_to_an_offline_cell_waits_and_completes_when_it_returns() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, mut edges) = fleet_on_v1(&dir).await;
    assert!(
        !registry
            .upsert_cell_seen(&cell("cell-c"), false)
            .await
            .unwrap()
    );
    let rollout = registry
        .start_rollout(&push(2), &all_cells(), &RolloutStrategy::List, "ada")
        .await
        .unwrap();
    let orders = registry.next_orders(rollout).await.unwrap();
    assert_eq!(orders.len(), 2);
    for (index, name) in ["cell-a", "cell-b"].into_iter().enumerate() {
        let order = edges[index]
            .accept(&registry, order_for(&orders, name))
            .await;
        registry
            .record_report(&report(&order, DeploymentOutcome::Activated, 2000))
            .await
            .unwrap();
    }
    let status = registry.rollout(rollout).await.unwrap();
    assert_eq!(status.state, RolloutState::Active);
    assert_eq!(status.cells[2].state, RolloutCellState::Pending);
    assert!(registry.pending_orders().await.unwrap().is_empty());

    assert!(
        registry
            .upsert_cell_seen(&cell("cell-c"), true)
            .await
            .unwrap()
    );
    let orders = registry.pending_orders().await.unwrap();
    let order = edges[2]
        .accept(&registry, order_for(&orders, "cell-c"))
        .await;
    let effect = registry
        .record_report(&report(&order, DeploymentOutcome::Activated, 2500))
        .await
        .unwrap();
    assert_eq!(effect, ReportEffect::Applied(RolloutState::Succeeded));
    assert_eq!(running_everywhere(&registry).await, vec![Some(push(2)); 3]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_order_lost_while_the_cell_was_away_is_signed_again_and_the_old_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, mut edges) = fleet_on_v1(&dir).await;
    let rollout = registry
        .start_rollout(&push(2), &[cell("cell-a")], &RolloutStrategy::Single, "ada")
        .await
        .unwrap();
    let lost = registry.next_orders(rollout).await.unwrap().remove(0);
    registry
        .upsert_cell_seen(&cell("cell-a"), false)
        .await
        .unwrap();
    registry
        .upsert_cell_seen(&cell("cell-a"), true)
        .await
        .unwrap();
    let again = registry.pending_orders().await.unwrap().remove(0);
    assert_ne!(again.order.nonce, lost.order.nonce);
    assert!(again.order.issued_unix_ms > lost.order.issued_unix_ms);
    let order = edges[0].accept(&registry, &again).await;
    let stale = edges[0].verify(&lost.signed);
    assert_eq!(stale.unwrap_err().kind(), "stale");
    // The cell reports its refusal of the old copy (as a real edge does):
    // that answers the old copy only, and the order issued since stays
    // open, so a replayed old order cannot fail a rollout; the history
    // keeps the answer on the old copy.
    let refused_copy = registry
        .record_report(&report(
            &lost.order,
            DeploymentOutcome::Refused("stale".into()),
            1500,
        ))
        .await
        .unwrap();
    assert!(
        matches!(&refused_copy, ReportEffect::RecordedOnly(why) if why.contains("another copy")),
        "{refused_copy:?}"
    );
    assert_eq!(
        registry.rollout(rollout).await.unwrap().state,
        RolloutState::Active
    );
    registry
        .record_report(&report(&order, DeploymentOutcome::Activated, 2000))
        .await
        .unwrap();
    let history = registry.history(Some(&cell("cell-a")), None).await.unwrap();
    let states: Vec<DeploymentState> = history.iter().map(|d| d.state).collect();
    assert_eq!(
        states,
        [
            DeploymentState::Activated,
            DeploymentState::Refused,
            DeploymentState::Activated
        ]
    );
    assert_eq!(history[1].reason.as_deref(), Some("stale"), "{history:?}");
    // The same report again (a cell that did not hear the answer) is
    // recorded once: nothing written, not even an audit row.
    let audit_before = registry.audit_entries(0, 1000).await.unwrap().len();
    let repeated = registry
        .record_report(&report(&order, DeploymentOutcome::Activated, 2000))
        .await
        .unwrap();
    assert_eq!(repeated, ReportEffect::AlreadyRecorded);
    assert_eq!(
        registry.history(Some(&cell("cell-a")), None).await.unwrap(),
        history
    );
    assert_eq!(
        registry.audit_entries(0, 1000).await.unwrap().len(),
        audit_before
    );
    // Another answer to an answered order is a repeat, noted and ignored.
    let repeated = registry
        .record_report(&report(&order, DeploymentOutcome::Activated, 2500))
        .await
        .unwrap();
    assert!(matches!(repeated, ReportEffect::Ignored(_)), "{repeated:?}");
    let mut forged = report(&order, DeploymentOutcome::Activated, 2000);
    forged.model = push(1);
    assert!(matches!(
        registry.record_report(&forged).await.unwrap(),
        ReportEffect::Ignored(why) if why.contains("no order for push@1")
    ));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_rollouts_racing_for_a_cell_one_wins_the_other_is_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, _edges) = fleet_on_v1(&dir).await;
    // Two registry processes on one database: the check-then-take cannot
    // be serialised by one process's lock, only by the database.
    let other_process = Registry::open(dir.path()).await.unwrap();
    let ask = |registry: &Registry, cells: [&str; 2], by: &'static str| {
        let registry = registry.clone();
        let cells: Vec<CellId> = cells.iter().map(|name| cell(name)).collect();
        tokio::spawn(async move {
            registry
                .start_rollout(&push(2), &cells, &RolloutStrategy::List, by)
                .await
        })
    };
    let first = ask(&registry, ["cell-a", "cell-b"], "ada");
    let second = ask(&other_process, ["cell-b", "cell-c"], "bob");
    let (first, second) = (first.await.unwrap(), second.await.unwrap());
    let (winner, loser, winner_by) = match (first, second) {
        (Ok(id), Err(error)) => (id, error, "ada"),
        (Err(error), Ok(id)) => (id, error, "bob"),
        (first, second) => panic!("exactly one must win: {first:?} {second:?}"),
    };
    match &loser {
        RegistryError::CellBusy {
            cell: busy,
            rollout,
            requested_by,
            ..
        } => {
            assert_eq!(
                (busy, *rollout, requested_by.as_str()),
                (&cell("cell-b"), winner, winner_by)
            );
        }
        other => panic!("{other:?}"),
    }
    let text = loser.to_string();
    assert!(text.contains("cell cell-b is already in rollout"), "{text}");
    // The loser left nothing behind: only the winner (and the bootstrap).
    let rollouts = registry.rollouts(true).await.unwrap();
    assert_eq!(rollouts.iter().map(|r| r.id).collect::<Vec<_>>(), [winner]);
    // A rollback of a held cell is refused the same way.
    let busy = registry
        .rollback_cell(&cell("cell-b"), None, "carol")
        .await
        .unwrap_err();
    assert!(matches!(busy, RegistryError::CellBusy { .. }), "{busy:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rollout_requests_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, _edges) = fleet_on_v1(&dir).await;
    let start = |target: ModelVersion, cells: Vec<CellId>, strategy: RolloutStrategy| {
        let registry = registry.clone();
        async move {
            registry
                .start_rollout(&target, &cells, &strategy, "ada")
                .await
                .unwrap_err()
                .to_string()
        }
    };
    assert!(
        start(push(9), all_cells(), RolloutStrategy::List)
            .await
            .contains("push@9 does not exist")
    );
    assert!(
        start(push(2), vec![], RolloutStrategy::List)
            .await
            .contains("at least one cell")
    );
    assert!(
        start(
            push(2),
            vec![cell("cell-a"), cell("cell-a")],
            RolloutStrategy::List
        )
        .await
        .contains("named twice")
    );
    assert!(
        start(push(2), all_cells(), RolloutStrategy::Single)
            .await
            .contains("names one cell, not 3")
    );
    let canary_d = RolloutStrategy::Canary {
        canary: cell("cell-d"),
    };
    assert!(
        start(push(2), all_cells(), canary_d)
            .await
            .contains("canary cell-d is not among")
    );
    assert!(
        start(push(2), vec![cell("cell-z")], RolloutStrategy::Single)
            .await
            .contains("never been seen")
    );
}

/// Rolls `edge` back without naming a version and checks it lands on
/// `expected`.
async fn rollback_to(
    registry: &Registry,
    edge: &mut SimEdge,
    expected: ModelVersion,
    at_unix_ms: u64,
) {
    let rollout = registry
        .rollback_cell(&edge.cell, None, "dave")
        .await
        .unwrap();
    let orders = registry.next_orders(rollout).await.unwrap();
    let order = edge.accept(registry, &orders[0]).await;
    assert_eq!(order.model, expected);
    let effect = registry
        .record_report(&report(&order, DeploymentOutcome::Activated, at_unix_ms))
        .await
        .unwrap();
    assert_eq!(effect, ReportEffect::Applied(RolloutState::Succeeded));
    let status = registry.rollout(rollout).await.unwrap();
    assert_eq!(
        (status.kind, status.requested_by.as_str()),
        (RolloutKind::Rollback, "dave")
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn history_answers_what_ran_on_a_cell_at_a_time_and_rollbacks_walk_back() {
    let dir = tempfile::tempdir().unwrap();
    let registry = registry_with(&dir, 3, &["cell-a"]).await;
    let mut edges = vec![SimEdge::new(&registry, "cell-a")];
    for (version, at) in [(1, 1000), (2, 2000), (3, 3000)] {
        deploy_everywhere(&registry, &mut edges, &push(version), at).await;
    }
    let a = cell("cell-a");
    let at = |t| {
        let registry = registry.clone();
        let a = a.clone();
        async move {
            registry
                .history(Some(&a), Some(t))
                .await
                .unwrap()
                .first()
                .map(|d| d.model.clone())
        }
    };
    assert_eq!(at(500).await, None);
    assert_eq!(at(1000).await, Some(push(1)));
    assert_eq!(at(1999).await, Some(push(1)));
    assert_eq!(at(2500).await, Some(push(2)));
    assert_eq!(at(9000).await, Some(push(3)));

    // Rollback without a target: v3 -> v2 -> v1, then nothing earlier.
    rollback_to(&registry, &mut edges[0], push(2), 4000).await;
    rollback_to(&registry, &mut edges[0], push(1), 5000).await;
    let nothing = registry.rollback_cell(&a, None, "dave").await.unwrap_err();
    assert!(
        nothing.to_string().contains("no earlier version"),
        "{nothing}"
    );
    let same = registry
        .rollback_cell(&a, Some(&push(1)), "dave")
        .await
        .unwrap_err();
    assert!(same.to_string().contains("runs push@1 already"), "{same}");
    assert_eq!(at(4500).await, Some(push(2)));
    assert_eq!(at(5500).await, Some(push(1)));

    // A chosen version.
    let rollout = registry
        .rollback_cell(&a, Some(&push(3)), "erin")
        .await
        .unwrap();
    let order = edges[0]
        .accept(&registry, &registry.next_orders(rollout).await.unwrap()[0])
        .await;
    registry
        .record_report(&report(&order, DeploymentOutcome::Activated, 6000))
        .await
        .unwrap();
    assert_eq!(at(6000).await, Some(push(3)));
    let everything = registry.history(Some(&a), None).await.unwrap();
    assert_eq!(everything.len(), 6);
    assert_eq!(everything[5].requested_by, "erin");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_whole_rollout_is_undone_once() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, mut edges) = fleet_on_v1(&dir).await;
    let two: Vec<CellId> = vec![cell("cell-a"), cell("cell-b")];
    let rollout = registry
        .start_rollout(&push(2), &two, &RolloutStrategy::List, "ada")
        .await
        .unwrap();
    for issued in registry.next_orders(rollout).await.unwrap() {
        let edge = edges.iter_mut().find(|e| e.cell == issued.cell).unwrap();
        let order = edge.accept(&registry, &issued).await;
        registry
            .record_report(&report(&order, DeploymentOutcome::Activated, 2000))
            .await
            .unwrap();
    }
    let active = registry.rollback_rollout(rollout, "frank").await;
    let undo = active.unwrap();
    let status = registry.rollout(undo).await.unwrap();
    assert_eq!(
        (status.undoes, status.target.clone()),
        (Some(rollout), Some(push(1)))
    );
    for issued in registry.next_orders(undo).await.unwrap() {
        let edge = edges.iter_mut().find(|e| e.cell == issued.cell).unwrap();
        let order = edge.accept(&registry, &issued).await;
        assert_eq!(order.model, push(1));
        registry
            .record_report(&report(&order, DeploymentOutcome::Activated, 3000))
            .await
            .unwrap();
    }
    assert_eq!(
        registry.rollout(undo).await.unwrap().state,
        RolloutState::Succeeded
    );
    assert_eq!(running_everywhere(&registry).await, vec![Some(push(1)); 3]);
    let again = registry
        .rollback_rollout(rollout, "frank")
        .await
        .unwrap_err();
    assert!(again.to_string().contains("undone already"), "{again}");
    let audit = registry.audit_entries(0, 1000).await.unwrap();
    assert!(
        audit
            .iter()
            .any(|e| e.action == "rollback.rollout" && e.actor == "frank")
    );
}
