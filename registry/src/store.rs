//! The registry's data directory: the SQLite database, the signing key and
//! the artifact files.
//!
//! ```text
//! DIR/registry.sqlite            models, versions, cells, rollouts, deployments, audit
//! DIR/registry.key               ed25519 secret (32 bytes, mode 0600), made at first start
//! DIR/artifacts/ab/abcd....vtpm  artifacts by blake3, written atomically
//! DIR/uploads/HASH.N.part       uploads under way (crate::uploads), deleted at start
//! ```

use crate::trust::{RandomnessError, RegistryKey, SECRET_KEY_LEN};
use sqlx::sqlite::{SqliteConnection, SqlitePool};
use std::fmt::Display;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use vtp_proto::ArtifactError;
use vtp_proto::ContentHash;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::registry::{ModelVersion, RolloutId, RolloutState};

/// Name of the database file in the data directory.
pub const DATABASE_FILE: &str = "registry.sqlite";
/// Name of the signing key file in the data directory.
pub const KEY_FILE: &str = "registry.key";
/// Directory of the artifact files in the data directory.
pub const ARTIFACTS_DIR: &str = "artifacts";

/// Connections in the pool: SQLite has one writer at a time.
const POOL_CONNECTIONS: u32 = 4;

/// Why the registry could not do something. The text of a refusal is
/// meant for the fleet manager who asked.
#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("registry database: {0}")]
    Database(#[from] sqlx::Error),
    #[error("registry database schema: {0}")]
    Migration(#[from] sqlx::migrate::MigrateError),
    #[error(transparent)]
    Randomness(#[from] RandomnessError),
    #[error("signing key {path}: {reason}")]
    KeyFile { path: PathBuf, reason: String },
    #[error("artifact {hash} is not in the registry")]
    NoSuchArtifact { hash: ContentHash },
    #[error(
        "artifact {hash} at {path} is corrupt: {found}; restore it from a backup or register the model again"
    )]
    CorruptArtifact {
        hash: ContentHash,
        path: PathBuf,
        found: String,
    },
    #[error("artifact {hash} is {total} bytes: offset {offset} is past its end")]
    OffsetPastEnd {
        hash: ContentHash,
        offset: u64,
        total: u64,
    },
    #[error("the artifact is not a vtp model: {0}")]
    NotAModel(#[source] ArtifactError),
    #[error("model {0} does not exist")]
    NoSuchModel(ModelName),
    #[error("version {0} does not exist")]
    NoSuchVersion(ModelVersion),
    #[error("model {model} plays task {task}, not {requested}: register it under another name")]
    TaskMismatch {
        model: ModelName,
        task: TaskId,
        requested: TaskId,
    },
    #[error("{0} does not exist")]
    NoSuchRollout(RolloutId),
    #[error(
        "cell {0} has never been seen by the registry (is its name right, has its edge ever started?)"
    )]
    UnknownCell(CellId),
    #[error(
        "cell {cell} is already in {rollout} ({state}, asked by {requested_by}); wait for it to finish or roll it back"
    )]
    CellBusy {
        cell: CellId,
        rollout: RolloutId,
        state: RolloutState,
        requested_by: String,
    },
    #[error("rollout refused: {0}")]
    BadRollout(String),
    #[error("nothing to roll back: {0}")]
    NothingToRollBack(String),
    #[error("the stored {what} does not read back: {reason}")]
    Corrupt { what: &'static str, reason: String },
}

pub(crate) fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> RegistryError + '_ {
    move |source| RegistryError::Io {
        path: path.to_owned(),
        source,
    }
}

