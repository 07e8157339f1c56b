//! Artifacts being uploaded, staged on disk until their hash checks.
//!
//! ```text
//! DIR/uploads/HASH.N.part   one file per upload under way, bytes in order
//! ```
//!
//! An upload is one file that chunks are appended to, with a blake3 hasher
//! fed as they arrive, so completing it does not read the file again to
//! check its hash. In memory an upload is a file handle, a hasher and a
//! few numbers: the bytes live in the file (the page cache, not the
//! registry's heap), so a flood of partial uploads costs disk, bounded by
//! [`MAX_UPLOAD_BYTES_PER_IDENTITY`] and [`MAX_UPLOADS`], not memory.
//!
//! Resuming is as the protocol says ([`RegistryRequest::UploadArtifact`]):
//! every answer is the count of bytes held, a chunk at another offset is
//! answered with that count, a changed `total` drops the upload. Nothing
//! survives a restart (a hasher cannot be saved): [`Uploads::open`] deletes
//! what a previous run left, and the sender, answered `0`, starts over.
//!
//! Blocking file I/O: the service calls it off the async threads.
//!
//! [`RegistryRequest::UploadArtifact`]: vtp_proto::registry::RegistryRequest::UploadArtifact

use std::collections::HashMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use vtp_proto::registry::MAX_ARTIFACT_CHUNK;
use vtp_proto::{ContentHash, ContentHasher};

/// Directory of the staged uploads in the data directory. It is on the
/// same file system as the artifacts, so a finished upload is moved into
/// the store with a rename, not copied.
pub const UPLOADS_DIR: &str = "uploads";

/// Largest artifact accepted for upload (a VGA model with N = 50 is about
/// 60 MB).
pub const MAX_UPLOAD_BYTES: u64 = 512 << 20;

/// Uploads under way at the same time, whoever sends them. Full = the
/// idlest upload gives way if it is stalled (no bytes for
/// [`UPLOAD_STALLED_AFTER`]; its sender's next chunk is answered `0` and it
/// starts over); if none is, the new upload is refused
/// ([`UploadError::Full`]) and the ones under way keep their place until
/// they finish, stall or sit idle for [`UPLOAD_IDLE_TIMEOUT`].
///
/// Why not evict the idlest whatever its age (the rule before uploads were
/// staged on disk): anyone who starts uploads faster than an honest sender
/// finishes one would cancel every honest upload, over and over. Why not
/// only refuse: a flood that stopped sending would lock every sender out
/// for the idle timeout, longer than the trainer retries a refused model
/// (`MAX_PUBLISH_REFUSALS`, seconds apart). A live sender appends a chunk
/// far more often than every [`UPLOAD_STALLED_AFTER`], so it is never the
/// one that gives way.
pub const MAX_UPLOADS: usize = 4;

/// Bytes one identity may have staged at once: the sum of the announced
/// `total`s of its uploads under way (reserved when an upload starts, so
/// a live upload once accepted never fails half-way on the quota). Two of the
/// largest artifacts, so a sender can replace an upload before the old one
/// has timed out. Full = the identity's own stalled uploads (no bytes for
/// [`UPLOAD_STALLED_AFTER`]) give way, idlest first, until the new one
/// fits; if they do not free enough, the new upload is refused with
/// [`UploadError::QuotaExceeded`], which names the limit, and the
/// identity's uploads under way go on. The reasons are those given at
/// [`MAX_UPLOADS`]; once identities are authenticated a flood then only
/// refuses its own sender.
pub const MAX_UPLOAD_BYTES_PER_IDENTITY: u64 = 2 * MAX_UPLOAD_BYTES;

/// An upload with no new bytes for this long is deleted (its file
/// removed); a later chunk of it is answered `0` held, and its sender
/// starts over. Only chunks that add bytes count: answering a resent chunk
/// does not keep an upload alive.
pub const UPLOAD_IDLE_TIMEOUT: Duration = Duration::from_secs(60);

