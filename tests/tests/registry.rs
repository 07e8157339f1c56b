//! The registry service over real Zenoh sessions on loopback: versions
//! registered and fetched in chunks through the client, three fake edges
//! (a subscriber on their orders, a liveliness token, the trust checks the
//! real edge runs, reports published), a rollout, a canary rollout, a
//! rollback of one cell, the history of what ran where, and a malformed
//! request refused and counted. On the secure setup: each person and cell
//! has its own certificate, requests and reports are signed, and the
//! history names the keys' holders.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use vtp_bus::decode;
use vtp_proto::auth::Role;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::keys::Keys;
use vtp_proto::registry::{
    DeploymentOutcome, DeploymentReport, Lineage, ModelVersion, RegistryResponse, RolloutId,
    RolloutState, RolloutStrategy, SignedOrder,
};
use vtp_proto::{ContentHash, ImageSize};
use vtp_registry::client::RegistryClient;
use vtp_registry::service::{RegistryConfig, RegistryService};
use vtp_registry::trust::{ReplayGuard, verify_artifact_bytes, verify_order};
use vtp_tests::{POLL, TestFleet, until};
use zenoh::Session;

/// Orders waiting for a fake edge's task; full = the test fails (a test
/// edge gets a handful of orders).
const EDGE_ORDER_QUEUE: usize = 16;
/// Activations waiting for the test; full = the edge waits (its task, not
/// a Zenoh callback).
const ACTIVATION_QUEUE: usize = 16;
/// How long any step may take before the test fails.
const STEP_TIMEOUT: Duration = Duration::from_secs(60);

/// A valid model of `width` x `height` pixels; `tag` makes its bytes
/// distinct.
fn model_bytes(tag: &str, width: u32, height: u32) -> Vec<u8> {
    vtp_proto::fixture::small_model(ImageSize { width, height }, tag).encode()
}

fn lineage(cell: &CellId) -> Lineage {
    Lineage {
        cell: cell.clone(),
        task: "push".parse().unwrap(),
        episodes: vec![0, 1],
        job: None,
        parameters: None,
        metrics: None,
        trainer_version: "test".into(),
        corrections: Vec::new(),
    }
}

/// What a fake edge tells the test: it activated a version, or refused an
/// order (which fails the test).
type Activation = Result<(CellId, ModelVersion, u64), String>;

/// A fake edge: verifies each order as the real edge must, fetches the
/// artifact, checks it, reports `Activated` at the cells' shared clock.
struct FakeEdge {
    /// Its liveliness token: dropping it takes the cell offline.
    _alive: zenoh::liveliness::LivelinessToken,
    /// Its subscription to its orders.
    _orders: zenoh::pubsub::Subscriber<()>,
}

async fn start_edge(
    session: Session,
    identity: Arc<vtp_auth::Identity>,
    keys: Keys,
    cell: CellId,
    pinned: [u8; 32],
    clock: Arc<AtomicU64>,
    activations: mpsc::Sender<Activation>,
) -> FakeEdge {
    let (order_tx, mut order_rx) = mpsc::channel::<SignedOrder>(EDGE_ORDER_QUEUE);
    let orders = session
        .declare_subscriber(keys.orders(&cell))
        .callback(move |sample| {
            let signed = decode::<SignedOrder>(sample.payload()).expect("orders decode");
            order_tx
                .try_send(signed)
                .expect("edge order queue has room");
        })
        .await
        .unwrap();
    let client = RegistryClient::new(session.clone(), keys.clone());
    tokio::spawn({
        let cell = cell.clone();
        let session = session.clone();
        let keys = keys.clone();
        async move {
            let mut guard = ReplayGuard::new(60_000);
            while let Some(signed) = order_rx.recv().await {
                let outcome = async {
                    let order = verify_order(&pinned, &signed, &cell, &mut guard)
                        .map_err(|e| format!("{cell}: order refused: {e}"))?;
                    let mut bytes = Vec::new();
                    client
                        .download_artifact(&order.artifact_hash, &mut bytes, |_, _| {})
                        .await
                        .map_err(|e| format!("{cell}: download: {e}"))?;
                    verify_artifact_bytes(&order, &bytes)
                        .map_err(|e| format!("{cell}: artifact refused: {e}"))?;
                    let at = clock.fetch_add(1, Ordering::SeqCst);
                    let report = DeploymentReport {
                        cell: cell.clone(),
                        rollout: order.rollout,
                        model: order.model.clone(),
                        order_nonce: order.nonce,
                        outcome: DeploymentOutcome::Activated,
                        at_unix_ms: at,
                    };
                    let signed = identity
                        .sign(&report, keys.namespace())
                        .map_err(|e| format!("{cell}: signing the report: {e}"))?;
                    session
                        .put(keys.report(&cell), signed)
                        .congestion_control(zenoh::qos::CongestionControl::Block)
                        .await
                        .map_err(|e| format!("{cell}: report: {e}"))?;
                    Ok((cell.clone(), order.model, at))
                }
                .await;
                if activations.send(outcome).await.is_err() {
                    return;
                }
            }
        }
    });
    // After the subscriber: the registry sends what is due on seeing it.
    let alive = session
        .liveliness()
        .declare_token(keys.cell_alive(&cell))
        .await
        .unwrap();
    FakeEdge {
        _alive: alive,
        _orders: orders,
    }
}

