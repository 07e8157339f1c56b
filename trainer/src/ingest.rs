//! Ingest: demonstrations arriving from cells over Zenoh, stored exactly
//! once, in order (the protocol is in `vtp_proto::stream`).
//!
//! Zenoh callbacks only decode and route: each cell has a worker task with
//! a queue of [`CELL_QUEUE_INPUTS`]; when a cell's queue is full the record
//! is dropped and counted, and the hole it leaves is back-filled from the
//! cell's spool like any other gap. An announcement that finds the queue
//! full is not dropped: it waits in its cell's one held slot (a newer one
//! replaces it, as it lists every episode the cell has not had confirmed)
//! until the queue is drained. Dropped, it could take an episode's `End`
//! record's only sign with it (the `End` dropped too), and the episode
//! would wait for the cell's next periodic announcement (measured: a 1 s
//! stall in one of three retakes of `vtp improve`). The worker stores
//! records strictly in index order; anything before the next expected index
//! is a duplicate and is dropped, anything after it starts a back-fill.

use crate::store::{Store, StoreError};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use vtp_bus::{DecodeErrors, RateLimitedLog, decode, payload};
use vtp_proto::ids::CellId;
use vtp_proto::keys::Keys;
use vtp_proto::stream::{
    BackfillRequest, Commit, EpisodeAnnounce, EpisodeRecord, MAX_BACKFILL_RECORDS, SpoolEpisode,
};
use zenoh::Session;
use zenoh::qos::CongestionControl;
use zenoh::query::ConsolidationMode;

/// Inputs (records and announcements) queued per cell: about 2 s of VGA
/// records at 30 Hz, 20 MB. See the module comment for when it is full.
pub const CELL_QUEUE_INPUTS: usize = 64;
/// Most live records stored in one append (one sync, one transaction).
pub const MAX_BATCH_RECORDS: usize = 32;
/// How long one back-fill query may take before it is given up (and
/// retried at the cell's next announcement).
pub const BACKFILL_TIMEOUT: Duration = Duration::from_secs(10);

/// An append (file sync and commit) slower than this is logged: while it
/// lasts the cell's queue fills, and past [`CELL_QUEUE_INPUTS`] records
/// (about 2 s) live records are dropped and back-filled.
pub const SLOW_APPEND: Duration = Duration::from_secs(1);
/// Shortest time between two slow-append lines of one cell.
pub const SLOW_APPEND_LOG_INTERVAL: Duration = Duration::from_secs(10);

/// What ingest has done, for status, benchmarks and tests.
#[derive(Debug, Default)]
pub struct IngestStats {
    /// Records received live.
    pub records_received: AtomicU64,
    /// Records stored (live and back-filled).
    pub records_committed: AtomicU64,
    /// Records dropped because they were already stored.
    pub duplicates: AtomicU64,
    /// Records that arrived past the next expected index.
    pub gaps: AtomicU64,
    /// Records dropped because their cell's queue was full.
    pub dropped_queue_full: AtomicU64,
    /// Announcements that found their cell's queue full and were held
    /// for the worker (see the module comment).
    pub announcements_held: AtomicU64,
    /// Back-fill queries sent.
    pub backfill_queries: AtomicU64,
    /// Records stored from back-fill replies.
    pub backfilled: AtomicU64,
    /// Records the store refused (damaged, out of order, foreign).
    pub rejected: AtomicU64,
    /// Episodes completed (every record stored, digest verified).
    pub episodes_completed: AtomicU64,
    /// Messages that did not decode, by kind.
    pub decode_errors: DecodeErrors,
}

/// Why ingest could not start.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("Zenoh: {0}")]
    Zenoh(String),
}

enum Input {
    Record(EpisodeRecord),
    Announce(EpisodeAnnounce),
}

/// An episode that just became complete in the store.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CompletedEpisode {
    /// The cell that recorded it: auto-training is per cell and task.
    pub cell: CellId,
    /// Its episode number.
    pub episode: u64,
}

/// Completions waiting for the service (auto-training); when full the
/// notice is dropped and logged: the demonstration itself is stored, only
/// an automatic job is not queued for it.
pub const COMPLETED_QUEUE: usize = 1024;

/// Everything a cell worker needs.
struct Shared {
    /// Told of every completed episode, if anyone listens.
    completed: Option<mpsc::Sender<CompletedEpisode>>,
    store: Store,
    session: Session,
    keys: Keys,
    stats: Arc<IngestStats>,
    shutdown: CancellationToken,
}

