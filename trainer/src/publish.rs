//! Publishing finished models into the registry, for a trainer started with
//! `publish` ([`crate::service::TrainerConfig::publish`]).
//!
//! A job that succeeds is marked `pending` in the statement that records
//! its success ([`JobQueue::succeed`]); from then on the database is the
//! publisher's queue, so a crash, a restart or a registry that is not
//! there loses nothing. The publisher is one task beside the scheduler
//! (which never waits for it): for each pending job, oldest first, it
//! uploads the artifact with [`RegistryClient`] and registers it as the
//! next version of the model named after the job's task, with the job's
//! [`Lineage`] and `created_by` = who submitted the job; then records the
//! version in the job's row ([`JobQueue::record_publish_attempt`]).
//!
//! **Retry rule.** An unreachable registry (no answer, a Zenoh error, an
//! answer that does not decode) stops the round: every pending job is
//! tried again after [`PUBLISH_RETRY_FIRST`], doubling up to
//! [`PUBLISH_RETRY_MAX`], without limit, and at once when the registry's
//! liveliness token appears or another job succeeds. A refusal counts
//! towards [`MAX_PUBLISH_REFUSALS`] (retried on the same schedule), after
//! which the job's publication is `refused` (shown by `vtp jobs`; `vtp
//! register --job` still works). A round that leaves nothing pending
//! resets the wait to [`PUBLISH_RETRY_FIRST`].
//! Wake-ups are a [`Notify`]: they coalesce, so nothing queues in memory.
//!
//! **Exactly one version per job.** An answer lost after the registry
//! registered would make a retry register the model twice; so before
//! uploading, the publisher looks for a version of the model with this
//! job's number and artifact hash and adopts it if there is one.
//!
//! The model's name is the task's (the same grammar): the registry keeps
//! one task per model, and `vtp rollout push@N` sends the latest fit of
//! the task to the cells that perform it; each version's lineage names the
//! cell it was fitted on. A fleet whose cells need models of their own
//! gives their tasks their own names.

use crate::queue::{JobQueue, MAX_PUBLISH_REFUSALS, PublishAttempt, QueueError};
use crate::runner;
use crate::store::Store;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{Notify, watch};
use tokio_util::sync::CancellationToken;
use vtp_proto::ids::ModelName;
use vtp_proto::jobs::{JobStatus, Publication};
use vtp_proto::registry::{Lineage, LineageCorrection, ModelVersion};
use vtp_registry::client::{ClientError, RegistryClient};

/// First wait before trying an unreachable registry again.
pub const PUBLISH_RETRY_FIRST: Duration = Duration::from_secs(1);
/// Longest wait between two tries of an unreachable registry.
pub const PUBLISH_RETRY_MAX: Duration = Duration::from_secs(60);

/// Version of the software that trained, for the lineage.
pub const TRAINER_VERSION: &str = env!("CARGO_PKG_VERSION");

/// How a round over the pending jobs ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Round {
    /// Nothing is left pending (registered, or refused for good).
    Done,
    /// Something is left pending: the registry was not reached (the rest
    /// of the round waits too), or refused a job fewer than
    /// [`MAX_PUBLISH_REFUSALS`] times.
    Again,
}

/// The publisher task's inputs.
pub struct Publisher {
    /// Where the artifacts are.
    pub store: Store,
    /// The jobs' rows.
    pub queue: JobQueue,
    /// The registry.
    pub registry: RegistryClient,
    /// Raised when a job succeeded or the registry appeared.
    pub wake: Arc<Notify>,
    /// Counts the publications settled since the start: registered, or
    /// refused for good (for tests and the demo: `wait_for` it instead of
    /// polling the jobs).
    pub settled: watch::Sender<u64>,
}

impl Publisher {
    /// Publishes until `shutdown`; see the module docs.
    pub async fn run(self, shutdown: CancellationToken) -> Result<(), QueueError> {
        let mut retry = PUBLISH_RETRY_FIRST;
        loop {
            let round = tokio::select! {
                _ = shutdown.cancelled() => return Ok(()),
                round = self.round() => round,
            };
            let wait = match round {
                Ok(Round::Done) => {
                    retry = PUBLISH_RETRY_FIRST;
                    None
                }
                Ok(Round::Again) => {
                    let wait = retry;
                    retry = (retry * 2).min(PUBLISH_RETRY_MAX);
                    Some(wait)
                }
                Err(error) => {
                    // The database: the rows stay pending; look again later.
                    tracing::error!(%error, "publication: reading or recording jobs");
                    Some(PUBLISH_RETRY_MAX)
                }
            };
            tokio::select! {
                _ = shutdown.cancelled() => return Ok(()),
                _ = self.wake.notified() => {}
                _ = tokio::time::sleep(wait.unwrap_or(PUBLISH_RETRY_MAX)), if wait.is_some() => {}
            }
        }
    }

