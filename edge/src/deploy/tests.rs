//! The deployment agent on real Zenoh sessions on loopback: against the
//! real registry service (rollouts, activation between playbacks, restart
//! with no link, rollback from the cell's own files), and against orders
//! the test forges (each kind of bad order refused and reported).
//!
//! All of it on the secure setup of a throwaway fleet (`SecureFleet`: the
//! router with mutual TLS in QUIC and the roster's access control; every
//! registration, rollout and report signed). The `vtp-tests` crate's
//! `TestFleet` cannot be used here: it depends on this crate.

use super::*;
use std::collections::HashMap;
use vtp_auth::{Gate, Refusal, Verifier};
use vtp_bus::secure::SecureFleet;
use vtp_bus::{BusMode, payload};
use vtp_proto::ContentHash;
use vtp_proto::auth::{Credential, Role};
use vtp_proto::ids::ModelName;
use vtp_proto::registry::{
    Lineage, ModelVersion, RegistryRequest, RegistryResponse, RolloutId, RolloutState,
    RolloutStrategy, Signature,
};
use vtp_registry::service::{RegistryConfig, RegistryService};
use vtp_registry::trust::RegistryKey;
use vtp_trainer::synthetic_model::probed_model;

/// The cells' camera in these tests: small, so artifacts are quick.
const IMAGE: ImageSize = ImageSize {
    width: 48,
    height: 32,
};
/// How long any step may take before the test fails.
const STEP_TIMEOUT: Duration = Duration::from_secs(60);

fn cell() -> CellId {
    "cell-1".parse().unwrap()
}

fn artifact(seed: u64) -> Vec<u8> {
    probed_model(IMAGE, 3, seed).unwrap().encode()
}

/// The name the stand-ins for the registry (and the real one) hold.
const REGISTRY: &str = "registry";
/// The operator who registers and the fleet manager who rolls out.
const OPERATOR: &str = "ana";
const FLEET_MANAGER: &str = "bob";

/// A throwaway fleet in `namespace` (its authority and bundles in `dir`)
/// with the registry, the people and the cell, and its router, open.
async fn secure_fleet(dir: &Path, namespace: &str) -> (SecureFleet, Session) {
    let fleet = SecureFleet::create(
        dir,
        namespace.parse().unwrap(),
        &[
            (REGISTRY, Role::Registry),
            (OPERATOR, Role::Operator),
            (FLEET_MANAGER, Role::FleetManager),
            (cell().as_str(), Role::Cell),
        ],
    )
    .unwrap();
    let router = vtp_bus::open(&fleet.router().unwrap()).await.unwrap();
    (fleet, router)
}

fn identity(fleet: &SecureFleet, name: &str) -> Arc<vtp_auth::Identity> {
    Arc::new(fleet.identity(name).unwrap())
}

async fn session(fleet: &SecureFleet, name: &str) -> Session {
    fleet.open_as(name).await.unwrap()
}

/// A registry client signing as `name`.
async fn client(fleet: &SecureFleet, name: &str) -> RegistryClient {
    RegistryClient::new(
        session(fleet, name).await,
        Keys::new(fleet.namespace().clone()),
    )
    .with_identity(Some(identity(fleet, name)))
}

fn config(fleet: &SecureFleet, dir: &Path, registry_key: [u8; 32]) -> DeployConfig {
    DeployConfig {
        cell: cell(),
        keys: Keys::new(fleet.namespace().clone()),
        dir: dir.to_owned(),
        registry_key,
        image: IMAGE,
        precision: ComponentPrecision::Int8,
        identity: Some(identity(fleet, cell().as_str())),
        fetch_patience: super::FETCH_PATIENCE,
    }
}

/// Polls `condition` until it holds (the state it waits for is another
/// process's, seen through a query), failing after [`STEP_TIMEOUT`].
async fn until(what: &str, condition: impl AsyncFnMut() -> bool) {
    vtp_bus::wait::until(STEP_TIMEOUT, Duration::from_millis(10), condition)
        .await
        .unwrap_or_else(|timed_out| panic!("waiting for {what}: {timed_out}"));
}

/// Whether `session` sees the cell's liveliness token through the router
/// (declared after the agent's order subscriber: once it is seen, the
/// router routes orders to the agent).
async fn token_seen(session: &zenoh::Session, keys: &Keys) -> bool {
    let replies = session
        .liveliness()
        .get(keys.cell_alive(&cell()))
        .await
        .unwrap();
    replies.recv_async().await.is_ok()
}

