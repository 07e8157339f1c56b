//! Commit positions of many cells' episodes in one transaction.
//!
//! Every append ends with a database commit, and a commit is synced to the
//! disk (`synchronous = FULL`). With one transaction per append, 16 cells
//! streaming at 30 Hz asked SQLite for hundreds of synced commits a second
//! through its single write lock; writers waiting on that lock back off in
//! SQLite's busy handler, and statements took 1-3 s under the disk load of
//! the streams themselves. Every cell's worker waited behind them, their
//! queues overflowed, and the dropped records were back-filled.
//!
//! So appends commit in groups: an append puts its new position on a
//! pending list and waits for whichever comes first, a group with its
//! position committed or the writer lock; whoever gets the lock commits
//! everything pending in one transaction (one sync) and tells each member
//! its outcome. An append whose position went out in a group before the
//! lock came to it does not take the lock at all. While one group is being
//! synced the next one gathers, so the number of syncs follows the disk's
//! speed, not the number of cells.

use super::StoreError;
use crate::lock_ignoring_poison;
use sqlx::SqlitePool;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::oneshot;
use vtp_proto::episode::EpisodeStart;
use vtp_proto::ids::CellId;

/// One episode's new commit position.
pub(super) struct Position {
    pub cell: CellId,
    pub episode: u64,
    /// When first seen, for a new row.
    pub first_seen_unix_ms: i64,
    /// The `Start` record, when this append stored it.
    pub start: Option<EpisodeStart>,
    /// Records from index 0 now in the synced file.
    pub committed_records: u64,
    /// Their bytes.
    pub committed_bytes: u64,
    /// The episode's steps, once its `End` is stored.
    pub steps: Option<u64>,
    /// Its duration, from the `End`.
    pub duration_ns: Option<i64>,
}

/// A position waiting for the writer, and who to tell.
struct Waiting {
    /// Which append it is, for taking it back if that append is dropped
    /// before a writer took it.
    id: u64,
    position: Position,
    /// The group's outcome: `None` committed, `Some(why)` it failed.
    done: oneshot::Sender<Option<String>>,
}

/// The pending list and the writer lock of one store (shared by its
/// clones).
#[derive(Default)]
pub(super) struct GroupCommit {
    /// Positions not yet taken by a writer. A std mutex: held only to push
    /// or take, never across an await.
    pending: Mutex<Vec<Waiting>>,
    /// Held while a group is being committed; owned by the task that
    /// commits it, so the group finishes (and every member hears how) even
    /// if the append that started it is dropped.
    writer: Arc<tokio::sync::Mutex<()>>,
    /// Numbers the appends.
    next_id: AtomicU64,
    /// Transactions committed (or tried), for tests.
    pub(super) groups: AtomicU64,
}

impl std::fmt::Debug for GroupCommit {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter.write_str("GroupCommit")
    }
}

/// Takes a dropped append's position back off the pending list: committed
/// later, after the worker had appended that episode again from the count
/// it read, it could count records its file no longer holds.
struct TakeBackIfDropped<'a> {
    pending: &'a Mutex<Vec<Waiting>>,
    id: u64,
}

impl Drop for TakeBackIfDropped<'_> {
    fn drop(&mut self) {
        lock_ignoring_poison(self.pending).retain(|waiting| waiting.id != self.id);
    }
}

impl GroupCommit {
    /// Commits `position`, with whatever other appends have pending, and
    /// returns once it is durable (or the group failed).
    pub(super) async fn commit(
        &self,
        pool: &SqlitePool,
        position: Position,
    ) -> Result<(), StoreError> {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (done, mut outcome) = oneshot::channel();
        lock_ignoring_poison(&self.pending).push(Waiting { id, position, done });
        let take_back = TakeBackIfDropped {
            pending: &self.pending,
            id,
        };
        // Either a group with this position in it finishes, or the writer
        // is free and this append commits what is pending itself.
        let said = tokio::select! {
            biased;
            said = &mut outcome => said,
            writer = self.writer.clone().lock_owned() => {
                let group = std::mem::take(&mut *lock_ignoring_poison(&self.pending));
                if !group.is_empty() {
                    self.groups.fetch_add(1, Ordering::Relaxed);
                    let pool = pool.clone();
                    // Spawned: a dropped append does not cut its group short.
                    tokio::spawn(async move {
                        let failure = write_group(&pool, &group).await.err();
                        let said = failure.map(|error| error.to_string());
                        for waiting in group {
                            // An append that went away hears nothing.
                            let _ = waiting.done.send(said.clone());
                        }
                        drop(writer);
                    });
                } else {
                    drop(writer);
                }
                // This position was in the group taken (or in one taken
                // just before the lock came free).
                outcome.await
            }
        };
        // Taken by a writer by now: nothing to take back.
        std::mem::forget(take_back);
        match said {
            Ok(None) => Ok(()),
            Ok(Some(why)) => Err(StoreError::GroupCommit(why)),
            // Only if the runtime shut down under a committing task; said
            // as a failure rather than assumed committed.
            Err(_) => Err(StoreError::GroupCommit(
                "the commit was dropped before its outcome was known".into(),
            )),
        }
    }
}

/// The group's positions in one transaction.
async fn write_group(pool: &SqlitePool, group: &[Waiting]) -> Result<(), sqlx::Error> {
    let mut transaction = pool.begin().await?;
    for Waiting { position, .. } in group {
        let cell = position.cell.as_str();
        let episode = position.episode as i64;
        sqlx::query(
            "INSERT INTO episodes (cell, episode, first_seen_unix_ms) VALUES (?, ?, ?)
             ON CONFLICT (cell, episode) DO NOTHING",
        )
        .bind(cell)
        .bind(episode)
        .bind(position.first_seen_unix_ms)
        .execute(&mut *transaction)
        .await?;
        if let Some(start) = &position.start {
            sqlx::query(
                "UPDATE episodes SET task = ?, operator = ?, image_width = ?, image_height = ?,
                 started_unix_ms = ?, kind = ?, corrects = ? WHERE cell = ? AND episode = ?",
            )
            .bind(start.task.as_str())
            .bind(&start.operator)
            .bind(start.image.width as i64)
            .bind(start.image.height as i64)
            .bind(start.started_unix_ms as i64)
            .bind(start.kind.name())
            .bind(start.kind.corrects())
            .bind(cell)
            .bind(episode)
            .execute(&mut *transaction)
            .await?;
        }
        sqlx::query(
            "UPDATE episodes SET committed_records = ?, committed_bytes = ?,
             steps = COALESCE(?, steps), duration_ns = COALESCE(?, duration_ns)
             WHERE cell = ? AND episode = ?",
        )
        .bind(position.committed_records as i64)
        .bind(position.committed_bytes as i64)
        .bind(position.steps.map(|s| s as i64))
        .bind(position.duration_ns)
        .bind(cell)
        .bind(episode)
        .execute(&mut *transaction)
        .await?;
    }
    transaction.commit().await
}