    /// Offers every pending job once, oldest first, until the registry is
    /// found unreachable.
    async fn round(&self) -> Result<Round, QueueError> {
        let mut round = Round::Done;
        for job in self.queue.pending_publications().await? {
            let status = self.queue.status(job).await?;
            let attempt = self.attempt(&status).await;
            let unreachable = matches!(attempt, PublishAttempt::Unreachable(_));
            let after = self.queue.record_publish_attempt(job, &attempt).await?;
            match (&attempt, &after) {
                (PublishAttempt::Registered(version), _) => {
                    tracing::info!(job = job.0, %version, "model registered");
                    self.settled.send_modify(|count| *count += 1);
                }
                (PublishAttempt::Unreachable(error), _) => {
                    tracing::info!(job = job.0, %error, "registry not reached; publication retried");
                }
                (PublishAttempt::Refused(reason), Some(Publication::Refused { .. })) => {
                    tracing::warn!(job = job.0, %reason, "the registry refused the model {MAX_PUBLISH_REFUSALS} times; not offered again");
                    self.settled.send_modify(|count| *count += 1);
                }
                (PublishAttempt::Refused(reason), _) => {
                    tracing::warn!(job = job.0, %reason, "the registry refused the model; offered again");
                    round = Round::Again;
                }
            }
            if unreachable {
                return Ok(Round::Again);
            }
        }
        Ok(round)
    }

    /// One attempt at `status`'s model.
    async fn attempt(&self, status: &JobStatus) -> PublishAttempt {
        let Some(result) = &status.result else {
            return PublishAttempt::Refused(format!("{} has no model", status.id));
        };
        let name = model_name(status);
        match self.already_registered(&name, status).await {
            Ok(Some(version)) => return PublishAttempt::Registered(version),
            Ok(None) => {}
            Err(error) => return classify(error),
        }
        let path = runner::artifact_path(&self.store, result);
        let bytes = match tokio::fs::read(&path).await {
            Ok(bytes) => bytes,
            Err(error) => {
                return PublishAttempt::Refused(format!(
                    "the artifact {} cannot be read: {error}",
                    path.display()
                ));
            }
        };
        // The corrections among the episodes fitted, named with what they
        // corrected, so the version's lineage says which failures it
        // learned from.
        let corrections = match self.store.episodes(Some(&status.spec.cell)).await {
            Ok(stored) => stored
                .into_iter()
                .filter(|episode| result.episodes.contains(&episode.episode))
                .filter_map(|episode| {
                    Some(LineageCorrection {
                        episode: episode.episode,
                        corrects: episode.corrects?,
                    })
                })
                .collect(),
            Err(error) => {
                return PublishAttempt::Refused(format!(
                    "the store's episodes cannot be read: {error}"
                ));
            }
        };
        let lineage = Lineage {
            cell: status.spec.cell.clone(),
            task: status.spec.task.clone(),
            episodes: result.episodes.clone(),
            job: Some(status.id),
            parameters: Some(status.spec.clone()),
            metrics: Some(result.into()),
            trainer_version: TRAINER_VERSION.into(),
            corrections,
        };
        match self
            .registry
            .register(
                &name,
                &status.spec.task,
                &bytes,
                &lineage,
                &status.submitted_by,
                |_, _| {},
            )
            .await
        {
            Ok(info) => PublishAttempt::Registered(info.model),
            Err(error) => classify(error),
        }
    }

    /// The version of `name` this job registered before, if one exists
    /// (an earlier attempt whose answer was lost).
    async fn already_registered(
        &self,
        name: &ModelName,
        status: &JobStatus,
    ) -> Result<Option<ModelVersion>, ClientError> {
        let hash = status.result.as_ref().map(|result| result.model_hash);
        let models = self.registry.models().await?;
        if !models.iter().any(|model| &model.name == name) {
            return Ok(None);
        }
        Ok(self
            .registry
            .versions(name)
            .await?
            .into_iter()
            .find(|info| info.lineage.job == Some(status.id) && Some(info.artifact_hash) == hash)
            .map(|info| info.model))
    }
}

/// The model a job's artifact is published under: its task's name.
pub fn model_name(status: &JobStatus) -> ModelName {
    status
        .spec
        .task
        .as_str()
        .parse()
        .expect("task IDs and model names share one grammar")
}

fn classify(error: ClientError) -> PublishAttempt {
    match error {
        // A signature that could not be made (no randomness) is tried
        // again like an unreachable registry: nothing was sent.
        ClientError::NoAnswer(_)
        | ClientError::Zenoh(_)
        | ClientError::Signing(_)
        | ClientError::Decode(_)
        | ClientError::Unexpected(_) => PublishAttempt::Unreachable(error.to_string()),
        ClientError::Refused(_)
        | ClientError::ArtifactMismatch { .. }
        | ClientError::NoSuchVersion(_)
        | ClientError::Untrusted(_) => PublishAttempt::Refused(error.to_string()),
    }
}
