//! A canary released by its field results: the others are told after its
//! N successful playbacks; a canary doing worse than with the version it
//! replaced is rolled back by itself.

use super::*;
use crate::ReportEffect;
use crate::playbacks::PlaybackRecorded;
use vtp_proto::registry::{
    PlaybackReport, RolloutCellState, RolloutId, RolloutState, RolloutStrategy,
};

const CELLS: [&str; 2] = ["cell-a", "cell-b"];

fn playback(
    cell_name: &str,
    model: ModelVersion,
    started_unix_ms: u64,
    reached: bool,
) -> PlaybackReport {
    PlaybackReport {
        cell: cell(cell_name),
        model,
        started_unix_ms,
        steps: 100,
        duration_ms: 3300,
        reached_goal: reached,
        stop_kind: if reached {
            "reached the goal"
        } else {
            "no progress"
        }
        .into(),
        stop_reason: "test".into(),
        true_error_mm: None,
        corrected: false,
    }
}

/// Both cells on push@1 (activated at t = 1000), push@2 registered; a
/// rollout of push@2 with cell-a the canary until 2 successes, whose
/// canary has activated it at t = 2000.
async fn canary_activated(dir: &tempfile::TempDir) -> (Registry, Vec<SimEdge>, RolloutId) {
    let registry = registry_with(dir, 2, &CELLS).await;
    let mut edges: Vec<SimEdge> = CELLS
        .iter()
        .map(|name| SimEdge::new(&registry, name))
        .collect();
    deploy_everywhere(&registry, &mut edges, &push(1), 1000).await;
    // push@1's record on the canary: 3 of 4 reached the goal.
    for (at, reached) in [(1100, true), (1200, true), (1300, false), (1400, true)] {
        let (recorded, moved) = registry
            .record_playback(&playback("cell-a", push(1), at, reached))
            .await
            .unwrap();
        assert_eq!((recorded, moved), (PlaybackRecorded::Recorded, None));
    }
    let cells: Vec<CellId> = CELLS.iter().map(|name| cell(name)).collect();
    let rollout = registry
        .start_rollout(
            &push(2),
            &cells,
            &RolloutStrategy::CanaryPlaybacks {
                canary: cell("cell-a"),
                successes: 2,
            },
            "ada",
        )
        .await
        .unwrap();
    let orders = registry.next_orders(rollout).await.unwrap();
    assert_eq!(orders.len(), 1, "the canary alone is told first");
    let order = edges[0].accept(&registry, &orders[0]).await;
    registry
        .record_report(&report(&order, DeploymentOutcome::Activated, 2000))
        .await
        .unwrap();
    assert!(
        registry.next_orders(rollout).await.unwrap().is_empty(),
        "activated is not enough: the others wait for the canary's playbacks"
    );
    (registry, edges, rollout)
}

