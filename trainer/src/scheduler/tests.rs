use super::*;
use crate::runner::tests::{
    PATIENCE, cell, endless_spec, first_report, progress_channel, store_two_demos, tiny_spec,
};
use tokio::sync::mpsc;
use vtp_proto::jobs::{JobState, JobStatus};
use vtp_proto::{ContentHash, Model};

/// A running scheduler and what a test needs around it.
struct Running {
    store: Store,
    handle: SchedulerHandle,
    shutdown: CancellationToken,
    reports: mpsc::UnboundedReceiver<JobProgress>,
    task: tokio::task::JoinHandle<Result<(), SchedulerError>>,
}

impl Running {
    async fn start(store: Store, config: SchedulerConfig) -> Running {
        let scheduler = Scheduler::new(store.clone(), config);
        let handle = scheduler.handle();
        let (sink, reports) = progress_channel();
        let shutdown = CancellationToken::new();
        let task = tokio::spawn(scheduler.run(Arc::new(sink), shutdown.clone()));
        Running {
            store,
            handle,
            shutdown,
            reports,
            task,
        }
    }

    async fn report(&mut self, job: JobId, phase: JobPhase) -> JobProgress {
        first_report(&mut self.reports, |p| p.job == job && p.phase == phase).await
    }

    async fn status(&self, job: JobId) -> JobStatus {
        self.handle.queue().status(job).await.unwrap()
    }

    async fn stop(self) {
        self.shutdown.cancel();
        tokio::time::timeout(PATIENCE, self.task)
            .await
            .expect("shutdown is quick")
            .unwrap()
            .unwrap();
    }
}

fn one_at_a_time() -> SchedulerConfig {
    SchedulerConfig {
        max_concurrent_jobs: 1,
        // Long: the tests pass only if events, not the poll, wake it.
        poll_interval: Duration::from_secs(3600),
    }
}

async fn demo_store(dir: &tempfile::TempDir) -> Store {
    let store = Store::open(dir.path()).await.unwrap();
    store_two_demos(&store, &cell("cell-a")).await;
    store_two_demos(&store, &cell("cell-b")).await;
    store
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_later_job_of_another_cell_runs_second_not_sixth() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo_store(&dir).await;
    let queue = JobQueue::new(store.pool().clone());
    let mut a = Vec::new();
    for _ in 0..5 {
        a.push(queue.submit(&tiny_spec("cell-a"), "ada").await.unwrap());
    }
    let b = queue.submit(&tiny_spec("cell-b"), "bob").await.unwrap();
    let mut running = Running::start(store, one_at_a_time()).await;
    let mut started = Vec::new();
    let mut done = 0;
    while done < 6 {
        let report = first_report(&mut running.reports, |p| {
            matches!(p.phase, JobPhase::Loading | JobPhase::Done)
        })
        .await;
        match report.phase {
            JobPhase::Done => done += 1,
            _ if !started.contains(&report.job) => started.push(report.job),
            _ => {}
        }
    }
    assert_eq!(started, [a[0], b, a[1], a[2], a[3], a[4]]);
    for job in started {
        let status = running.status(job).await;
        assert_eq!((status.state, status.attempts), (JobState::Succeeded, 1));
        assert_eq!(status.progress.unwrap().phase, JobPhase::Done);
        let result = status.result.unwrap();
        let bytes = std::fs::read(running.store.root().join(&result.model_path)).unwrap();
        assert_eq!(ContentHash::of(&bytes), result.model_hash);
        Model::decode(&bytes).unwrap();
    }
    running.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_submission_wakes_the_scheduler_and_failures_are_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo_store(&dir).await;
    let mut running = Running::start(store, one_at_a_time()).await;
    let ok = running
        .handle
        .submit(&tiny_spec("cell-a"), "ada")
        .await
        .unwrap();
    running.report(ok, JobPhase::Done).await;
    let missing = running
        .handle
        .submit(
            &JobSpec {
                episodes: Some(vec![9]),
                ..tiny_spec("cell-b")
            },
            "bob",
        )
        .await
        .unwrap();
    let failed = running.report(missing, JobPhase::Failed).await;
    let message = failed.message.unwrap();
    assert_eq!(
        message,
        "cell cell-b episode 9 is not in the trainer's store"
    );
    let status = running.status(missing).await;
    assert_eq!(status.state, JobState::Failed);
    assert_eq!(status.error.as_deref(), Some(message.as_str()));
    assert_eq!(status.progress.unwrap().phase, JobPhase::Failed);
    assert_eq!(running.status(ok).await.state, JobState::Succeeded);
    running.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_a_queued_and_a_running_job() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo_store(&dir).await;
    let mut running = Running::start(store, one_at_a_time()).await;
    let endless = running
        .handle
        .submit(&endless_spec("cell-a"), "ada")
        .await
        .unwrap();
    let waiting = running
        .handle
        .submit(&tiny_spec("cell-b"), "bob")
        .await
        .unwrap();
    running.report(endless, JobPhase::Bpm).await;

    let queued = running.handle.cancel(waiting, "cy").await.unwrap();
    assert_eq!(queued, CancelOutcome::Cancelled);
    assert_eq!(running.status(waiting).await.state, JobState::Cancelled);

    let stopping = running.handle.cancel(endless, "cy").await.unwrap();
    assert_eq!(stopping, CancelOutcome::Stopping);
    let report = running.report(endless, JobPhase::Cancelled).await;
    assert_eq!(report.message.as_deref(), Some("cancelled by cy"));
    let status = running.status(endless).await;
    assert_eq!(status.state, JobState::Cancelled);
    assert_eq!(status.cancel_requested_by.as_deref(), Some("cy"));
    assert!(status.result.is_none() && status.finished_unix_ms.is_some());

    let again = running.handle.cancel(endless, "cy").await.unwrap();
    assert_eq!(again, CancelOutcome::AlreadyFinished(JobState::Cancelled));
    // The slot is free again.
    let next = running
        .handle
        .submit(&tiny_spec("cell-a"), "ada")
        .await
        .unwrap();
    running.report(next, JobPhase::Done).await;
    running.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancel_made_beside_the_scheduler_reaches_the_job_at_the_next_poll() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo_store(&dir).await;
    let config = SchedulerConfig {
        max_concurrent_jobs: 1,
        poll_interval: Duration::from_millis(50),
    };
    let mut running = Running::start(store.clone(), config).await;
    let job = running
        .handle
        .submit(&endless_spec("cell-a"), "ada")
        .await
        .unwrap();
    running.report(job, JobPhase::Bpm).await;
    // Another process (a second trainer front end, a repair tool) flags it.
    let outcome = JobQueue::new(store.pool().clone())
        .cancel(job, "ops")
        .await
        .unwrap();
    assert_eq!(outcome, CancelOutcome::Stopping);
    running.report(job, JobPhase::Cancelled).await;
    assert_eq!(running.status(job).await.state, JobState::Cancelled);
    running.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_stops_a_running_job_and_hands_it_back() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo_store(&dir).await;
    let mut running = Running::start(store.clone(), one_at_a_time()).await;
    let job = running
        .handle
        .submit(&endless_spec("cell-a"), "ada")
        .await
        .unwrap();
    running.report(job, JobPhase::Bpm).await;
    let mut reports = {
        let Running {
            shutdown,
            task,
            reports,
            ..
        } = running;
        shutdown.cancel();
        tokio::time::timeout(PATIENCE, task)
            .await
            .expect("shutdown is quick")
            .unwrap()
            .unwrap();
        reports
    };
    let handed_back = first_report(&mut reports, |p| p.phase != JobPhase::Bpm).await;
    assert_eq!(
        (handed_back.job, handed_back.phase),
        (job, JobPhase::Queued)
    );
    let status = JobQueue::new(store.pool().clone())
        .status(job)
        .await
        .unwrap();
    assert_eq!((status.state, status.attempts), (JobState::Queued, 0));
    assert_eq!(status.progress.unwrap().phase, JobPhase::Queued);
}

