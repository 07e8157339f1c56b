//! The trainer publishing models into the registry, over real Zenoh
//! sessions on loopback and a real registry on a SQLite file: a job that
//! finishes while no registry runs stays pending, and the registry started
//! afterwards gets it as v1 with its lineage; a job that finishes while the
//! registry runs becomes v2; a model the registry refuses (its name is
//! taken by another task) is offered `MAX_PUBLISH_REFUSALS` times and then
//! marked refused; a restarted trainer whose record of a registration was
//! lost adopts the version instead of registering twice. Every wait is on
//! an event (the commit, the job's end,
//! the registry's notice, the trainer's count of settled publications).

use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use vtp_bus::decode;
use vtp_edge::spool::Spool;
use vtp_edge::uploader::{Uploader, UploaderConfig};
use vtp_proto::ContentHash;
use vtp_proto::auth::Role;
use vtp_proto::episode::{EpisodeKind, Takeover};
use vtp_proto::ids::CellId;
use vtp_proto::jobs::{JobSpec, JobState, Publication};
use vtp_proto::keys::Keys;
use vtp_proto::registry::LineageCorrection;
use vtp_proto::registry::{ModelVersion, VersionRegistered};
use vtp_proto::stream::Commit;
use vtp_registry::client::RegistryClient;
use vtp_registry::service::{RegistryConfig, RegistryService};
use vtp_tests::TestFleet;
use vtp_tests::{record_demonstration, record_demonstration_of, record_episode_of_kind};
use vtp_trainer::client::TrainerClient;
use vtp_trainer::publish::TRAINER_VERSION;
use vtp_trainer::queue::MAX_PUBLISH_REFUSALS;
use vtp_trainer::scheduler::SchedulerConfig;
use vtp_trainer::service::{Trainer, TrainerConfig};
use vtp_trainer::store::Store;

/// How long any step may take before the test fails.
const STEP_TIMEOUT: Duration = Duration::from_secs(120);
/// Version notices waiting for the test; full = dropped, and the test
/// then fails on its timeout (a handful arrive).
const NOTICE_QUEUE: usize = 64;
/// Commits waiting for the test; full = dropped, and the test then fails on
/// its timeout (at most one per record of a 70-step demonstration arrives
/// between two drains).
const COMMIT_QUEUE: usize = 1024;

