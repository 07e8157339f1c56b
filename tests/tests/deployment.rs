//! Fleet deployment end to end with the real pieces: a `RegistryService`
//! on a real SQLite file and three cells, each a real `DeployAgent` on its
//! own Zenoh session (the same code `vtp edge --registry-key` runs).
//!
//! A version reaches all three; then a canary rollout of a version whose
//! artifact is damaged at the registry fails on the canary, is aborted, and
//! every cell stays on the version it ran. The registry restarted in the
//! middle of a canary rollout finishes it, and nothing registered is lost.
//!
//! All of it on the secure setup: a router with mutual TLS and access
//! control, every state change signed (the operator registers, the fleet
//! manager rolls out, each cell signs its reports).

use tokio_util::sync::CancellationToken;
use vtp_edge::deploy::{DeployAgent, DeployConfig};
use vtp_policy::ComponentPrecision;
use vtp_proto::ImageSize;
use vtp_proto::auth::Role;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::keys::Keys;
use vtp_proto::registry::{
    ModelVersion, RolloutCellState, RolloutId, RolloutState, RolloutStrategy,
};
use vtp_registry::artifacts::artifact_location;
use vtp_registry::client::RegistryClient;
use vtp_registry::service::{RegistryConfig, RegistryService};
use vtp_tests::{TestFleet, test_lineage, until};
use vtp_trainer::synthetic_model::probed_model;
use zenoh::Session;

const IMAGE: ImageSize = ImageSize {
    width: 64,
    height: 48,
};

async fn finished(client: &RegistryClient, rollout: RolloutId) -> RolloutState {
    until("the rollout to finish", || async {
        match client.rollout(rollout).await {
            Ok(status) => !status.state.holds_cells(),
            // A registry that just restarted is a moment from being routed
            // through the router again: ask until it answers.
            Err(vtp_registry::client::ClientError::NoAnswer(_)) => false,
            Err(error) => panic!("asking for {rollout}: {error}"),
        }
    })
    .await;
    client.rollout(rollout).await.unwrap().state
}

async fn start_registry(
    data: &std::path::Path,
    fleet: &TestFleet,
    session: &Session,
) -> (RegistryService, CancellationToken) {
    let stop = CancellationToken::new();
    let service = RegistryService::start(
        &RegistryConfig {
            data: data.to_owned(),
            keys: fleet.keys(),
            authority: fleet.authority(),
            identity: Some(fleet.identity("registry")),
        },
        session.clone(),
        stop.clone(),
    )
    .await
    .unwrap();
    (service, stop)
}

/// A playback's outcome as the loop returns it, stopped by `cause`.
fn playback_outcome(cause: vtp_edge::playback::StopCause) -> vtp_edge::playback::PlaybackOutcome {
    vtp_edge::playback::PlaybackOutcome {
        cause,
        steps: 90,
        seconds: 3.0,
        final_score_error: 100.0,
        final_position_error_mm: 1.0,
        closest_score_error: 100.0,
        closest_step: 80,
        refused_goal_views: Default::default(),
        hand_path_mm: Vec::new(),
        compute_ms_median: 0.3,
        compute_ms_p99: 0.5,
        compute_ms_max: 0.6,
        compute_ms_histogram: Vec::new(),
    }
}