/// A cell's announcement that found its queue full, held for its worker.
#[derive(Default)]
struct HeldAnnouncement {
    /// The latest such announcement (it supersedes earlier ones: each
    /// lists every episode the cell has not had confirmed).
    announce: Mutex<Option<EpisodeAnnounce>>,
    /// Wakes the worker if it is already waiting on an empty queue (a
    /// permit is kept when it is not, so no wake-up is lost).
    wake: tokio::sync::Notify,
}

impl HeldAnnouncement {
    fn take(&self) -> Option<EpisodeAnnounce> {
        self.announce.lock().expect("held announcement lock").take()
    }
}

/// Where a cell's inputs go.
struct CellQueue {
    inputs: mpsc::Sender<Input>,
    held: Arc<HeldAnnouncement>,
}

/// Hands inputs to per-cell workers, starting a worker on a cell's first
/// message.
struct Router {
    shared: Arc<Shared>,
    runtime: tokio::runtime::Handle,
    /// One queue per cell seen.
    cells: Mutex<HashMap<CellId, CellQueue>>,
    /// The workers, for a clean stop.
    workers: Mutex<Vec<tokio::task::JoinHandle<()>>>,
}

impl Router {
    fn route(&self, cell: CellId, input: Input) {
        let mut cells = self.cells.lock().expect("router lock");
        let queue = cells.entry(cell.clone()).or_insert_with(|| {
            let (queue, inputs) = mpsc::channel(CELL_QUEUE_INPUTS);
            let held = Arc::new(HeldAnnouncement::default());
            let worker = CellWorker {
                cell,
                shared: self.shared.clone(),
                episodes: HashMap::new(),
                slow_appends: RateLimitedLog::new(SLOW_APPEND_LOG_INTERVAL),
            };
            let handle = self.runtime.spawn(worker.run(inputs, held.clone()));
            self.workers.lock().expect("router lock").push(handle);
            CellQueue {
                inputs: queue,
                held,
            }
        });
        match queue.inputs.try_send(input) {
            Err(mpsc::error::TrySendError::Full(Input::Record(_))) => {
                self.shared
                    .stats
                    .dropped_queue_full
                    .fetch_add(1, Ordering::Relaxed);
            }
            Err(mpsc::error::TrySendError::Full(Input::Announce(announce))) => {
                *queue.held.announce.lock().expect("held announcement lock") = Some(announce);
                queue.held.wake.notify_one();
                self.shared
                    .stats
                    .announcements_held
                    .fetch_add(1, Ordering::Relaxed);
            }
            // The worker has stopped (shutdown): nothing is stored anyway.
            Ok(()) | Err(mpsc::error::TrySendError::Closed(_)) => {}
        }
    }
}