/// An upload with no new bytes for this long gives way to a new upload
/// when [`MAX_UPLOADS`] or its identity's quota is full. Ten seconds: a
/// 4 MiB chunk arrives in that time over anything faster than 400 kB/s.
pub const UPLOAD_STALLED_AFTER: Duration = Duration::from_secs(10);

/// Why a chunk was not taken. The text is for the person who sent it.
#[derive(Debug, thiserror::Error)]
pub enum UploadError {
    #[error(
        "a chunk of {bytes} bytes is larger than the {MAX_ARTIFACT_CHUNK} bytes a chunk may carry"
    )]
    ChunkTooLarge { bytes: usize },
    #[error("an artifact of {total} bytes is larger than the {MAX_UPLOAD_BYTES} accepted")]
    TooLarge { total: u64 },
    #[error(
        "uploader {identity} has {staged} bytes of uploads under way: another {total} would pass \
         the {MAX_UPLOAD_BYTES_PER_IDENTITY} bytes one uploader may stage at once; finish them, or \
         an upload of yours with no new bytes for {} s gives way",
        UPLOAD_STALLED_AFTER.as_secs()
    )]
    QuotaExceeded {
        identity: String,
        staged: u64,
        total: u64,
    },
    #[error(
        "the registry is receiving {MAX_UPLOADS} uploads already, the most it takes at once; \
         try again shortly (an upload with no new bytes for {} s gives way)",
        UPLOAD_STALLED_AFTER.as_secs()
    )]
    Full,
    #[error("artifact {hash} was announced as {announced} bytes, now {total}; start again")]
    TotalChanged {
        hash: ContentHash,
        announced: u64,
        total: u64,
    },
    #[error("artifact {hash}: bytes past its {total} announced; start again")]
    PastEnd { hash: ContentHash, total: u64 },
    #[error("the uploaded bytes hash to {found}, not {hash}; start again")]
    HashMismatch {
        hash: ContentHash,
        found: ContentHash,
    },
    #[error("staging an upload in {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl UploadError {
    /// A short name of the kind of refusal, for counters and rate-limited
    /// logs.
    pub fn kind(&self) -> &'static str {
        match self {
            UploadError::ChunkTooLarge { .. } => "chunk too large",
            UploadError::TooLarge { .. } => "artifact too large",
            UploadError::QuotaExceeded { .. } => "uploader quota",
            UploadError::Full => "uploads full",
            UploadError::TotalChanged { .. } => "total changed",
            UploadError::PastEnd { .. } => "past end",
            UploadError::HashMismatch { .. } => "hash mismatch",
            UploadError::Io { .. } => "staging i/o",
        }
    }
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> UploadError + '_ {
    move |source| UploadError::Io {
        path: path.to_owned(),
        source,
    }
}

/// A file that is deleted when this is dropped, unless [`TempFile::keep`]
/// took it: an upload's file goes with the upload, whichever way it ends.
#[derive(Debug)]
struct TempFile(Option<PathBuf>);

impl TempFile {
    fn path(&self) -> &Path {
        self.0.as_deref().expect("kept files are not used")
    }

    fn keep(&mut self) {
        self.0 = None;
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if let Some(path) = self.0.take()
            && let Err(error) = std::fs::remove_file(&path)
            && error.kind() != std::io::ErrorKind::NotFound
        {
            // Not lost: the next start-up removes every staging file.
            tracing::warn!(path = %path.display(), %error, "removing an upload's staging file");
        }
    }
}

/// One upload under way.
struct Upload {
    /// Its announced size.
    total: u64,
    /// Bytes appended so far, from offset 0.
    received: u64,
    /// Open for appending; removed with the upload.
    file: File,
    path: TempFile,
    /// blake3 of the bytes appended so far.
    hasher: ContentHasher,
    /// When bytes were last appended (see [`UPLOAD_IDLE_TIMEOUT`]).
    touched: Instant,
}

