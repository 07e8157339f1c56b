//! The scheduler: runs queued jobs, a few at a time, until shutdown.
//!
//! At start it hands jobs that were running when the trainer last stopped
//! back to the queue ([`JobQueue::requeue_interrupted`]). Then it claims
//! jobs (fairly between cells, see [`crate::queue`]) up to
//! [`SchedulerConfig::max_concurrent_jobs`], runs each in its own task, and
//! records how each ended. It wakes when a job is submitted
//! ([`SchedulerHandle::notify_submitted`]) or one ends; the
//! [`SchedulerConfig::poll_interval`] tick is only a coarse fallback (jobs
//! submitted by another process, cancel requests not made through the
//! handle).
//!
//! Cancelling a running job through [`SchedulerHandle::cancel`] flags it in
//! the queue and stops its BPM at the next epoch; the job ends `Cancelled`.
//!
//! **Shutdown** stops every running job the same way and hands it back to
//! the queue (`Queued`, this start not counted as an attempt), so shutdown
//! takes at most one BPM epoch, or the rest of a PCA or of one episode's
//! read, and the next start runs those jobs again from the beginning.
//! A job that had already finished fitting is recorded as finished.

use crate::queue::{CancelOutcome, Job, JobQueue, QueueError};
use crate::runner::{JobError, JobMemory, run_job};
use crate::store::Store;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{Notify, watch};
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;
use vtp_proto::jobs::{JobId, JobPhase, JobProgress, JobSpec};

/// Where every job's progress goes (the service publishes it on Zenoh).
/// Called from async and blocking threads; must return at once.
pub type ProgressSink = Arc<dyn Fn(JobProgress) + Send + Sync>;

/// How the scheduler runs jobs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SchedulerConfig {
    /// Jobs fitted at once. PCA and BPM use every core already, so more
    /// than 1 mostly shares the cores; it lets a small job pass a big one.
    pub max_concurrent_jobs: usize,
    /// Fallback look at the queue when nothing woke the scheduler.
    pub poll_interval: Duration,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        SchedulerConfig {
            max_concurrent_jobs: 1,
            poll_interval: Duration::from_secs(5),
        }
    }
}

/// Why the scheduler stopped.
#[derive(Debug, thiserror::Error)]
pub enum SchedulerError {
    #[error("max_concurrent_jobs must be at least 1")]
    NoJobSlots,
    #[error("job queue: {0}")]
    Queue(#[from] QueueError),
}

/// Submits, cancels and wakes, for the service's jobs queryable. Cheap to
/// clone.
#[derive(Clone, Debug)]
pub struct SchedulerHandle {
    /// State shared with the scheduler.
    shared: Arc<Shared>,
}

#[derive(Debug)]
struct Shared {
    /// The queue the scheduler claims from.
    queue: JobQueue,
    /// Woken by a submission; holds one wake-up if the scheduler is busy.
    submitted: Notify,
    /// Stop tokens of the running jobs.
    running: Mutex<HashMap<JobId, CancellationToken>>,
}

impl SchedulerHandle {
    /// The queue, for status and list requests.
    pub fn queue(&self) -> &JobQueue {
        &self.shared.queue
    }

    /// Tells the scheduler that a job was queued (by [`JobQueue::submit`]).
    pub fn notify_submitted(&self) {
        self.shared.submitted.notify_one();
    }

    /// Queues a job and wakes the scheduler.
    pub async fn submit(&self, spec: &JobSpec, requested_by: &str) -> Result<JobId, QueueError> {
        let job = self.shared.queue.submit(spec, requested_by).await?;
        self.notify_submitted();
        Ok(job)
    }

    /// Cancels a queued job, or stops a running one at its next BPM epoch;
    /// see [`JobQueue::cancel`].
    pub async fn cancel(
        &self,
        job: JobId,
        requested_by: &str,
    ) -> Result<CancelOutcome, QueueError> {
        let outcome = self.shared.queue.cancel(job, requested_by).await?;
        if outcome == CancelOutcome::Stopping {
            self.stop(job);
        }
        Ok(outcome)
    }