/// A stored text that must parse (an ID, a state name).
pub(crate) fn parse<T>(what: &'static str, text: &str) -> Result<T, RegistryError>
where
    T: FromStr,
    T::Err: Display,
{
    text.parse()
        .map_err(|error: T::Err| RegistryError::Corrupt {
            what,
            reason: format!("{text:?}: {error}"),
        })
}

/// `name` and `version` columns as a [`ModelVersion`].
pub(crate) fn model_version(name: &str, version: i64) -> Result<ModelVersion, RegistryError> {
    Ok(ModelVersion::new(
        parse("model name", name)?,
        u32::try_from(version).map_err(|_| RegistryError::Corrupt {
            what: "version number",
            reason: version.to_string(),
        })?,
    ))
}

/// `name` and `version` columns that may both be NULL.
pub(crate) fn optional_model_version(
    name: Option<String>,
    version: Option<i64>,
) -> Result<Option<ModelVersion>, RegistryError> {
    match (name, version) {
        (Some(name), Some(version)) => Ok(Some(model_version(&name, version)?)),
        _ => Ok(None),
    }
}

pub(crate) fn now_unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// Appends one audit entry, in the caller's transaction.
pub(crate) async fn audit(
    connection: &mut SqliteConnection,
    actor: &str,
    action: &str,
    subject: &str,
    detail: &str,
) -> Result<(), RegistryError> {
    sqlx::query(
        "INSERT INTO audit (at_unix_ms, actor, action, subject, detail) VALUES (?, ?, ?, ?, ?)",
    )
    .bind(now_unix_ms() as i64)
    .bind(actor)
    .bind(action)
    .bind(subject)
    .bind(detail)
    .execute(connection)
    .await?;
    Ok(())
}

/// The audit actor of a cell's report.
pub(crate) fn cell_actor(cell: &CellId) -> String {
    format!("cell:{cell}")
}

/// The audit actor of what the registry does by itself.
pub(crate) const REGISTRY_ACTOR: &str = "registry";

/// The shared state of an open registry.
#[derive(Debug)]
pub(crate) struct Inner {
    /// The database.
    pub(crate) pool: SqlitePool,
    /// The data directory.
    pub(crate) root: PathBuf,
    /// Signs artifact hashes and deployment orders.
    pub(crate) key: RegistryKey,
    /// Serialises this process's changes, so that a check and the change
    /// it allows (a cell is free -> the rollout takes it) cannot interleave
    /// with another; the database's constraints guard against another
    /// process.
    pub(crate) writer: tokio::sync::Mutex<()>,
    /// Artifacts whose whole file matched its hash lately, and when: a
    /// rollout's cells all start their transfer within seconds, and
    /// reading and hashing the whole file for each of them was the
    /// registry's largest cost in a rollout.
    pub(crate) verified:
        std::sync::Mutex<std::collections::HashMap<ContentHash, std::time::Instant>>,
    /// Held while a whole file is checked: the cells of a rollout ask for
    /// their first chunk at the same moment, and without it each of them
    /// read and hashed the whole file before any check was remembered.
    /// The ones that waited find the check in `verified`.
    pub(crate) checking: std::sync::Mutex<()>,
    /// Whole-file checks made for transfers, for the test that a burst of
    /// first chunks makes one.
    pub(crate) whole_file_checks: std::sync::atomic::AtomicU64,
}

/// The model registry, opened on its data directory. Cheap to clone.
#[derive(Clone, Debug)]
pub struct Registry {
    /// Shared by every clone.
    pub(crate) inner: Arc<Inner>,
}

impl Registry {
    /// Opens (creating) the data directory: the database with its schema
    /// up to date, and the signing key (made on first start). Call
    /// [`Registry::resume_after_restart`] before serving.
    pub async fn open(root: impl Into<PathBuf>) -> Result<Registry, RegistryError> {
        Registry::open_signing_with(root, None).await
    }

    /// As [`Registry::open`], signing with `secret` (the registry's fleet
    /// identity's key, so that what it signs can be checked against its
    /// credential) instead of the data directory's own key.
    pub async fn open_signing_with(
        root: impl Into<PathBuf>,
        secret: Option<[u8; SECRET_KEY_LEN]>,
    ) -> Result<Registry, RegistryError> {
        let root = root.into();
        for directory in [root.clone(), root.join(ARTIFACTS_DIR)] {
            std::fs::create_dir_all(&directory).map_err(io_error(&directory))?;
        }
        let key = match secret {
            Some(secret) => RegistryKey::from_secret_bytes(&secret),
            None => load_or_create_key(&root.join(KEY_FILE))?,
        };
        // A recorded deployment must survive a power cut, not only a crash.
        let pool =
            vtp_files::database::open_durable(&root.join(DATABASE_FILE), POOL_CONNECTIONS, true)
                .await?;
        sqlx::migrate!("./migrations").run(&pool).await?;
        Ok(Registry {
            inner: Arc::new(Inner {
                pool,
                root,
                key,
                writer: tokio::sync::Mutex::new(()),
                verified: Default::default(),
                checking: Default::default(),
                whole_file_checks: Default::default(),
            }),
        })
    }

    /// The registry's public key, for edges to pin.
    pub fn public_key(&self) -> [u8; 32] {
        self.inner.key.public_key()
    }

    /// The data directory.
    pub fn root(&self) -> &Path {
        &self.inner.root
    }

    /// Closes the database, waiting for its connections to finish.
    pub async fn close(&self) {
        self.inner.pool.close().await;
    }

    pub(crate) fn pool(&self) -> &SqlitePool {
        &self.inner.pool
    }

    /// A transaction that takes SQLite's write lock at its start, so that
    /// what it reads cannot change before it writes, also when another
    /// process shares the database (a deferred one would fail with
    /// "database is locked" where it should wait).
    pub(crate) async fn begin_write(
        &self,
    ) -> Result<sqlx::Transaction<'static, sqlx::Sqlite>, RegistryError> {
        Ok(self.inner.pool.begin_with("BEGIN IMMEDIATE").await?)
    }
}

/// The key in `path`, or a new one written there (0600, synced, renamed
/// into place so a crash never leaves half a key).
fn load_or_create_key(path: &Path) -> Result<RegistryKey, RegistryError> {
    let key_error = |reason: String| RegistryError::KeyFile {
        path: path.to_owned(),
        reason,
    };
    match std::fs::read(path) {
        Ok(bytes) => {
            let mode = std::fs::metadata(path)
                .map_err(io_error(path))?
                .permissions()
                .mode();
            if mode & 0o077 != 0 {
                return Err(key_error(format!(
                    "is readable by others (mode {:o}); `chmod 600` it",
                    mode & 0o777
                )));
            }
            let secret: [u8; SECRET_KEY_LEN] = bytes.as_slice().try_into().map_err(|_| {
                key_error(format!(
                    "is {} bytes, a key is {SECRET_KEY_LEN}",
                    bytes.len()
                ))
            })?;
            Ok(RegistryKey::from_secret_bytes(&secret))
        }
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => {
            let key = RegistryKey::generate()?;
            vtp_files::write_atomically(path, &key.secret_bytes(), vtp_files::Access::Private)
                .map_err(crate::artifacts::written)?;
            Ok(key)
        }
        Err(error) => Err(io_error(path)(error)),
    }
}

/// Makes a rename in `directory` durable.
pub(crate) fn sync_directory(directory: &Path) -> Result<(), RegistryError> {
    vtp_files::sync_directory(directory).map_err(crate::artifacts::written)
}
