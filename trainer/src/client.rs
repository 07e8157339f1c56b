//! Talking to a trainer over Zenoh: what `vtp train`, `vtp jobs`, the demo
//! and the tests use.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use vtp_auth::Identity;
use vtp_bus::{AskError, decode};
use vtp_proto::ids::CellId;
use vtp_proto::jobs::{
    EpisodeSummary, JobId, JobPhase, JobProgress, JobRequest, JobResponse, JobSpec, JobStatus,
    MAX_ARTIFACT_CHUNK, Publication,
};
use vtp_proto::keys::Keys;
use vtp_proto::wire::WireError;
use zenoh::Session;

/// How long one request may take.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);
/// Progress reports buffered for a watcher; older ones are dropped when
/// it falls behind (the next report supersedes them).
pub const WATCH_QUEUE: usize = 64;
/// How often [`TrainerClient::wait`] asks for the job's status when no
/// final report came: reports may be dropped; the queue's word is final.
pub const WAIT_POLL_INTERVAL: Duration = Duration::from_secs(1);

/// Why a request failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("no trainer answered: {0}; is `vtp trainer` running and reachable (--connect)?")]
    NoAnswer(vtp_bus::Silence),
    #[error("the trainer refused: {0}")]
    Refused(String),
    #[error("the trainer's answer does not decode: {0}")]
    Decode(#[from] WireError),
    #[error("unexpected answer from the trainer: {0}")]
    Unexpected(String),
    #[error("Zenoh: {0}")]
    Zenoh(String),
    #[error("the request could not be signed (no randomness for its nonce): {0}")]
    Signing(String),
    #[error("writing the model: {0}")]
    Write(String),
}

/// An answer that does not fit the request, named by its kind (never
/// dumped: it may be a large artifact chunk).
fn unexpected(response: &JobResponse) -> ClientError {
    ClientError::Unexpected(format!("{} instead of what was asked", response.kind()))
}

