//! The trainer's durable state: one directory holding a SQLite database
//! (through sqlx, schema by migrations in `trainer/migrations/`) and the
//! demonstrations' frame data in files beside it.
//!
//! ```text
//! DIR/trainer.sqlite                 metadata, commit positions, job queue
//! DIR/episodes/CELL/EPISODE.records  framed records, as the cell spooled them
//! DIR/models/...                     artifacts of finished jobs
//! ```
//!
//! Invariant: a record counted in `episodes.committed_records` is in its
//! file and was synced to disk before the count was committed. The reverse
//! need not hold (a crash between the two leaves extra bytes, which are cut
//! off on next use), so a crash never loses a committed record and never
//! leaves a half-written one visible.

mod episodes;
mod group_commit;

pub use episodes::{AppendOutcome, EpisodeInfo, EpisodeState};

use sqlx::sqlite::{SqliteConnectOptions, SqlitePool, SqlitePoolOptions};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use vtp_proto::ids::CellId;

/// Name of the database file in the data directory.
pub const DATABASE_FILE: &str = "trainer.sqlite";

/// Connections in the pool: SQLite has one writer at a time, so more
/// would only queue inside SQLite instead of here.
const POOL_CONNECTIONS: u32 = 4;

/// Why the store could not do something.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("trainer database: {0}")]
    Database(#[from] sqlx::Error),
    #[error("trainer database schema: {0}")]
    Migration(#[from] sqlx::migrate::MigrateError),
    #[error("cell {cell} episode {episode}: record {index} is not valid: {reason}")]
    BadRecord {
        cell: CellId,
        episode: u64,
        index: u64,
        reason: String,
    },
    #[error(
        "cell {cell} episode {episode}: record {index} arrived but {committed} is the next to store (a gap: back-fill it)"
    )]
    Gap {
        cell: CellId,
        episode: u64,
        index: u64,
        committed: u64,
    },
    #[error(
        "cell {cell} episode {episode}: the file holds {file_bytes} bytes but {committed_bytes} are committed; the stored records were damaged and will be fetched again"
    )]
    FileShort {
        cell: CellId,
        episode: u64,
        file_bytes: u64,
        committed_bytes: u64,
    },
    #[error("cell {cell} episode {episode} is not in the store")]
    NoSuchEpisode { cell: CellId, episode: u64 },
    #[error("trainer database: a group of commit positions failed: {0}")]
    GroupCommit(String),
}

pub(crate) fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_owned(),
        source,
    }
}

/// The trainer's data directory, opened. Cheap to clone.
#[derive(Clone, Debug)]
pub struct Store {
    /// Metadata, commit positions and the job queue.
    pool: SqlitePool,
    /// The data directory.
    root: Arc<PathBuf>,
    /// The digest of each episode being streamed, kept up to date as its
    /// records are committed, so completing an episode does not read its
    /// whole file again (hundreds of MB for a long VGA demonstration).
    /// Shared by every clone; empty after a restart, when the file is read.
    digests: Arc<std::sync::Mutex<episodes::RunningDigests>>,
    /// Appends' commit positions, committed in groups (see
    /// `group_commit`). Shared by every clone.
    group: Arc<group_commit::GroupCommit>,
}

impl Store {
    /// Opens (creating) the data directory and brings its schema up to date.
    pub async fn open(root: impl Into<PathBuf>) -> Result<Store, StoreError> {
        let root = root.into();
        for directory in [root.clone(), root.join("episodes"), root.join("models")] {
            std::fs::create_dir_all(&directory).map_err(io_error(&directory))?;
        }
        // A commit position must survive a power cut, not only a crash.
        let pool =
            vtp_files::database::open_durable(&root.join(DATABASE_FILE), POOL_CONNECTIONS, false)
                .await?;
        sqlx::migrate!("./migrations").run(&pool).await?;
        Ok(Store {
            pool,
            root: Arc::new(root),
            digests: Default::default(),
            group: Default::default(),
        })
    }

    /// Opens an existing data directory for reading only (`vtp demos`):
    /// nothing is created, migrated or written, so it works on a
    /// directory this user may not write (a backup, another user's
    /// trainer) and never changes what a running trainer holds.
    pub async fn open_read_only(root: impl Into<PathBuf>) -> Result<Store, StoreError> {
        let root = root.into();
        let database = root.join(DATABASE_FILE);
        // A WAL database is read through its `-shm` index, which a reader
        // must create if no writer has it open. A running trainer keeps
        // `-wal` (and `-shm`) present; without them nobody is writing, and
        // the file can be read as it stands (`immutable`), creating nothing.
        let nobody_writing = !root.join(format!("{DATABASE_FILE}-wal")).exists();
        let options = SqliteConnectOptions::new()
            .filename(&database)
            .read_only(true)
            .immutable(nobody_writing)
            .busy_timeout(vtp_files::database::BUSY_TIMEOUT);
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options)
            .await?;
        Ok(Store {
            pool,
            root: Arc::new(root),
            digests: Default::default(),
            group: Default::default(),
        })
    }

    /// The connection pool, for the job queue beside the episodes.
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// The data directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Where finished jobs' model artifacts go.
    pub fn models_dir(&self) -> PathBuf {
        self.root.join("models")
    }

    /// Closes the pool, waiting for its connections to finish.
    pub async fn close(&self) {
        self.pool.close().await;
    }
}

pub(crate) fn now_unix_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests;