    fn stop(&self, job: JobId) {
        let running = self
            .shared
            .running
            .lock()
            .expect("the job map is not poisoned");
        if let Some(token) = running.get(&job) {
            token.cancel();
        }
    }
}

/// Runs the trainer's jobs; see the module docs.
#[derive(Debug)]
pub struct Scheduler {
    /// Demonstrations, artifacts and the queue's database.
    store: Store,
    /// Limits and timing.
    config: SchedulerConfig,
    /// Shared with the service.
    handle: SchedulerHandle,
    /// What one job keeps for the next (Gram blocks).
    memory: Arc<JobMemory>,
}

/// Runs a scheduler without a handle: jobs submitted meanwhile are found
/// at the next poll.
pub async fn run_scheduler(
    store: Store,
    config: SchedulerConfig,
    progress: ProgressSink,
    shutdown: CancellationToken,
) -> Result<(), SchedulerError> {
    Scheduler::new(store, config).run(progress, shutdown).await
}

impl Scheduler {
    /// A scheduler over the store's job queue.
    pub fn new(store: Store, config: SchedulerConfig) -> Scheduler {
        let queue = JobQueue::new(store.pool().clone());
        Scheduler::with_queue(store, config, queue)
    }

    /// A scheduler over `queue` (the store's, configured by the caller:
    /// marking succeeded jobs for publication).
    pub fn with_queue(store: Store, config: SchedulerConfig, queue: JobQueue) -> Scheduler {
        let handle = SchedulerHandle {
            shared: Arc::new(Shared {
                queue,
                submitted: Notify::new(),
                running: Mutex::new(HashMap::new()),
            }),
        };
        Scheduler {
            store,
            config,
            handle,
            memory: Arc::default(),
        }
    }

    /// The handle for submitting and cancelling.
    pub fn handle(&self) -> SchedulerHandle {
        self.handle.clone()
    }

    /// Runs jobs until `shutdown`, then stops and hands back the running
    /// ones and returns. Fails only if the queue cannot be recovered at
    /// start; later database errors are logged and retried.
    pub async fn run(
        self,
        progress: ProgressSink,
        shutdown: CancellationToken,
    ) -> Result<(), SchedulerError> {
        let slots = self.config.max_concurrent_jobs;
        if slots == 0 {
            return Err(SchedulerError::NoJobSlots);
        }
        let queue = self.handle.queue().clone();
        let interrupted = queue.requeue_interrupted().await?;
        if !interrupted.requeued.is_empty() {
            tracing::info!(jobs = ?interrupted.requeued, "jobs interrupted by the last stop run again");
        }
        if !interrupted.failed.is_empty() {
            tracing::warn!(jobs = ?interrupted.failed, "jobs interrupted too often are failed");
        }
        let mut jobs = JoinSet::new();
        let mut poll = tokio::time::interval(self.config.poll_interval);
        poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            while jobs.len() < slots && !shutdown.is_cancelled() {
                match queue.claim_next(slots).await {
                    Ok(Some(job)) => {
                        let stop = shutdown.child_token();
                        self.handle
                            .shared
                            .running
                            .lock()
                            .expect("the job map is not poisoned")
                            .insert(job.id, stop.clone());
                        jobs.spawn(supervise(
                            self.store.clone(),
                            self.handle.clone(),
                            self.memory.clone(),
                            job,
                            progress.clone(),
                            stop,
                        ));
                    }
                    Ok(None) => break,
                    Err(error) => {
                        tracing::error!(%error, "cannot claim a job; trying again later");
                        break;
                    }
                }
            }
            tokio::select! {
                _ = shutdown.cancelled() => break,
                _ = self.handle.shared.submitted.notified() => {}
                Some(ended) = jobs.join_next(), if !jobs.is_empty() => {
                    if let Err(error) = ended {
                        tracing::error!(%error, "a job's task failed");
                    }
                }
                _ = poll.tick() => self.forward_cancel_requests().await,
            }
        }
        // Every job's token is a child of `shutdown`: they are stopping.
        while let Some(ended) = jobs.join_next().await {
            if let Err(error) = ended {
                tracing::error!(%error, "a job's task failed");
            }
        }
        Ok(())
    }

    /// Stops running jobs flagged in the queue by someone other than
    /// [`SchedulerHandle::cancel`].
    async fn forward_cancel_requests(&self) {
        match self.handle.queue().running_with_cancel_requested().await {
            Ok(flagged) => flagged.into_iter().for_each(|job| self.handle.stop(job)),
            Err(error) => tracing::error!(%error, "cannot read cancel requests"),
        }
    }
}

