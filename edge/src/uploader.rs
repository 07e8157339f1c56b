//! The uploader: streams a cell's spooled demonstrations to the trainer and
//! serves back-fill from the spool, so that no demonstration is lost
//! whatever goes down (see `vtp_proto::stream` for the protocol).
//!
//! It never touches the teaching loop: it reads the spool files the
//! recorder writes. The spool is the buffer; when the trainer is slow or
//! gone, publishing blocks this thread, not the recorder, and what was not
//! streamed live is fetched later by the trainer's back-fill queries.
//!
//! Two threads:
//! - the scanner lists the spool, reads records appended to open episodes
//!   and publishes them (`CongestionControl::Block`), announces unconfirmed
//!   episodes, and marks episodes the trainer confirmed complete;
//! - the server answers back-fill queries from the spool.
//!
//! Commits arrive on a Zenoh callback, which only hands them to the scanner
//! through a bounded queue ([`COMMIT_QUEUE`]); when it is full the commit is
//! dropped, which is harmless: the trainer answers every announcement of an
//! episode it holds completely with another commit.

use crate::spool::{RecordLog, Spool, SpoolError};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use vtp_bus::{DecodeErrors, decode, payload, record_payload};
use vtp_proto::ids::CellId;
use vtp_proto::keys::Keys;
use vtp_proto::stream::{
    BackfillRequest, Commit, EpisodeAnnounce, EpisodeRecord, MAX_BACKFILL_RECORDS, SpoolEpisode,
};
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

/// How often open episodes are checked for new records (a 30 Hz recorder
/// appends every 33 ms).
pub const SCAN_INTERVAL: Duration = Duration::from_millis(10);
/// How often the spool is listed for new episodes.
pub const LIST_INTERVAL: Duration = Duration::from_millis(200);
/// How often unconfirmed episodes are announced.
pub const ANNOUNCE_INTERVAL: Duration = Duration::from_secs(1);
/// Records a newly listed episode already holds that are published live
/// rather than left to back-fill: what a 30 Hz recorder writes between two
/// listings ([`LIST_INTERVAL`]) and more. A larger backlog (the spool after
/// a restart or a long outage) is left to the trainer's back-fill, at its
/// own pace.
pub const LIVE_BACKLOG_RECORDS: usize = 30;
/// Commits waiting for the scanner; see the module comment for when full.
pub const COMMIT_QUEUE: usize = 256;
/// How long the server waits for a query before checking for shutdown.
const SERVER_POLL: Duration = Duration::from_millis(100);

/// What to upload.
#[derive(Clone, Debug)]
pub struct UploaderConfig {
    /// The cell whose episodes these are.
    pub cell: CellId,
    /// The spool the recorder writes.
    pub spool: Spool,
    /// Keys of the fleet's namespace.
    pub keys: Keys,
}

impl UploaderConfig {
    /// Record `index` of `episode` of this cell, as the spool holds it.
    fn record(&self, episode: u64, index: u64, framed: Vec<u8>) -> EpisodeRecord {
        EpisodeRecord {
            cell: self.cell.clone(),
            episode,
            index,
            framed,
        }
    }
}

/// What the uploader has done, for status and tests.
#[derive(Debug, Default)]
pub struct UploaderStats {
    /// Records published live as they were recorded.
    pub records_published: AtomicU64,
    /// Records sent in reply to back-fill queries.
    pub records_served: AtomicU64,
    /// Back-fill queries answered.
    pub backfill_queries: AtomicU64,
    /// Announcements published.
    pub announcements: AtomicU64,
    /// Episodes the trainer confirmed complete (and marked uploaded).
    pub episodes_confirmed: AtomicU64,
    /// Messages from the network that did not decode.
    pub decode_errors: DecodeErrors,
}