async fn next_activation(
    activations: &mut mpsc::Receiver<Activation>,
) -> (CellId, ModelVersion, u64) {
    tokio::time::timeout(STEP_TIMEOUT, activations.recv())
        .await
        .expect("an activation in time")
        .expect("edges running")
        .unwrap_or_else(|refusal| panic!("{refusal}"))
}

/// Waits for `rollout` to reach `state` (the registry applies the last
/// report after the edge sent it: polled, with a deadline).
async fn until_state(client: &RegistryClient, rollout: RolloutId, state: RolloutState) {
    let mut last = None;
    let reached = vtp_bus::wait::until(STEP_TIMEOUT, POLL, async || {
        let status = client.rollout(rollout).await.unwrap();
        let reached = status.state == state;
        last = Some(status);
        reached
    })
    .await;
    assert!(reached.is_ok(), "{last:#?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rollouts_canaries_and_rollbacks_reach_edges_over_zenoh() {
    let fleet = TestFleet::start(
        "t-registry",
        &[
            ("registry", Role::Registry),
            ("ada", Role::Operator),
            ("bob", Role::FleetManager),
            ("carol", Role::FleetManager),
            ("cell-a", Role::Cell),
            ("cell-b", Role::Cell),
            ("cell-c", Role::Cell),
        ],
    )
    .await;
    let keys: Keys = fleet.keys();
    let data = tempfile::tempdir().unwrap();
    let shutdown = CancellationToken::new();
    let service = RegistryService::start(
        &RegistryConfig {
            data: data.path().to_owned(),
            keys: keys.clone(),
            authority: fleet.authority(),
            identity: Some(fleet.identity("registry")),
        },
        fleet.open_as("registry").await,
        shutdown.clone(),
    )
    .await
    .unwrap();

    // The operator's side: register two versions, the first larger than
    // one chunk, and fetch it back with a resumed transfer. The fleet
    // managers roll them out and back.
    let operator = RegistryClient::new(fleet.open_as("ada").await, keys.clone())
        .with_identity(Some(fleet.identity("ada")));
    let manager = fleet.open_as("bob").await;
    let client = RegistryClient::new(manager.clone(), keys.clone())
        .with_identity(Some(fleet.identity("bob")));
    let carol = RegistryClient::new(fleet.open_as("carol").await, keys.clone())
        .with_identity(Some(fleet.identity("carol")));
    let pinned = client.public_key().await.unwrap();
    assert_eq!(pinned, service.registry().public_key());
    let cells: Vec<CellId> = ["cell-a", "cell-b", "cell-c"]
        .iter()
        .map(|c| c.parse().unwrap())
        .collect();
    let name: ModelName = "push".parse().unwrap();
    let task: TaskId = "push".parse().unwrap();
    let big = model_bytes("v1", 1536, 1024);
    assert!(big.len() > 2 * vtp_proto::registry::MAX_ARTIFACT_CHUNK as usize);
    let mut chunks = 0;
    let v1 = operator
        .register(&name, &task, &big, &lineage(&cells[0]), "ada", |_, _| {
            chunks += 1
        })
        .await
        .unwrap();
    assert_eq!(v1.model, ModelVersion::new(name.clone(), 1));
    assert!(chunks >= 3, "{chunks} upload chunks");
    let v2 = operator
        .register(
            &name,
            &task,
            &model_bytes("v2", 2, 1),
            &lineage(&cells[0]),
            "ada",
            |_, _| {},
        )
        .await
        .unwrap();
    assert_eq!(v2.model, ModelVersion::new(name.clone(), 2));
    assert_eq!(client.versions(&name).await.unwrap().len(), 2);
    assert_eq!(client.models().await.unwrap()[0].latest_version, 2);
    let mut fetched = big[..1000].to_vec();
    client
        .download_artifact(&v1.artifact_hash, &mut fetched, |_, _| {})
        .await
        .unwrap();
    assert_eq!(fetched, big);
    let signed = client.artifact_signature(&v1.artifact_hash).await.unwrap();
    assert!(!signed.identity.is_empty());

    // Three edges come online; the registry sees them.
    let (activation_tx, mut activations) = mpsc::channel(ACTIVATION_QUEUE);
    let clock = Arc::new(AtomicU64::new(1_700_000_000_000));
    let mut edges = Vec::new();
    for cell in &cells {
        let session = fleet.open_as(cell.as_str()).await;
        edges.push(
            start_edge(
                session,
                fleet.identity(cell.as_str()),
                keys.clone(),
                cell.clone(),
                pinned,
                clock.clone(),
                activation_tx.clone(),
            )
            .await,
        );
    }
    until("three cells online at the registry", async || {
        let seen = client.cells().await.unwrap();
        seen.iter().filter(|c| c.online).count() == 3
    })
    .await;

    // push@1 everywhere at once.
    let first = client
        .start_rollout(&v1.model, &cells, &RolloutStrategy::List, "ada")
        .await
        .unwrap();
    for _ in 0..3 {
        assert_eq!(next_activation(&mut activations).await.1, v1.model);
    }
    until_state(&client, first, RolloutState::Succeeded).await;

    // push@2 with cell-a as the canary: it goes first, then the others.
    let canary = client
        .start_rollout(
            &v2.model,
            &cells,
            &RolloutStrategy::Canary {
                canary: cells[0].clone(),
            },
            "bob",
        )
        .await
        .unwrap();
    let (first_cell, model, _) = next_activation(&mut activations).await;
    assert_eq!((&first_cell, &model), (&cells[0], &v2.model));
    let mut rest = Vec::new();
    for _ in 0..2 {
        let (cell, model, _) = next_activation(&mut activations).await;
        assert_eq!(model, v2.model);
        rest.push(cell);
    }
    rest.sort();
    assert_eq!(rest, cells[1..]);
    until_state(&client, canary, RolloutState::Succeeded).await;
    let between = clock.fetch_add(1, Ordering::SeqCst);

    // cell-b back to the version before.
    let rollback = carol.rollback_cell(&cells[1], None, "carol").await.unwrap();
    let (cell, model, _) = next_activation(&mut activations).await;
    assert_eq!((cell, model), (cells[1].clone(), v1.model.clone()));
    until_state(&client, rollback, RolloutState::Succeeded).await;
    let now = client.cells().await.unwrap();
    let running: Vec<_> = now.iter().map(|c| c.running.clone().unwrap()).collect();
    assert_eq!(
        running,
        [v2.model.clone(), v1.model.clone(), v2.model.clone()]
    );

    // What ran where: before the rollback cell-b ran push@2, now push@1.
    let at = |records: Vec<vtp_proto::registry::DeploymentRecord>| {
        records.into_iter().map(|r| r.model).collect::<Vec<_>>()
    };
    assert_eq!(
        at(client
            .history(Some(&cells[1]), Some(between))
            .await
            .unwrap()),
        std::slice::from_ref(&v2.model)
    );
    assert_eq!(
        at(client
            .history(Some(&cells[1]), Some(clock.load(Ordering::SeqCst)))
            .await
            .unwrap()),
        std::slice::from_ref(&v1.model)
    );
    let all = client.history(None, None).await.unwrap();
    assert_eq!(all.len(), 7, "{all:#?}");
    let rollback_record = all.last().unwrap();
    assert_eq!(rollback_record.requested_by, "carol");
    assert!(
        client
            .audit(0, 1000)
            .await
            .unwrap()
            .iter()
            .any(|e| e.actor == "carol"),
        "who asked is in the audit history"
    );

    // Refusals: a bad rollback with a reason, a malformed request counted.
    let again = client.rollback_rollout(first, "dave").await;
    assert!(
        matches!(again, Err(vtp_registry::client::ClientError::Refused(_))),
        "{again:?}"
    );
    let replies = manager
        .get(keys.registry())
        .payload(b"garbage".to_vec())
        .timeout(Duration::from_secs(10))
        .await
        .unwrap();
    let reply = replies.recv_async().await.unwrap();
    let response: RegistryResponse = decode(reply.result().unwrap().payload()).unwrap();
    assert!(
        matches!(response, RegistryResponse::Refused(_)),
        "{response:?}"
    );
    assert_eq!(service.request_errors().total(), 1);
    assert_eq!(service.stats().orders_published.load(Ordering::Relaxed), 7);
    assert!(activations.try_recv().is_err(), "no order beyond those");
    let hash_of_big = ContentHash::of(&big);
    assert_eq!(hash_of_big, v1.artifact_hash);

    drop(edges);
    shutdown.cancel();
    service.stopped().await.unwrap();
}