/// Runs one job, records how it ended, then reports that end (`Done`,
/// `Failed`, `Cancelled`, or `Queued` when handed back).
async fn supervise(
    store: Store,
    handle: SchedulerHandle,
    memory: Arc<JobMemory>,
    job: Job,
    progress: ProgressSink,
    stop: CancellationToken,
) {
    let queue = handle.queue().clone();
    // A cancel request that came between the claim and the token's
    // registration.
    if let Ok(Some(_)) = queue.cancel_requested(job.id).await {
        stop.cancel();
    }
    // The latest report goes to the database on its own task, so the
    // callback never waits for SQLite.
    let (latest, latest_receiver) = watch::channel(None::<JobProgress>);
    let writer = tokio::spawn(keep_latest_progress(queue.clone(), job.id, latest_receiver));
    let sink = progress.clone();
    let callback = move |report: JobProgress| {
        latest.send_replace(Some(report.clone()));
        sink(report);
    };
    let outcome = run_job(&store, &job, &memory, callback, stop.clone()).await;
    // The callback (and the watch sender) ended with the job.
    if let Err(error) = writer.await {
        tracing::error!(%error, job = job.id.0, "the progress writer failed");
    }
    let recorded = match outcome {
        Ok(result) => {
            tracing::info!(job = job.id.0, model = %result.model_hash, "job succeeded");
            let mut report = terminal(
                &job,
                JobPhase::Done,
                format!("model {} ({} bytes)", result.model_hash, result.model_bytes),
            );
            report.pca_seconds = Some(result.pca_seconds);
            report.epoch = Some(result.epochs);
            report.residual = Some(result.final_residual);
            report.eta_seconds = Some(0.0);
            let recorded = finish(&queue, &report, queue.succeed(job.id, &result)).await;
            progress(report);
            recorded
        }
        Err(JobError::Cancelled) => match queue.cancel_requested(job.id).await {
            Ok(Some(requested_by)) => {
                let report = terminal(
                    &job,
                    JobPhase::Cancelled,
                    format!("cancelled by {requested_by}"),
                );
                let recorded = finish(&queue, &report, queue.finish_cancelled(job.id)).await;
                progress(report);
                recorded
            }
            Ok(None) => {
                let report = terminal(
                    &job,
                    JobPhase::Queued,
                    "the trainer stopped; the job runs again at its next start".into(),
                );
                let recorded = queue.hand_back(job.id, &report).await;
                progress(report);
                recorded
            }
            Err(error) => Err(error),
        },
        Err(error) => {
            tracing::warn!(job = job.id.0, %error, "job failed");
            let message = error.to_string();
            let report = terminal(&job, JobPhase::Failed, message.clone());
            let recorded = finish(&queue, &report, queue.fail(job.id, &message)).await;
            progress(report);
            recorded
        }
    };
    if let Err(error) = recorded {
        tracing::error!(job = job.id.0, %error, "cannot record how the job ended");
    }
    handle
        .shared
        .running
        .lock()
        .expect("the job map is not poisoned")
        .remove(&job.id);
}

/// Keeps `report` as the job's latest progress, then runs `change` (which
/// ends the job: later progress is not kept).
async fn finish(
    queue: &JobQueue,
    report: &JobProgress,
    change: impl Future<Output = Result<(), QueueError>>,
) -> Result<(), QueueError> {
    queue.record_progress(report.job, report).await?;
    change.await
}

fn terminal(job: &Job, phase: JobPhase, message: String) -> JobProgress {
    JobProgress {
        job: job.id,
        cell: job.spec.cell.clone(),
        task: job.spec.task.clone(),
        phase,
        fraction: if phase == JobPhase::Queued { 0.0 } else { 1.0 },
        pca_seconds: None,
        epoch: None,
        residual: None,
        eta_seconds: None,
        message: Some(message),
    }
}

/// Writes each new latest report of a job until its sender is dropped.
async fn keep_latest_progress(
    queue: JobQueue,
    job: JobId,
    mut latest: watch::Receiver<Option<JobProgress>>,
) {
    while latest.changed().await.is_ok() {
        let report = latest.borrow_and_update().clone();
        if let Some(report) = report
            && let Err(error) = queue.record_progress(job, &report).await
        {
            tracing::warn!(job = job.0, %error, "cannot keep the job's progress");
        }
    }
}

#[cfg(test)]
mod tests;