/// Ingest running on a session.
pub struct Ingest {
    router: Arc<Router>,
    stats: Arc<IngestStats>,
    /// Keep the subscriptions alive.
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Ingest {
    /// Subscribes to every cell's records and announcements.
    pub async fn start(
        store: Store,
        session: Session,
        keys: Keys,
        shutdown: CancellationToken,
    ) -> Result<Ingest, IngestError> {
        Self::start_notifying(store, session, keys, shutdown, None).await
    }

    /// The same, telling `completed` of every episode that becomes complete.
    pub async fn start_notifying(
        store: Store,
        session: Session,
        keys: Keys,
        shutdown: CancellationToken,
        completed: Option<mpsc::Sender<CompletedEpisode>>,
    ) -> Result<Ingest, IngestError> {
        let stats = Arc::new(IngestStats::default());
        let router = Arc::new(Router {
            shared: Arc::new(Shared {
                completed,
                store,
                session: session.clone(),
                keys: keys.clone(),
                stats: stats.clone(),
                shutdown,
            }),
            runtime: tokio::runtime::Handle::current(),
            cells: Mutex::default(),
            workers: Mutex::default(),
        });
        let records = session
            .declare_subscriber(keys.all_records())
            .callback({
                let router = router.clone();
                let keys = keys.clone();
                move |sample| {
                    let key = sample.key_expr().as_str();
                    let stats = &router.shared.stats;
                    match decode::<EpisodeRecord>(sample.payload()) {
                        Ok(record) if keys.cell_of(key).as_ref() == Some(&record.cell) => {
                            stats.records_received.fetch_add(1, Ordering::Relaxed);
                            router.route(record.cell.clone(), Input::Record(record));
                        }
                        Ok(_) => {
                            stats.rejected.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(error) => stats.decode_errors.record("episode record", key, &error),
                    }
                }
            })
            .await
            .map_err(|e| IngestError::Zenoh(e.to_string()))?;
        let announcements =
            session
                .declare_subscriber(keys.all_announcements())
                .callback({
                    let router = router.clone();
                    let keys = keys.clone();
                    move |sample| {
                        let key = sample.key_expr().as_str();
                        match decode::<EpisodeAnnounce>(sample.payload()) {
                            Ok(announce) if keys.cell_of(key).as_ref() == Some(&announce.cell) => {
                                router.route(announce.cell.clone(), Input::Announce(announce));
                            }
                            Ok(_) => {
                                router.shared.stats.rejected.fetch_add(1, Ordering::Relaxed);
                            }
                            Err(error) => router.shared.stats.decode_errors.record(
                                "announcement",
                                key,
                                &error,
                            ),
                        }
                    }
                })
                .await
                .map_err(|e| IngestError::Zenoh(e.to_string()))?;
        Ok(Ingest {
            router,
            stats,
            _subscribers: vec![records, announcements],
        })
    }

    /// What ingest has done so far.
    pub fn stats(&self) -> &Arc<IngestStats> {
        &self.stats
    }

    /// Waits for the cell workers to end (they end on the shutdown token).
    pub async fn stopped(self) {
        drop(self._subscribers);
        let workers: Vec<_> =
            std::mem::take(&mut *self.router.workers.lock().expect("router lock"));
        self.router.cells.lock().expect("router lock").clear();
        for worker in workers {
            let _ = worker.await;
        }
    }
}

/// What a worker knows of one episode.
#[derive(Debug, Default)]
struct Progress {
    /// Records stored from index 0.
    committed: u64,
    /// The `End` record is stored.
    ended: bool,
    /// Complete in the store.
    complete: bool,
    /// The cell's latest announcement of it.
    announced: Option<SpoolEpisode>,
}

struct CellWorker {
    cell: CellId,
    shared: Arc<Shared>,
    episodes: HashMap<u64, Progress>,
    /// Slow appends' log lines: at most one per
    /// [`SLOW_APPEND_LOG_INTERVAL`], saying how many were left out.
    slow_appends: RateLimitedLog<()>,
}

impl CellWorker {
    async fn run(mut self, mut inputs: mpsc::Receiver<Input>, announcement: Arc<HeldAnnouncement>) {
        // An input taken from the queue while batching that did not fit
        // the batch; handled next.
        let mut held: Option<Input> = None;
        loop {
            let input = match held.take() {
                Some(input) => input,
                None => tokio::select! {
                    // The queue before a held announcement: it came after
                    // what the queue holds, and handled first it would
                    // back-fill records already on their way.
                    biased;
                    _ = self.shared.shutdown.cancelled() => return,
                    input = inputs.recv() => match input {
                        Some(input) => input,
                        None => return,
                    },
                    _ = announcement.wake.notified() => match announcement.take() {
                        Some(announce) => Input::Announce(announce),
                        // Taken already, after an earlier wake-up.
                        None => continue,
                    },
                },
            };
            let outcome = match input {
                Input::Record(record) => {
                    // Records queued behind this one that continue it are
                    // stored with it: one file sync per batch, its count committed in
                    // the store's next group.
                    let mut batch = vec![record];
                    while batch.len() < MAX_BATCH_RECORDS {
                        match inputs.try_recv() {
                            Ok(Input::Record(next))
                                if next.episode == batch[0].episode
                                    && next.index == batch[batch.len() - 1].index + 1 =>
                            {
                                batch.push(next)
                            }
                            Ok(other) => {
                                held = Some(other);
                                break;
                            }
                            Err(_) => break,
                        }
                    }
                    self.on_records(batch).await
                }
                Input::Announce(announce) => self.on_announce(announce).await,
            };
            if let Err(error) = outcome {
                // The database or disk failed: what is committed stays
                // committed; the cell keeps its spool and announces again.
                tracing::error!(cell = %self.cell, %error, "storing demonstrations");
            }
        }
    }

    async fn progress(&mut self, episode: u64) -> Result<&mut Progress, StoreError> {
        if !self.episodes.contains_key(&episode) {
            let state = self.shared.store.episode_state(&self.cell, episode).await?;
            let progress = match state {
                Some(state) => Progress {
                    committed: state.committed_records,
                    ended: state.ended(),
                    complete: state.complete,
                    announced: None,
                },
                None => Progress::default(),
            };
            self.episodes.insert(episode, progress);
        }
        Ok(self.episodes.get_mut(&episode).expect("inserted above"))
    }

    /// Consecutive records of one episode, as they arrived live.
    async fn on_records(&mut self, batch: Vec<EpisodeRecord>) -> Result<(), StoreError> {
        let stats = self.shared.stats.clone();
        let episode = batch[0].episode;
        let first = batch[0].index;
        let last = batch[batch.len() - 1].index;
        let progress = self.progress(episode).await?;
        if progress.complete || last < progress.committed {
            stats
                .duplicates
                .fetch_add(batch.len() as u64, Ordering::Relaxed);
            return Ok(());
        }
        if first > progress.committed {
            stats.gaps.fetch_add(1, Ordering::Relaxed);
            let target = progress
                .announced
                .as_ref()
                .map_or(0, |a| a.records)
                .max(last + 1);
            return self.backfill(episode, target).await;
        }
        let framed = batch.into_iter().map(|record| record.framed).collect();
        self.store(episode, first, framed, false).await?;
        self.try_complete(episode).await
    }

    async fn on_announce(&mut self, announce: EpisodeAnnounce) -> Result<(), StoreError> {
        for episode in announce.episodes {
            let number = episode.episode;
            let records = episode.records;
            let progress = self.progress(number).await?;
            progress.announced = Some(episode);
            if progress.complete {
                self.publish_commit(number).await;
            } else if progress.committed < records {
                self.backfill(number, records).await?;
            } else {
                self.try_complete(number).await?;
            }
        }
        Ok(())
    }

    /// Appends and commits; `Gap` and `FileShort` mean "back-fill", a bad
    /// record is counted and dropped.
    async fn store(
        &mut self,
        episode: u64,
        first_index: u64,
        framed: Vec<Vec<u8>>,
        backfilled: bool,
    ) -> Result<u64, StoreError> {
        let offered = framed.len() as u64;
        let stats = self.shared.stats.clone();
        let started = std::time::Instant::now();
        let appended = self
            .shared
            .store
            .append(&self.cell, episode, first_index, framed)
            .await;
        let took = started.elapsed();
        if took >= SLOW_APPEND
            && let Some(left_out) = self.slow_appends.admit((), std::time::Instant::now())
        {
            tracing::warn!(
                cell = %self.cell,
                episode,
                records = offered,
                slow_appends_not_logged = left_out,
                "storing records took {:.1} s (the trainer's disk or database is slow): live records that arrive meanwhile past the cell's queue of {CELL_QUEUE_INPUTS} are back-filled from its spool",
                took.as_secs_f64()
            );
        }
        match appended {
            Ok(outcome) => {
                let stored = offered - outcome.duplicates;
                stats.records_committed.fetch_add(stored, Ordering::Relaxed);
                stats
                    .duplicates
                    .fetch_add(outcome.duplicates, Ordering::Relaxed);
                if backfilled {
                    stats.backfilled.fetch_add(stored, Ordering::Relaxed);
                }
                let progress = self.progress(episode).await?;
                progress.committed = outcome.committed_records;
                progress.ended = outcome.ended;
                self.publish_commit(episode).await;
                Ok(stored)
            }
            Err(StoreError::Gap { committed, .. }) => {
                self.progress(episode).await?.committed = committed;
                Ok(0)
            }
            Err(error @ StoreError::FileShort { .. }) => {
                tracing::warn!(cell = %self.cell, episode, %error, "re-fetching an episode");
                *self.progress(episode).await? = Progress::default();
                Ok(0)
            }
            Err(error @ StoreError::BadRecord { .. }) => {
                stats.rejected.fetch_add(offered, Ordering::Relaxed);
                tracing::warn!(cell = %self.cell, episode, %error, "record refused");
                Ok(0)
            }
            Err(error) => Err(error),
        }
    }

    /// Fetches records from the cell's spool until `target` are stored or
    /// the cell stops answering.
    async fn backfill(&mut self, episode: u64, target: u64) -> Result<(), StoreError> {
        loop {
            let committed = self.progress(episode).await?.committed;
            if committed >= target || self.shared.shutdown.is_cancelled() {
                break;
            }
            let records = self.query_spool(episode, committed).await;
            if records.is_empty() {
                break;
            }
            let framed: Vec<Vec<u8>> = records.into_iter().map(|r| r.framed).collect();
            if self.store(episode, committed, framed, true).await? == 0 {
                break;
            }
        }
        self.try_complete(episode).await
    }

    /// Up to [`MAX_BACKFILL_RECORDS`] records from `from`, consecutive;
    /// empty if the cell does not answer.
    async fn query_spool(&self, episode: u64, from: u64) -> Vec<EpisodeRecord> {
        self.shared
            .stats
            .backfill_queries
            .fetch_add(1, Ordering::Relaxed);
        let request = BackfillRequest {
            episode,
            from_index: from,
            max_records: MAX_BACKFILL_RECORDS,
        };
        let key = self.shared.keys.spool(&self.cell);
        let replies = match self
            .shared
            .session
            .get(&key)
            .payload(payload(&request))
            // Every reply has the same key: without this, Zenoh keeps one.
            .consolidation(ConsolidationMode::None)
            // Replies travel with the query's congestion control.
            .congestion_control(CongestionControl::Block)
            .timeout(BACKFILL_TIMEOUT)
            .await
        {
            Ok(replies) => replies,
            Err(error) => {
                tracing::warn!(cell = %self.cell, %error, "back-fill query");
                return Vec::new();
            }
        };
        let mut records = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            let sample = match reply.result() {
                Ok(sample) => sample,
                Err(error) => {
                    tracing::warn!(cell = %self.cell, episode, error = %String::from_utf8_lossy(&error.payload().to_bytes()), "back-fill refused");
                    continue;
                }
            };
            match decode::<EpisodeRecord>(sample.payload()) {
                Ok(record)
                    if record.cell == self.cell
                        && record.episode == episode
                        && record.index == from + records.len() as u64 =>
                {
                    records.push(record)
                }
                Ok(_) => {
                    self.shared.stats.rejected.fetch_add(1, Ordering::Relaxed);
                }
                Err(error) => self.shared.stats.decode_errors.record(
                    "back-fill reply",
                    sample.key_expr().as_str(),
                    &error,
                ),
            }
        }
        records
    }

    async fn try_complete(&mut self, episode: u64) -> Result<(), StoreError> {
        let progress = self.progress(episode).await?;
        let digest = match (&progress.announced, progress.ended, progress.complete) {
            (
                Some(SpoolEpisode {
                    complete: Some(digest),
                    ..
                }),
                true,
                false,
            ) => *digest,
            _ => return Ok(()),
        };
        match self
            .shared
            .store
            .complete(&self.cell, episode, digest)
            .await
        {
            Ok(true) => {
                self.progress(episode).await?.complete = true;
                self.shared
                    .stats
                    .episodes_completed
                    .fetch_add(1, Ordering::Relaxed);
                self.publish_commit(episode).await;
                tracing::info!(cell = %self.cell, episode, "demonstration complete");
                if let Some(completed) = &self.shared.completed {
                    let notice = CompletedEpisode {
                        cell: self.cell.clone(),
                        episode,
                    };
                    if completed.try_send(notice).is_err() {
                        tracing::warn!(cell = %self.cell, episode, "completion notice dropped");
                    }
                }
            }
            Ok(false) => {}
            Err(error) => {
                tracing::warn!(cell = %self.cell, episode, %error, "digest mismatch");
                *self.progress(episode).await? = Progress::default();
            }
        }
        Ok(())
    }

    async fn publish_commit(&mut self, episode: u64) {
        let Some(progress) = self.episodes.get(&episode) else {
            return;
        };
        let commit = Commit {
            cell: self.cell.clone(),
            episode,
            committed_records: progress.committed,
            complete: progress.complete,
        };
        if let Err(error) = self
            .shared
            .session
            .put(self.shared.keys.commit(&self.cell), payload(&commit))
            .congestion_control(CongestionControl::Block)
            .await
        {
            tracing::warn!(cell = %self.cell, %error, "publishing a commit");
        }
    }
}

#[cfg(test)]
mod tests;