/// The reverting `rollout`'s order puts the canary back on push@1; its
/// report ends the rollout aborted.
async fn the_canary_goes_back_to_push1(
    registry: &Registry,
    edges: &mut [SimEdge],
    rollout: RolloutId,
) {
    let reverts = registry.next_orders(rollout).await.unwrap();
    let revert = edges[0]
        .accept(registry, order_for(&reverts, "cell-a"))
        .await;
    assert_eq!(revert.model, push(1));
    registry
        .record_report(&report(&revert, DeploymentOutcome::Activated, 2500))
        .await
        .unwrap();
    assert_eq!(
        registry.rollout(rollout).await.unwrap().state,
        RolloutState::Aborted
    );
    assert_eq!(
        registry.running(&cell("cell-a")).await.unwrap(),
        Some(push(1))
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_others_are_told_after_the_canarys_successful_playbacks() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, mut edges, rollout) = canary_activated(&dir).await;
    // A playback of the old version from before the switch, reported
    // late, and one success: not yet.
    for report in [
        playback("cell-a", push(1), 1900, true),
        playback("cell-a", push(2), 2100, true),
    ] {
        let (_, moved) = registry.record_playback(&report).await.unwrap();
        assert_eq!(moved, None);
    }
    assert!(registry.next_orders(rollout).await.unwrap().is_empty());
    // The same success sent again changes nothing.
    let (again, moved) = registry
        .record_playback(&playback("cell-a", push(2), 2100, true))
        .await
        .unwrap();
    assert_eq!((again, moved), (PlaybackRecorded::AlreadyRecorded, None));
    // The second success releases cell-b.
    let (_, moved) = registry
        .record_playback(&playback("cell-a", push(2), 2200, true))
        .await
        .unwrap();
    assert_eq!(moved, Some(rollout));
    let rest = registry.next_orders(rollout).await.unwrap();
    assert_eq!(rest.len(), 1);
    let order = edges[1].accept(&registry, order_for(&rest, "cell-b")).await;
    assert_eq!(order.model, push(2));
    let effect = registry
        .record_report(&report(&order, DeploymentOutcome::Activated, 2300))
        .await
        .unwrap();
    assert_eq!(effect, ReportEffect::Applied(RolloutState::Succeeded));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_canary_doing_worse_than_before_is_rolled_back_by_itself() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, mut edges, rollout) = canary_activated(&dir).await;
    let (_, moved) = registry
        .record_playback(&playback("cell-a", push(2), 2100, false))
        .await
        .unwrap();
    assert_eq!(moved, None, "one playback is too few to judge");
    // 1 of 2 against push@1's 3 of 4 on the same cell: worse.
    let (_, moved) = registry
        .record_playback(&playback("cell-a", push(2), 2200, true))
        .await
        .unwrap();
    assert_eq!(moved, Some(rollout));
    let status = registry.rollout(rollout).await.unwrap();
    assert_eq!(status.state, RolloutState::Reverting);
    let reason = status.reason.unwrap();
    assert!(
        reason.contains(
            "did worse with push@2 (1 of 2 playbacks reached the goal) than with push@1 (3 of 4)"
        ),
        "{reason}"
    );
    let states: Vec<RolloutCellState> = status.cells.iter().map(|c| c.state).collect();
    assert_eq!(
        states,
        [RolloutCellState::RevertPending, RolloutCellState::Skipped]
    );
    the_canary_goes_back_to_push1(&registry, &mut edges, rollout).await;
    let audit = registry.audit_entries(0, 1000).await.unwrap();
    assert!(
        audit
            .iter()
            .any(|e| e.action == "rollout.abort" && e.detail.contains("did worse")),
        "{audit:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_canary_still_waiting_for_its_successes_can_be_stopped_and_goes_back() {
    let dir = tempfile::tempdir().unwrap();
    let (registry, mut edges, rollout) = canary_activated(&dir).await;
    // One success of two: the rollout waits, holding both cells, and a
    // newer version could not be rolled out to them.
    registry
        .record_playback(&playback("cell-a", push(2), 2100, true))
        .await
        .unwrap();
    assert_eq!(
        registry.rollout(rollout).await.unwrap().state,
        RolloutState::Active
    );
    // The fleet manager stops it: the same id, now reverting.
    let stopped = registry.rollback_rollout(rollout, "ben").await.unwrap();
    assert_eq!(stopped, rollout);
    let status = registry.rollout(rollout).await.unwrap();
    assert_eq!(status.state, RolloutState::Reverting);
    assert!(status.reason.unwrap().contains("stopped by ben"));
    let states: Vec<RolloutCellState> = status.cells.iter().map(|c| c.state).collect();
    assert_eq!(
        states,
        [RolloutCellState::RevertPending, RolloutCellState::Skipped],
        "the canary goes back; the cell never told stays as it is"
    );
    // Stopping it again is refused, with the reason.
    let again = registry.rollback_rollout(rollout, "ben").await.unwrap_err();
    assert!(
        again.to_string().contains("being put back already"),
        "{again}"
    );
    the_canary_goes_back_to_push1(&registry, &mut edges, rollout).await;
    // The cells are free again: push@2 can go out anew.
    let cells: Vec<CellId> = CELLS.iter().map(|name| cell(name)).collect();
    registry
        .start_rollout(&push(2), &cells, &RolloutStrategy::List, "ben")
        .await
        .unwrap();
    let audit = registry.audit_entries(0, 1000).await.unwrap();
    assert!(
        audit
            .iter()
            .any(|e| e.action == "rollout.stop" && e.actor == "ben"),
        "{audit:?}"
    );
}
