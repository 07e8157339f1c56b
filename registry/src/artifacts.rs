//! Artifact files, content-addressed beside the database.
//!
//! An artifact lives at `artifacts/ab/abcdef....vtpm`, named by the blake3
//! of its bytes. It is written to a temporary file in the same directory,
//! synced and renamed into place, so a reader (or a crash) sees the whole
//! file or none. Storing bytes already stored writes nothing. Every read
//! checks size and hash, so a damaged file is reported, never served.
//! An upload, staged on disk ([`crate::uploads`]), is renamed into place
//! instead of written again.

use crate::store::{Registry, RegistryError, io_error, now_unix_ms, sync_directory};
use crate::uploads::Staged;
use sqlx::Row;
use sqlx::sqlite::SqliteConnection;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use vtp_proto::ContentHash;
use vtp_proto::registry::{ArtifactIdentity, MAX_ARTIFACT_CHUNK, SignedArtifactHash};
use vtp_proto::wire;

/// One piece of an artifact, for transfer in chunks.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ArtifactChunk {
    /// Where in the artifact `bytes` start.
    pub offset: u64,
    /// The artifact's whole size.
    pub total: u64,
    /// The piece (empty at the end).
    pub bytes: Vec<u8>,
}

/// The file of `hash`, relative to the data directory.
pub fn artifact_location(hash: &ContentHash) -> PathBuf {
    let hex = hash.to_string();
    Path::new(crate::store::ARTIFACTS_DIR)
        .join(&hex[..2])
        .join(format!("{hex}.vtpm"))
}

/// Writes `bytes` as the artifact file at `path` unless a sound copy is
/// there already. Blocking: run it off the async threads.
fn write_artifact_file(path: &Path, bytes: &[u8], hash: &ContentHash) -> Result<(), RegistryError> {
    if let Ok(existing) = std::fs::read(path)
        && ContentHash::of(&existing) == *hash
    {
        return Ok(());
    }
    let directory = path.parent().expect("artifact paths have a directory");
    std::fs::create_dir_all(directory).map_err(io_error(directory))?;
    vtp_files::write_atomically(path, bytes, vtp_files::Access::Shared).map_err(written)
}

pub(crate) fn written(error: vtp_files::WriteError) -> RegistryError {
    io_error(&error.path)(error.source)
}

/// Moves a staged upload to `path`. The rename replaces a file already
/// there, atomically: its name is the hash the staged bytes were checked
/// against, so it held the same bytes or was damaged. Blocking.
fn adopt_staged_file(staged: Staged, path: &Path) -> Result<(), RegistryError> {
    let directory = path.parent().expect("artifact paths have a directory");
    std::fs::create_dir_all(directory).map_err(io_error(directory))?;
    match std::fs::rename(staged.path(), path) {
        Ok(()) => staged.moved(),
        // The artifacts directory was put on another file system: copy,
        // with the same temporary file, sync and rename. Reads the
        // artifact into memory once (the upload's completion did already).
        Err(error) if error.kind() == std::io::ErrorKind::CrossesDevices => {
            let bytes = std::fs::read(staged.path()).map_err(io_error(staged.path()))?;
            return write_artifact_file(path, &bytes, &staged.hash());
        }
        Err(error) => return Err(io_error(path)(error)),
    }
    sync_directory(directory)
}

impl Registry {
    /// Stores `bytes` as a signed artifact and returns their hash (nothing
    /// is written if they are stored already).
    pub async fn put_artifact(&self, bytes: &[u8]) -> Result<ContentHash, RegistryError> {
        let hash = self.write_artifact(bytes).await?;
        let mut connection = self.pool().acquire().await?;
        self.record_artifact(&mut connection, &hash, bytes.len() as u64)
            .await?;
        Ok(hash)
    }

    /// Stores a complete upload as a signed artifact by renaming its
    /// staging file into place (no copy; the upload synced it), then
    /// syncing the directory, as [`Registry::put_artifact`] does with its
    /// temporary file. The caller has validated the bytes.
    pub async fn put_staged_artifact(&self, staged: Staged) -> Result<ContentHash, RegistryError> {
        let hash = staged.hash();
        let size = staged.size();
        let path = self.root().join(artifact_location(&hash));
        tokio::task::spawn_blocking(move || adopt_staged_file(staged, &path))
            .await
            .map_err(|error| RegistryError::Io {
                path: artifact_location(&hash),
                source: std::io::Error::other(error),
            })??;
        let mut connection = self.pool().acquire().await?;
        self.record_artifact(&mut connection, &hash, size).await?;
        Ok(hash)
    }

    /// The file part of [`Registry::put_artifact`].
    pub(crate) async fn write_artifact(&self, bytes: &[u8]) -> Result<ContentHash, RegistryError> {
        let hash = ContentHash::of(bytes);
        let path = self.root().join(artifact_location(&hash));
        let owned = bytes.to_vec();
        tokio::task::spawn_blocking(move || write_artifact_file(&path, &owned, &hash))
            .await
            .map_err(|error| RegistryError::Io {
                path: artifact_location(&hash),
                source: std::io::Error::other(error),
            })??;
        Ok(hash)
    }

