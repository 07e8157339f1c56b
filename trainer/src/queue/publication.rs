//! The job queue's publication columns (migration `0003_publication.sql`):
//! which succeeded jobs' models still go to the registry, and how their
//! attempts went. The publisher that uses them is [`crate::publish`].

use super::{JobQueue, QueueError};
use sqlx::Row;
use sqlx::sqlite::SqliteRow;
use vtp_proto::jobs::{JobId, Publication};
use vtp_proto::registry::ModelVersion;

/// Refusals by the registry after which a job's model is not offered again
/// (`Publication::Refused`). A refusal is the registry's considered answer
/// (not a model, a task that differs from the model's, a database error),
/// so it is retried a few times in case it was passing; an unreachable
/// registry is retried without limit.
pub const MAX_PUBLISH_REFUSALS: u32 = 3;

/// How one publication attempt ended.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PublishAttempt {
    /// The registry holds the model as this version.
    Registered(ModelVersion),
    /// The registry was not reached or its answer did not come through:
    /// tried again later, without limit.
    Unreachable(String),
    /// The registry (or the trainer's own artifact file) said no: tried
    /// again up to [`MAX_PUBLISH_REFUSALS`] times in all.
    Refused(String),
}

impl JobQueue {
    /// Jobs whose models wait for the registry, oldest first.
    pub async fn pending_publications(&self) -> Result<Vec<JobId>, QueueError> {
        let ids: Vec<i64> =
            sqlx::query_scalar("SELECT id FROM jobs WHERE publication = 'pending' ORDER BY id")
                .fetch_all(self.pool())
                .await?;
        Ok(ids.into_iter().map(|id| JobId(id as u64)).collect())
    }

    /// Records how an attempt to publish `job`'s model ended and returns
    /// the job's publication after it. Only a pending publication changes.
    pub async fn record_publish_attempt(
        &self,
        job: JobId,
        attempt: &PublishAttempt,
    ) -> Result<Option<Publication>, QueueError> {
        let statement = match attempt {
            PublishAttempt::Registered(version) => sqlx::query(
                "UPDATE jobs SET publication = 'registered', publish_attempts = publish_attempts + 1,
                     publish_error = NULL, published_model = ?, published_version = ?
                 WHERE id = ? AND publication = 'pending'",
            )
            .bind(version.name.as_str())
            .bind(i64::from(version.version)),
            PublishAttempt::Unreachable(error) => sqlx::query(
                "UPDATE jobs SET publish_attempts = publish_attempts + 1, publish_error = ?
                 WHERE id = ? AND publication = 'pending'",
            )
            .bind(error),
            PublishAttempt::Refused(reason) => sqlx::query(
                "UPDATE jobs SET publish_attempts = publish_attempts + 1,
                     publish_refusals = publish_refusals + 1, publish_error = ?,
                     publication = CASE WHEN publish_refusals + 1 >= ? THEN 'refused'
                                        ELSE 'pending' END
                 WHERE id = ? AND publication = 'pending'",
            )
            .bind(reason)
            .bind(i64::from(MAX_PUBLISH_REFUSALS)),
        };
        statement.bind(job.0 as i64).execute(self.pool()).await?;
        Ok(self.status(job).await?.publication)
    }
}

/// The publication of the job in `row`, from its columns starting at
/// `first` (publication, attempts, error, model, version).
pub(super) fn from_row(
    job: JobId,
    row: &SqliteRow,
    first: usize,
) -> Result<Option<Publication>, QueueError> {
    let attempts = row.get::<i64, _>(first + 1) as u32;
    let error: Option<String> = row.get(first + 2);
    let corrupt = |reason: String| QueueError::Corrupt {
        job,
        what: "publication",
        reason,
    };
    Ok(match row.get::<Option<String>, _>(first).as_deref() {
        None => None,
        Some("pending") => Some(Publication::Pending {
            attempts,
            last_error: error,
        }),
        Some("registered") => {
            let name: Option<String> = row.get(first + 3);
            let version: Option<i64> = row.get(first + 4);
            let (Some(name), Some(version)) = (name, version) else {
                return Err(corrupt("registered without a version".into()));
            };
            let name = name.parse().map_err(|e| corrupt(format!("{e}")))?;
            let version = u32::try_from(version)
                .ok()
                .filter(|v| *v > 0)
                .ok_or_else(|| corrupt(format!("version {version}")))?;
            Some(Publication::Registered(ModelVersion::new(name, version)))
        }
        Some("refused") => Some(Publication::Refused {
            attempts,
            reason: error.unwrap_or_default(),
        }),
        Some(other) => return Err(corrupt(format!("state {other:?}"))),
    })
}