fn lineage() -> Lineage {
    Lineage {
        cell: cell(),
        task: "push".parse().unwrap(),
        episodes: vec![0, 1],
        job: None,
        parameters: None,
        metrics: None,
        trainer_version: "test".into(),
        corrections: Vec::new(),
    }
}

fn version_of(slot: &ModelSlot) -> Option<String> {
    slot.current().map(|model| model.version.to_string())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rollouts_activate_between_playbacks_and_survive_a_restart_with_no_link() {
    let fleet_dir = tempfile::tempdir().unwrap();
    let (fleet, _router) = secure_fleet(fleet_dir.path(), "t-deploy").await;
    let keys = Keys::new(fleet.namespace().clone());
    let registry_dir = tempfile::tempdir().unwrap();
    let cell_dir = tempfile::tempdir().unwrap();
    let shutdown = CancellationToken::new();
    let service = RegistryService::start(
        &RegistryConfig {
            data: registry_dir.path().to_owned(),
            keys: keys.clone(),
            authority: Some(fleet.authority_key()),
            identity: Some(identity(&fleet, REGISTRY)),
        },
        session(&fleet, REGISTRY).await,
        shutdown.clone(),
    )
    .await
    .unwrap();
    // Registering is an operator's; rolling out and back a fleet manager's.
    let operator = client(&fleet, OPERATOR).await;
    let manager = client(&fleet, FLEET_MANAGER).await;
    let name: ModelName = "push".parse().unwrap();
    let task = "push".parse().unwrap();
    let v1 = operator
        .register(&name, &task, &artifact(1), &lineage(), OPERATOR, |_, _| {})
        .await
        .unwrap();
    let pinned = manager.public_key().await.unwrap();

    let edge_session = session(&fleet, cell().as_str()).await;
    let agent_stop = CancellationToken::new();
    let agent = DeployAgent::start(
        config(&fleet, cell_dir.path(), pinned),
        edge_session.clone(),
        agent_stop.clone(),
    )
    .await
    .unwrap();
    assert!(
        agent.slot().current().is_none(),
        "a fresh cell has no model"
    );
    until("the cell online", || async {
        manager
            .cells()
            .await
            .unwrap()
            .iter()
            .any(|c| c.cell == cell() && c.online)
    })
    .await;

    let rollout_done = |id: RolloutId| {
        let manager = &manager;
        move || async move { manager.rollout(id).await.unwrap().state == RolloutState::Succeeded }
    };
    let first = manager
        .start_rollout(
            &v1.model,
            &[cell()],
            &RolloutStrategy::Single,
            FLEET_MANAGER,
        )
        .await
        .unwrap();
    until("v1 rolled out", rollout_done(first)).await;
    assert_eq!(version_of(agent.slot()).as_deref(), Some("push@1"));
    assert_eq!(agent.stats().downloads.load(Ordering::Relaxed), 1);

    // A playback holds v1: v2 is fetched and checked, but the switch waits
    // for the playback to end.
    let lease = agent.slot().begin_playback().unwrap();
    let v2 = operator
        .register(&name, &task, &artifact(2), &lineage(), OPERATOR, |_, _| {})
        .await
        .unwrap();
    let second = manager
        .start_rollout(
            &v2.model,
            &[cell()],
            &RolloutStrategy::Single,
            FLEET_MANAGER,
        )
        .await
        .unwrap();
    let slot = agent.slot().clone();
    until("the switch waiting for the playback", || {
        let slot = slot.clone();
        async move { slot.is_switch_waiting() }
    })
    .await;
    assert_eq!(lease.model.version.to_string(), "push@1");
    assert_eq!(version_of(agent.slot()).as_deref(), Some("push@1"));
    assert_eq!(
        manager.rollout(second).await.unwrap().state,
        RolloutState::Active
    );
    drop(lease);
    until("v2 rolled out", rollout_done(second)).await;
    assert_eq!(version_of(agent.slot()).as_deref(), Some("push@2"));
    assert_eq!(agent.stats().activations.load(Ordering::Relaxed), 2);

    // Restart with no link at all: the cell plays v2 at once, v1 is on
    // disk as last-known-good.
    agent_stop.cancel();
    agent.stopped().await.unwrap();
    drop(edge_session);
    // The cell's own secure configuration, its links taken away.
    let mut no_link = fleet.client(cell().as_str()).unwrap();
    no_link.mode = BusMode::Peer;
    no_link.connect.clear();
    let offline = vtp_bus::open(&no_link).await.unwrap();
    let offline_stop = CancellationToken::new();
    let restarted = DeployAgent::start(
        config(&fleet, cell_dir.path(), pinned),
        offline.clone(),
        offline_stop.clone(),
    )
    .await
    .unwrap();
    assert_eq!(version_of(restarted.slot()).as_deref(), Some("push@2"));
    assert!(
        restarted.warnings().is_empty(),
        "{:?}",
        restarted.warnings()
    );
    let models = std::fs::read_dir(cell_dir.path().join(installed::MODELS_DIR))
        .unwrap()
        .count();
    assert_eq!(models, 2, "active and last-known-good model files");
    offline_stop.cancel();
    restarted.stopped().await.unwrap();
    drop(offline);

    // Back online: a rollback to v1 is served from the cell's own file.
    let edge_session = session(&fleet, cell().as_str()).await;
    let agent_stop = CancellationToken::new();
    let agent = DeployAgent::start(
        config(&fleet, cell_dir.path(), pinned),
        edge_session,
        agent_stop.clone(),
    )
    .await
    .unwrap();
    until("the cell back online", || async {
        manager
            .cells()
            .await
            .unwrap()
            .iter()
            .any(|c| c.cell == cell() && c.online)
    })
    .await;
    let back = manager
        .rollback_cell(&cell(), None, FLEET_MANAGER)
        .await
        .unwrap();
    until("rolled back", rollout_done(back)).await;
    assert_eq!(version_of(agent.slot()).as_deref(), Some("push@1"));
    assert_eq!(
        agent.stats().downloads.load(Ordering::Relaxed),
        0,
        "v1 came from the cell's disk"
    );
    let history = manager.history(Some(&cell()), None).await.unwrap();
    assert!(history.len() >= 3, "{history:#?}");

    agent_stop.cancel();
    agent.stopped().await.unwrap();
    shutdown.cancel();
    service.stopped().await.unwrap();
}

/// What the stand-in for the registry's report requests heard: a report
/// and who signed it, or why the fleet's gate refused the request.
type Heard = Result<(DeploymentReport, Option<Credential>), Refusal>;

/// A stand-in for the registry's report requests, beside the artifacts'
/// (each answers only its own kind): every report the fleet's gate admits
/// is acknowledged, and handed to the test the first time (a cell stopped
/// before it heard an acknowledgment sends the report again after its
/// restart, and the registry records it once). A refused one is handed
/// over too, so a test fails saying why instead of waiting for a report.
async fn record_reports(
    session: &Session,
    fleet: &SecureFleet,
) -> (zenoh::query::Queryable<()>, mpsc::Receiver<Heard>) {
    let (report_tx, reports) = mpsc::channel::<Heard>(32);
    let seen = std::sync::Mutex::new(Vec::new());
    let gate = std::sync::Mutex::new(Gate::fleet(
        Verifier::new(&fleet.authority_key(), fleet.namespace()).unwrap(),
    ));
    let queryable = session
        .declare_queryable(Keys::new(fleet.namespace().clone()).registry())
        .callback(move |query| {
            let Some(bytes) = query.payload() else { return };
            let admitted = gate
                .lock()
                .unwrap()
                .admit::<RegistryRequest>(&bytes.to_bytes());
            let (report, signer) = match admitted {
                Ok(admitted) => match admitted.message {
                    RegistryRequest::Report(report) => (report, admitted.signer),
                    _ => return,
                },
                Err(refusal) => {
                    let _ = report_tx.try_send(Err(refusal));
                    return;
                }
            };
            let mut seen = seen.lock().unwrap();
            if !seen.contains(&report) {
                seen.push(report.clone());
                report_tx.try_send(Ok((report, signer))).unwrap();
            }
            use zenoh::Wait;
            query
                .reply(
                    query.key_expr().clone(),
                    payload(&RegistryResponse::ReportRecorded("recorded".into())),
                )
                .wait()
                .unwrap();
        })
        .await
        .unwrap();
    (queryable, reports)
}

/// The next report the stand-in heard, which the cell must have signed.
async fn next_report(reports: &mut mpsc::Receiver<Heard>) -> DeploymentReport {
    let heard = tokio::time::timeout(STEP_TIMEOUT, reports.recv())
        .await
        .expect("a report in time")
        .unwrap();
    let (report, signer) = heard.expect("a report the fleet's gate admits");
    let signer = signer.map(|credential| credential.name.to_string());
    assert_eq!(signer, Some(cell().to_string()), "{report:?}");
    report
}

/// A stand-in for the registry's artifact queries that serves chosen bytes
/// under a hash (the tampered case serves other bytes than the hash names).
async fn serve_artifacts(
    session: &Session,
    keys: &Keys,
    artifacts: HashMap<ContentHash, Vec<u8>>,
) -> zenoh::query::Queryable<()> {
    session
        .declare_queryable(keys.registry())
        .callback(move |query| {
            let Some(bytes) = query.payload() else { return };
            let Ok(RegistryRequest::Artifact {
                hash,
                offset,
                max_bytes,
            }) = decode::<RegistryRequest>(bytes)
            else {
                return;
            };
            let response = match artifacts.get(&hash) {
                Some(artifact) => {
                    let start = (offset as usize).min(artifact.len());
                    let end = (start + max_bytes as usize).min(artifact.len());
                    RegistryResponse::ArtifactChunk {
                        hash,
                        offset,
                        total: artifact.len() as u64,
                        bytes: artifact[start..end].to_vec(),
                    }
                }
                None => RegistryResponse::Refused("no such artifact".into()),
            };
            use zenoh::Wait;
            query
                .reply(query.key_expr().clone(), payload(&response))
                .wait()
                .unwrap();
        })
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_replayed_misaddressed_tampered_and_unhealthy_orders_are_refused_and_reported() {
    let fleet_dir = tempfile::tempdir().unwrap();
    let (fleet, _router) = secure_fleet(fleet_dir.path(), "t-deploy-refusals").await;
    let keys = Keys::new(fleet.namespace().clone());
    // The test stands in for the registry, on its certificate: the router
    // lets only the registry publish orders and answer on its key.
    let stand_in = session(&fleet, REGISTRY).await;
    let registry = RegistryKey::generate().unwrap();
    let impostor = RegistryKey::generate().unwrap();

    let good = artifact(1);
    let tampered_original = artifact(2);
    let mut tampered = tampered_original.clone();
    let flip = tampered.len() / 2;
    tampered[flip] ^= 0x01;
    let wrong_size = probed_model(
        ImageSize {
            width: 32,
            height: 32,
        },
        3,
        3,
    )
    .unwrap()
    .encode();
    let mut bad_probes_model = probed_model(IMAGE, 3, 4).unwrap();
    bad_probes_model.probes[1].movement_mm[0] += 0.5;
    let bad_probes = bad_probes_model.encode();
    let mut served = HashMap::new();
    served.insert(ContentHash::of(&good), good.clone());
    served.insert(ContentHash::of(&tampered_original), tampered);
    served.insert(ContentHash::of(&wrong_size), wrong_size.clone());
    served.insert(ContentHash::of(&bad_probes), bad_probes.clone());
    let _artifacts = serve_artifacts(&stand_in, &keys, served).await;

    let (_reports, mut reports) = record_reports(&stand_in, &fleet).await;

    let cell_dir = tempfile::tempdir().unwrap();
    let edge_session = session(&fleet, cell().as_str()).await;
    let stop = CancellationToken::new();
    let agent = DeployAgent::start(
        config(&fleet, cell_dir.path(), registry.public_key()),
        edge_session.clone(),
        stop.clone(),
    )
    .await
    .unwrap();
    // The token is declared after the subscriber: once it is seen,
    // orders reach the agent.
    let token_seen = || token_seen(&stand_in, &keys);
    until("the cell's token", token_seen).await;

    let mut issued = 1_700_000_000_000u64;
    let mut order_for = |cell: &str, model: u32, bytes: &[u8]| {
        issued += 1;
        DeploymentOrder {
            cell: cell.parse().unwrap(),
            model: ModelVersion::new("push".parse().unwrap(), model),
            artifact_hash: ContentHash::of(bytes),
            artifact_bytes: bytes.len() as u64,
            rollout: RolloutId(u64::from(model)),
            issued_unix_ms: issued,
            nonce: [model as u8; 16],
        }
    };
    let send = |signed: SignedOrder| {
        let (stand_in, key) = (stand_in.clone(), keys.orders(&cell()));
        async move {
            stand_in
                .put(key, payload(&signed))
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await
                .unwrap()
        }
    };
    let refused_because = |report: DeploymentReport| match report.outcome {
        DeploymentOutcome::Refused(why) => why,
        other => panic!("expected a refusal, got {other:?} for {}", report.model),
    };

    // A good order: activated.
    let first = registry.sign_order(&order_for("cell-1", 1, &good));
    send(first.clone()).await;
    let report = next_report(&mut reports).await;
    assert_eq!(report.outcome, DeploymentOutcome::Activated);
    assert_eq!(version_of(agent.slot()).as_deref(), Some("push@1"));

    // The same order again: a replay.
    send(first.clone()).await;
    let why = refused_because(next_report(&mut reports).await);
    assert!(why.contains("replay"), "{why}");

    // Signed by another key; and not signed at all.
    send(impostor.sign_order(&order_for("cell-1", 2, &good))).await;
    assert!(refused_because(next_report(&mut reports).await).contains("signature"));
    let unsigned = SignedOrder {
        order: wire::encode(&order_for("cell-1", 3, &good)),
        signature: Signature([0; 64]),
    };
    send(unsigned).await;
    assert!(refused_because(next_report(&mut reports).await).contains("signature"));

    // Tampered with after signing: the cell field changed.
    let mut altered = registry.sign_order(&order_for("cell-1", 4, &good));
    let at = altered.order.len() - 20;
    altered.order[at] ^= 0x01;
    send(altered).await;
    assert!(refused_because(next_report(&mut reports).await).contains("signature"));

    // For another cell: the registry signed it, but not for this one.
    send(registry.sign_order(&order_for("cell-2", 5, &good))).await;
    let why = refused_because(next_report(&mut reports).await);
    assert!(why.contains("cell-2"), "{why}");

    // The artifact served is not the one signed.
    send(registry.sign_order(&order_for("cell-1", 6, &tampered_original))).await;
    let why = refused_because(next_report(&mut reports).await);
    assert!(why.contains("hash"), "{why}");

    // Healthy artifacts only: another image size; probes that disagree.
    send(registry.sign_order(&order_for("cell-1", 7, &wrong_size))).await;
    match next_report(&mut reports).await.outcome {
        DeploymentOutcome::HealthCheckFailed(why) => assert!(why.contains("32x32"), "{why}"),
        other => panic!("{other:?}"),
    }
    send(registry.sign_order(&order_for("cell-1", 8, &bad_probes))).await;
    match next_report(&mut reports).await.outcome {
        DeploymentOutcome::HealthCheckFailed(why) => assert!(why.contains("probe 1"), "{why}"),
        other => panic!("{other:?}"),
    }

    // Through all of it the cell kept running what it was given first.
    assert_eq!(version_of(agent.slot()).as_deref(), Some("push@1"));
    assert_eq!(agent.stats().activations.load(Ordering::Relaxed), 1);
    assert_eq!(
        agent.stats().health_checks_failed.load(Ordering::Relaxed),
        2
    );

    // The replay guard outlives a restart (of the agent and its session:
    // the old token must be gone before the new one tells the orders will
    // arrive).
    stop.cancel();
    agent.stopped().await.unwrap();
    edge_session.close().await.unwrap();
    until("the old token gone", || async { !token_seen().await }).await;
    let edge_session = session(&fleet, cell().as_str()).await;
    let stop = CancellationToken::new();
    let agent = DeployAgent::start(
        config(&fleet, cell_dir.path(), registry.public_key()),
        edge_session.clone(),
        stop.clone(),
    )
    .await
    .unwrap();
    until("the new token", token_seen).await;
    send(first).await;
    assert!(refused_because(next_report(&mut reports).await).contains("replay"));
    assert_eq!(version_of(agent.slot()).as_deref(), Some("push@1"));

    // Garbage on the order key is counted, not acted on.
    stand_in
        .put(keys.orders(&cell()), vec![1u8, 2, 3])
        .await
        .unwrap();
    until("the garbage counted", || async {
        agent.order_errors().total() == 1
    })
    .await;

    stop.cancel();
    agent.stopped().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fetch_the_registry_does_not_deliver_is_retried_while_the_order_is_valid() {
    let fleet_dir = tempfile::tempdir().unwrap();
    let (fleet, _router) = secure_fleet(fleet_dir.path(), "t-deploy-retry").await;
    let keys = Keys::new(fleet.namespace().clone());
    // The test stands in for the registry, on its certificate: the router
    // lets only the registry publish orders and answer on its key.
    let stand_in = session(&fleet, REGISTRY).await;
    let registry = RegistryKey::generate().unwrap();
    let (_reports, mut reports) = record_reports(&stand_in, &fleet).await;
    let cell_dir = tempfile::tempdir().unwrap();
    let edge_session = session(&fleet, cell().as_str()).await;
    let stop = CancellationToken::new();
    let agent = DeployAgent::start(
        config(&fleet, cell_dir.path(), registry.public_key()),
        edge_session.clone(),
        stop.clone(),
    )
    .await
    .unwrap();
    until("the cell's token", || token_seen(&stand_in, &keys)).await;
    let order = |model: u32, bytes: &[u8]| {
        registry.sign_order(&DeploymentOrder {
            cell: cell(),
            model: ModelVersion::new("push".parse().unwrap(), model),
            artifact_hash: ContentHash::of(bytes),
            artifact_bytes: bytes.len() as u64,
            rollout: RolloutId(u64::from(model)),
            issued_unix_ms: 1_700_000_000_000 + u64::from(model),
            nonce: [model as u8; 16],
        })
    };
    let send = |signed: SignedOrder| {
        let (stand_in, key) = (stand_in.clone(), keys.orders(&cell()));
        async move {
            stand_in
                .put(key, payload(&signed))
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await
                .unwrap()
        }
    };
    let retries = || agent.stats().fetch_retries.load(Ordering::Relaxed);

    // The registry is away when the order comes (nothing serves its
    // artifacts): the cell keeps trying, well past the three attempts in
    // 0.4 s it used to make, and activates once the registry is back.
    let good = artifact(1);
    send(order(1, &good)).await;
    until("four failed fetches", || async { retries() >= 4 }).await;
    let served = serve_artifacts(
        &stand_in,
        &keys,
        HashMap::from([(ContentHash::of(&good), good.clone())]),
    )
    .await;
    let report = next_report(&mut reports).await;
    assert_eq!(report.outcome, DeploymentOutcome::Activated, "{report:?}");
    assert_eq!(version_of(agent.slot()).as_deref(), Some("push@1"));
    assert_eq!(agent.stats().downloads.load(Ordering::Relaxed), 1);

    // Away again, and a newer order arrives while the cell tries: the
    // older one is given up, saying why, and the newer one is carried out
    // (its bytes are the ones the cell runs).
    served.undeclare().await.unwrap();
    let other = artifact(2);
    send(order(2, &other)).await;
    let before = retries();
    until("a failed fetch of v2", || async { retries() > before }).await;
    send(order(3, &good)).await;
    let given_up = next_report(&mut reports).await;
    assert_eq!(given_up.model.to_string(), "push@2");
    let DeploymentOutcome::Refused(why) = &given_up.outcome else {
        panic!("{given_up:?}");
    };
    assert!(
        why.contains("a newer order arrived while fetching"),
        "{why}"
    );
    assert!(why.contains("attempts over"), "{why}");
    let report = next_report(&mut reports).await;
    assert_eq!(
        (report.model.to_string(), report.outcome),
        ("push@3".to_owned(), DeploymentOutcome::Activated)
    );
    assert_eq!(version_of(agent.slot()).as_deref(), Some("push@3"));

    stop.cancel();
    agent.stopped().await.unwrap();
}

/// [`FETCH_PATIENCE`] is ten minutes; the rule is the same for any
/// patience, so a short one shows it: a registry that never delivers is
/// given up on when the patience is spent, and the report says how many
/// attempts over how long, and the last error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fetch_past_its_patience_is_given_up_and_reported_with_why() {
    let fleet_dir = tempfile::tempdir().unwrap();
    let (fleet, _router) = secure_fleet(fleet_dir.path(), "t-deploy-patience").await;
    let keys = Keys::new(fleet.namespace().clone());
    // The test stands in for the registry, on its certificate: the router
    // lets only the registry publish orders and answer on its key.
    let stand_in = session(&fleet, REGISTRY).await;
    let registry = RegistryKey::generate().unwrap();
    // Reports are taken; artifacts are served by nobody.
    let (_reports, mut reports) = record_reports(&stand_in, &fleet).await;
    let cell_dir = tempfile::tempdir().unwrap();
    let edge_session = session(&fleet, cell().as_str()).await;
    let stop = CancellationToken::new();
    let patience = Duration::from_millis(1500);
    let agent = DeployAgent::start(
        DeployConfig {
            fetch_patience: patience,
            ..config(&fleet, cell_dir.path(), registry.public_key())
        },
        edge_session.clone(),
        stop.clone(),
    )
    .await
    .unwrap();
    until("the cell's token", || token_seen(&stand_in, &keys)).await;
    let bytes = artifact(1);
    let order = registry.sign_order(&DeploymentOrder {
        cell: cell(),
        model: ModelVersion::new("push".parse().unwrap(), 1),
        artifact_hash: ContentHash::of(&bytes),
        artifact_bytes: bytes.len() as u64,
        rollout: RolloutId(1),
        issued_unix_ms: 1_700_000_000_001,
        nonce: [1; 16],
    });
    let sent = std::time::Instant::now();
    stand_in
        .put(keys.orders(&cell()), payload(&order))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .unwrap();
    let report = next_report(&mut reports).await;
    let waited = sent.elapsed();
    let DeploymentOutcome::Refused(why) = &report.outcome else {
        panic!("{report:?}");
    };
    assert!(why.contains("failed for 1.5 s"), "{why}");
    let attempts = agent.stats().fetch_retries.load(Ordering::Relaxed) + 1;
    assert!(attempts >= 3, "{attempts} attempts: {why}");
    assert!(why.contains(&format!("{attempts} attempts over")), "{why}");
    assert!(why.contains("0 of") && why.contains("bytes held"), "{why}");
    assert!(why.contains("the last: no registry answered"), "{why}");
    // Given up within the patience (the next pause would have passed it),
    // not long after.
    assert!(waited < patience + Duration::from_secs(5), "{waited:?}");
    assert!(agent.slot().current().is_none());

    stop.cancel();
    agent.stopped().await.unwrap();
}

#[test]
fn a_damaged_state_file_is_an_error_and_is_left_as_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(installed::STATE_FILE);
    std::fs::write(&path, b"not a state file").unwrap();
    let key = RegistryKey::generate().unwrap().public_key();
    let error = installed::InstalledModels::open(dir.path(), &cell(), &key)
        .err()
        .expect("refused");
    assert!(matches!(error, DeployError::DamagedState { .. }));
    assert!(error.to_string().contains("Move it away"), "{error}");
    assert_eq!(std::fs::read(&path).unwrap(), b"not a state file");
}

#[test]
fn a_missing_active_model_falls_back_to_last_known_good() {
    let dir = tempfile::tempdir().unwrap();
    let registry = RegistryKey::generate().unwrap();
    let (first, second) = (artifact(1), artifact(2));
    let order = |version: u32, bytes: &[u8]| {
        registry.sign_order(&DeploymentOrder {
            cell: cell(),
            model: ModelVersion::new("push".parse().unwrap(), version),
            artifact_hash: ContentHash::of(bytes),
            artifact_bytes: bytes.len() as u64,
            rollout: RolloutId(u64::from(version)),
            issued_unix_ms: u64::from(version),
            nonce: [version as u8; 16],
        })
    };
    {
        let mut installed =
            installed::InstalledModels::open(dir.path(), &cell(), &registry.public_key())
                .unwrap()
                .installed;
        for (version, bytes) in [(1, &first), (2, &second)] {
            let hash = ContentHash::of(bytes);
            installed.store_model(&hash, bytes).unwrap();
            installed
                .activate(&order(version, bytes), &hash, 10)
                .unwrap();
        }
        std::fs::remove_file(installed.model_path(&ContentHash::of(&second))).unwrap();
    }
    let opened =
        installed::InstalledModels::open(dir.path(), &cell(), &registry.public_key()).unwrap();
    let model = opened.model.expect("last-known-good");
    assert_eq!(model.version.to_string(), "push@1");
    assert_eq!(opened.warnings.len(), 1, "{:?}", opened.warnings);
    assert!(opened.warnings[0].contains("missing or damaged"));

    // Another registry's key trusts neither.
    let other = RegistryKey::generate().unwrap().public_key();
    let opened = installed::InstalledModels::open(dir.path(), &cell(), &other).unwrap();
    assert!(opened.model.is_none());
}
