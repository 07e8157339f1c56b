//! The trainer service over real Zenoh sessions on loopback: demonstrations
//! streamed from an edge trigger automatic retraining, jobs are submitted,
//! watched and their models fetched through the jobs queryable.

use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use vtp_bus::{BusConfig, free_loopback_endpoint};
use vtp_edge::spool::Spool;
use vtp_edge::uploader::{Uploader, UploaderConfig};
use vtp_proto::episode::{EpisodeStart, Step};
use vtp_proto::ids::CellId;
use vtp_proto::jobs::{JobPhase, JobSpec, JobState};
use vtp_proto::keys::Keys;
use vtp_proto::{ContentHash, ImageSize, Model};
use vtp_trainer::client::{ClientError, TrainerClient};
use vtp_trainer::scheduler::SchedulerConfig;
use vtp_trainer::service::{AUTO_TRAIN_REQUESTER, Trainer, TrainerConfig};

const IMAGE: ImageSize = ImageSize {
    width: 32,
    height: 24,
};

/// A demonstration the fit can learn from: a bright blob moving across a
/// textured background as the hand moves, one pixel per step.
fn record(spool: &Spool, cell: &CellId, episode: u64, steps: u64) {
    let mut writer = spool
        .begin(EpisodeStart {
            cell: cell.clone(),
            task: "push".parse().unwrap(),
            episode,
            image: IMAGE,
            operator: "test".into(),
            started_unix_ms: 0,
        })
        .unwrap();
    let mut noise = 0x2545_f491_4f6c_dd1d_u64 ^ episode;
    for sequence in 0..steps {
        let x = (sequence as usize + episode as usize * 3) % IMAGE.width as usize;
        let frame = (0..IMAGE.pixels())
            .map(|i| {
                noise ^= noise << 13;
                noise ^= noise >> 7;
                noise ^= noise << 17;
                let (row, col) = (i / IMAGE.width as usize, i % IMAGE.width as usize);
                let blob = if col.abs_diff(x) <= 2 && row.abs_diff(12) <= 3 {
                    150
                } else {
                    0
                };
                (40 + (row * 3 + col) % 50 + blob + (noise % 5) as usize) as u8
            })
            .collect();
        writer
            .append(&Step {
                sequence,
                capture_ns: sequence * 33_333_333,
                frame,
                movement_mm: [1.0, 0.1 * episode as f32],
                hand_mm: [200.0 + sequence as f32, 0.0, 0.0],
            })
            .unwrap();
    }
    writer.finish().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn new_demonstrations_retrain_and_models_come_back_over_zenoh() {
    let keys = Keys::new("t-training".parse().unwrap());
    let endpoint = free_loopback_endpoint().unwrap();
    let data = tempfile::tempdir().unwrap();
    let cell: CellId = "cell-9".parse().unwrap();
    let router =
        vtp_bus::open(&BusConfig::router(&endpoint).with_namespace(keys.namespace().clone()))
            .await
            .unwrap();
    let shutdown = CancellationToken::new();
    let trainer = Trainer::start(
        &TrainerConfig {
            data: data.path().to_owned(),
            keys: keys.clone(),
            scheduler: SchedulerConfig::default(),
            auto_train: vec![(cell.clone(), "push".parse().unwrap())],
        },
        router.clone(),
        shutdown.clone(),
    )
    .await
    .unwrap();

    let edge =
        vtp_bus::open(&BusConfig::client(&endpoint).with_namespace(keys.namespace().clone()))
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
    record(&spool, &cell, 0, 70);
    record(&spool, &cell, 1, 70);

    // Each completed demonstration queued a job by itself.
    let client = TrainerClient::new(edge.clone(), keys.clone());
    let deadline = Instant::now() + Duration::from_secs(60);
    let automatic = loop {
        let jobs = client.list(Some(cell.clone()), true).await.unwrap();
        let finished: Vec<_> = jobs
            .iter()
            .filter(|j| j.submitted_by == AUTO_TRAIN_REQUESTER && j.state == JobState::Succeeded)
            .cloned()
            .collect();
        if finished.len() == 2 {
            break finished;
        }
        assert!(Instant::now() < deadline, "automatic jobs: {jobs:#?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    // The later one trained on both demonstrations.
    assert_eq!(automatic[1].result.as_ref().unwrap().episodes, vec![0, 1]);

    // A job asked for over the network, watched, and its model fetched.
    let mut spec = JobSpec::paper(cell.clone(), "push".parse().unwrap());
    spec.components = 10;
    let job = client.submit(spec, "ada").await.unwrap();
    let (mut progress, _watching) = client.watch(job).await.unwrap();
    let mut phases = Vec::new();
    let status = loop {
        tokio::select! {
            Some(report) = progress.recv() => {
                phases.push(report.phase);
                if report.phase != JobPhase::Done {
                    continue;
                }
            }
            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
        }
        let status = client.status(job).await.unwrap();
        if status.state == JobState::Succeeded {
            break status;
        }
        assert!(
            Instant::now() < deadline + Duration::from_secs(30),
            "{status:#?}"
        );
    };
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
    let replies = edge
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
    assert_eq!(client.list(Some(cell), true).await.unwrap().len(), 3);

    shutdown.cancel();
    tokio::task::spawn_blocking(move || uploader.stop())
        .await
        .unwrap()
        .unwrap();
    trainer.stopped().await.unwrap();
}