async fn within<T>(what: &str, future: impl Future<Output = T>) -> T {
    tokio::time::timeout(STEP_TIMEOUT, future)
        .await
        .unwrap_or_else(|_| panic!("{what}: not within {STEP_TIMEOUT:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn finished_models_reach_the_registry_also_one_started_later() {
    // On the secure setup: the trainer registers with its own key on
    // behalf of the operator whose signed job it ran.
    let fleet = TestFleet::start(
        "t-publishing",
        &[
            ("trainer", Role::Trainer),
            ("registry", Role::Registry),
            ("cell-3", Role::Cell),
            ("ada", Role::Operator),
            ("bob", Role::Operator),
            ("cy", Role::Operator),
            ("eve", Role::Operator),
        ],
    )
    .await;
    let keys: Keys = fleet.keys();
    let trainer_data = tempfile::tempdir().unwrap();
    let registry_data = tempfile::tempdir().unwrap();
    let cell: CellId = "cell-3".parse().unwrap();
    let router = fleet.open_as("trainer").await;
    let shutdown = CancellationToken::new();
    let trainer_config = TrainerConfig {
        data: trainer_data.path().to_owned(),
        keys: keys.clone(),
        scheduler: SchedulerConfig::default(),
        auto_train: Vec::new(),
        publish: true,
        authority: fleet.authority(),
        identity: Some(fleet.identity("trainer")),
    };
    let trainer_shutdown = CancellationToken::new();
    let trainer = Trainer::start(&trainer_config, router.clone(), trainer_shutdown.clone())
        .await
        .unwrap();
    let mut settled = trainer.publications_settled();

    // An edge streams two demonstrations; the test waits for their commits.
    let edge = fleet.open_as("cell-3").await;
    // The operators' side: notices, jobs, the registry.
    let desk = fleet.open_as("ada").await;
    let (commit_tx, mut commits) = mpsc::channel::<Commit>(COMMIT_QUEUE);
    let _commits = edge
        .declare_subscriber(keys.commit(&cell))
        .callback(move |sample| {
            if let Ok(commit) = decode::<Commit>(sample.payload()) {
                let _ = commit_tx.try_send(commit);
            }
        })
        .await
        .unwrap();
    let spool_dir = tempfile::tempdir().unwrap();
    let spool = Spool::open(spool_dir.path()).unwrap();
    let uploader = Uploader::start(
        UploaderConfig {
            cell: cell.clone(),
            spool: spool.clone(),
            keys: keys.clone(),
        },
        edge.clone(),
    )
    .unwrap();
    record_demonstration(&spool, &cell, 0, 70);
    // Episode 1 is a correction: an operator's takeover of a playback of
    // push@1 that stopped short.
    record_episode_of_kind(
        &spool,
        &cell,
        "push",
        1,
        70,
        EpisodeKind::Correction(Takeover {
            model: Some("push@1".parse().unwrap()),
            artifact: vtp_proto::model::ContentHash([4; 32]),
            playback_started_unix_ms: 1_797_000_000_000,
            policy_steps: 61,
            stop_kind: "no progress".into(),
            stop_reason: "no progress for 2 s".into(),
            policy_steps_recorded: 0,
        }),
    );
    let mut complete = std::collections::BTreeSet::new();
    within("both demonstrations stored", async {
        while complete.len() < 2 {
            let commit = commits.recv().await.unwrap();
            if commit.complete {
                complete.insert(commit.episode);
            }
        }
    })
    .await;

    // Whoever watches the registry's notices, from before it exists.
    let (notice_tx, mut notices) = mpsc::channel::<VersionRegistered>(NOTICE_QUEUE);
    let _notices = desk
        .declare_subscriber(keys.registry_versions())
        .callback(move |sample| {
            if let Ok(notice) = decode::<VersionRegistered>(sample.payload()) {
                let _ = notice_tx.try_send(notice);
            }
        })
        .await
        .unwrap();

    // A job finishes while no registry runs: its model waits, pending.
    let as_operator = |name: &str| {
        TrainerClient::new(desk.clone(), keys.clone()).with_identity(Some(fleet.identity(name)))
    };
    let client = as_operator("ada");
    let mut spec = JobSpec::paper(cell.clone(), "push".parse().unwrap());
    spec.episodes = Some(vec![0]);
    spec.components = 8;
    let first = client.submit(spec.clone(), "ada").await.unwrap();
    let finished = within("the first job", client.wait(first, |_| {}))
        .await
        .unwrap();
    assert_eq!(finished.state, JobState::Succeeded, "{finished:#?}");
    assert!(
        matches!(finished.publication, Some(Publication::Pending { .. })),
        "{:?}",
        finished.publication
    );
    let result = finished.result.clone().unwrap();

    // The registry starts only now, on its own session and SQLite file.
    let registry_session = fleet.open_as("registry").await;
    let registry = RegistryService::start(
        &RegistryConfig {
            data: registry_data.path().to_owned(),
            keys: keys.clone(),
            authority: fleet.authority(),
            identity: Some(fleet.identity("registry")),
        },
        registry_session.clone(),
        shutdown.clone(),
    )
    .await
    .unwrap();
    let v1 = ModelVersion::new("push".parse().unwrap(), 1);
    let notice = within("the notice of v1", notices.recv()).await.unwrap();
    assert_eq!(notice.model, v1);
    assert_eq!(notice.job, Some(first));
    assert_eq!(notice.cell, cell);
    assert_eq!(notice.created_by, "ada via trainer");
    assert_eq!(notice.artifact_hash, result.model_hash);
    within("the trainer's record of v1", settled.wait_for(|n| *n >= 1))
        .await
        .unwrap();
    let status = client.status(first).await.unwrap();
    assert_eq!(
        status.publication,
        Some(Publication::Registered(v1.clone()))
    );

    // The version, as anyone reads it from the registry.
    let reader =
        RegistryClient::new(desk.clone(), keys.clone()).with_identity(Some(fleet.identity("eve")));
    let info = reader.version(&v1).await.unwrap();
    assert_eq!(info.task.as_str(), "push");
    assert_eq!(info.created_by, "ada via trainer");
    assert_eq!(info.artifact_hash, result.model_hash);
    assert_eq!(info.artifact_bytes, result.model_bytes);
    let lineage = &info.lineage;
    assert_eq!(lineage.cell, cell);
    assert_eq!(lineage.task.as_str(), "push");
    assert_eq!(lineage.episodes, vec![0]);
    assert_eq!(lineage.job, Some(first));
    assert_eq!(lineage.parameters.as_ref(), Some(&spec));
    let metrics = lineage.metrics.as_ref().unwrap();
    assert_eq!(metrics.frames, result.frames);
    assert_eq!(metrics.epochs, result.epochs);
    assert_eq!(lineage.trainer_version, TRAINER_VERSION);
    assert!(
        lineage.corrections.is_empty(),
        "episode 0 is a demonstration"
    );
    let mut artifact = Vec::new();
    reader
        .download_artifact(&info.artifact_hash, &mut artifact, |_, _| {})
        .await
        .unwrap();
    assert_eq!(ContentHash::of(&artifact), result.model_hash);

    // With the registry up, the next job's model is the next version, at
    // once, and the first is not registered twice.
    spec.episodes = None;
    let second = as_operator("bob")
        .submit(spec.clone(), "bob")
        .await
        .unwrap();
    let finished = within("the second job", client.wait(second, |_| {}))
        .await
        .unwrap();
    assert_eq!(finished.state, JobState::Succeeded, "{finished:#?}");
    let notice = within("the notice of v2", notices.recv()).await.unwrap();
    assert_eq!(notice.model, ModelVersion::new("push".parse().unwrap(), 2));
    assert_eq!(
        (notice.job, notice.created_by.as_str()),
        (Some(second), "bob via trainer")
    );
    within("the trainer's record of v2", settled.wait_for(|n| *n >= 2))
        .await
        .unwrap();
    let versions = reader.versions(&"push".parse().unwrap()).await.unwrap();
    assert_eq!(versions.len(), 2, "{versions:#?}");
    assert_eq!(versions[1].lineage.episodes, vec![0, 1]);
    assert_eq!(
        versions[1].lineage.corrections,
        [LineageCorrection {
            episode: 1,
            corrects: "push@1 (no progress)".into(),
        }],
        "the version names the correction it learned from"
    );
    let listed = client.list(Some(cell.clone()), true).await.unwrap();
    let published: Vec<_> = listed.iter().map(|j| j.publication.clone()).collect();
    assert_eq!(
        published,
        vec![
            Some(Publication::Registered(v1)),
            Some(Publication::Registered(notice.model)),
        ]
    );

    // Model `pull` is taken by another task: a job of task `pull` is
    // refused, offered again, then left refused; nothing else changes.
    let pull: vtp_proto::ids::ModelName = "pull".parse().unwrap();
    reader
        .register(
            &pull,
            &"other".parse().unwrap(),
            &artifact,
            &info.lineage,
            "eve",
            |_, _| {},
        )
        .await
        .unwrap();
    let notice = within("the notice of pull@1", notices.recv())
        .await
        .unwrap();
    assert_eq!(notice.model, ModelVersion::new(pull.clone(), 1));
    while commits.try_recv().is_ok() {}
    record_demonstration_of(&spool, &cell, "pull", 2, 70);
    within("the pull demonstration stored", async {
        while !complete.contains(&2) {
            let commit = commits.recv().await.unwrap();
            if commit.complete {
                complete.insert(commit.episode);
            }
        }
    })
    .await;
    let mut spec = JobSpec::paper(cell.clone(), "pull".parse().unwrap());
    spec.components = 8;
    let third = as_operator("cy").submit(spec, "cy").await.unwrap();
    let finished = within("the third job", client.wait(third, |_| {}))
        .await
        .unwrap();
    assert_eq!(finished.state, JobState::Succeeded, "{finished:#?}");
    within("the refusal settled", settled.wait_for(|n| *n >= 3))
        .await
        .unwrap();
    let publication = client.status(third).await.unwrap().publication;
    let Some(Publication::Refused { attempts, reason }) = &publication else {
        panic!("{publication:?}");
    };
    assert_eq!(*attempts, MAX_PUBLISH_REFUSALS);
    assert!(reason.contains("plays task other"), "{reason}");
    assert_eq!(reader.versions(&pull).await.unwrap().len(), 1);
    assert_eq!(
        registry
            .stats()
            .versions_announced
            .load(std::sync::atomic::Ordering::Relaxed),
        3
    );

    // A registration whose answer was lost: the trainer stops, and the
    // first job's row is set back to pending as if push@1's answer had not
    // come. The restarted trainer takes the row up again and adopts push@1
    // instead of registering the model a second time.
    trainer_shutdown.cancel();
    trainer.stopped().await.unwrap();
    let store = Store::open(trainer_data.path()).await.unwrap();
    sqlx::query(
        "UPDATE jobs SET publication = 'pending', published_model = NULL,
             published_version = NULL WHERE id = ?",
    )
    .bind(first.0 as i64)
    .execute(store.pool())
    .await
    .unwrap();
    store.close().await;
    let trainer_shutdown = CancellationToken::new();
    let trainer = Trainer::start(&trainer_config, router.clone(), trainer_shutdown.clone())
        .await
        .unwrap();
    within(
        "the restarted trainer's record of v1",
        trainer.publications_settled().wait_for(|n| *n >= 1),
    )
    .await
    .unwrap();
    assert_eq!(
        client.status(first).await.unwrap().publication,
        Some(Publication::Registered(ModelVersion::new(
            "push".parse().unwrap(),
            1
        )))
    );
    let versions = reader.versions(&"push".parse().unwrap()).await.unwrap();
    assert_eq!(versions.len(), 2, "registered once: {versions:#?}");

    trainer_shutdown.cancel();
    trainer.stopped().await.unwrap();
    shutdown.cancel();
    tokio::task::spawn_blocking(move || uploader.stop())
        .await
        .unwrap()
        .unwrap();
    registry.stopped().await.unwrap();
}