fn running(agents: &[(CellId, DeployAgent)]) -> Vec<Option<String>> {
    agents
        .iter()
        .map(|(_, agent)| agent.slot().current().map(|m| m.version.to_string()))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_damaged_canary_aborts_the_rollout_and_a_restarted_registry_finishes_one() {
    let fleet = TestFleet::start(
        "t-deployment",
        &[
            ("registry", Role::Registry),
            ("ana", Role::Operator),
            ("bob", Role::FleetManager),
            ("cell-a", Role::Cell),
            ("cell-b", Role::Cell),
            ("cell-c", Role::Cell),
        ],
    )
    .await;
    let keys: Keys = fleet.keys();
    let registry_session = fleet.open_as("registry").await;
    let registry_dir = tempfile::tempdir().unwrap();
    let (service, registry_stop) =
        start_registry(registry_dir.path(), &fleet, &registry_session).await;
    let pinned = service.registry().public_key();
    // The fleet manager rolls out; the operator registers.
    let manager = RegistryClient::new(fleet.open_as("bob").await, keys.clone())
        .with_identity(Some(fleet.identity("bob")));
    let operator = RegistryClient::new(fleet.open_as("ana").await, keys.clone())
        .with_identity(Some(fleet.identity("ana")));

    let cells: Vec<CellId> = ["cell-a", "cell-b", "cell-c"]
        .iter()
        .map(|c| c.parse().unwrap())
        .collect();
    let cell_dirs: Vec<_> = cells.iter().map(|_| tempfile::tempdir().unwrap()).collect();
    let agents_stop = CancellationToken::new();
    let mut agents = Vec::new();
    for (cell, dir) in cells.iter().zip(&cell_dirs) {
        let session = fleet.open_as(cell.as_str()).await;
        let agent = DeployAgent::start(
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
            session,
            agents_stop.clone(),
        )
        .await
        .unwrap();
        agents.push((cell.clone(), agent));
    }
    until("three cells online", || async {
        manager
            .cells()
            .await
            .unwrap()
            .iter()
            .filter(|c| c.online)
            .count()
            == 3
    })
    .await;

    let name: ModelName = "push".parse().unwrap();
    let task: TaskId = "push".parse().unwrap();
    let mut versions: Vec<ModelVersion> = Vec::new();
    let mut hashes = Vec::new();
    for seed in 1..=3 {
        let bytes = probed_model(IMAGE, 4, seed).unwrap().encode();
        let info = operator
            .register(
                &name,
                &task,
                &bytes,
                &test_lineage(&cells[0]),
                "ana",
                |_, _| {},
            )
            .await
            .unwrap();
        versions.push(info.model);
        hashes.push(info.artifact_hash);
    }

    // push@1 to all three.
    let first = manager
        .start_rollout(&versions[0], &cells, &RolloutStrategy::List, "ana")
        .await
        .unwrap();
    assert_eq!(finished(&manager, first).await, RolloutState::Succeeded);
    assert_eq!(running(&agents), vec![Some("push@1".to_string()); 3]);

    // push@2's artifact is damaged on the registry's disk: the canary
    // cannot get it, the rollout aborts, nobody leaves push@1.
    let stored = registry_dir.path().join(artifact_location(&hashes[1]));
    let mut damaged = std::fs::read(&stored).unwrap();
    damaged[100] ^= 0xff;
    std::fs::write(&stored, &damaged).unwrap();
    let canary = manager
        .start_rollout(
            &versions[1],
            &cells,
            &RolloutStrategy::Canary {
                canary: cells[0].clone(),
            },
            "ana",
        )
        .await
        .unwrap();
    assert_eq!(finished(&manager, canary).await, RolloutState::Aborted);
    let status = manager.rollout(canary).await.unwrap();
    let canary_cell = status.cells.iter().find(|c| c.cell == cells[0]).unwrap();
    assert_eq!(canary_cell.state, RolloutCellState::Refused, "{status:#?}");
    assert!(
        canary_cell
            .reason
            .as_deref()
            .unwrap_or("")
            .contains("fetching"),
        "{status:#?}"
    );
    assert_eq!(running(&agents), vec![Some("push@1".to_string()); 3]);
    for cell in manager.cells().await.unwrap() {
        assert_eq!(cell.running.as_ref(), Some(&versions[0]), "{cell:?}");
    }

    // A canary rollout of push@3, with the registry stopped as soon as it
    // has started and started again on the same data directory: the
    // rollout ends consistently (here: succeeded on every cell), and every
    // version registered is still there.
    let third = manager
        .start_rollout(
            &versions[2],
            &cells,
            &RolloutStrategy::Canary {
                canary: cells[1].clone(),
            },
            "ana",
        )
        .await
        .unwrap();
    registry_stop.cancel();
    service.stopped().await.unwrap();
    let (service, registry_stop) =
        start_registry(registry_dir.path(), &fleet, &registry_session).await;
    assert_eq!(finished(&manager, third).await, RolloutState::Succeeded);
    until("every cell on push@3", || async {
        running(&agents) == vec![Some("push@3".to_string()); 3]
    })
    .await;
    let registered = manager.versions(&name).await.unwrap();
    assert_eq!(registered.len(), 3);
    // What ran on cell-b, by the history: push@1 then push@3.
    let history: Vec<String> = manager
        .history(Some(&cells[1]), None)
        .await
        .unwrap()
        .iter()
        .filter(|r| r.state.as_str() == "activated" || r.state.as_str() == "superseded")
        .map(|r| r.model.to_string())
        .collect();
    assert!(history.contains(&"push@1".to_string()), "{history:?}");
    assert!(history.contains(&"push@3".to_string()), "{history:?}");

    agents_stop.cancel();
    for (_, agent) in agents {
        agent.stopped().await.unwrap();
    }
    registry_stop.cancel();
    service.stopped().await.unwrap();
}

/// A report the cell makes while the registry is down is kept (on disk,
/// across the cell's restart) and sent again until the registry, back,
/// acknowledges it: the history
/// shows the activation when it happened, not a later answer to the order
/// the restarted registry signs again. A report sent again is recorded
/// once, each copy signed afresh (the replay check passes).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_report_made_while_the_registry_is_down_reaches_it_when_it_is_back() {
    let fleet = TestFleet::start(
        "t-deployment-outbox",
        &[
            ("registry", Role::Registry),
            ("ana", Role::Operator),
            ("bob", Role::FleetManager),
            ("cell-a", Role::Cell),
        ],
    )
    .await;
    let keys: Keys = fleet.keys();
    let registry_session = fleet.open_as("registry").await;
    let registry_dir = tempfile::tempdir().unwrap();
    let (service, registry_stop) =
        start_registry(registry_dir.path(), &fleet, &registry_session).await;
    let pinned = service.registry().public_key();
    let manager = RegistryClient::new(fleet.open_as("bob").await, keys.clone())
        .with_identity(Some(fleet.identity("bob")));
    let operator = RegistryClient::new(fleet.open_as("ana").await, keys.clone())
        .with_identity(Some(fleet.identity("ana")));
    let cell: CellId = "cell-a".parse().unwrap();
    let cell_dir = tempfile::tempdir().unwrap();
    let agents_stop = CancellationToken::new();
    let agent_config = DeployConfig {
        cell: cell.clone(),
        keys: keys.clone(),
        dir: cell_dir.path().to_owned(),
        registry_key: pinned,
        image: IMAGE,
        precision: ComponentPrecision::Int8,
        identity: Some(fleet.identity("cell-a")),
        fetch_patience: vtp_edge::deploy::FETCH_PATIENCE,
    };
    let agent = DeployAgent::start(
        agent_config.clone(),
        fleet.open_as("cell-a").await,
        agents_stop.clone(),
    )
    .await
    .unwrap();
    until("the cell online", || async {
        manager.cells().await.unwrap().iter().any(|c| c.online)
    })
    .await;
    let name: ModelName = "push".parse().unwrap();
    let task: TaskId = "push".parse().unwrap();
    let mut versions = Vec::new();
    for seed in 1..=2 {
        let bytes = probed_model(IMAGE, 4, seed).unwrap().encode();
        let info = operator
            .register(&name, &task, &bytes, &test_lineage(&cell), "ana", |_, _| {})
            .await
            .unwrap();
        versions.push(info.model);
    }
    let cells = vec![cell.clone()];
    let first = manager
        .start_rollout(&versions[0], &cells, &RolloutStrategy::List, "ana")
        .await
        .unwrap();
    assert_eq!(finished(&manager, first).await, RolloutState::Succeeded);

    // A playback holds push@1, so the switch to push@2 waits for it; the
    // registry goes down meanwhile, and the playback ends: the cell
    // activates push@2 and reports it to nobody.
    let playing = agent.slot().begin_playback().expect("push@1 is deployed");
    let second = manager
        .start_rollout(&versions[1], &cells, &RolloutStrategy::List, "ana")
        .await
        .unwrap();
    until("the switch to wait for the playback", || async {
        agent.slot().is_switch_waiting()
    })
    .await;
    registry_stop.cancel();
    service.stopped().await.unwrap();
    // Three playbacks of push@1 end while the registry is down: their
    // reports wait in the outbox with the activation's.
    for (index, cause) in [
        vtp_edge::playback::StopCause::Terminated,
        vtp_edge::playback::StopCause::Terminated,
        vtp_edge::playback::StopCause::TimeLimit { steps: 90 },
    ]
    .into_iter()
    .enumerate()
    {
        let outcome = playback_outcome(cause);
        agent
            .report_playback(
                &playing.model,
                vtp_edge::deploy::PlaybackSummary {
                    started_unix_ms: 1_797_000_000_000 + index as u64,
                    outcome: &outcome,
                    true_error_mm: Some(0.5),
                    corrected: index == 2,
                },
            )
            .await;
    }
    drop(playing);
    let stats = agent.stats().clone();
    let retries = || {
        stats
            .report_retries
            .load(std::sync::atomic::Ordering::Relaxed)
    };
    until("the reports tried and kept", || async {
        retries() > 0 && agent.pending_reports() == 4
    })
    .await;
    let activated_by_then = agent.slot().current().unwrap();
    assert_eq!(activated_by_then.version, versions[1]);
    // The cell restarts too before the registry is back: the report is on
    // its disk.
    agents_stop.cancel();
    agent.stopped().await.unwrap();
    let agents_stop = CancellationToken::new();
    let agent = DeployAgent::start(
        agent_config,
        fleet.open_as("cell-a").await,
        agents_stop.clone(),
    )
    .await
    .unwrap();
    assert_eq!(agent.pending_reports(), 4);
    let back_at = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64;

    let (service, registry_stop) =
        start_registry(registry_dir.path(), &fleet, &registry_session).await;
    until("the report acknowledged", || async {
        agent.pending_reports() == 0
    })
    .await;
    assert_eq!(finished(&manager, second).await, RolloutState::Succeeded);
    let history = manager.history(Some(&cell), None).await.unwrap();
    let recorded = history
        .iter()
        .find(|r| r.rollout == second && r.state.as_str() == "activated")
        .unwrap_or_else(|| panic!("no activation of push@2 in {history:#?}"));
    assert_eq!(recorded.model, versions[1]);
    // The cell's own time of the switch, from before the registry was back.
    assert!(
        recorded.since_unix_ms < back_at
            && recorded.since_unix_ms >= activated_by_then.activated_unix_ms,
        "recorded at {} (activated {}, registry back {back_at}): {history:#?}",
        recorded.since_unix_ms,
        activated_by_then.activated_unix_ms
    );

    // The same report sent twice more, as the cell (each signed afresh):
    // acknowledged both times, recorded once (the registry's own tests
    // show that nothing, not even an audit row, is written for it).
    let as_cell = RegistryClient::new(fleet.open_as("cell-a").await, keys.clone())
        .with_identity(Some(fleet.identity("cell-a")));
    let again = vtp_proto::registry::DeploymentReport {
        cell: cell.clone(),
        rollout: second,
        model: versions[1].clone(),
        order_nonce: [0; 16],
        outcome: vtp_proto::registry::DeploymentOutcome::Activated,
        at_unix_ms: recorded.since_unix_ms,
    };
    for _ in 0..2 {
        let effect = as_cell.report(&again).await.unwrap();
        assert!(effect.contains("recorded already"), "{effect}");
    }
    assert_eq!(manager.history(Some(&cell), None).await.unwrap(), history);

    // The playbacks, each recorded once, counted for push@1 on the cell;
    // one sent again is recorded once.
    let field = vtp_proto::registry::FieldResults {
        version: 1,
        cell: cell.clone(),
        playbacks: 3,
        reached_goal: 2,
        corrected: 1,
        last_unix_ms: 1_797_000_000_002,
    };
    assert_eq!(
        manager.field_results(&name).await.unwrap(),
        std::slice::from_ref(&field)
    );
    let replayed = vtp_proto::registry::PlaybackReport {
        cell: cell.clone(),
        model: versions[0].clone(),
        started_unix_ms: 1_797_000_000_000,
        steps: 1,
        duration_ms: 1,
        reached_goal: false,
        stop_kind: "x".into(),
        stop_reason: "x".into(),
        true_error_mm: None,
        corrected: false,
    };
    let effect = as_cell.report_playback(&replayed).await.unwrap();
    assert!(effect.contains("already recorded"), "{effect}");
    assert_eq!(manager.field_results(&name).await.unwrap(), [field]);
    // The fleet manager cannot report for the cell.
    let forged = vtp_proto::registry::PlaybackReport {
        started_unix_ms: 1_797_000_000_100,
        ..replayed
    };
    let refused = manager.report_playback(&forged).await.unwrap_err();
    assert!(
        matches!(refused, vtp_registry::client::ClientError::Refused(_)),
        "{refused}"
    );
    assert_eq!(
        service
            .stats()
            .reports_refused
            .load(std::sync::atomic::Ordering::Relaxed),
        1,
        "only the fleet manager's forged report"
    );

    agents_stop.cancel();
    agent.stopped().await.unwrap();
    registry_stop.cancel();
    service.stopped().await.unwrap();
}

