use super::*;
use vtp_proto::registry::{RolloutCellState, RolloutState, RolloutStrategy};

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// The registry dies (its runtime torn down, the database never closed)
/// after the canary activated and the other cells' orders were signed but
/// before they were sent. The restarted registry signs them again when the
/// cells are back, the rollout completes, and nothing registered is lost.
#[test]
fn a_registry_killed_mid_rollout_resumes_from_its_recorded_state() {
    let dir = tempfile::tempdir().unwrap();
    let cells = ["cell-a", "cell-b", "cell-c"];
    let first = runtime();
    let (rollout, mut edges, unsent) = first.block_on(async {
        let registry = registry_with(&dir, 2, &cells).await;
        let mut edges: Vec<SimEdge> = cells
            .iter()
            .map(|name| SimEdge::new(&registry, name))
            .collect();
        deploy_everywhere(&registry, &mut edges, &push(1), 1000).await;
        let all: Vec<CellId> = cells.iter().map(|name| cell(name)).collect();
        let canary = RolloutStrategy::Canary {
            canary: cell("cell-a"),
        };
        let rollout = registry
            .start_rollout(&push(2), &all, &canary, "ada")
            .await
            .unwrap();
        let orders = registry.next_orders(rollout).await.unwrap();
        let order = edges[0].accept(&registry, &orders[0]).await;
        registry
            .record_report(&report(&order, DeploymentOutcome::Activated, 2000))
            .await
            .unwrap();
        let unsent = registry.next_orders(rollout).await.unwrap();
        assert_eq!(unsent.len(), 2);
        (rollout, edges, unsent)
    });
    first.shutdown_background();

    let second = runtime();
    second.block_on(async {
        let registry = Registry::open(dir.path()).await.unwrap();
        let summary = registry.resume_after_restart().await.unwrap();
        assert_eq!(summary.continuing, [rollout]);
        assert_eq!(summary.orders_to_reissue, 2);
        let status = registry.rollout(rollout).await.unwrap();
        assert_eq!(status.state, RolloutState::Active);
        let states: Vec<_> = status.cells.iter().map(|c| c.state).collect();
        assert_eq!(
            states,
            [
                RolloutCellState::Activated,
                RolloutCellState::Pending,
                RolloutCellState::Pending
            ]
        );
        // Every cell is offline until its liveliness token is seen.
        assert!(registry.pending_orders().await.unwrap().is_empty());
        for name in cells {
            registry.upsert_cell_seen(&cell(name), true).await.unwrap();
        }
        let orders = registry.pending_orders().await.unwrap();
        assert_eq!(orders.len(), 2);
        for (edge, old) in edges[1..].iter_mut().zip(&unsent) {
            let order = edge
                .accept(&registry, order_for(&orders, edge.cell.as_str()))
                .await;
            // The order signed before the crash is stale now.
            let stale = edge.verify(&old.signed);
            assert_eq!(stale.unwrap_err().kind(), "stale");
            registry
                .record_report(&report(&order, DeploymentOutcome::Activated, 3000))
                .await
                .unwrap();
        }
        assert_eq!(
            registry.rollout(rollout).await.unwrap().state,
            RolloutState::Succeeded
        );
        for name in cells {
            assert_eq!(registry.running(&cell(name)).await.unwrap(), Some(push(2)));
        }
        let versions = registry.versions(&"push".parse().unwrap()).await.unwrap();
        assert_eq!(versions.len(), 2);
        for version in versions {
            registry
                .read_artifact(&version.artifact_hash)
                .await
                .unwrap();
        }
        let audit = registry.audit_entries(0, 1000).await.unwrap();
        assert!(audit.iter().any(|e| e.action == "registry.resume"));
    });
}

/// Killed while reverting: the revert orders are signed again after the
/// restart and the rollout ends aborted with every cell back.
#[test]
fn a_registry_killed_while_reverting_finishes_the_revert() {
    let dir = tempfile::tempdir().unwrap();
    let cells = ["cell-a", "cell-b"];
    let first = runtime();
    let (rollout, mut edges) = first.block_on(async {
        let registry = registry_with(&dir, 2, &cells).await;
        let mut edges: Vec<SimEdge> = cells
            .iter()
            .map(|name| SimEdge::new(&registry, name))
            .collect();
        deploy_everywhere(&registry, &mut edges, &push(1), 1000).await;
        let all: Vec<CellId> = cells.iter().map(|name| cell(name)).collect();
        let rollout = registry
            .start_rollout(&push(2), &all, &RolloutStrategy::List, "ada")
            .await
            .unwrap();
        let orders = registry.next_orders(rollout).await.unwrap();
        let a = edges[0]
            .accept(&registry, order_for(&orders, "cell-a"))
            .await;
        let b = edges[1]
            .accept(&registry, order_for(&orders, "cell-b"))
            .await;
        registry
            .record_report(&report(&a, DeploymentOutcome::Activated, 2000))
            .await
            .unwrap();
        let failed = DeploymentOutcome::HealthCheckFailed("novelty".into());
        registry
            .record_report(&report(&b, failed, 2000))
            .await
            .unwrap();
        // The revert order is signed, never sent.
        assert_eq!(registry.next_orders(rollout).await.unwrap().len(), 1);
        (rollout, edges)
    });
    first.shutdown_background();

    let second = runtime();
    second.block_on(async {
        let registry = Registry::open(dir.path()).await.unwrap();
        let summary = registry.resume_after_restart().await.unwrap();
        assert_eq!(
            (summary.continuing, summary.orders_to_reissue),
            (vec![rollout], 1)
        );
        registry
            .upsert_cell_seen(&cell("cell-a"), true)
            .await
            .unwrap();
        let orders = registry.pending_orders().await.unwrap();
        let revert = edges[0]
            .accept(&registry, order_for(&orders, "cell-a"))
            .await;
        assert_eq!(revert.model, push(1));
        registry
            .record_report(&report(&revert, DeploymentOutcome::Activated, 3000))
            .await
            .unwrap();
        assert_eq!(
            registry.rollout(rollout).await.unwrap().state,
            RolloutState::Aborted
        );
        for name in cells {
            assert_eq!(registry.running(&cell(name)).await.unwrap(), Some(push(1)));
        }
    });
}