    /// The database part: the artifact's row with its signature (kept if
    /// there is one).
    pub(crate) async fn record_artifact(
        &self,
        connection: &mut SqliteConnection,
        hash: &ContentHash,
        bytes: u64,
    ) -> Result<(), RegistryError> {
        let signed = self
            .inner
            .key
            .sign_artifact(&ArtifactIdentity { hash: *hash, bytes });
        sqlx::query(
            "INSERT INTO artifacts (hash, bytes, location, signature, stored_unix_ms)
             VALUES (?, ?, ?, ?, ?) ON CONFLICT (hash) DO NOTHING",
        )
        .bind(hash.to_string())
        .bind(bytes as i64)
        .bind(artifact_location(hash).to_string_lossy().into_owned())
        .bind(wire::encode(&signed))
        .bind(now_unix_ms() as i64)
        .execute(connection)
        .await?;
        Ok(())
    }

    async fn artifact_row(&self, hash: &ContentHash) -> Result<(PathBuf, u64), RegistryError> {
        let row = sqlx::query("SELECT location, bytes FROM artifacts WHERE hash = ?")
            .bind(hash.to_string())
            .fetch_optional(self.pool())
            .await?
            .ok_or(RegistryError::NoSuchArtifact { hash: *hash })?;
        Ok((
            self.root().join(row.get::<String, _>(0)),
            row.get::<i64, _>(1) as u64,
        ))
    }

    /// The artifact's bytes, checked against its hash and size.
    pub async fn read_artifact(&self, hash: &ContentHash) -> Result<Vec<u8>, RegistryError> {
        let (path, size) = self.artifact_row(hash).await?;
        let hash = *hash;
        let inner = self.inner.clone();
        tokio::task::spawn_blocking(move || {
            // A failed check also stops the transfers' shortcut; a good one
            // is not remembered (only transfers are: they come in bursts).
            read_checked(&path, &hash, size).inspect_err(|_| inner.forget_verified(&hash))
        })
        .await
        .map_err(|error| RegistryError::Io {
            path: artifact_location(&hash),
            source: std::io::Error::other(error),
        })?
    }

    /// Up to `max_bytes` (capped at [`MAX_ARTIFACT_CHUNK`]) of the artifact
    /// from `offset`. The chunk at offset 0 checks the whole file's hash
    /// first (unless it matched within [`VERIFIED_FOR`]), so a transfer of a
    /// damaged artifact fails at its start; later chunks are read as they
    /// are (the receiver checks the hash of the whole against the signed
    /// order).
    pub async fn artifact_chunk(
        &self,
        hash: &ContentHash,
        offset: u64,
        max_bytes: u32,
    ) -> Result<ArtifactChunk, RegistryError> {
        let (path, total) = self.artifact_row(hash).await?;
        if offset > total {
            return Err(RegistryError::OffsetPastEnd {
                hash: *hash,
                offset,
                total,
            });
        }
        let hash = *hash;
        let length = (total - offset).min(u64::from(max_bytes.min(MAX_ARTIFACT_CHUNK)));
        let inner = self.inner.clone();
        tokio::task::spawn_blocking(move || {
            if offset == 0 {
                inner.check_once(&path, &hash, total)?;
            }
            let mut bytes = vec![0u8; length as usize];
            let mut file = std::fs::File::open(&path).map_err(io_error(&path))?;
            // A file cut short since its check is caught without reading it.
            let on_disk = file.metadata().map_err(io_error(&path))?.len();
            if on_disk != total {
                inner.forget_verified(&hash);
                return Err(RegistryError::CorruptArtifact {
                    hash,
                    path: path.clone(),
                    found: format!("the file is {on_disk} bytes, {total} were stored"),
                });
            }
            file.seek(SeekFrom::Start(offset))
                .and_then(|_| file.read_exact(&mut bytes))
                .map_err(|error| RegistryError::CorruptArtifact {
                    hash,
                    path: path.clone(),
                    found: format!("reading {length} bytes at {offset}: {error}"),
                })?;
            Ok(ArtifactChunk {
                offset,
                total,
                bytes,
            })
        })
        .await
        .map_err(|error| RegistryError::Io {
            path: artifact_location(&hash),
            source: std::io::Error::other(error),
        })?
    }

    /// The registry's signature over the artifact's hash and size.
    pub async fn signed_artifact_hash(
        &self,
        hash: &ContentHash,
    ) -> Result<SignedArtifactHash, RegistryError> {
        let blob: Vec<u8> = sqlx::query_scalar("SELECT signature FROM artifacts WHERE hash = ?")
            .bind(hash.to_string())
            .fetch_optional(self.pool())
            .await?
            .ok_or(RegistryError::NoSuchArtifact { hash: *hash })?;
        wire::decode(&blob).map_err(|error| RegistryError::Corrupt {
            what: "artifact signature",
            reason: error.to_string(),
        })
    }
}

