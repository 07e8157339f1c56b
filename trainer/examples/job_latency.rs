//! Latency of one training job through the queue, against the target
//! "a queued job on 817 frames finishes (PCA + BPM + artifact) in <= 3 s
//! after it starts".
//!
//! Stores the benchmark's synthetic teaching data (817 VGA frames, the two
//! demonstrations `vtp bench` uses) as two episodes in a temporary trainer
//! store, starts the scheduler, submits a job with the paper's parameters
//! and prints one JSON line when it is done.
//!
//! ```sh
//! cargo run --release -p vtp-trainer --example job_latency
//! ```

use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use vtp_proto::ImageSize;
use vtp_proto::episode::{EpisodeEnd, EpisodeStart, Record, Step};
use vtp_proto::ids::{CellId, TaskId};
use vtp_proto::jobs::{JobPhase, JobProgress, JobSpec, JobState};
use vtp_proto::stream::EpisodeHasher;
use vtp_trainer::scheduler::{ProgressSink, Scheduler, SchedulerConfig};
use vtp_trainer::store::Store;
use vtp_trainer::synthetic::{self, SyntheticDemo};

/// The target, seconds from start to finish.
const TARGET_SECONDS: f64 = 3.0;

/// Stores `demo` as a complete episode, the way ingest does.
async fn store_episode(
    store: &Store,
    cell: &CellId,
    task: &TaskId,
    episode: u64,
    demo: &SyntheticDemo,
) -> Result<(), Box<dyn std::error::Error>> {
    let steps = demo.frames.len() as u64;
    let mut records = Vec::with_capacity(demo.frames.len() + 2);
    records.push(
        Record::Start(EpisodeStart {
            cell: cell.clone(),
            task: task.clone(),
            episode,
            image: ImageSize::VGA,
            operator: "bench".into(),
            started_unix_ms: 1_700_000_000_000,
            kind: vtp_proto::episode::EpisodeKind::Demonstration,
        })
        .encode(),
    );
    for (sequence, frame) in demo.frames.iter().enumerate() {
        let hand = demo.hand_mm[sequence];
        records.push(
            Record::Step(Step {
                sequence: sequence as u64,
                capture_ns: sequence as u64 * 33_333_333,
                frame: frame.clone(),
                movement_mm: demo.movements[sequence],
                hand_mm: [hand[0], hand[1], 0.0],
            })
            .encode(),
        );
    }
    records.push(
        Record::End(EpisodeEnd {
            steps,
            duration_ns: steps * 33_333_333,
        })
        .encode(),
    );
    let mut hasher = EpisodeHasher::default();
    records.iter().for_each(|record| hasher.add(record));
    store.append(cell, episode, 0, records).await?;
    if !store.complete(cell, episode, hasher.finish()).await? {
        return Err(format!("episode {episode} did not complete").into());
    }
    Ok(())
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = tempfile::tempdir()?;
    let store = Store::open(dir.path()).await?;
    let cell: CellId = "bench-cell".parse()?;
    let task: TaskId = "push".parse()?;
    let demos = synthetic::demonstrations(ImageSize::VGA, &synthetic::paper_plans(), 1);
    let frames: usize = demos.iter().map(|demo| demo.frames.len()).sum();
    for (index, demo) in demos.iter().enumerate() {
        store_episode(&store, &cell, &task, index as u64 + 1, demo).await?;
    }
    drop(demos);

    let scheduler = Scheduler::new(
        store.clone(),
        SchedulerConfig {
            max_concurrent_jobs: 1,
            poll_interval: Duration::from_secs(3600),
        },
    );
    let handle = scheduler.handle();
    let (sender, mut reports) = mpsc::unbounded_channel::<JobProgress>();
    let sink: ProgressSink = Arc::new(move |report| {
        let _ = sender.send(report);
    });
    let shutdown = CancellationToken::new();
    let running = tokio::spawn(scheduler.run(sink, shutdown.clone()));

    let job = handle.submit(&JobSpec::paper(cell, task), "bench").await?;
    // When each phase was first reported, to split the time outside PCA
    // and BPM into loading and saving.
    let mut first_seen: Vec<(JobPhase, Instant)> = Vec::new();
    loop {
        let report = reports.recv().await.ok_or("the scheduler stopped")?;
        if report.job != job {
            continue;
        }
        if !first_seen.iter().any(|(phase, _)| *phase == report.phase) {
            first_seen.push((report.phase, Instant::now()));
        }
        if matches!(
            report.phase,
            JobPhase::Done | JobPhase::Failed | JobPhase::Cancelled
        ) {
            break;
        }
    }
    let seen = |phase| {
        first_seen
            .iter()
            .find(|(seen, _)| *seen == phase)
            .map(|(_, at)| *at)
            .ok_or(format!("no {phase:?} report"))
    };
    let status = handle.queue().status(job).await?;
    shutdown.cancel();
    running.await??;
    if status.state != JobState::Succeeded {
        return Err(format!("{job} {}: {:?}", status.state, status.error).into());
    }
    let result = status.result.ok_or("a succeeded job has a result")?;
    let started = status.started_unix_ms.ok_or("a finished job has started")?;
    let finished = status.finished_unix_ms.ok_or("a finished job has ended")?;
    let started_to_finished = (finished - started) as f64 / 1000.0;
    let loading = seen(JobPhase::Pca)? - seen(JobPhase::Loading)?;
    let saving = seen(JobPhase::Done)? - seen(JobPhase::Saving)?;
    println!(
        "{{\"frames\": {frames}, \"seconds_queued_to_started\": {:.3}, \"seconds_started_to_finished\": {:.3}, \"pca_seconds\": {:.3}, \"bpm_seconds\": {:.3}, \"epochs\": {}, \"loading_seconds\": {:.3}, \"saving_seconds\": {:.3}, \"stop_reason\": \"{:?}\", \"model_bytes\": {}, \"target_seconds\": {TARGET_SECONDS}, \"target_met\": {}}}",
        (started - status.submitted_unix_ms) as f64 / 1000.0,
        started_to_finished,
        result.pca_seconds,
        result.bpm_seconds,
        result.epochs,
        loading.as_secs_f64(),
        saving.as_secs_f64(),
        result.stop_reason,
        result.model_bytes,
        started_to_finished <= TARGET_SECONDS,
    );
    Ok(())
}