/// Why the uploader stopped.
#[derive(Debug, thiserror::Error)]
pub enum UploadError {
    #[error("Zenoh: {0}")]
    Zenoh(String),
    #[error(transparent)]
    Spool(#[from] SpoolError),
}

fn zenoh_error(error: impl std::fmt::Display) -> UploadError {
    UploadError::Zenoh(error.to_string())
}

/// One episode the uploader follows until the trainer confirms it.
struct Tracked {
    /// Its records by index.
    log: RecordLog,
    /// Records the trainer last said it holds.
    committed: u64,
    /// An announcement with its digest has gone out. The `End` record is
    /// read before its writer has synced it and marked the episode
    /// complete, so the announcement made on the `End` has no digest yet;
    /// this says whether the one with it is still due (at once, not at the
    /// next [`ANNOUNCE_INTERVAL`]: the trainer completes the episode, and
    /// starts training on it, from that announcement).
    announced_complete: bool,
}

/// The episodes followed, shared by the scanner and the server.
type Episodes = Arc<Mutex<BTreeMap<u64, Tracked>>>;

/// A running uploader; stops (and joins its threads) on [`stop`](Self::stop)
/// or drop.
pub struct Uploader {
    stats: Arc<UploaderStats>,
    shutdown: CancellationToken,
    threads: Vec<JoinHandle<Result<(), UploadError>>>,
    /// Keeps the commit subscription alive.
    _commits: zenoh::pubsub::Subscriber<()>,
}

impl Uploader {
    /// Starts uploading `config.cell`'s spool over `session`.
    pub fn start(config: UploaderConfig, session: Session) -> Result<Uploader, UploadError> {
        let stats = Arc::new(UploaderStats::default());
        let shutdown = CancellationToken::new();
        let episodes: Episodes = Arc::default();
        let (commit_queue, commits) = sync_channel::<Commit>(COMMIT_QUEUE);
        let commit_key = config.keys.commit(&config.cell);
        let subscriber = session
            .declare_subscriber(&commit_key)
            .callback({
                let stats = stats.clone();
                let cell = config.cell.clone();
                move |sample| match decode::<Commit>(sample.payload()) {
                    Ok(commit) if commit.cell == cell => match commit_queue.try_send(commit) {
                        Ok(())
                        | Err(TrySendError::Full(_))
                        | Err(TrySendError::Disconnected(_)) => {}
                    },
                    Ok(_) => {}
                    Err(error) => {
                        stats
                            .decode_errors
                            .record("commit", sample.key_expr().as_str(), &error)
                    }
                }
            })
            .wait()
            .map_err(zenoh_error)?;
        let publisher = session
            .declare_publisher(config.keys.records(&config.cell))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zenoh_error)?;
        let queryable = session
            .declare_queryable(config.keys.spool(&config.cell))
            .wait()
            .map_err(zenoh_error)?;

        let scanner = Scanner {
            config: config.clone(),
            session: session.clone(),
            publisher,
            episodes: episodes.clone(),
            commits,
            stats: stats.clone(),
            shutdown: shutdown.clone(),
        };
        let server = Server {
            config,
            queryable,
            episodes,
            stats: stats.clone(),
            shutdown: shutdown.clone(),
        };
        let threads = vec![
            std::thread::Builder::new()
                .name("uploader-scan".into())
                .spawn(move || scanner.run())
                .expect("spawning the uploader's scanner"),
            std::thread::Builder::new()
                .name("uploader-serve".into())
                .spawn(move || server.run())
                .expect("spawning the uploader's server"),
        ];
        Ok(Uploader {
            stats,
            shutdown,
            threads,
            _commits: subscriber,
        })
    }

    /// What it has done so far.
    pub fn stats(&self) -> &Arc<UploaderStats> {
        &self.stats
    }

    /// Stops both threads and reports the first error either met.
    pub fn stop(mut self) -> Result<(), UploadError> {
        self.join()
    }

    fn join(&mut self) -> Result<(), UploadError> {
        self.shutdown.cancel();
        let mut result = Ok(());
        for thread in self.threads.drain(..) {
            let outcome = thread.join().expect("uploader threads do not panic");
            if result.is_ok() {
                result = outcome;
            }
        }
        result
    }
}

impl Drop for Uploader {
    fn drop(&mut self) {
        let _ = self.join();
    }
}