/// A complete upload whose bytes hash to its hash, synced to disk. The
/// file is deleted if this is dropped before [`Staged::moved`] (e.g. the
/// bytes are not a model).
#[derive(Debug)]
pub struct Staged {
    hash: ContentHash,
    size: u64,
    path: TempFile,
}

impl Staged {
    /// The artifact's hash (checked).
    pub fn hash(&self) -> ContentHash {
        self.hash
    }

    /// Its size in bytes.
    pub fn size(&self) -> u64 {
        self.size
    }

    /// Where its file is.
    pub fn path(&self) -> &Path {
        self.path.path()
    }

    /// Marks the file as moved away (renamed into the artifact store):
    /// it is no longer deleted on drop.
    pub fn moved(mut self) {
        self.path.keep();
    }
}

/// What a chunk made of its upload.
#[derive(Debug)]
pub enum Progress {
    /// This many bytes are held from offset 0: the next chunk starts
    /// there.
    Held(u64),
    /// Every byte arrived and the hash checks: the artifact is ready to be
    /// validated and stored.
    Complete(Staged),
}

/// An upload deleted for being idle, for the log.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Expired {
    pub hash: ContentHash,
    pub received: u64,
    pub total: u64,
}

/// What [`Uploads::open`] found left by a previous run and removed
/// (`bytes`: of the files; a directory counts as one file of no bytes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Leftovers {
    pub files: u64,
    pub bytes: u64,
}

/// The uploads under way, by uploader identity and artifact hash (at most
/// [`MAX_UPLOADS`]).
pub struct Uploads {
    directory: PathBuf,
    uploads: HashMap<(String, ContentHash), Upload>,
    /// Makes each staging file's name new within this run (the directory
    /// is emptied at start, and the data directory's lock keeps other
    /// processes out).
    serial: u64,
}

impl Uploads {
    /// Stages uploads in `data/uploads`, after deleting whatever a previous
    /// run (a crash, a kill) left there.
    pub fn open(data: &Path) -> Result<(Uploads, Leftovers), UploadError> {
        let directory = data.join(UPLOADS_DIR);
        std::fs::create_dir_all(&directory).map_err(io_error(&directory))?;
        let mut leftovers = Leftovers::default();
        for entry in std::fs::read_dir(&directory).map_err(io_error(&directory))? {
            let entry = entry.map_err(io_error(&directory))?;
            let path = entry.path();
            let metadata = entry.metadata().map_err(io_error(&path))?;
            if metadata.is_dir() {
                std::fs::remove_dir_all(&path).map_err(io_error(&path))?;
            } else {
                std::fs::remove_file(&path).map_err(io_error(&path))?;
                leftovers.bytes += metadata.len();
            }
            leftovers.files += 1;
        }
        Ok((
            Uploads {
                directory,
                uploads: HashMap::new(),
                serial: 0,
            },
            leftovers,
        ))
    }

    /// Uploads under way.
    pub fn len(&self) -> usize {
        self.uploads.len()
    }

    /// Whether none is under way.
    pub fn is_empty(&self) -> bool {
        self.uploads.is_empty()
    }

    /// Bytes `identity` has reserved: the announced sizes of its uploads
    /// under way.
    pub fn reserved_by(&self, identity: &str) -> u64 {
        self.uploads
            .iter()
            .filter(|((who, _), _)| who == identity)
            .map(|(_, upload)| upload.total)
            .sum()
    }

    /// Bytes written to staging files, over every upload.
    pub fn staged_bytes(&self) -> u64 {
        self.uploads.values().map(|upload| upload.received).sum()
    }

    /// Drops `identity`'s upload of `hash`, if any (e.g. the artifact is
    /// stored already).
    pub fn forget(&mut self, identity: &str, hash: &ContentHash) {
        self.uploads.remove(&(identity.to_owned(), *hash));
    }

