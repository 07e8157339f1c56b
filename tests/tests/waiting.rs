//! Waiting for a job across a trainer restart: the trainer's router and
//! service go away mid-job and come back on the same endpoint and data
//! directory; the waiter (a client session, as `vtp train --wait` has)
//! hears that the trainer stopped answering, keeps waiting, and gets the
//! job's end when it ran again. On the secure setup, with the trainer's
//! session as the fleet's router.

use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use vtp_edge::spool::Spool;
use vtp_edge::uploader::{Uploader, UploaderConfig};
use vtp_proto::auth::Role;
use vtp_proto::ids::CellId;
use vtp_proto::jobs::{JobPhase, JobSpec, JobState};
use vtp_proto::keys::Keys;
use vtp_tests::TestFleet;
use vtp_tests::record_demonstration as record;
use vtp_trainer::client::{TrainerClient, WaitNotice};
use vtp_trainer::scheduler::SchedulerConfig;
use vtp_trainer::service::{Trainer, TrainerConfig};

/// What the waiter heard, in order.
#[derive(Debug, PartialEq)]
enum Heard {
    Fitting,
    Unreachable(String),
    Back,
}

/// The trainer on the fleet's router session.
async fn start_trainer(
    fleet: &TestFleet,
    data: &std::path::Path,
) -> (zenoh::Session, Trainer, CancellationToken) {
    let keys: Keys = fleet.keys();
    let router = vtp_bus::open(&fleet.fleet.router().unwrap()).await.unwrap();
    let shutdown = CancellationToken::new();
    let trainer = Trainer::start(
        &TrainerConfig {
            data: data.to_owned(),
            keys: keys.clone(),
            scheduler: SchedulerConfig::default(),
            auto_train: Vec::new(),
            publish: false,
            authority: fleet.authority(),
            identity: Some(fleet.identity("trainer")),
        },
        router.clone(),
        shutdown.clone(),
    )
    .await
    .unwrap();
    (router, trainer, shutdown)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_waiter_keeps_waiting_across_a_trainer_restart() {
    let fleet = TestFleet::without_router(
        "t-waiting",
        &[
            ("trainer", Role::Trainer),
            ("cell-3", Role::Cell),
            ("ada", Role::Operator),
        ],
    );
    let keys: Keys = fleet.keys();
    let data = tempfile::tempdir().unwrap();
    let cell: CellId = "cell-3".parse().unwrap();
    let (router, trainer, shutdown) = start_trainer(&fleet, data.path()).await;

    // One demonstration, streamed in.
    let edge = fleet.open_as("cell-3").await;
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
    record(&spool, &cell, 0, 70);
    vtp_tests::until("the demonstration to complete at the trainer", async || {
        !trainer
            .store()
            .complete_episodes(&cell, &"push".parse().unwrap())
            .await
            .unwrap()
            .is_empty()
    })
    .await;
    tokio::task::spawn_blocking(move || uploader.stop())
        .await
        .unwrap()
        .unwrap();

    // A job whose BPM runs for its whole 2 s budget (it never converges:
    // the convergence rule needs more epochs than it can run; a tolerance
    // of 0 alone still stops a residual that rises for `patience` epochs,
    // which on a loaded machine ended the job before the waiter heard
    // BPM), so it is still running when the trainer goes.
    let mut spec = JobSpec::paper(cell.clone(), "push".parse().unwrap());
    spec.components = 5;
    spec.training.max_epochs = u32::MAX;
    spec.training.relative_tolerance = 0.0;
    spec.training.patience = u32::MAX;
    spec.training.time_budget_s = 2.0;
    let waiter_session = fleet.open_as("ada").await;
    let client = TrainerClient::new(waiter_session.clone(), keys.clone())
        .with_identity(Some(fleet.identity("ada")));
    let job = client.submit(spec, "ada").await.unwrap();
    let (heard_tx, mut heard) = mpsc::unbounded_channel();
    let waiting = tokio::spawn({
        let client = client.clone();
        async move {
            client
                .follow(job, |notice| {
                    let _ = heard_tx.send(match notice {
                        WaitNotice::Progress(report) if report.phase == JobPhase::Bpm => {
                            Heard::Fitting
                        }
                        WaitNotice::Progress(_) => return,
                        WaitNotice::Unreachable(error) => Heard::Unreachable(error.to_string()),
                        WaitNotice::Back => Heard::Back,
                    });
                })
                .await
        }
    });
    assert_eq!(heard.recv().await, Some(Heard::Fitting));

    // The trainer goes, router and all, mid-job: its job goes back to
    // the queue.
    shutdown.cancel();
    trainer.stopped().await.unwrap();
    router.close().await.unwrap();
    drop(router);
    let unreachable = loop {
        match heard.recv().await.unwrap() {
            Heard::Fitting => continue,
            Heard::Unreachable(text) => break text,
            Heard::Back => panic!("back before it went"),
        }
    };
    assert!(unreachable.contains("no trainer answered"), "{unreachable}");
    assert!(!waiting.is_finished(), "the waiter gave up");

    // It comes back on the same endpoint and directory; the job runs again.
    let restarted_unix_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64;
    let (router, trainer, shutdown) = start_trainer(&fleet, data.path()).await;
    let status = tokio::time::timeout(Duration::from_secs(60), waiting)
        .await
        .expect("the waiter heard the end within a minute of the restart")
        .unwrap()
        .unwrap();
    assert_eq!(status.state, JobState::Succeeded, "{status:#?}");
    // (A job handed back at a stop does not count the attempt.)
    assert_eq!(status.attempts, 1, "{status:#?}");
    assert!(
        status.started_unix_ms.unwrap() >= restarted_unix_ms,
        "it ran again after the restart: {status:#?}"
    );
    let mut rest = Vec::new();
    while let Ok(notice) = heard.try_recv() {
        rest.push(notice);
    }
    assert!(rest.contains(&Heard::Back), "{rest:?}");

    // A person re-attaches later and fetches the model.
    let out = data.path().join("later.vtpm");
    let size = client.download(job, &out, |_, _| {}).await.unwrap();
    assert_eq!(std::fs::metadata(&out).unwrap().len(), size);
    assert_eq!(
        status.result.unwrap().model_hash,
        vtp_proto::ContentHash::of(&std::fs::read(&out).unwrap())
    );

    waiter_session.close().await.unwrap();
    edge.close().await.unwrap();
    shutdown.cancel();
    trainer.stopped().await.unwrap();
    router.close().await.unwrap();
}
