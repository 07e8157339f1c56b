//! The trainer service: what `vtp trainer` runs on the back-end PC, shared
//! by every cell of a fleet.
//!
//! - stores the demonstrations cells stream to it ([`crate::ingest`]);
//! - runs training jobs from the persistent queue ([`crate::scheduler`]),
//!   answering [`JobRequest`]s on its jobs queryable and publishing each
//!   job's [`JobProgress`];
//! - queues a job by itself when a new demonstration completes for a cell
//!   and task that opted in (`auto_train`);
//! - with `publish`, registers every model a job produces in the registry
//!   of the same namespace ([`crate::publish`]), beside the scheduler;
//! - declares its presence with a liveliness token;
//! - holds its data directory's lock: a second trainer on it is refused.
//!
//! Progress comes from fitting threads, which must never wait on the
//! network: it goes through a queue of [`PROGRESS_QUEUE`]; when full, the
//! report is dropped (the next one supersedes it, and the final state is
//! in the database).

use crate::ingest::{COMPLETED_QUEUE, CompletedEpisode, Ingest, IngestError, IngestStats};
use crate::publish::Publisher;
use crate::queue::{JobQueue, QueueError};
use crate::runner;
use crate::scheduler::{Scheduler, SchedulerConfig, SchedulerError, SchedulerHandle};
use crate::store::{Store, StoreError};
use std::path::PathBuf;
use std::sync::Arc;
use tokio::sync::{Notify, mpsc, watch};
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;
use vtp_auth::{Action, Admitted, Gate, Verifier};
use vtp_bus::datadir::DataDirLock;
use vtp_bus::serve::Request;
use vtp_bus::{DecodeErrors, payload};
use vtp_proto::ids::{CellId, TaskId};
use vtp_proto::jobs::{
    JobId, JobPhase, JobProgress, JobRequest, JobResponse, JobSpec, JobState, JobStatus,
    MAX_ARTIFACT_CHUNK,
};
use vtp_proto::keys::Keys;
use vtp_registry::client::RegistryClient;
use zenoh::Session;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

/// Progress reports waiting to be published; see the module comment.
pub const PROGRESS_QUEUE: usize = 256;
/// Who the automatic retraining policy says asked.
pub const AUTO_TRAIN_REQUESTER: &str = "auto-train";

/// How the trainer runs.
#[derive(Clone, Debug)]
pub struct TrainerConfig {
    /// Data directory: database, demonstrations, models.
    pub data: PathBuf,
    /// Keys of the fleet's namespace.
    pub keys: Keys,
    /// Jobs and concurrency.
    pub scheduler: SchedulerConfig,
    /// (cell, task) pairs retrained automatically, with the paper's
    /// parameters, whenever a new demonstration of theirs completes.
    pub auto_train: Vec<(CellId, TaskId)>,
    /// Register every model a job produces from now on in the registry of
    /// this namespace, as the next version of the model named after the
    /// job's task ([`crate::publish`]); retried until the registry answers.
    pub publish: bool,
    /// The fleet authority's public key: job submissions and cancellations
    /// must then be signed by an operator. `None`: no authority (one
    /// machine, loopback only): names are taken as claimed.
    pub authority: Option<[u8; vtp_proto::auth::PUBLIC_KEY_LEN]>,
    /// Who the trainer is: it signs its registrations with this (a
    /// registry with an authority takes them only from a trainer's key).
    pub identity: Option<Arc<vtp_auth::Identity>>,
}