    /// Deletes the uploads with no new bytes for [`UPLOAD_IDLE_TIMEOUT`]
    /// at `now`.
    pub fn expire(&mut self, now: Instant) -> Vec<Expired> {
        let mut expired = Vec::new();
        self.uploads.retain(|(_, hash), upload| {
            let idle = now.saturating_duration_since(upload.touched) >= UPLOAD_IDLE_TIMEOUT;
            if idle {
                expired.push(Expired {
                    hash: *hash,
                    received: upload.received,
                    total: upload.total,
                });
            }
            !idle
        });
        expired
    }

    /// Takes one chunk of `identity`'s upload of `hash` (see
    /// [`vtp_proto::registry::RegistryRequest::UploadArtifact`]) at `now`.
    /// Idle uploads are expired first, so they never count against a
    /// limit.
    pub fn chunk(
        &mut self,
        identity: &str,
        hash: ContentHash,
        total: u64,
        offset: u64,
        bytes: &[u8],
        now: Instant,
    ) -> Result<Progress, UploadError> {
        self.expire(now);
        if bytes.len() > MAX_ARTIFACT_CHUNK as usize {
            return Err(UploadError::ChunkTooLarge { bytes: bytes.len() });
        }
        if total > MAX_UPLOAD_BYTES {
            return Err(UploadError::TooLarge { total });
        }
        let key = (identity.to_owned(), hash);
        match self.uploads.get(&key) {
            Some(upload) if upload.total != total => {
                let announced = upload.total;
                self.uploads.remove(&key);
                return Err(UploadError::TotalChanged {
                    hash,
                    announced,
                    total,
                });
            }
            Some(_) => {}
            // Not under way (never started, expired, or the registry
            // restarted): the sender starts over from 0.
            None if offset != 0 => return Ok(Progress::Held(0)),
            None => {
                self.make_room(identity, total, now);
                let staged = self.reserved_by(identity);
                if staged + total > MAX_UPLOAD_BYTES_PER_IDENTITY {
                    return Err(UploadError::QuotaExceeded {
                        identity: identity.to_owned(),
                        staged,
                        total,
                    });
                }
                if self.uploads.len() >= MAX_UPLOADS {
                    return Err(UploadError::Full);
                }
                let upload = self.create(&hash, total, now)?;
                self.uploads.insert(key.clone(), upload);
            }
        }
        let upload = self.uploads.get_mut(&key).expect("present or inserted");
        if offset != upload.received {
            return Ok(Progress::Held(upload.received));
        }
        if offset + bytes.len() as u64 > total {
            self.uploads.remove(&key);
            return Err(UploadError::PastEnd { hash, total });
        }
        if let Err(error) = upload.file.write_all(bytes) {
            // The file may hold part of the chunk now: the upload is
            // dropped (and its file with it) rather than resumed from a
            // count that is no longer true.
            let error = io_error(upload.path.path())(error);
            self.uploads.remove(&key);
            return Err(error);
        }
        upload.hasher.update(bytes);
        upload.received += bytes.len() as u64;
        upload.touched = now;
        if upload.received < total {
            return Ok(Progress::Held(upload.received));
        }
        let upload = self.uploads.remove(&key).expect("present");
        let found = upload.hasher.finish();
        if found != hash {
            return Err(UploadError::HashMismatch { hash, found });
        }
        // Synced before the artifact store renames it into place: the store
        // promises a file it records survives a crash.
        upload
            .file
            .sync_all()
            .map_err(io_error(upload.path.path()))?;
        Ok(Progress::Complete(Staged {
            hash,
            size: total,
            path: upload.path,
        }))
    }

    /// Removes stalled uploads, idlest first, while `identity`'s new upload
    /// of `total` bytes would not fit: its own, for its quota; anyone's,
    /// for the count (see [`MAX_UPLOADS`]).
    fn make_room(&mut self, identity: &str, total: u64, now: Instant) {
        loop {
            let over_quota = self.reserved_by(identity) + total > MAX_UPLOAD_BYTES_PER_IDENTITY;
            let full = self.uploads.len() >= MAX_UPLOADS;
            if !over_quota && !full {
                return;
            }
            let Some(stalled) = self
                .uploads
                .iter()
                .filter(|((who, _), upload)| {
                    now.saturating_duration_since(upload.touched) >= UPLOAD_STALLED_AFTER
                        && (!over_quota || who == identity)
                })
                .min_by_key(|(_, upload)| upload.touched)
                .map(|(key, _)| key.clone())
            else {
                return;
            };
            if let Some(upload) = self.uploads.remove(&stalled) {
                tracing::info!(
                    artifact = %stalled.1,
                    uploader = %stalled.0,
                    received = upload.received,
                    total = upload.total,
                    "a stalled upload gave way to a new one"
                );
            }
        }
    }