/// How long a whole-file check of an artifact stands for the transfers
/// that start after it: long enough for one rollout's cells, short enough
/// that a file damaged on disk since is caught at the next rollout's first
/// transfer (a cell checks the whole hash itself in any case).
pub const VERIFIED_FOR: std::time::Duration = std::time::Duration::from_secs(60);
/// Artifacts remembered as checked; beyond it the oldest is forgotten (it
/// is checked again on its next transfer).
const MAX_VERIFIED: usize = 64;

impl crate::store::Inner {
    fn recently_verified(&self, hash: &ContentHash) -> bool {
        let verified = self.verified.lock().unwrap_or_else(|p| p.into_inner());
        verified
            .get(hash)
            .is_some_and(|at| at.elapsed() < VERIFIED_FOR)
    }

    /// Checks the whole file of `hash` unless it matched within
    /// [`VERIFIED_FOR`]; one check at a time, so the cells of a rollout
    /// that ask at once wait for one check instead of each making its own.
    fn check_once(&self, path: &Path, hash: &ContentHash, size: u64) -> Result<(), RegistryError> {
        let _one_at_a_time = self.checking.lock().unwrap_or_else(|p| p.into_inner());
        if self.recently_verified(hash) {
            return Ok(());
        }
        self.whole_file_checks
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        check_file(path, hash, size).inspect_err(|_| self.forget_verified(hash))?;
        self.verified_now(*hash);
        Ok(())
    }

    pub(crate) fn forget_verified(&self, hash: &ContentHash) {
        let mut verified = self.verified.lock().unwrap_or_else(|p| p.into_inner());
        verified.remove(hash);
    }

    fn verified_now(&self, hash: ContentHash) {
        let mut verified = self.verified.lock().unwrap_or_else(|p| p.into_inner());
        verified.retain(|_, at| at.elapsed() < VERIFIED_FOR);
        if verified.len() >= MAX_VERIFIED
            && let Some(oldest) = verified.iter().min_by_key(|(_, at)| **at).map(|(h, _)| *h)
        {
            verified.remove(&oldest);
        }
        verified.insert(hash, std::time::Instant::now());
    }
}

/// Checks the file's size and hash, reading it through one small buffer
/// (not into memory whole: the registry serves many cells at once).
fn check_file(path: &Path, hash: &ContentHash, size: u64) -> Result<(), RegistryError> {
    let mut file = open_stored(path, hash)?;
    let mut hasher = vtp_proto::model::ContentHasher::default();
    let mut buffer = vec![0u8; CHECK_BUFFER_BYTES];
    let mut read = 0u64;
    loop {
        let got = match file.read(&mut buffer) {
            Ok(0) => break,
            Ok(got) => got,
            Err(error) if error.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(error) => return Err(io_error(path)(error)),
        };
        hasher.update(&buffer[..got]);
        read += got as u64;
    }
    judge_stored(path, hash, size, read, || hasher.finish())
}

/// The stored file of `hash`; a missing one is a corrupt artifact (its row
/// says it is there).
fn open_stored(path: &Path, hash: &ContentHash) -> Result<std::fs::File, RegistryError> {
    match std::fs::File::open(path) {
        Ok(file) => Ok(file),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => {
            Err(corrupt(path, hash, "the file is missing".into()))
        }
        Err(error) => Err(io_error(path)(error)),
    }
}

/// A stored file of `read` bytes against its row: the size first, then
/// the hash (`found`, computed only for the right size).
fn judge_stored(
    path: &Path,
    hash: &ContentHash,
    size: u64,
    read: u64,
    found: impl FnOnce() -> ContentHash,
) -> Result<(), RegistryError> {
    if read != size {
        return Err(corrupt(
            path,
            hash,
            format!("the file is {read} bytes, {size} were stored"),
        ));
    }
    let found = found();
    if found != *hash {
        return Err(corrupt(path, hash, format!("its bytes hash to {found}")));
    }
    Ok(())
}

fn corrupt(path: &Path, hash: &ContentHash, found: String) -> RegistryError {
    RegistryError::CorruptArtifact {
        hash: *hash,
        path: path.to_owned(),
        found,
    }
}

/// The read size of a whole-file check: large enough for blake3's wide
/// kernels, small enough to stay in cache.
const CHECK_BUFFER_BYTES: usize = 1 << 20;

fn read_checked(path: &Path, hash: &ContentHash, size: u64) -> Result<Vec<u8>, RegistryError> {
    let mut bytes = Vec::new();
    open_stored(path, hash)?
        .read_to_end(&mut bytes)
        .map_err(io_error(path))?;
    judge_stored(path, hash, size, bytes.len() as u64, || {
        ContentHash::of(&bytes)
    })?;
    Ok(bytes)
}