/// What [`TrainerClient::follow`] tells its caller on the way.
#[derive(Debug)]
pub enum WaitNotice<'a> {
    /// A progress report of the job.
    Progress(&'a JobProgress),
    /// The trainer stopped answering (said once, until it answers again).
    Unreachable(&'a ClientError),
    /// The trainer answers again.
    Back,
}

/// A trainer, reached through a session.
#[derive(Clone)]
pub struct TrainerClient {
    /// The session requests go out on.
    session: Session,
    /// Where the trainer's queryable is.
    keys: Keys,
    /// Signs requests that change state; without it they go unsigned (a
    /// trainer with a fleet authority refuses them).
    identity: Option<Arc<Identity>>,
}

impl TrainerClient {
    /// A client of the trainer in `keys`' namespace.
    pub fn new(session: Session, keys: Keys) -> TrainerClient {
        TrainerClient {
            session,
            keys,
            identity: None,
        }
    }

    /// The same, signing what changes state as `identity`.
    pub fn with_identity(mut self, identity: Option<Arc<Identity>>) -> TrainerClient {
        self.identity = identity;
        self
    }

    /// One request, one answer; a `Refused` answer is an error.
    pub async fn request(&self, request: &JobRequest) -> Result<JobResponse, ClientError> {
        let key = self.keys.jobs();
        let bytes = Identity::encode_for(
            self.identity.as_deref(),
            request,
            request.changes_state(),
            self.keys.namespace(),
        )
        .map_err(|error| ClientError::Signing(error.to_string()))?;
        match vtp_bus::ask_bytes(&self.session, &key, bytes, REQUEST_TIMEOUT).await {
            Ok(JobResponse::Refused(reason)) | Err(AskError::ErrorReply(reason)) => {
                Err(ClientError::Refused(reason))
            }
            Ok(response) => Ok(response),
            Err(AskError::NoAnswer(silence)) => Err(ClientError::NoAnswer(silence)),
            Err(AskError::Decode(error)) => Err(ClientError::Decode(error)),
            Err(AskError::Zenoh(error)) => Err(ClientError::Zenoh(error)),
        }
    }

    /// Queues a job.
    pub async fn submit(&self, spec: JobSpec, requested_by: &str) -> Result<JobId, ClientError> {
        match self
            .request(&JobRequest::Submit {
                spec,
                requested_by: requested_by.into(),
            })
            .await?
        {
            JobResponse::Submitted(job) => Ok(job),
            other => Err(unexpected(&other)),
        }
    }

    /// One job's status.
    pub async fn status(&self, job: JobId) -> Result<JobStatus, ClientError> {
        match self.request(&JobRequest::Status(job)).await? {
            JobResponse::Status(status) => Ok(*status),
            other => Err(unexpected(&other)),
        }
    }

    /// Cancels a queued job or stops a running one.
    pub async fn cancel(&self, job: JobId, requested_by: &str) -> Result<(), ClientError> {
        match self
            .request(&JobRequest::Cancel {
                job,
                requested_by: requested_by.into(),
            })
            .await?
        {
            JobResponse::Cancelled(_) => Ok(()),
            other => Err(unexpected(&other)),
        }
    }

    /// The queue.
    pub async fn list(
        &self,
        cell: Option<CellId>,
        include_finished: bool,
    ) -> Result<Vec<JobStatus>, ClientError> {
        match self
            .request(&JobRequest::List {
                cell,
                include_finished,
            })
            .await?
        {
            JobResponse::List(jobs) => Ok(jobs),
            other => Err(unexpected(&other)),
        }
    }

    /// The newest `limit` episodes the trainer holds, of `cell` or of every
    /// cell, newest first, each with where it stands.
    pub async fn episodes(
        &self,
        cell: Option<CellId>,
        limit: u32,
    ) -> Result<Vec<EpisodeSummary>, ClientError> {
        match self.request(&JobRequest::Episodes { cell, limit }).await? {
            JobResponse::Episodes(episodes) => Ok(episodes),
            other => Err(unexpected(&other)),
        }
    }

    /// Progress reports of `job` as the trainer publishes them.
    pub async fn watch(
        &self,
        job: JobId,
    ) -> Result<(mpsc::Receiver<JobProgress>, zenoh::pubsub::Subscriber<()>), ClientError> {
        let (sender, receiver) = mpsc::channel(WATCH_QUEUE);
        let subscriber = self
            .session
            .declare_subscriber(self.keys.job_progress(job.0))
            .callback(move |sample| {
                if let Ok(progress) = decode::<JobProgress>(sample.payload()) {
                    let _ = sender.try_send(progress);
                }
            })
            .await
            .map_err(|e| ClientError::Zenoh(e.to_string()))?;
        Ok((receiver, subscriber))
    }

    /// Waits until `job` has finished and returns its final status;
    /// `on_progress` sees each progress report on the way. See
    /// [`follow`](Self::follow), which this is without the notices.
    pub async fn wait(
        &self,
        job: JobId,
        mut on_progress: impl FnMut(&JobProgress),
    ) -> Result<JobStatus, ClientError> {
        self.follow(job, |notice| {
            if let WaitNotice::Progress(report) = notice {
                on_progress(report);
            }
        })
        .await
    }

    /// Waits until `job` has finished and returns its final status, telling
    /// `on_notice` each progress report and when the trainer stops and
    /// starts answering. A final report (or, failing reports, every
    /// [`WAIT_POLL_INTERVAL`]) makes it ask the queue, whose answer
    /// decides; the status is also asked for at once, so a job that
    /// finished before the call returns without a report.
    ///
    /// A trainer that does not answer (restarting, its link down) is
    /// waited for, however long: the job is in its persistent queue and
    /// runs again after a restart. Only an answer ends the wait: the job's
    /// end, or a refusal (no such job).
    pub async fn follow(
        &self,
        job: JobId,
        mut on_notice: impl FnMut(WaitNotice<'_>),
    ) -> Result<JobStatus, ClientError> {
        let (mut reports, _subscription) = self.watch(job).await?;
        let mut unreachable = false;
        // The first tick is immediate: the status after subscribing.
        let mut poll = tokio::time::interval(WAIT_POLL_INTERVAL);
        poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                Some(report) = reports.recv() => {
                    on_notice(WaitNotice::Progress(&report));
                    if !matches!(report.phase, JobPhase::Done | JobPhase::Failed | JobPhase::Cancelled) {
                        continue;
                    }
                }
                _ = poll.tick() => {}
            }
            let status = match self.status(job).await {
                Ok(status) => status,
                Err(error @ (ClientError::NoAnswer(_) | ClientError::Zenoh(_))) => {
                    if !unreachable {
                        on_notice(WaitNotice::Unreachable(&error));
                        unreachable = true;
                    }
                    continue;
                }
                Err(error) => return Err(error),
            };
            if std::mem::take(&mut unreachable) {
                on_notice(WaitNotice::Back);
            }
            if status.state.is_finished() {
                return Ok(status);
            }
        }
    }

    /// Waits until a finished job's model is registered or refused by the
    /// registry (a trainer that publishes registers it a moment after the
    /// job ends, later if the registry is out of reach), at most `limit`;
    /// `on_pending` sees each new pending state on the way. The status it
    /// ended with, which may still be pending at the limit.
    pub async fn until_published(
        &self,
        job: JobId,
        limit: Duration,
        mut on_pending: impl FnMut(&Publication),
    ) -> Result<JobStatus, ClientError> {
        let deadline = tokio::time::Instant::now() + limit;
        let mut last_seen: Option<Publication> = None;
        loop {
            let status = self.status(job).await?;
            match &status.publication {
                Some(pending @ Publication::Pending { .. }) => {
                    if last_seen.as_ref() != Some(pending) {
                        on_pending(pending);
                        last_seen = Some(pending.clone());
                    }
                }
                _ => return Ok(status),
            }
            if tokio::time::Instant::now() >= deadline {
                return Ok(status);
            }
            tokio::time::sleep(WAIT_POLL_INTERVAL.min(deadline - tokio::time::Instant::now()))
                .await;
        }
    }

    /// Fetches a finished job's model artifact in chunks and writes it to
    /// `out` atomically; `on_chunk(done, total)` after each chunk. Returns
    /// the artifact's bytes written.
    pub async fn download(
        &self,
        job: JobId,
        out: &Path,
        mut on_chunk: impl FnMut(u64, u64),
    ) -> Result<u64, ClientError> {
        let mut artifact = Vec::new();
        loop {
            let response = self
                .request(&JobRequest::Artifact {
                    job,
                    offset: artifact.len() as u64,
                    max_bytes: MAX_ARTIFACT_CHUNK,
                })
                .await?;
            let JobResponse::ArtifactChunk {
                offset,
                total,
                bytes,
                ..
            } = response
            else {
                return Err(unexpected(&response));
            };
            if offset != artifact.len() as u64 || (bytes.is_empty() && offset < total) {
                return Err(ClientError::Unexpected(format!(
                    "artifact chunk at {offset} of {total} with {} bytes",
                    bytes.len()
                )));
            }
            artifact.extend_from_slice(&bytes);
            on_chunk(artifact.len() as u64, total);
            if artifact.len() as u64 >= total {
                break;
            }
        }
        let size = artifact.len() as u64;
        let out = out.to_owned();
        tokio::task::spawn_blocking(move || {
            crate::runner::write_atomically(&out, &artifact)
                .map_err(|error| ClientError::Write(error.to_string()))
        })
        .await
        .expect("the artifact write does not panic")?;
        Ok(size)
    }
}