/// `vtp play`'s path for a playback report: through an outbox of the
/// cell's own, kept while the registry is down (and across the command's
/// end: a later run opens it from disk), sent by the next pass once the
/// registry is back, and counted once however often it is sent.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_playback_report_the_registry_cannot_take_waits_on_disk_and_counts_once() {
    use vtp_edge::deploy::outbox::{CellReport, Outbox, send_pending};
    let fleet = TestFleet::start(
        "t-play-outbox",
        &[
            ("registry", Role::Registry),
            ("ana", Role::Operator),
            ("cell-a", Role::Cell),
        ],
    )
    .await;
    let keys = fleet.keys();
    let registry_session = fleet.open_as("registry").await;
    let registry_dir = tempfile::tempdir().unwrap();
    let (service, registry_stop) =
        start_registry(registry_dir.path(), &fleet, &registry_session).await;
    let operator = RegistryClient::new(fleet.open_as("ana").await, keys.clone())
        .with_identity(Some(fleet.identity("ana")));
    let cell: CellId = "cell-a".parse().unwrap();
    let name: ModelName = "push".parse().unwrap();
    let bytes = probed_model(IMAGE, 4, 1).unwrap().encode();
    let version = operator
        .register(
            &name,
            &"push".parse().unwrap(),
            &bytes,
            &test_lineage(&cell),
            "ana",
            |_, _| {},
        )
        .await
        .unwrap()
        .model;
    registry_stop.cancel();
    service.stopped().await.unwrap();

    let as_cell = RegistryClient::new(fleet.open_as("cell-a").await, keys.clone())
        .with_identity(Some(fleet.identity("cell-a")));
    let report = |index: u64| {
        CellReport::Playback(vtp_edge::deploy::playback_report(
            &cell,
            &version,
            vtp_edge::deploy::PlaybackSummary {
                started_unix_ms: 1_797_000_000_000 + index,
                outcome: &playback_outcome(vtp_edge::playback::StopCause::Terminated),
                true_error_mm: Some(0.4),
                corrected: false,
            },
        ))
    };
    let outcomes = tempfile::tempdir().unwrap();
    // Two plays while the registry is down: each report stays.
    for index in 0..2 {
        let (mut outbox, damaged) = Outbox::open(outcomes.path()).unwrap();
        assert!(damaged.is_empty(), "{damaged:?}");
        outbox.push(report(index)).1.unwrap();
        let delivery = send_pending(&mut outbox, &as_cell).await.unwrap();
        assert_eq!(delivery.sent, 0);
        assert!(delivery.stopped.is_some(), "{delivery:?}");
        assert_eq!(outbox.len(), index as usize + 1);
    }

    // The registry is back: the next play's pass sends both, oldest
    // first, and the outbox is empty on disk too.
    let (service, registry_stop) =
        start_registry(registry_dir.path(), &fleet, &registry_session).await;
    let (mut outbox, _) = Outbox::open(outcomes.path()).unwrap();
    assert_eq!(outbox.len(), 2, "kept across the command's end");
    let mut sent = 0;
    until("the waiting reports sent", async || {
        // The restarted registry's queryable reaches the cell a moment
        // after it is declared: a pass before that sends nothing.
        sent += send_pending(&mut outbox, &as_cell).await.unwrap().sent;
        outbox.is_empty()
    })
    .await;
    assert_eq!(sent, 2);
    assert!(Outbox::open(outcomes.path()).unwrap().0.is_empty());
    // One sent again (its answer lost, say) still counts once.
    outbox.push(report(0)).1.unwrap();
    let again = send_pending(&mut outbox, &as_cell).await.unwrap();
    assert_eq!(again.sent, 1, "{again:?}");
    let results = operator.field_results(&name).await.unwrap();
    assert_eq!(results.len(), 1, "{results:?}");
    assert_eq!(results[0].cell, cell);
    assert_eq!(results[0].playbacks, 2, "{results:?}");
    assert_eq!(results[0].reached_goal, 2);
    registry_stop.cancel();
    service.stopped().await.unwrap();
}

#[test]
fn a_playback_the_operator_corrected_did_not_reach_the_goal_by_itself() {
    use vtp_edge::playback::StopCause;
    let cell: CellId = "cell-a".parse().unwrap();
    let version: vtp_proto::registry::ModelVersion = "push@1".parse().unwrap();
    for (cause, corrected, reached) in [
        (StopCause::Terminated, false, true),
        // Eq. 3 ended it and the operator rejected the part's place.
        (StopCause::Terminated, true, false),
        (StopCause::TimeLimit { steps: 90 }, false, false),
        (StopCause::TimeLimit { steps: 90 }, true, false),
    ] {
        let outcome = playback_outcome(cause.clone());
        let report = vtp_edge::deploy::playback_report(
            &cell,
            &version,
            vtp_edge::deploy::PlaybackSummary {
                started_unix_ms: 1_797_000_000_000,
                outcome: &outcome,
                true_error_mm: None,
                corrected,
            },
        );
        assert_eq!(
            report.reached_goal, reached,
            "{cause}, corrected {corrected}"
        );
        assert_eq!(report.corrected, corrected);
    }
}
