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
//! pending list and takes the writer lock; whoever holds the lock commits
//! everything pending in one transaction (one sync) and tells each waiting
//! append its outcome. While one group is being synced the next one
//! gathers, so the number of syncs follows the disk's speed, not the
//! number of cells.

use super::StoreError;
use sqlx::SqlitePool;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use tokio::sync::oneshot;
use vtp_proto::episode::{EpisodeKind, EpisodeStart};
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
    /// Held by the append committing a group.
    writer: tokio::sync::Mutex<()>,
    /// Transactions committed (or tried), for tests.
    pub(super) groups: AtomicU64,
}

impl std::fmt::Debug for GroupCommit {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter.write_str("GroupCommit")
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
        let (done, outcome) = oneshot::channel();
        self.pending
            .lock()
            .unwrap_or_else(|poison| poison.into_inner())
            .push(Waiting { position, done });
        {
            let _writer = self.writer.lock().await;
            // The holder before may have committed this position already;
            // then the list holds only what came after it, or nothing.
            let group = std::mem::take(
                &mut *self
                    .pending
                    .lock()
                    .unwrap_or_else(|poison| poison.into_inner()),
            );
            if !group.is_empty() {
                self.groups.fetch_add(1, Ordering::Relaxed);
                let failure = write_group(pool, &group).await.err();
                let said = failure.as_ref().map(|error| error.to_string());
                for waiting in group {
                    // An append that went away (its caller stopped) is
                    // committed all the same; nobody is left to tell.
                    let _ = waiting.done.send(said.clone());
                }
            }
        }
        match outcome.await {
            Ok(None) => Ok(()),
            Ok(Some(why)) => Err(StoreError::GroupCommit(why)),
            // Unreachable while the writer sends to every waiting append;
            // said as a failure rather than assumed committed.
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
            .bind(match &start.kind {
                EpisodeKind::Demonstration => None,
                EpisodeKind::Correction(takeover) => Some(takeover.corrects()),
            })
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