/// Runs an uploader until `shutdown`, the service form used by `vtp edge`.
pub async fn run(
    config: UploaderConfig,
    session: Session,
    shutdown: CancellationToken,
) -> Result<(), UploadError> {
    let uploader = Uploader::start(config, session)?;
    shutdown.cancelled().await;
    tokio::task::spawn_blocking(move || uploader.stop())
        .await
        .expect("stopping the uploader does not panic")
}

struct Scanner {
    config: UploaderConfig,
    session: Session,
    publisher: zenoh::pubsub::Publisher<'static>,
    episodes: Episodes,
    commits: Receiver<Commit>,
    stats: Arc<UploaderStats>,
    shutdown: CancellationToken,
}

impl Scanner {
    fn run(self) -> Result<(), UploadError> {
        let mut last_list: Option<Instant> = None;
        let mut last_announce = Instant::now();
        while !self.shutdown.is_cancelled() {
            let held_but_open = self.apply_commits()?;
            if last_list.is_none_or(|at| at.elapsed() >= LIST_INTERVAL) {
                let backlog = self.list()?;
                self.publish(backlog)?;
                last_list = Some(Instant::now());
            }
            let ended = self.publish_new_records()?;
            let completed = self.newly_complete();
            if ended || completed || held_but_open || last_announce.elapsed() >= ANNOUNCE_INTERVAL {
                self.announce()?;
                last_announce = Instant::now();
            }
            std::thread::sleep(SCAN_INTERVAL);
        }
        Ok(())
    }

    /// Applies the trainer's commits; whether one says the trainer holds
    /// every record of a complete episode but has not completed it (the
    /// digest's announcement came before its last records): announcing
    /// again at once lets it complete now rather than at the next
    /// [`ANNOUNCE_INTERVAL`].
    fn apply_commits(&self) -> Result<bool, UploadError> {
        let mut announce = false;
        while let Ok(commit) = self.commits.try_recv() {
            let mut episodes = self.episodes.lock().expect("episode lock");
            let Some(tracked) = episodes.get_mut(&commit.episode) else {
                continue;
            };
            tracked.committed = tracked.committed.max(commit.committed_records);
            announce |= !commit.complete
                && commit.committed_records >= tracked.log.len()
                && tracked.log.complete();
            if commit.complete && tracked.log.complete() {
                self.config
                    .spool
                    .mark_uploaded(&self.config.cell, commit.episode)?;
                episodes.remove(&commit.episode);
                self.stats
                    .episodes_confirmed
                    .fetch_add(1, Ordering::Relaxed);
            }
        }
        Ok(announce)
    }

    /// Starts following episodes not yet confirmed. What one already holds
    /// is returned for publishing if it is at most [`LIVE_BACKLOG_RECORDS`]
    /// (an episode that began since the last listing), else left to
    /// back-fill.
    fn list(&self) -> Result<Vec<EpisodeRecord>, UploadError> {
        let mut backlog = Vec::new();
        let numbers = self.config.spool.episode_numbers(&self.config.cell)?;
        let mut episodes = self.episodes.lock().expect("episode lock");
        for episode in numbers {
            if episodes.contains_key(&episode) {
                continue;
            }
            let mut log = self.config.spool.record_log(&self.config.cell, episode);
            if log.uploaded() {
                continue;
            }
            let mut held = Vec::new();
            let mut more = false;
            let refreshed = log.refresh(|index, framed| {
                if held.len() < LIVE_BACKLOG_RECORDS {
                    held.push(self.config.record(episode, index, framed));
                } else {
                    more = true;
                }
            });
            match refreshed {
                Ok(()) => {}
                // The recorder has created the directory but not the file.
                Err(SpoolError::Io { .. }) => continue,
                Err(error) => return Err(error.into()),
            }
            if !more {
                backlog.extend(held);
            }
            episodes.insert(
                episode,
                Tracked {
                    log,
                    committed: 0,
                    announced_complete: false,
                },
            );
        }
        Ok(backlog)
    }

    /// Publishes records appended since the last scan; returns whether an
    /// episode ended (worth announcing at once).
    fn publish_new_records(&self) -> Result<bool, UploadError> {
        let mut fresh: Vec<EpisodeRecord> = Vec::new();
        let mut ended = false;
        {
            let mut episodes = self.episodes.lock().expect("episode lock");
            for (&episode, tracked) in episodes.iter_mut() {
                if tracked.log.ended() || tracked.log.torn() {
                    continue;
                }
                tracked.log.refresh(|index, framed| {
                    fresh.push(self.config.record(episode, index, framed))
                })?;
                ended |= tracked.log.ended();
            }
        }
        self.publish(fresh)?;
        Ok(ended)
    }