/// The trainer dies during BPM: its runtime is torn down with the job's
/// database row still `Running`. The next trainer runs the job to the end.
#[test]
fn a_job_interrupted_by_a_killed_trainer_finishes_after_the_restart() {
    let dir = tempfile::tempdir().unwrap();
    let runtime = || {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap()
    };
    let (reached, at_bpm) = std::sync::mpsc::channel::<JobId>();
    let (release, released) = std::sync::mpsc::channel::<()>();
    let released = Mutex::new(released);
    let first = runtime();
    let job = first.block_on(async {
        let store = demo_store(&dir).await;
        let scheduler = Scheduler::new(store, one_at_a_time());
        let job = scheduler
            .handle()
            .submit(&tiny_spec("cell-a"), "ada")
            .await
            .unwrap();
        // The first BPM report freezes the job where a kill would find it:
        // nothing after this point of the job happens in this trainer.
        let sink: ProgressSink = Arc::new(move |report: JobProgress| {
            if report.phase == JobPhase::Bpm && reached.send(report.job).is_ok() {
                let _ = released.lock().unwrap().recv();
            }
        });
        tokio::spawn(scheduler.run(sink, CancellationToken::new()));
        job
    });
    assert_eq!(at_bpm.recv_timeout(PATIENCE).unwrap(), job);
    first.shutdown_background();

    let second = runtime();
    second.block_on(async {
        let store = Store::open(dir.path()).await.unwrap();
        let before = JobQueue::new(store.pool().clone())
            .status(job)
            .await
            .unwrap();
        assert_eq!((before.state, before.attempts), (JobState::Running, 1));
        let mut running = Running::start(store, one_at_a_time()).await;
        running.report(job, JobPhase::Done).await;
        let status = running.status(job).await;
        assert_eq!((status.state, status.attempts), (JobState::Succeeded, 2));
        let result = status.result.unwrap();
        let bytes = std::fs::read(running.store.root().join(&result.model_path)).unwrap();
        assert_eq!(ContentHash::of(&bytes), result.model_hash);
        running.stop().await;
    });
    // Let the frozen thread of the dead trainer see its job is gone.
    drop(release);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_slots_run_two_jobs_while_the_third_waits() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo_store(&dir).await;
    let none = Scheduler::new(
        store.clone(),
        SchedulerConfig {
            max_concurrent_jobs: 0,
            ..one_at_a_time()
        },
    );
    let refused = none
        .run(Arc::new(|_| {}), CancellationToken::new())
        .await
        .unwrap_err();
    assert!(matches!(refused, SchedulerError::NoJobSlots), "{refused}");

    let config = SchedulerConfig {
        max_concurrent_jobs: 2,
        ..one_at_a_time()
    };
    let mut running = Running::start(store, config).await;
    let mut jobs = Vec::new();
    for cell_name in ["cell-a", "cell-b", "cell-a"] {
        let job = running
            .handle
            .submit(&endless_spec(cell_name), "ada")
            .await
            .unwrap();
        jobs.push(job);
    }
    running.report(jobs[0], JobPhase::Bpm).await;
    running.report(jobs[1], JobPhase::Bpm).await;
    assert_eq!(running.status(jobs[2]).await.state, JobState::Queued);
    let listed = running.handle.queue().list(None, false).await.unwrap();
    let states: Vec<JobState> = listed.iter().map(|s| s.state).collect();
    assert_eq!(
        states,
        [JobState::Running, JobState::Running, JobState::Queued]
    );
    running.stop().await;
}
