//! Tests of the registry against real SQLite files in temporary
//! directories. The edges are simulated by [`SimEdge`]: it verifies each
//! order and artifact with the functions the real edge calls
//! ([`crate::trust`]) and reports what the test says happened.

mod canary_playbacks;
mod catalog;
mod restart;
mod rollout;

use crate::trust::{ReplayGuard, verify_artifact_bytes, verify_order};
use crate::{IssuedOrder, Registry};
use vtp_proto::ids::CellId;
use vtp_proto::registry::{
    DeploymentOrder, DeploymentOutcome, DeploymentReport, Lineage, ModelVersion,
};
use vtp_proto::{ImageSize, Model};

pub(crate) fn cell(name: &str) -> CellId {
    name.parse().unwrap()
}

pub(crate) fn push(version: u32) -> ModelVersion {
    ModelVersion::new("push".parse().unwrap(), version)
}

/// A tiny valid model; `tag` makes its bytes (and hash) distinct.
pub(crate) fn model_bytes(tag: &str) -> Vec<u8> {
    vtp_proto::fixture::small_model(
        ImageSize {
            width: 2,
            height: 1,
        },
        tag,
    )
    .encode()
}

pub(crate) fn lineage() -> Lineage {
    Lineage {
        cell: cell("cell-a"),
        task: "push".parse().unwrap(),
        episodes: vec![1, 2],
        job: None,
        parameters: None,
        metrics: None,
        trainer_version: "test".into(),
        corrections: Vec::new(),
    }
}

/// A registry on a fresh directory with `versions` versions of `push`
/// (artifacts "v1", "v2", ...) and these cells online.
pub(crate) async fn registry_with(
    dir: &tempfile::TempDir,
    versions: u32,
    cells: &[&str],
) -> Registry {
    let registry = Registry::open(dir.path()).await.unwrap();
    registry.resume_after_restart().await.unwrap();
    for version in 1..=versions {
        let registered = registry
            .register_version(
                &"push".parse().unwrap(),
                &"push".parse().unwrap(),
                &model_bytes(&format!("v{version}")),
                &lineage(),
                "trainer",
            )
            .await
            .unwrap();
        assert_eq!(registered, push(version));
    }
    for name in cells {
        assert!(registry.upsert_cell_seen(&cell(name), true).await.unwrap());
    }
    registry
}

/// An edge as far as deployments go: the pinned key, its replay guard,
/// and what it runs.
pub(crate) struct SimEdge {
    /// Its cell.
    pub(crate) cell: CellId,
    /// The registry's key, pinned.
    pub(crate) pinned: [u8; 32],
    /// Orders accepted so far.
    pub(crate) guard: ReplayGuard,
}

impl SimEdge {
    pub(crate) fn new(registry: &Registry, name: &str) -> SimEdge {
        SimEdge {
            cell: cell(name),
            pinned: registry.public_key(),
            guard: ReplayGuard::new(crate::trust::DEFAULT_REPLAY_WINDOW_MS),
        }
    }

    /// What the edge's check says about `signed`.
    pub(crate) fn verify(
        &mut self,
        signed: &vtp_proto::registry::SignedOrder,
    ) -> Result<DeploymentOrder, crate::trust::OrderRefused> {
        verify_order(&self.pinned, signed, &self.cell, &mut self.guard)
    }

    /// Verifies `issued` and the artifact it names as the edge would.
    pub(crate) async fn accept(
        &mut self,
        registry: &Registry,
        issued: &IssuedOrder,
    ) -> DeploymentOrder {
        assert_eq!(issued.cell, self.cell);
        let order = self.verify(&issued.signed).unwrap();
        let bytes = registry.read_artifact(&order.artifact_hash).await.unwrap();
        verify_artifact_bytes(&order, &bytes).unwrap();
        Model::decode(&bytes).unwrap();
        order
    }
}

pub(crate) fn report(
    order: &DeploymentOrder,
    outcome: DeploymentOutcome,
    at_unix_ms: u64,
) -> DeploymentReport {
    DeploymentReport {
        cell: order.cell.clone(),
        rollout: order.rollout,
        model: order.model.clone(),
        order_nonce: order.nonce,
        outcome,
        at_unix_ms,
    }
}

/// The one order in `orders` for `name`.
pub(crate) fn order_for<'a>(orders: &'a [IssuedOrder], name: &str) -> &'a IssuedOrder {
    let mut matching = orders.iter().filter(|o| o.cell.as_str() == name);
    let found = matching
        .next()
        .unwrap_or_else(|| panic!("no order for {name} in {orders:?}"));
    assert!(matching.next().is_none(), "two orders for {name}");
    found
}

/// Runs `target` to `cells` with every cell activating at `at_unix_ms`.
pub(crate) async fn deploy_everywhere(
    registry: &Registry,
    edges: &mut [SimEdge],
    target: &ModelVersion,
    at_unix_ms: u64,
) {
    let cells: Vec<CellId> = edges.iter().map(|edge| edge.cell.clone()).collect();
    let rollout = registry
        .start_rollout(
            target,
            &cells,
            &vtp_proto::registry::RolloutStrategy::List,
            "ada",
        )
        .await
        .unwrap();
    let orders = registry.next_orders(rollout).await.unwrap();
    assert_eq!(orders.len(), edges.len());
    for edge in edges.iter_mut() {
        let order = edge
            .accept(registry, order_for(&orders, edge.cell.as_str()))
            .await;
        registry
            .record_report(&report(&order, DeploymentOutcome::Activated, at_unix_ms))
            .await
            .unwrap();
    }
    let status = registry.rollout(rollout).await.unwrap();
    assert_eq!(status.state, vtp_proto::registry::RolloutState::Succeeded);
}
