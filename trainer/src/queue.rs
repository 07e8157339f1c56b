//! The persistent training job queue, shared by every cell.
//!
//! Jobs live in the `jobs` table of the trainer's database (migration
//! `0002_jobs.sql`), beside the demonstrations, so a queued job survives
//! any restart and a job that was running when the trainer died is found
//! again at the next start ([`JobQueue::requeue_interrupted`]).
//!
//! **Fairness rule.** [`JobQueue::claim_next`] starts, among the queued
//! jobs, one of the cell whose latest job start is the oldest (a cell that
//! never had a job started comes first), and within that cell the job
//! submitted first. Cells are therefore served round robin by their last
//! start: a cell that queues many jobs gets one start per round, and a cell
//! that queues one job later waits for at most one job of every other cell.
//! Ties (cells that never started a job) go to the oldest queued job.
//!
//! Every state change is one SQL statement guarded by the state it expects
//! (`... WHERE state = 'running'`), so claiming, cancelling and finishing
//! cannot interleave into an impossible state even with several callers.

mod publication;

pub use publication::{MAX_PUBLISH_REFUSALS, PublishAttempt};

use crate::store::now_unix_ms;
use sqlx::Row;
use sqlx::sqlite::{SqlitePool, SqliteRow};
use vtp_proto::ids::CellId;
use vtp_proto::jobs::{
    JobId, JobProgress, JobResult, JobSpec, JobSpecError, JobState, JobStatus, UnknownJobState,
};
use vtp_proto::wire::{self, WireError, WireMessage};

/// Starts after which a job that was running whenever the trainer died is
/// failed instead of queued again (it may be what kills the trainer).
pub const MAX_ATTEMPTS: u32 = 3;

/// Why the queue could not do something.
#[derive(Debug, thiserror::Error)]
pub enum QueueError {
    #[error("job queue database: {0}")]
    Database(#[from] sqlx::Error),
    #[error("job spec refused: {0}")]
    InvalidSpec(#[from] JobSpecError),
    #[error("{0} does not exist")]
    NoSuchJob(JobId),
    #[error("{job} is {state}, not running")]
    NotRunning { job: JobId, state: JobState },
    #[error("{job}: the stored {what} does not read back: {reason}")]
    Corrupt {
        job: JobId,
        what: &'static str,
        reason: String,
    },
}

/// A job claimed to run.
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    /// Its number, given at submission and never reused.
    pub id: JobId,
    /// What to train.
    pub spec: JobSpec,
    /// Starts so far, this one included.
    pub attempts: u32,
    /// Who submitted it, for logs.
    pub submitted_by: String,
}

/// What a cancel request did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CancelOutcome {
    /// The job was queued and is now cancelled.
    Cancelled,
    /// The job is running; it is flagged and its scheduler stops it.
    Stopping,
    /// The job had already finished in this state; nothing changed.
    AlreadyFinished(JobState),
}

impl CancelOutcome {
    /// Why the request was refused, if it was.
    pub fn refusal(&self, job: JobId) -> Option<String> {
        match self {
            CancelOutcome::AlreadyFinished(state) => Some(format!(
                "{job} has already {state}; there is nothing to cancel"
            )),
            CancelOutcome::Cancelled | CancelOutcome::Stopping => None,
        }
    }
}

/// What [`JobQueue::requeue_interrupted`] found.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct InterruptedJobs {
    /// Queued again, to run from the start.
    pub requeued: Vec<JobId>,
    /// Failed: they had used up [`MAX_ATTEMPTS`].
    pub failed: Vec<JobId>,
    /// Cancelled: someone had asked for it before the trainer stopped.
    pub cancelled: Vec<JobId>,
}

/// The job queue over the trainer's database. Cheap to clone.
#[derive(Clone, Debug)]
pub struct JobQueue {
    /// The store's pool (the same database as the demonstrations).
    pool: SqlitePool,
    /// A job that succeeds is marked for publication into the registry in
    /// the statement that records its success, so a crash cannot lose the
    /// publication (see [`crate::publish`]).
    mark_for_publication: bool,
}

const STATUS_COLUMNS: &str = "id, spec, state, submitted_by, submitted_unix_ms, started_unix_ms,
    finished_unix_ms, attempts, cancel_requested_by, error, result, progress,
    publication, publish_attempts, publish_error, published_model, published_version";

impl JobQueue {
    /// The queue in the database of `pool` (schema from the store's
    /// migrations).
    pub fn new(pool: SqlitePool) -> JobQueue {
        JobQueue {
            pool,
            mark_for_publication: false,
        }
    }