/// Why the trainer stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Ingest(#[from] IngestError),
    #[error(transparent)]
    Scheduler(#[from] SchedulerError),
    #[error("publishing models: {0}")]
    Publish(#[from] QueueError),
    #[error("trainer data directory: {0}")]
    DataDir(#[from] vtp_bus::datadir::DataDirError),
    #[error("Zenoh: {0}")]
    Zenoh(String),
    #[error("--identity: {0}")]
    Authority(String),
}

fn zenoh_error(error: impl std::fmt::Display) -> ServiceError {
    ServiceError::Zenoh(error.to_string())
}

/// A started trainer, for callers that want its counters (the demo, tests).
pub struct Trainer {
    /// Held until the trainer is dropped: its restart logic (requeue the
    /// jobs that were running) is right only for the one process on the
    /// directory.
    _lock: DataDirLock,
    /// The demonstrations' subscribers and workers.
    ingest: Ingest,
    /// Database and files, closed when the trainer stops.
    store: Store,
    /// Submits and cancels, for in-process callers.
    scheduler: SchedulerHandle,
    /// Scheduler, progress publisher, auto-training, jobs queryable and,
    /// with `publish`, the publisher: waited for at the stop.
    tasks: JoinSet<Result<(), ServiceError>>,
    /// Job requests that did not decode.
    request_errors: Arc<DecodeErrors>,
    /// Publications settled (registered or refused for good) since the
    /// start; stays 0 without `publish`.
    settled: watch::Receiver<u64>,
    /// Kept alive while publishing: the registry's liveliness wakes the
    /// publisher.
    _registry_presence: Option<zenoh::pubsub::Subscriber<()>>,
    /// Kept alive while serving: our presence.
    _alive: zenoh::liveliness::LivelinessToken,
}

impl Trainer {
    /// Opens the store and starts serving.
    pub async fn start(
        config: &TrainerConfig,
        session: Session,
        shutdown: CancellationToken,
    ) -> Result<Trainer, ServiceError> {
        let lock = DataDirLock::acquire(&config.data, "vtp trainer")?;
        let store = Store::open(&config.data).await?;
        let (completed_tx, completed_rx) = mpsc::channel(COMPLETED_QUEUE);
        let ingest = Ingest::start_notifying(
            store.clone(),
            session.clone(),
            config.keys.clone(),
            shutdown.clone(),
            Some(completed_tx),
        )
        .await?;

        let (progress_tx, progress_rx) = mpsc::channel::<JobProgress>(PROGRESS_QUEUE);
        let queue = JobQueue::new(store.pool().clone()).marking_for_publication(config.publish);
        let scheduler = Scheduler::with_queue(store.clone(), config.scheduler.clone(), queue);
        let handle = scheduler.handle();
        let mut tasks = JoinSet::new();
        // Raised when a job succeeded (its row is pending by then: the end
        // is reported after it is recorded) or the registry appeared.
        let publish_wake = Arc::new(Notify::new());
        let (settled_tx, settled) = watch::channel(0u64);
        tasks.spawn({
            let shutdown = shutdown.clone();
            let publish_wake = publish_wake.clone();
            let sink = Arc::new(move |progress: JobProgress| {
                if progress.phase == JobPhase::Done {
                    publish_wake.notify_one();
                }
                let _ = progress_tx.try_send(progress);
            });
            async move { Ok(scheduler.run(sink, shutdown).await?) }
        });
        tasks.spawn(publish_progress(
            session.clone(),
            config.keys.clone(),
            progress_rx,
        ));
        tasks.spawn(auto_train(
            store.clone(),
            handle.clone(),
            config.auto_train.clone(),
            completed_rx,
            shutdown.clone(),
        ));
        let request_errors = Arc::new(DecodeErrors::default());
        let queryable = session
            .declare_queryable(config.keys.jobs())
            .await
            .map_err(zenoh_error)?;
        let gate = match &config.authority {
            Some(key) => {
                tracing::info!("signed job requests required (fleet authority pinned)");
                let revocations = vtp_auth::Revocations::default();
                if let Some(identity) = &config.identity {
                    let watching = vtp_bus::revocations::watch(
                        identity,
                        revocations.clone(),
                        "trainer",
                        Some(vtp_bus::revocations::FleetSource {
                            session: session.clone(),
                            keys: config.keys.clone(),
                        }),
                        shutdown.clone(),
                    );
                    tasks.spawn(async move {
                        watching.await;
                        Ok(())
                    });
                }
                Gate::fleet(
                    Verifier::new(key, config.keys.namespace())
                        .map_err(|error| ServiceError::Authority(error.to_string()))?
                        .with_revocations(revocations),
                )
            }
            None => {
                tracing::warn!(
                    "no fleet authority (--identity): job requests are taken with the names they claim; use only on one machine"
                );
                Gate::open()
            }
        };
        tasks.spawn(serve_jobs(
            store.clone(),
            queryable,
            handle.clone(),
            (gate, request_errors.clone()),
            (session.clone(), config.keys.clone()),
            shutdown.clone(),
        ));
        let registry_presence = if config.publish {
            let publisher = Publisher {
                store: store.clone(),
                queue: handle.queue().clone(),
                registry: RegistryClient::new(session.clone(), config.keys.clone())
                    .with_identity(config.identity.clone()),
                wake: publish_wake.clone(),
                settled: settled_tx,
            };
            tasks.spawn({
                let shutdown = shutdown.clone();
                async move { Ok(publisher.run(shutdown).await?) }
            });
            // The registry coming (back) online retries at once; history:
            // one already there counts too.
            let subscriber = session
                .liveliness()
                .declare_subscriber(config.keys.registry_alive())
                .history(true)
                .callback(move |sample| {
                    if sample.kind() == SampleKind::Put {
                        publish_wake.notify_one();
                    }
                })
                .await
                .map_err(zenoh_error)?;
            Some(subscriber)
        } else {
            None
        };
        let alive = session
            .liveliness()
            .declare_token(config.keys.trainer_alive())
            .await
            .map_err(zenoh_error)?;
        tracing::info!(data = %config.data.display(), publish = config.publish, "trainer started");
        Ok(Trainer {
            _lock: lock,
            ingest,
            store,
            scheduler: handle,
            tasks,
            request_errors,
            settled,
            _registry_presence: registry_presence,
            _alive: alive,
        })
    }

    /// Ingest counters.
    pub fn ingest_stats(&self) -> &Arc<IngestStats> {
        self.ingest.stats()
    }

    /// Job requests that did not decode.
    pub fn request_errors(&self) -> &DecodeErrors {
        &self.request_errors
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// How many jobs' publications this trainer settled since it started
    /// (registered, or refused for good; with `publish`): `wait_for` it to
    /// follow publication.
    pub fn publications_settled(&self) -> watch::Receiver<u64> {
        self.settled.clone()
    }

    /// Submits and cancels jobs in-process.
    pub fn scheduler(&self) -> &SchedulerHandle {
        &self.scheduler
    }

    /// Waits for everything (stopped by the shutdown token) and closes the
    /// store; running jobs are handed back to the queue.
    pub async fn stopped(mut self) -> Result<(), ServiceError> {
        self.ingest.stopped().await;
        let mut result = Ok(());
        while let Some(outcome) = self.tasks.join_next().await {
            if let Ok(Err(error)) = outcome {
                tracing::error!(%error, "trainer task");
                if result.is_ok() {
                    result = Err(error);
                }
            }
        }
        self.store.close().await;
        tracing::info!("trainer stopped");
        result
    }
}

/// Runs the trainer until `shutdown` is cancelled.
pub async fn run(
    config: TrainerConfig,
    session: Session,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    let trainer = Trainer::start(&config, session, shutdown.clone()).await?;
    shutdown.cancelled().await;
    trainer.stopped().await
}

async fn publish_progress(
    session: Session,
    keys: Keys,
    mut reports: mpsc::Receiver<JobProgress>,
) -> Result<(), ServiceError> {
    // Ends when the scheduler (the only sender) has ended.
    while let Some(progress) = reports.recv().await {
        if let Err(error) = session
            .put(keys.job_progress(progress.job.0), payload(&progress))
            // Progress is superseded by the next report: never hold a queue.
            .congestion_control(CongestionControl::Drop)
            .await
        {
            tracing::warn!(%error, "publishing job progress");
        }
    }
    Ok(())
}

async fn auto_train(
    store: Store,
    scheduler: SchedulerHandle,
    policy: Vec<(CellId, TaskId)>,
    mut completed: mpsc::Receiver<CompletedEpisode>,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    loop {
        let notice = tokio::select! {
            _ = shutdown.cancelled() => return Ok(()),
            notice = completed.recv() => match notice {
                Some(notice) => notice,
                None => return Ok(()),
            },
        };
        let episodes = store.episodes(Some(&notice.cell)).await?;
        let Some(task) = episodes
            .iter()
            .find(|e| e.episode == notice.episode)
            .and_then(|e| e.task.clone())
        else {
            continue;
        };
        if !policy.contains(&(notice.cell.clone(), task.clone())) {
            continue;
        }
        match scheduler.queue().list(Some(&notice.cell), false).await {
            Ok(jobs) if retraining_already_queued(&jobs, &task) => {
                tracing::info!(cell = %notice.cell, %task, episode = notice.episode, "a queued retraining will fit this episode too");
                continue;
            }
            Ok(_) => {}
            // Not knowing, retrain: a redundant job costs time, a missing
            // one the episode.
            Err(error) => tracing::warn!(%error, "reading the job queue before retraining"),
        }
        let spec = JobSpec::paper(notice.cell.clone(), task.clone());
        match scheduler.submit(&spec, AUTO_TRAIN_REQUESTER).await {
            Ok(job) => {
                tracing::info!(cell = %notice.cell, %task, job = job.0, "retraining after a new demonstration")
            }
            Err(error) => {
                tracing::warn!(cell = %notice.cell, %error, "automatic retraining not queued")
            }
        }
    }
}

/// Whether `jobs` (a cell's queued and running jobs) hold an automatic
/// retraining of `task` that has not started: it reads the cell's complete
/// episodes when it starts, so an episode completed now is fitted by it,
/// and a second job would fit the same episodes again. (Episodes that
/// complete in a burst, as when a cell comes back online, make one job.)
fn retraining_already_queued(jobs: &[JobStatus], task: &TaskId) -> bool {
    jobs.iter().any(|job| {
        job.state == JobState::Queued
            && job.submitted_by == AUTO_TRAIN_REQUESTER
            && &job.spec.task == task
            && job.spec.episodes.is_none()
    })
}

async fn serve_jobs(
    store: Store,
    queryable: vtp_bus::serve::Requests,
    scheduler: SchedulerHandle,
    (mut gate, errors): (Gate, Arc<DecodeErrors>),
    (session, keys): (Session, Keys),
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    const WHAT: &str = "job request";
    while let Some(Request { query, admitted }) =
        vtp_bus::serve::next_request::<JobRequest>(&queryable, &mut gate, &shutdown).await
    {
        let key = query.key_expr().as_str().to_owned();
        let response = match admitted {
            Ok(Admitted {
                message: mut request,
                signer,
            }) => {
                let action = match &request {
                    JobRequest::Submit { .. } => Some(Action::SubmitJob),
                    JobRequest::Cancel { .. } => Some(Action::CancelJob),
                    _ => None,
                };
                let refusal =
                    action.and_then(|action| gate.authorize(signer.as_ref(), action).err());
                match refusal {
                    Some(refusal) => JobResponse::Refused(vtp_bus::serve::refusal_reply(
                        &errors, WHAT, &key, &refusal,
                    )),
                    None => {
                        // The job's record names the key's holder, never
                        // the name the request claims.
                        if let (
                            Some(signer),
                            JobRequest::Submit { requested_by, .. }
                            | JobRequest::Cancel { requested_by, .. },
                        ) = (&signer, &mut request)
                        {
                            *requested_by = signer.name.to_string();
                        }
                        answer(&store, &scheduler, (&session, &keys), request).await
                    }
                }
            }
            Err(refusal) => {
                JobResponse::Refused(vtp_bus::serve::refusal_reply(&errors, WHAT, &key, &refusal))
            }
        };
        vtp_bus::serve::reply(&query, &response, WHAT).await;
    }
    Ok(())
}

/// The answer to [`JobRequest::Episodes`]: the store's episodes with where
/// each stands, given which cells are online now.
async fn list_episodes(
    store: &Store,
    session: &Session,
    keys: &Keys,
    cell: Option<CellId>,
    limit: u32,
) -> JobResponse {
    let present = match vtp_bus::presence::cells_present(session, keys).await {
        Ok(present) => present,
        Err(error) => {
            return JobResponse::Refused(format!("cannot see which cells are online: {error}"));
        }
    };
    let now = vtp_auth::now_unix_ms();
    match crate::listing::episodes(store, cell.as_ref(), limit, &present, now).await {
        Ok(episodes) => JobResponse::Episodes(episodes),
        Err(error) => JobResponse::Refused(error.to_string()),
    }
}

async fn answer(
    store: &Store,
    scheduler: &SchedulerHandle,
    (session, keys): (&Session, &Keys),
    request: JobRequest,
) -> JobResponse {
    let refused = |error: QueueError| JobResponse::Refused(error.to_string());
    match request {
        JobRequest::Submit { spec, requested_by } => {
            if let Err(error) = spec.validate() {
                return JobResponse::Refused(error.to_string());
            }
            // A job over "every complete demonstration" with none to take
            // would only fail when it starts: refused now, saying so. (A
            // job naming episodes is queued: they may still be arriving.)
            if spec.episodes.is_none() {
                match store.complete_episodes(&spec.cell, &spec.task).await {
                    Ok(complete) if complete.is_empty() => {
                        return JobResponse::Refused(format!(
                            "cell {} has no complete demonstration of task {} in this trainer, so nothing was queued: record one (vtp teach) and stream it (vtp edge); vtp demos lists what the trainer holds",
                            spec.cell, spec.task
                        ));
                    }
                    Ok(_) => {}
                    Err(error) => return JobResponse::Refused(error.to_string()),
                }
            }
            match scheduler.submit(&spec, &requested_by).await {
                Ok(job) => JobResponse::Submitted(job),
                Err(error) => refused(error),
            }
        }
        JobRequest::Status(job) => match scheduler.queue().status(job).await {
            Ok(status) => JobResponse::Status(Box::new(status)),
            Err(error) => refused(error),
        },
        JobRequest::Cancel { job, requested_by } => {
            match scheduler.cancel(job, &requested_by).await {
                Ok(outcome) => match outcome.refusal(job) {
                    Some(reason) => JobResponse::Refused(reason),
                    None => JobResponse::Cancelled(job),
                },
                Err(error) => refused(error),
            }
        }
        JobRequest::List {
            cell,
            include_finished,
        } => match scheduler
            .queue()
            .list(cell.as_ref(), include_finished)
            .await
        {
            Ok(jobs) => JobResponse::List(jobs),
            Err(error) => refused(error),
        },
        JobRequest::Artifact {
            job,
            offset,
            max_bytes,
        } => artifact_chunk(store, scheduler, job, offset, max_bytes).await,
        JobRequest::Episodes { cell, limit } => {
            list_episodes(store, session, keys, cell, limit).await
        }
    }
}

async fn artifact_chunk(
    store: &Store,
    scheduler: &SchedulerHandle,
    job: JobId,
    offset: u64,
    max_bytes: u32,
) -> JobResponse {
    let status = match scheduler.queue().status(job).await {
        Ok(status) => status,
        Err(error) => return JobResponse::Refused(error.to_string()),
    };
    let Some(result) = status.result else {
        return JobResponse::Refused(format!(
            "job {} has no model (it is {})",
            job.0, status.state
        ));
    };
    let path = runner::artifact_path(store, &result);
    let length = max_bytes.min(MAX_ARTIFACT_CHUNK) as usize;
    let read = tokio::task::spawn_blocking(move || -> std::io::Result<(u64, Vec<u8>)> {
        use std::os::unix::fs::FileExt;
        let file = std::fs::File::open(&path)?;
        let total = file.metadata()?.len();
        let length = length.min(total.saturating_sub(offset) as usize);
        let mut bytes = vec![0u8; length];
        file.read_exact_at(&mut bytes, offset)?;
        Ok((total, bytes))
    })
    .await
    .expect("the artifact read does not panic");
    match read {
        Ok((total, bytes)) => JobResponse::ArtifactChunk {
            job,
            offset,
            total,
            bytes,
        },
        Err(error) => JobResponse::Refused(format!("job {}'s artifact: {error}", job.0)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(
        state: JobState,
        submitted_by: &str,
        task: &str,
        episodes: Option<Vec<u64>>,
    ) -> JobStatus {
        let mut spec = JobSpec::paper("cell-1".parse().unwrap(), task.parse().unwrap());
        spec.episodes = episodes;
        JobStatus {
            id: JobId(1),
            spec,
            state,
            submitted_by: submitted_by.into(),
            submitted_unix_ms: 0,
            started_unix_ms: None,
            finished_unix_ms: None,
            attempts: 0,
            cancel_requested_by: None,
            error: None,
            result: None,
            progress: None,
            publication: None,
        }
    }

    #[test]
    fn an_episode_joins_an_automatic_retraining_that_has_not_started() {
        let push: TaskId = "push".parse().unwrap();
        let queued = job(JobState::Queued, AUTO_TRAIN_REQUESTER, "push", None);
        assert!(retraining_already_queued(&[queued], &push));
        // Not when the job runs already (it read its episodes), is an
        // operator's, another task's, or names its episodes.
        for other in [
            job(JobState::Running, AUTO_TRAIN_REQUESTER, "push", None),
            job(JobState::Queued, "ada", "push", None),
            job(JobState::Queued, AUTO_TRAIN_REQUESTER, "stack", None),
            job(
                JobState::Queued,
                AUTO_TRAIN_REQUESTER,
                "push",
                Some(vec![0]),
            ),
        ] {
            assert!(!retraining_already_queued(&[other], &push));
        }
        assert!(!retraining_already_queued(&[], &push));
    }
}