    fn create(
        &mut self,
        hash: &ContentHash,
        total: u64,
        now: Instant,
    ) -> Result<Upload, UploadError> {
        self.serial += 1;
        let path = self.directory.join(format!("{hash}.{}.part", self.serial));
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(io_error(&path))?;
        Ok(Upload {
            total,
            received: 0,
            file,
            path: TempFile(Some(path)),
            hasher: ContentHasher::default(),
            touched: now,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ADA: &str = "ada";

    fn staging_files(data: &Path) -> Vec<(String, u64)> {
        let mut files: Vec<_> = std::fs::read_dir(data.join(UPLOADS_DIR))
            .unwrap()
            .map(|entry| {
                let entry = entry.unwrap();
                (
                    entry.file_name().to_string_lossy().into_owned(),
                    entry.metadata().unwrap().len(),
                )
            })
            .collect();
        files.sort();
        files
    }

    fn held(progress: Progress) -> u64 {
        match progress {
            Progress::Held(received) => received,
            Progress::Complete(staged) => panic!("complete early: {}", staged.hash()),
        }
    }

    #[test]
    fn an_upload_resumes_from_what_is_held_and_completes_with_its_hash() {
        let data = tempfile::tempdir().unwrap();
        let (mut uploads, _) = Uploads::open(data.path()).unwrap();
        let artifact: Vec<u8> = (0..10_000u32).map(|i| (i % 251) as u8).collect();
        let hash = ContentHash::of(&artifact);
        let total = artifact.len() as u64;
        let now = Instant::now();
        let chunk = |from: usize, to: usize| &artifact[from..to];

        // Not started: any offset but 0 is told to start at 0.
        assert_eq!(
            held(
                uploads
                    .chunk(ADA, hash, total, 4000, chunk(4000, 5000), now)
                    .unwrap()
            ),
            0
        );
        assert!(uploads.is_empty());
        assert_eq!(
            held(
                uploads
                    .chunk(ADA, hash, total, 0, chunk(0, 4000), now)
                    .unwrap()
            ),
            4000
        );
        // The answer was lost: the sender resends, and is told where to go on.
        assert_eq!(
            held(
                uploads
                    .chunk(ADA, hash, total, 0, chunk(0, 4000), now)
                    .unwrap()
            ),
            4000
        );
        // Out of order: ahead of what is held.
        assert_eq!(
            held(
                uploads
                    .chunk(ADA, hash, total, 8000, chunk(8000, 10_000), now)
                    .unwrap()
            ),
            4000
        );
        // The bytes are in the file, not held in memory.
        assert_eq!(staging_files(data.path()).len(), 1);
        assert_eq!(staging_files(data.path())[0].1, 4000);
        assert_eq!(uploads.staged_bytes(), 4000);
        assert_eq!(
            held(
                uploads
                    .chunk(ADA, hash, total, 4000, chunk(4000, 8000), now)
                    .unwrap()
            ),
            8000
        );
        let Progress::Complete(staged) = uploads
            .chunk(ADA, hash, total, 8000, chunk(8000, 10_000), now)
            .unwrap()
        else {
            panic!("not complete");
        };
        assert_eq!(staged.hash(), hash);
        assert_eq!(staged.size(), total);
        assert_eq!(std::fs::read(staged.path()).unwrap(), artifact);
        assert!(uploads.is_empty());
        // Dropped without being moved: the file goes.
        let path = staged.path().to_owned();
        drop(staged);
        assert!(!path.exists());
        assert!(staging_files(data.path()).is_empty());
    }

    #[test]
    fn a_changed_total_restarts_and_wrong_bytes_are_refused() {
        let data = tempfile::tempdir().unwrap();
        let (mut uploads, _) = Uploads::open(data.path()).unwrap();
        let artifact = vec![7u8; 3000];
        let hash = ContentHash::of(&artifact);
        let now = Instant::now();
        assert_eq!(
            held(
                uploads
                    .chunk(ADA, hash, 3000, 0, &artifact[..1000], now)
                    .unwrap()
            ),
            1000
        );
        let error = uploads
            .chunk(ADA, hash, 4000, 1000, &artifact[1000..2000], now)
            .unwrap_err();
        assert!(
            matches!(
                error,
                UploadError::TotalChanged {
                    announced: 3000,
                    total: 4000,
                    ..
                }
            ),
            "{error}"
        );
        assert!(error.to_string().contains("start again"), "{error}");
        assert!(uploads.is_empty());
        assert!(staging_files(data.path()).is_empty());
        // Started again: bytes past the total are refused, the upload goes.
        uploads.chunk(ADA, hash, 3000, 0, &artifact, now).ok();
        let other = ContentHash::of(b"something else");
        held(uploads.chunk(ADA, other, 10, 0, &[1; 6], now).unwrap());
        let error = uploads.chunk(ADA, other, 10, 6, &[1; 6], now).unwrap_err();
        assert!(matches!(error, UploadError::PastEnd { .. }), "{error}");
        // Bytes that do not hash to the announced hash.
        let error = uploads
            .chunk(ADA, other, 3, 0, &[1, 2, 3], now)
            .unwrap_err();
        assert!(matches!(error, UploadError::HashMismatch { .. }), "{error}");
        assert!(uploads.is_empty());
        assert!(staging_files(data.path()).is_empty());
        // Limits on sizes.
        let error = uploads
            .chunk(ADA, other, MAX_UPLOAD_BYTES + 1, 0, &[], now)
            .unwrap_err();
        assert!(matches!(error, UploadError::TooLarge { .. }), "{error}");
        let oversized = vec![0u8; MAX_ARTIFACT_CHUNK as usize + 1];
        let error = uploads
            .chunk(ADA, other, MAX_UPLOAD_BYTES, 0, &oversized, now)
            .unwrap_err();
        assert!(
            matches!(error, UploadError::ChunkTooLarge { .. }),
            "{error}"
        );
    }

    #[test]
    fn one_identity_is_refused_past_its_quota_and_the_count_is_bounded() {
        let data = tempfile::tempdir().unwrap();
        let (mut uploads, _) = Uploads::open(data.path()).unwrap();
        let now = Instant::now();
        let hash = |n: u8| ContentHash([n; 32]);
        // Two of the largest fill one identity's quota.
        held(
            uploads
                .chunk(ADA, hash(1), MAX_UPLOAD_BYTES, 0, &[0; 10], now)
                .unwrap(),
        );
        held(
            uploads
                .chunk(ADA, hash(2), MAX_UPLOAD_BYTES, 0, &[0; 10], now)
                .unwrap(),
        );
        assert_eq!(uploads.reserved_by(ADA), MAX_UPLOAD_BYTES_PER_IDENTITY);
        let error = uploads.chunk(ADA, hash(3), 1, 0, &[0], now).unwrap_err();
        assert!(
            matches!(error, UploadError::QuotaExceeded { staged, total: 1, .. } if staged == MAX_UPLOAD_BYTES_PER_IDENTITY),
            "{error}"
        );
        let message = error.to_string();
        assert!(
            message.contains(&MAX_UPLOAD_BYTES_PER_IDENTITY.to_string()) && message.contains(ADA),
            "{message}"
        );
        // The uploads under way are untouched, and go on.
        assert_eq!(uploads.len(), 2);
        assert_eq!(
            held(
                uploads
                    .chunk(ADA, hash(1), MAX_UPLOAD_BYTES, 10, &[0; 10], now)
                    .unwrap()
            ),
            20
        );
        // Another identity has its own quota, up to the global count.
        held(
            uploads
                .chunk("bob", hash(3), 100, 0, &[0; 10], now)
                .unwrap(),
        );
        held(
            uploads
                .chunk("bob", hash(4), 100, 0, &[0; 10], now)
                .unwrap(),
        );
        assert_eq!(uploads.len(), MAX_UPLOADS);
        let error = uploads
            .chunk("eve", hash(5), 100, 0, &[0; 10], now)
            .unwrap_err();
        assert!(matches!(error, UploadError::Full), "{error}");
        assert!(error.to_string().contains(&MAX_UPLOADS.to_string()));
        assert_eq!(staging_files(data.path()).len(), MAX_UPLOADS);
    }

    #[test]
    fn stalled_uploads_give_way_to_new_ones_and_live_ones_do_not() {
        let data = tempfile::tempdir().unwrap();
        let (mut uploads, _) = Uploads::open(data.path()).unwrap();
        let t0 = Instant::now();
        let at = |seconds: u64| t0 + Duration::from_secs(seconds);
        let hash = |n: u8| ContentHash([n; 32]);
        let start = |uploads: &mut Uploads, who: &str, n: u8, total: u64, time| {
            uploads.chunk(who, hash(n), total, 0, &[0; 10], time)
        };
        // Started 2 s apart: at 13 s, 1 and 2 are stalled, 3 and 4 are not.
        held(start(&mut uploads, ADA, 1, MAX_UPLOAD_BYTES, at(0)).unwrap());
        held(start(&mut uploads, "bob", 2, 100, at(2)).unwrap());
        held(start(&mut uploads, ADA, 3, MAX_UPLOAD_BYTES, at(4)).unwrap());
        held(start(&mut uploads, "bob", 4, 100, at(6)).unwrap());
        assert_eq!(uploads.len(), MAX_UPLOADS);

        // The count is full: the idlest stalled upload, whoever's, gives way.
        held(start(&mut uploads, "eve", 5, 100, at(13)).unwrap());
        assert_eq!(uploads.len(), MAX_UPLOADS);
        assert_eq!(
            held(
                uploads
                    .chunk(ADA, hash(1), MAX_UPLOAD_BYTES, 10, &[0; 10], at(13))
                    .unwrap()
            ),
            0,
            "the upload that gave way starts over"
        );
        held(start(&mut uploads, "eve", 6, 100, at(13)).unwrap());
        // Now none is stalled: refused, and the live ones keep their place.
        let error = start(&mut uploads, "eve", 7, 100, at(13)).unwrap_err();
        assert!(matches!(error, UploadError::Full), "{error}");
        for (who, n, total) in [(ADA, 3, MAX_UPLOAD_BYTES), ("bob", 4, 100), ("eve", 5, 100)] {
            assert_eq!(
                held(
                    uploads
                        .chunk(who, hash(n), total, 10, &[0; 10], at(13))
                        .unwrap()
                ),
                20
            );
        }
        assert_eq!(staging_files(data.path()).len(), MAX_UPLOADS);
    }

    #[test]
    fn past_its_quota_only_an_identitys_own_stalled_uploads_give_way() {
        let data = tempfile::tempdir().unwrap();
        let (mut uploads, _) = Uploads::open(data.path()).unwrap();
        let t0 = Instant::now();
        let at = |seconds: u64| t0 + Duration::from_secs(seconds);
        let hash = |n: u8| ContentHash([n; 32]);
        held(
            uploads
                .chunk("bob", hash(9), 100, 0, &[0; 10], at(0))
                .unwrap(),
        );
        held(
            uploads
                .chunk(ADA, hash(1), MAX_UPLOAD_BYTES, 0, &[0; 10], at(0))
                .unwrap(),
        );
        held(
            uploads
                .chunk(ADA, hash(2), MAX_UPLOAD_BYTES, 0, &[0; 10], at(5))
                .unwrap(),
        );
        // Ada's quota is full; her upload 1 has stalled and gives way.
        held(uploads.chunk(ADA, hash(3), 1, 0, &[], at(10)).unwrap());
        assert_eq!(uploads.reserved_by(ADA), MAX_UPLOAD_BYTES + 1);
        // Another would need ada's live upload 2's room: refused, though
        // bob's upload has stalled too (it is not ada's to take).
        let error = uploads
            .chunk(ADA, hash(4), MAX_UPLOAD_BYTES, 0, &[0; 10], at(10))
            .unwrap_err();
        assert!(
            matches!(error, UploadError::QuotaExceeded { .. }),
            "{error}"
        );
        assert_eq!(uploads.len(), 3);
        assert_eq!(uploads.reserved_by("bob"), 100);
    }

    #[test]
    fn an_idle_upload_expires_and_a_late_chunk_starts_over() {
        let data = tempfile::tempdir().unwrap();
        let (mut uploads, _) = Uploads::open(data.path()).unwrap();
        let start = Instant::now();
        let idle = ContentHash([1; 32]);
        let busy = ContentHash([2; 32]);
        held(uploads.chunk(ADA, idle, 100, 0, &[0; 10], start).unwrap());
        held(uploads.chunk(ADA, busy, 100, 0, &[0; 10], start).unwrap());
        let later = start + UPLOAD_IDLE_TIMEOUT / 2;
        held(uploads.chunk(ADA, busy, 100, 10, &[0; 10], later).unwrap());
        // A resend adds nothing and does not keep the upload alive.
        held(uploads.chunk(ADA, idle, 100, 0, &[0; 10], later).unwrap());
        assert!(uploads.expire(start + UPLOAD_IDLE_TIMEOUT / 2).is_empty());

        let expired = uploads.expire(start + UPLOAD_IDLE_TIMEOUT);
        assert_eq!(
            expired,
            vec![Expired {
                hash: idle,
                received: 10,
                total: 100
            }]
        );
        assert_eq!(staging_files(data.path()).len(), 1);
        // Its sender's next chunk is told to start from 0.
        let late = start + UPLOAD_IDLE_TIMEOUT + Duration::from_secs(1);
        assert_eq!(
            held(uploads.chunk(ADA, idle, 100, 10, &[0; 10], late).unwrap()),
            0
        );
        // The chunk that finds the other idle expires it first.
        let much_later = later + UPLOAD_IDLE_TIMEOUT;
        held(
            uploads
                .chunk(ADA, idle, 100, 0, &[0; 10], much_later)
                .unwrap(),
        );
        assert_eq!(uploads.len(), 1);
        assert_eq!(uploads.staged_bytes(), 10);
        assert_eq!(staging_files(data.path()).len(), 1);
    }

    #[test]
    fn leftovers_of_a_crash_are_removed_at_start() {
        let data = tempfile::tempdir().unwrap();
        {
            let (mut uploads, leftovers) = Uploads::open(data.path()).unwrap();
            assert_eq!(leftovers, Leftovers::default());
            held(
                uploads
                    .chunk(ADA, ContentHash([1; 32]), 100, 0, &[0; 40], Instant::now())
                    .unwrap(),
            );
            // A crash: the process ends without dropping anything.
            std::mem::forget(uploads);
        }
        std::fs::write(data.path().join(UPLOADS_DIR).join("stray.part"), [0; 2]).unwrap();
        std::fs::create_dir(data.path().join(UPLOADS_DIR).join("stray-dir")).unwrap();
        assert_eq!(staging_files(data.path()).len(), 3);
        let (uploads, leftovers) = Uploads::open(data.path()).unwrap();
        assert_eq!(
            leftovers,
            Leftovers {
                files: 3,
                bytes: 42
            }
        );
        assert!(uploads.is_empty());
        assert!(staging_files(data.path()).is_empty());
    }
}