    /// Publishes records live, in order.
    fn publish(&self, records: Vec<EpisodeRecord>) -> Result<(), UploadError> {
        for record in records {
            self.publisher
                .put(record_payload(record))
                .wait()
                .map_err(zenoh_error)?;
            self.stats.records_published.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }

    /// Whether an ended episode has been marked complete since its last
    /// announcement (so the one with its digest is due).
    fn newly_complete(&self) -> bool {
        let episodes = self.episodes.lock().expect("episode lock");
        episodes
            .values()
            .any(|tracked| !tracked.announced_complete && tracked.log.complete())
    }

    fn announce(&self) -> Result<(), UploadError> {
        let episodes: Vec<SpoolEpisode> = {
            let mut episodes = self.episodes.lock().expect("episode lock");
            episodes
                .iter_mut()
                // An episode cut by a crash that the trainer holds entirely
                // needs no more announcing.
                .filter(|(_, t)| !(t.log.torn() && t.committed >= t.log.len()))
                .map(|(&episode, tracked)| {
                    let complete = tracked.log.digest();
                    tracked.announced_complete |= complete.is_some();
                    SpoolEpisode {
                        episode,
                        records: tracked.log.len(),
                        complete,
                    }
                })
                .collect()
        };
        if episodes.is_empty() {
            return Ok(());
        }
        let announcement = EpisodeAnnounce {
            cell: self.config.cell.clone(),
            episodes,
        };
        self.session
            .put(
                self.config.keys.announce(&self.config.cell),
                payload(&announcement),
            )
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zenoh_error)?;
        self.stats.announcements.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }
}

struct Server {
    config: UploaderConfig,
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    episodes: Episodes,
    stats: Arc<UploaderStats>,
    shutdown: CancellationToken,
}

impl Server {
    fn run(self) -> Result<(), UploadError> {
        while !self.shutdown.is_cancelled() {
            let query = match self.queryable.recv_timeout(SERVER_POLL) {
                Ok(Some(query)) => query,
                Ok(None) => continue,
                Err(_) => return Ok(()),
            };
            let request = match query.payload().map(decode::<BackfillRequest>) {
                Some(Ok(request)) => request,
                Some(Err(error)) => {
                    self.stats.decode_errors.record(
                        "backfill request",
                        query.key_expr().as_str(),
                        &error,
                    );
                    let _ = query.reply_err(error.to_string()).wait();
                    continue;
                }
                None => {
                    let _ = query.reply_err("a back-fill query needs a payload").wait();
                    continue;
                }
            };
            let records = match self.read(&request) {
                Ok(records) => records,
                Err(error) => {
                    let _ = query.reply_err(error.to_string()).wait();
                    continue;
                }
            };
            self.stats.backfill_queries.fetch_add(1, Ordering::Relaxed);
            let key = self.config.keys.spool(&self.config.cell);
            for (index, framed) in records {
                let record = self.config.record(request.episode, index, framed);
                query
                    .reply(&key, record_payload(record))
                    .wait()
                    .map_err(zenoh_error)?;
                self.stats.records_served.fetch_add(1, Ordering::Relaxed);
            }
        }
        Ok(())
    }

    fn read(&self, request: &BackfillRequest) -> Result<Vec<(u64, Vec<u8>)>, SpoolError> {
        let max = request.max_records.min(MAX_BACKFILL_RECORDS);
        {
            let episodes = self.episodes.lock().expect("episode lock");
            if let Some(tracked) = episodes.get(&request.episode) {
                return tracked.log.read(request.from_index, max);
            }
        }
        // Confirmed earlier (or not followed yet): read it from the spool.
        let mut log = self
            .config
            .spool
            .record_log(&self.config.cell, request.episode);
        log.refresh(|_, _| {})?;
        log.read(request.from_index, max)
    }
}
