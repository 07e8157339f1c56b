//! What an outsider, or an insider beyond their role, tries against a
//! fleet on the secure setup, on real services with real certificates:
//! each try is refused, counted, and changes nothing.

use std::sync::atomic::Ordering;
use tokio_util::sync::CancellationToken;
use vtp_edge::deploy::{DeployAgent, DeployConfig};
use vtp_policy::ComponentPrecision;
use vtp_proto::ImageSize;
use vtp_proto::auth::Role;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::registry::{
    DeploymentOutcome, DeploymentReport, ModelVersion, RegistryResponse, RolloutId, RolloutState,
    RolloutStrategy,
};
use vtp_registry::client::{ClientError, RegistryClient};
use vtp_registry::service::{RegistryConfig, RegistryService};
use vtp_tests::{TestFleet, test_lineage, until};
use vtp_trainer::synthetic_model::probed_model;

const IMAGE: ImageSize = ImageSize {
    width: 64,
    height: 48,
};

fn refused(result: Result<impl std::fmt::Debug, ClientError>) -> String {
    match result {
        Err(ClientError::Refused(reason)) => reason,
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_beyond_a_role_and_forged_reports_are_refused_and_counted() {
    let fleet = TestFleet::start(
        "t-security",
        &[
            ("registry", Role::Registry),
            ("ana", Role::Operator),
            ("bob", Role::FleetManager),
            ("cell-a", Role::Cell),
            ("cell-b", Role::Cell),
        ],
    )
    .await;
    let keys = fleet.keys();
    let registry_dir = tempfile::tempdir().unwrap();
    let stop = CancellationToken::new();
    let service = RegistryService::start(
        &RegistryConfig {
            data: registry_dir.path().to_owned(),
            keys: keys.clone(),
            authority: fleet.authority(),
            identity: Some(fleet.identity("registry")),
        },
        fleet.open_as("registry").await,
        stop.clone(),
    )
    .await
    .unwrap();
    let pinned = service.registry().public_key();
    let stats = || {
        (
            service.stats().requests_refused.load(Ordering::Relaxed),
            service.stats().reports_refused.load(Ordering::Relaxed),
        )
    };

    let cells: Vec<CellId> = vec!["cell-a".parse().unwrap(), "cell-b".parse().unwrap()];
    let agents_stop = CancellationToken::new();
    let mut agents = Vec::new();
    let mut cell_dirs = Vec::new();
    for cell in &cells {
        let dir = tempfile::tempdir().unwrap();
        agents.push(
            DeployAgent::start(
                DeployConfig {
                    cell: cell.clone(),
                    keys: keys.clone(),
                    dir: dir.path().to_owned(),
                    registry_key: pinned,
                    image: IMAGE,
                    precision: ComponentPrecision::Int8,
                    identity: Some(fleet.identity(cell.as_str())),
                    fetch_patience: vtp_edge::deploy::FETCH_PATIENCE,
                },
                fleet.open_as(cell.as_str()).await,
                agents_stop.clone(),
            )
            .await
            .unwrap(),
        );
        cell_dirs.push(dir);
    }

    let ana_session = fleet.open_as("ana").await;
    let ana = RegistryClient::new(ana_session.clone(), keys.clone())
        .with_identity(Some(fleet.identity("ana")));
    let bob = RegistryClient::new(fleet.open_as("bob").await, keys.clone())
        .with_identity(Some(fleet.identity("bob")));
    // A cell's key, used for an operator's request.
    let cell_b_session = fleet.open_as("cell-b").await;
    let as_cell = RegistryClient::new(cell_b_session.clone(), keys.clone())
        .with_identity(Some(fleet.identity("cell-b")));
    // Ana's certificate on the link, but no signature on the request.
    let unsigned = RegistryClient::new(ana_session.clone(), keys.clone());
    until("both cells online", || async {
        bob.cells()
            .await
            .unwrap()
            .iter()
            .filter(|c| c.online)
            .count()
            == 2
    })
    .await;

    let name: ModelName = "push".parse().unwrap();
    let task: TaskId = "push".parse().unwrap();
    let bytes = probed_model(IMAGE, 4, 1).unwrap().encode();

    // Registering: a cell's key and an unsigned request are refused.
    let reason = refused(
        as_cell
            .register(
                &name,
                &task,
                &bytes,
                &test_lineage(&cells[0]),
                "mallory",
                |_, _| {},
            )
            .await,
    );
    assert!(
        reason.contains("cell-b (cell) may not upload models"),
        "{reason}"
    );
    let reason = refused(
        unsigned
            .register(
                &name,
                &task,
                &bytes,
                &test_lineage(&cells[0]),
                "mallory",
                |_, _| {},
            )
            .await,
    );
    assert!(reason.contains("must be signed"), "{reason}");
    assert!(bob.models().await.unwrap().is_empty());

    // The operator registers; the audit names her, not what she claimed.
    let info = ana
        .register(
            &name,
            &task,
            &bytes,
            &test_lineage(&cells[0]),
            "plant-manager",
            |_, _| {},
        )
        .await
        .unwrap();
    assert_eq!(info.created_by, "ana");
    let version: ModelVersion = info.model.clone();

    // An operator's key ordering a rollout, and a rollback: refused.
    let reason = refused(
        ana.start_rollout(&version, &cells, &RolloutStrategy::List, "bob")
            .await,
    );
    assert!(
        reason.contains("ana (operator) may not start rollouts"),
        "{reason}"
    );
    let reason = refused(ana.rollback_cell(&cells[0], None, "safety-officer").await);
    assert!(reason.contains("may not roll cells back"), "{reason}");
    assert!(bob.rollouts(false).await.unwrap().is_empty());
    let (requests_refused, _) = stats();
    // Two registrations (each refused at its first upload chunk), the
    // rollout and the rollback.
    assert_eq!(requests_refused, 4, "every refusal is counted");

    // The fleet manager's rollout goes through, named after the key.
    let rollout: RolloutId = bob
        .start_rollout(&version, &cells, &RolloutStrategy::List, "mallory")
        .await
        .unwrap();
    until("the rollout to succeed", || async {
        bob.rollout(rollout).await.unwrap().state == RolloutState::Succeeded
    })
    .await;
    let status = bob.rollout(rollout).await.unwrap();
    assert_eq!(status.requested_by, "bob");

    // Forged reports: cell-b reporting for cell-a on its own key (its
    // credential is not cell-a's), and the same signed report sent twice
    // (the second is a replay).
    let forged = DeploymentReport {
        cell: cells[0].clone(),
        rollout,
        model: version.clone(),
        order_nonce: [0; 16],
        outcome: DeploymentOutcome::HealthCheckFailed("forged".into()),
        at_unix_ms: vtp_auth::now_unix_ms(),
    };
    let signed_by_b = fleet
        .identity("cell-b")
        .sign(&forged, keys.namespace())
        .unwrap();
    let (_, before) = stats();
    cell_b_session
        .put(keys.report(&cells[1]), signed_by_b)
        .await
        .unwrap();
    until("the forged report refused", || async { stats().1 > before }).await;
    let mut own = forged.clone();
    own.cell = cells[1].clone();
    let once = fleet
        .identity("cell-b")
        .sign(&own, keys.namespace())
        .unwrap();
    let (_, before) = stats();
    cell_b_session
        .put(keys.report(&cells[1]), once.clone())
        .await
        .unwrap();
    cell_b_session
        .put(keys.report(&cells[1]), once)
        .await
        .unwrap();
    until("the replayed report refused", || async {
        stats().1 > before
    })
    .await;
    // The acknowledged way: cell-b's signed report request for cell-a is
    // refused and counted too; unsigned, it is refused as unsigned.
    let as_b = RegistryClient::new(cell_b_session.clone(), keys.clone())
        .with_identity(Some(fleet.identity("cell-b")));
    let (_, before) = stats();
    match as_b.report(&forged).await {
        Err(vtp_registry::client::ClientError::Refused(why)) => {
            assert!(why.contains("cell-a"), "{why}")
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(stats().1, before + 1);
    let unsigned = RegistryClient::new(cell_b_session.clone(), keys.clone());
    assert!(matches!(
        unsigned.report(&own).await,
        Err(vtp_registry::client::ClientError::Refused(_))
    ));
    // Nothing of it changed what the registry knows runs on the cells.
    for cell in bob.cells().await.unwrap() {
        assert_eq!(cell.running.as_ref(), Some(&version), "{cell:?}");
    }

    // A rogue registry on a cell's certificate: the router refuses its
    // queryable, so every answer comes from the real registry.
    let rogue = cell_b_session
        .declare_queryable(keys.registry())
        .callback(|query| {
            let _ = futures_reply(query);
        })
        .await
        .unwrap();
    for _ in 0..5 {
        let models = bob.models().await.unwrap();
        assert_eq!(models.len(), 1, "an answer from the rogue: {models:?}");
    }
    // What a CLI checks a fetched model against: the registry's key, as the
    // fleet authority vouches for it.
    let vouched = bob
        .verified_registry_key(&fleet.authority().unwrap(), &Default::default())
        .await
        .unwrap();
    assert_eq!(vouched, pinned);
    let other_fleet = TestFleet::start("t-security", &[("x", Role::Viewer)]).await;
    let refused_key = bob
        .verified_registry_key(&other_fleet.authority().unwrap(), &Default::default())
        .await
        .unwrap_err()
        .to_string();
    assert!(
        refused_key.contains("not signed by this fleet"),
        "{refused_key}"
    );
    // Once the authority revoked the registry's key (stolen, say), a
    // command holding the list takes nothing signed with it.
    let pki = fleet.fleet.pki_dir();
    vtp_auth::Authority::open(&pki)
        .unwrap()
        .revoke(&"registry".parse().unwrap())
        .unwrap();
    let revocations = vtp_auth::Revocations::of_bundle(&pki, &fleet.authority().unwrap()).unwrap();
    let revoked_key = bob
        .verified_registry_key(&fleet.authority().unwrap(), &revocations)
        .await
        .unwrap_err()
        .to_string();
    assert!(
        revoked_key.contains("a key the fleet authority revoked"),
        "{revoked_key}"
    );
    drop(rogue);

    agents_stop.cancel();
    for agent in agents {
        agent.stopped().await.unwrap();
    }
    stop.cancel();
    service.stopped().await.unwrap();
}

/// A rogue's answer: an empty model list.
fn futures_reply(query: zenoh::query::Query) -> Result<(), zenoh::Error> {
    use zenoh::Wait;
    query
        .reply(
            query.key_expr().clone(),
            vtp_bus::payload(&RegistryResponse::Models(Vec::new())),
        )
        .wait()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cell_learns_the_registrys_key_from_its_credential_and_keeps_it() {
    use vtp_edge::deploy::registry_key::{self, KeySource, REGISTRY_CREDENTIAL_FILE};
    let fleet = TestFleet::start(
        "t-learn-key",
        &[("registry", Role::Registry), ("cell-a", Role::Cell)],
    )
    .await;
    let keys = fleet.keys();
    let registry_dir = tempfile::tempdir().unwrap();
    let config = RegistryConfig {
        data: registry_dir.path().to_owned(),
        keys: keys.clone(),
        authority: fleet.authority(),
        identity: Some(fleet.identity("registry")),
    };
    let start_registry = || async {
        let stop = CancellationToken::new();
        let service =
            RegistryService::start(&config, fleet.open_as("registry").await, stop.clone())
                .await
                .unwrap();
        (service, stop)
    };
    let (service, stop) = start_registry().await;
    let pinned = service.registry().public_key();
    let cell = fleet.open_as("cell-a").await;
    let identity = fleet.identity("cell-a");
    let cell_dir = tempfile::tempdir().unwrap();
    let never = CancellationToken::new();
    let revocations = vtp_auth::Revocations::default();
    let learn = || {
        registry_key::learn(
            &cell,
            &keys,
            &identity,
            cell_dir.path(),
            &revocations,
            &never,
        )
    };

    // Asked of the registry, checked against the authority, and kept.
    let learnt = learn().await.unwrap();
    assert_eq!(learnt, Some((pinned, KeySource::Registry)));
    let kept = cell_dir.path().join(REGISTRY_CREDENTIAL_FILE);
    assert!(kept.exists());

    // With the registry gone, the kept credential still verifies offline.
    stop.cancel();
    service.stopped().await.unwrap();
    assert_eq!(learn().await.unwrap(), Some((pinned, KeySource::Kept)));

    // A damaged kept credential is not believed: the cell waits for the
    // registry, and learns the key again when it is back.
    let mut bytes = std::fs::read(&kept).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&kept, &bytes).unwrap();
    let waiting = learn();
    tokio::pin!(waiting);
    let (service, stop) = tokio::select! {
        learnt = &mut waiting => panic!("learnt {learnt:?} with no registry and a damaged credential"),
        started = start_registry() => started,
    };
    assert_eq!(waiting.await.unwrap(), Some((pinned, KeySource::Registry)));
    assert_ne!(
        std::fs::read(&kept).unwrap(),
        bytes,
        "the good credential is kept again"
    );

    // Shutting down while waiting ends the wait with no key.
    stop.cancel();
    service.stopped().await.unwrap();
    std::fs::remove_file(&kept).unwrap();
    let shutdown = CancellationToken::new();
    let waiting = registry_key::learn(
        &cell,
        &keys,
        &identity,
        cell_dir.path(),
        &revocations,
        &shutdown,
    );
    shutdown.cancel();
    assert_eq!(waiting.await.unwrap(), None);
}
