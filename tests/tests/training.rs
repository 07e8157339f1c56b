//! The trainer service over real Zenoh sessions on loopback: demonstrations
//! streamed from an edge trigger automatic retraining, jobs are submitted,
//! watched and their models fetched through the jobs queryable.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;
use tokio_util::sync::CancellationToken;
use vtp_edge::spool::Spool;
use vtp_edge::uploader::{Uploader, UploaderConfig};
use vtp_proto::auth::Role;
use vtp_proto::ids::CellId;
use vtp_proto::jobs::{EpisodeArrival, JobId, JobPhase, JobResponse, JobSpec, JobState};
use vtp_proto::keys::Keys;
use vtp_proto::{ContentHash, Model};
use vtp_tests::TestFleet;
use vtp_tests::record_demonstration as record;
use vtp_trainer::client::{ClientError, TrainerClient};
use vtp_trainer::scheduler::SchedulerConfig;
use vtp_trainer::service::{AUTO_TRAIN_REQUESTER, Trainer, TrainerConfig};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn new_demonstrations_retrain_and_models_come_back_over_zenoh() {
    // On the secure setup: episodes stream over mutual TLS through the
    // router's access control, and jobs are submitted with signatures.
    let fleet = TestFleet::start(
        "t-training",
        &[
            ("trainer", Role::Trainer),
            ("cell-9", Role::Cell),
            ("ada", Role::Operator),
            ("eve", Role::Operator),
        ],
    )
    .await;
    let keys: Keys = fleet.keys();
    let data = tempfile::tempdir().unwrap();
    let cell: CellId = "cell-9".parse().unwrap();
    let shutdown = CancellationToken::new();
    let trainer = Trainer::start(
        &TrainerConfig {
            data: data.path().to_owned(),
            keys: keys.clone(),
            scheduler: SchedulerConfig::default(),
            auto_train: vec![(cell.clone(), "push".parse().unwrap())],
            publish: false,
            authority: fleet.authority(),
            identity: Some(fleet.identity("trainer")),
        },
        fleet.open_as("trainer").await,
        shutdown.clone(),
    )
    .await
    .unwrap();

    let edge = fleet.open_as("cell-9").await;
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
    // A rogue trainer on an operator's certificate, up before anything is
    // streamed: the router's access control keeps its subscription to the
    // cells' records and its jobs queryable off the fleet.
    let eve = fleet.open_as("eve").await;
    let overheard = Arc::new(AtomicUsize::new(0));
    let _eavesdropper = eve
        .declare_subscriber(keys.all_records())
        .callback({
            let overheard = overheard.clone();
            move |_| {
                overheard.fetch_add(1, Ordering::Relaxed);
            }
        })
        .await
        .unwrap();
    let _rogue_jobs = eve
        .declare_queryable(keys.jobs())
        .callback(|query| {
            use zenoh::Wait;
            let _ = query
                .reply(
                    query.key_expr().clone(),
                    vtp_bus::payload(&JobResponse::Submitted(JobId(999))),
                )
                .wait();
        })
        .await
        .unwrap();
    record(&spool, &cell, 0, 70);
    record(&spool, &cell, 1, 70);

    // Each completed demonstration queued a job by itself.
    let operator = fleet.open_as("ada").await;
    let client = TrainerClient::new(operator.clone(), keys.clone())
        .with_identity(Some(fleet.identity("ada")));
    let mut jobs = Vec::new();
    let automatic = vtp_bus::wait::until_some(
        Duration::from_secs(60),
        Duration::from_millis(100),
        async || {
            jobs = client.list(Some(cell.clone()), true).await.unwrap();
            let finished: Vec<_> = jobs
                .iter()
                .filter(|j| {
                    j.submitted_by == AUTO_TRAIN_REQUESTER && j.state == JobState::Succeeded
                })
                .cloned()
                .collect();
            (finished.len() == 2).then_some(finished)
        },
    )
    .await
    .unwrap_or_else(|timed_out| panic!("two automatic jobs: {timed_out}: {jobs:#?}"));
    // The later one trained on both demonstrations.
    assert_eq!(automatic[1].result.as_ref().unwrap().episodes, vec![0, 1]);
    // An operator on another machine lists what the trainer holds (`vtp
    // demos` without --data): newest first, both complete.
    let listed = client.episodes(None, 10).await.unwrap();
    let seen: Vec<_> = listed
        .iter()
        .map(|e| (e.cell.clone(), e.episode, e.arrival))
        .collect();
    assert_eq!(
        seen,
        vec![
            (cell.clone(), 1, EpisodeArrival::Complete),
            (cell.clone(), 0, EpisodeArrival::Complete)
        ]
    );
    assert_eq!(listed[0].steps, 70);
    assert!(
        listed
            .iter()
            .all(|e| e.kind == vtp_proto::episode::EpisodeClass::Demonstration),
        "taught episodes are listed as demonstrations"
    );
    assert_eq!(
        client.episodes(None, 1).await.unwrap().len(),
        1,
        "the limit holds"
    );
    // The rogue heard none of the 140 frames, and every answer to a list
    // (five in a row, each the first reply to arrive) was the trainer's.
    assert_eq!(
        overheard.load(Ordering::Relaxed),
        0,
        "the rogue heard records"
    );
    for _ in 0..5 {
        assert_eq!(
            client.list(Some(cell.clone()), true).await.unwrap().len(),
            2
        );
    }

    // A job asked for over the network, watched, and its model fetched.
    let mut spec = JobSpec::paper(cell.clone(), "push".parse().unwrap());
    spec.components = 10;
    let job = client.submit(spec, "ada").await.unwrap();
    let mut phases = Vec::new();
    let status = client
        .wait(job, |report| phases.push(report.phase))
        .await
        .unwrap();
    assert_eq!(status.state, JobState::Succeeded, "{status:#?}");
    assert_eq!(status.publication, None, "publication is off");
    assert!(
        phases.contains(&JobPhase::Done),
        "progress seen: {phases:?}"
    );
    let out = data.path().join("fetched.vtpm");
    let size = client.download(job, &out, |_, _| {}).await.unwrap();
    let bytes = std::fs::read(&out).unwrap();
    assert_eq!(bytes.len() as u64, size);
    let result = status.result.unwrap();
    assert_eq!(ContentHash::of(&bytes), result.model_hash);
    let model = Model::decode(&bytes).unwrap();
    assert_eq!(model.pca.component_count, 10);

    // Bad requests are refused with a reason; the trainer keeps serving.
    let cancel_done = client.cancel(job, "ada").await;
    assert!(
        matches!(cancel_done, Err(ClientError::Refused(_))),
        "{cancel_done:?}"
    );
    let replies = operator
        .get(keys.jobs())
        .payload(b"garbage".to_vec())
        .timeout(Duration::from_secs(10))
        .await
        .unwrap();
    let reply = replies.recv_async().await.unwrap();
    let response: vtp_proto::jobs::JobResponse =
        vtp_bus::decode(reply.result().unwrap().payload()).unwrap();
    assert!(matches!(response, vtp_proto::jobs::JobResponse::Refused(_)));
    assert_eq!(trainer.request_errors().total(), 1);
    // Unsigned, and signed by a cell: refused, nothing queued.
    let unsigned = TrainerClient::new(operator.clone(), keys.clone());
    let refused = unsigned.submit(JobSpec::paper(cell.clone(), "push".parse().unwrap()), "ada");
    match refused.await {
        Err(ClientError::Refused(reason)) => assert!(reason.contains("must be signed"), "{reason}"),
        other => panic!("an unsigned submit: {other:?}"),
    }
    let as_cell = TrainerClient::new(operator.clone(), keys.clone())
        .with_identity(Some(fleet.identity("cell-9")));
    match as_cell
        .submit(JobSpec::paper(cell.clone(), "push".parse().unwrap()), "ada")
        .await
    {
        Err(ClientError::Refused(reason)) => {
            assert!(reason.contains("may not submit training jobs"), "{reason}")
        }
        other => panic!("a cell's submit: {other:?}"),
    }
    assert_eq!(trainer.request_errors().total(), 3);
    let jobs = client.list(Some(cell), true).await.unwrap();
    assert_eq!(jobs.len(), 3);
    // The job's record names the key's holder.
    assert!(
        jobs.iter().any(|job| job.submitted_by == "ada"),
        "{jobs:#?}"
    );

    shutdown.cancel();
    tokio::task::spawn_blocking(move || uploader.stop())
        .await
        .unwrap()
        .unwrap();
    trainer.stopped().await.unwrap();
}