    /// The same queue, marking every job that succeeds from now on for
    /// publication into the registry.
    pub fn marking_for_publication(mut self, mark: bool) -> JobQueue {
        self.mark_for_publication = mark;
        self
    }

    /// The database, for the publication statements.
    pub(crate) fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// Queues a job; refuses a spec that cannot run.
    pub async fn submit(&self, spec: &JobSpec, requested_by: &str) -> Result<JobId, QueueError> {
        spec.validate()?;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO jobs (cell, task, spec, state, submitted_by, submitted_unix_ms)
             VALUES (?, ?, ?, 'queued', ?, ?) RETURNING id",
        )
        .bind(spec.cell.as_str())
        .bind(spec.task.as_str())
        .bind(wire::encode(spec))
        .bind(requested_by)
        .bind(now_unix_ms())
        .fetch_one(&self.pool)
        .await?;
        Ok(JobId(id as u64))
    }

    /// Marks the next job (see the fairness rule in the module docs)
    /// running and returns it, unless `max_running` jobs already run or
    /// none is queued. One statement: two claimers never get the same job
    /// nor exceed `max_running` together.
    pub async fn claim_next(&self, max_running: usize) -> Result<Option<Job>, QueueError> {
        let row = sqlx::query(
            "UPDATE jobs SET state = 'running', attempts = attempts + 1, started_unix_ms = ?1,
                 start_sequence = (SELECT COALESCE(MAX(start_sequence), 0) + 1 FROM jobs),
                 progress = NULL
             WHERE id = (
                 SELECT queued.id FROM jobs AS queued
                 WHERE queued.state = 'queued'
                   AND (SELECT COUNT(*) FROM jobs WHERE state = 'running') < ?2
                 ORDER BY (SELECT MAX(started.start_sequence) FROM jobs AS started
                           WHERE started.cell = queued.cell) ASC NULLS FIRST,
                          queued.id ASC
                 LIMIT 1)
             RETURNING id, spec, attempts, submitted_by",
        )
        .bind(now_unix_ms())
        .bind(max_running as i64)
        .fetch_optional(&self.pool)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let id = JobId(row.get::<i64, _>(0) as u64);
        Ok(Some(Job {
            id,
            spec: decode_blob(id, "spec", &row.get::<Vec<u8>, _>(1))?,
            attempts: row.get::<i64, _>(2) as u32,
            submitted_by: row.get(3),
        }))
    }

    /// Keeps `progress` as the running job's latest (shown by
    /// [`JobQueue::status`], also after a restart). Ignored for a job that
    /// is no longer running, so a late report cannot overwrite the end.
    pub async fn record_progress(
        &self,
        job: JobId,
        progress: &JobProgress,
    ) -> Result<(), QueueError> {
        sqlx::query("UPDATE jobs SET progress = ? WHERE id = ? AND state = 'running'")
            .bind(wire::encode(progress))
            .bind(job.0 as i64)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The running job finished with a model (marked for publication if
    /// the queue marks them).
    pub async fn succeed(&self, job: JobId, result: &JobResult) -> Result<(), QueueError> {
        let done = sqlx::query(
            "UPDATE jobs SET state = 'succeeded', finished_unix_ms = ?, result = ?, error = NULL,
                 publication = CASE WHEN ? THEN 'pending' END
             WHERE id = ? AND state = 'running'",
        )
        .bind(now_unix_ms())
        .bind(wire::encode(result))
        .bind(self.mark_for_publication)
        .bind(job.0 as i64)
        .execute(&self.pool)
        .await?;
        self.expect_changed(job, done.rows_affected()).await
    }

    /// The running job finished without a model, for this reason.
    pub async fn fail(&self, job: JobId, error: &str) -> Result<(), QueueError> {
        let done = sqlx::query(
            "UPDATE jobs SET state = 'failed', finished_unix_ms = ?, error = ?
             WHERE id = ? AND state = 'running'",
        )
        .bind(now_unix_ms())
        .bind(error)
        .bind(job.0 as i64)
        .execute(&self.pool)
        .await?;
        self.expect_changed(job, done.rows_affected()).await
    }

    /// The running job stopped because someone cancelled it.
    pub async fn finish_cancelled(&self, job: JobId) -> Result<(), QueueError> {
        let done = sqlx::query(
            "UPDATE jobs SET state = 'cancelled', finished_unix_ms = ?
             WHERE id = ? AND state = 'running'",
        )
        .bind(now_unix_ms())
        .bind(job.0 as i64)
        .execute(&self.pool)
        .await?;
        self.expect_changed(job, done.rows_affected()).await
    }

    /// The running job was stopped by a graceful shutdown: queued again, and
    /// this start does not count towards [`MAX_ATTEMPTS`]. `progress` (a
    /// [`vtp_proto::jobs::JobPhase::Queued`] report) is kept as its latest.
    pub async fn hand_back(&self, job: JobId, progress: &JobProgress) -> Result<(), QueueError> {
        let done = sqlx::query(
            "UPDATE jobs SET state = 'queued', attempts = MAX(attempts - 1, 0), progress = ?
             WHERE id = ? AND state = 'running'",
        )
        .bind(wire::encode(progress))
        .bind(job.0 as i64)
        .execute(&self.pool)
        .await?;
        self.expect_changed(job, done.rows_affected()).await
    }

    /// Cancels a queued job at once; flags a running one (the scheduler
    /// stops it, see [`JobQueue::cancel_requested`]); refuses, without a
    /// change, a job that has finished.
    pub async fn cancel(
        &self,
        job: JobId,
        requested_by: &str,
    ) -> Result<CancelOutcome, QueueError> {
        // A job can move between the statements (claimed, handed back):
        // each is guarded by the state it expects, so retrying finds it.
        for _ in 0..3 {
            let queued = sqlx::query(
                "UPDATE jobs SET state = 'cancelled', cancel_requested_by = ?, finished_unix_ms = ?
                 WHERE id = ? AND state = 'queued'",
            )
            .bind(requested_by)
            .bind(now_unix_ms())
            .bind(job.0 as i64)
            .execute(&self.pool)
            .await?;
            if queued.rows_affected() == 1 {
                return Ok(CancelOutcome::Cancelled);
            }
            let running = sqlx::query(
                "UPDATE jobs SET cancel_requested_by = COALESCE(cancel_requested_by, ?)
                 WHERE id = ? AND state = 'running'",
            )
            .bind(requested_by)
            .bind(job.0 as i64)
            .execute(&self.pool)
            .await?;
            if running.rows_affected() == 1 {
                return Ok(CancelOutcome::Stopping);
            }
            let state = self.state(job).await?;
            if state.is_finished() {
                return Ok(CancelOutcome::AlreadyFinished(state));
            }
        }
        // Three state changes within one request: report it as running.
        Ok(CancelOutcome::Stopping)
    }

    /// Who asked to cancel this job, if anyone has.
    pub async fn cancel_requested(&self, job: JobId) -> Result<Option<String>, QueueError> {
        let row = sqlx::query("SELECT cancel_requested_by FROM jobs WHERE id = ?")
            .bind(job.0 as i64)
            .fetch_optional(&self.pool)
            .await?
            .ok_or(QueueError::NoSuchJob(job))?;
        Ok(row.get(0))
    }

    /// Running jobs that someone asked to cancel.
    pub async fn running_with_cancel_requested(&self) -> Result<Vec<JobId>, QueueError> {
        let ids: Vec<i64> = sqlx::query_scalar(
            "SELECT id FROM jobs WHERE state = 'running' AND cancel_requested_by IS NOT NULL
             ORDER BY id",
        )
        .fetch_all(&self.pool)
        .await?;
        Ok(ids.into_iter().map(|id| JobId(id as u64)).collect())
    }

    /// At startup, before anything is claimed: every job still marked
    /// running was interrupted by the trainer stopping without handing it
    /// back. It is queued again, unless it already used [`MAX_ATTEMPTS`]
    /// starts (failed, with the reason) or someone had asked to cancel it
    /// (cancelled). Attempts are kept.
    pub async fn requeue_interrupted(&self) -> Result<InterruptedJobs, QueueError> {
        let mut transaction = self.pool.begin().await?;
        let now = now_unix_ms();
        let ids = |rows: Vec<i64>| rows.into_iter().map(|id| JobId(id as u64)).collect();
        let cancelled: Vec<i64> = sqlx::query_scalar(
            "UPDATE jobs SET state = 'cancelled', finished_unix_ms = ?
             WHERE state = 'running' AND cancel_requested_by IS NOT NULL RETURNING id",
        )
        .bind(now)
        .fetch_all(&mut *transaction)
        .await?;
        let failed: Vec<i64> = sqlx::query_scalar(
            "UPDATE jobs SET state = 'failed', finished_unix_ms = ?1,
                 error = 'the trainer stopped during each of its ' || attempts ||
                         ' attempts; not retried (the job may be what stops the trainer)'
             WHERE state = 'running' AND attempts >= ?2 RETURNING id",
        )
        .bind(now)
        .bind(MAX_ATTEMPTS as i64)
        .fetch_all(&mut *transaction)
        .await?;
        let requeued: Vec<i64> = sqlx::query_scalar(
            "UPDATE jobs SET state = 'queued' WHERE state = 'running' RETURNING id",
        )
        .fetch_all(&mut *transaction)
        .await?;
        transaction.commit().await?;
        let mut interrupted = InterruptedJobs {
            requeued: ids(requeued),
            failed: ids(failed),
            cancelled: ids(cancelled),
        };
        for list in [
            &mut interrupted.requeued,
            &mut interrupted.failed,
            &mut interrupted.cancelled,
        ] {
            list.sort();
        }
        Ok(interrupted)
    }

    /// One job.
    pub async fn status(&self, job: JobId) -> Result<JobStatus, QueueError> {
        let row = sqlx::query(&format!("SELECT {STATUS_COLUMNS} FROM jobs WHERE id = ?"))
            .bind(job.0 as i64)
            .fetch_optional(&self.pool)
            .await?
            .ok_or(QueueError::NoSuchJob(job))?;
        job_status(&row)
    }

    /// Queued and running jobs (and, with `include_finished`, finished
    /// ones too), of one cell or of all, oldest first.
    pub async fn list(
        &self,
        cell: Option<&CellId>,
        include_finished: bool,
    ) -> Result<Vec<JobStatus>, QueueError> {
        let rows = sqlx::query(&format!(
            "SELECT {STATUS_COLUMNS} FROM jobs
             WHERE (?1 IS NULL OR cell = ?1) AND (?2 OR state IN ('queued', 'running'))
             ORDER BY id"
        ))
        .bind(cell.map(|cell| cell.as_str().to_owned()))
        .bind(include_finished)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(job_status).collect()
    }

    async fn state(&self, job: JobId) -> Result<JobState, QueueError> {
        let state: String = sqlx::query_scalar("SELECT state FROM jobs WHERE id = ?")
            .bind(job.0 as i64)
            .fetch_optional(&self.pool)
            .await?
            .ok_or(QueueError::NoSuchJob(job))?;
        parse_state(job, &state)
    }

    async fn expect_changed(&self, job: JobId, rows: u64) -> Result<(), QueueError> {
        if rows == 1 {
            return Ok(());
        }
        let state = self.state(job).await?;
        Err(QueueError::NotRunning { job, state })
    }
}

fn parse_state(job: JobId, state: &str) -> Result<JobState, QueueError> {
    state
        .parse()
        .map_err(|error: UnknownJobState| QueueError::Corrupt {
            job,
            what: "state",
            reason: error.to_string(),
        })
}

fn decode_blob<M: WireMessage>(
    job: JobId,
    what: &'static str,
    bytes: &[u8],
) -> Result<M, QueueError> {
    wire::decode(bytes).map_err(|error: WireError| QueueError::Corrupt {
        job,
        what,
        reason: error.to_string(),
    })
}

fn job_status(row: &SqliteRow) -> Result<JobStatus, QueueError> {
    let id = JobId(row.get::<i64, _>(0) as u64);
    let optional_ms = |index: usize| row.get::<Option<i64>, _>(index).map(|ms| ms as u64);
    Ok(JobStatus {
        id,
        spec: decode_blob(id, "spec", &row.get::<Vec<u8>, _>(1))?,
        state: parse_state(id, &row.get::<String, _>(2))?,
        submitted_by: row.get(3),
        submitted_unix_ms: row.get::<i64, _>(4) as u64,
        started_unix_ms: optional_ms(5),
        finished_unix_ms: optional_ms(6),
        attempts: row.get::<i64, _>(7) as u32,
        cancel_requested_by: row.get(8),
        error: row.get(9),
        result: row
            .get::<Option<Vec<u8>>, _>(10)
            .map(|bytes| decode_blob(id, "result", &bytes))
            .transpose()?,
        progress: row
            .get::<Option<Vec<u8>>, _>(11)
            .map(|bytes| decode_blob(id, "progress", &bytes))
            .transpose()?,
        publication: publication::from_row(id, row, 12)?,
    })
}

#[cfg(test)]
mod tests;
