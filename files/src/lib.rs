//! Files that appear whole or not at all, the one way the workspace writes
//! anything it promises to keep (models, keys, credentials, deployment
//! state, reports, plots).
//!
//! A write goes to a temporary file beside its destination (same
//! directory, so the rename stays on one file system; a random name, so
//! two writers never share it), created with its final permissions (a
//! secret is never readable by others, not even for a moment), synced,
//! renamed over the destination, and the directory synced so the rename
//! itself survives a power cut. After a crash the destination holds the
//! old bytes or the new ones; a failed write removes its temporary file.
//! Synchronous: async callers reach it through `spawn_blocking`.

#[cfg(feature = "sqlite")]
pub mod database;
mod watched;

pub use watched::WatchedFile;

use std::fs::{File, Permissions};
use std::io::{self, Write};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use tempfile::NamedTempFile;

/// Who may read a file once it is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// Everyone may read it, the owner write it (0644): models,
    /// certificates, state, reports.
    Shared,
    /// Only the owner (0600): private keys.
    Private,
}

impl Access {
    fn mode(self) -> u32 {
        match self {
            Access::Shared => 0o644,
            Access::Private => 0o600,
        }
    }
}

/// A write that did not happen; the destination is as it was.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct WriteError {
    /// The file (or directory) it failed on.
    pub path: PathBuf,
    /// Why.
    #[source]
    pub source: io::Error,
}

impl WriteError {
    fn at(path: &Path) -> impl FnOnce(io::Error) -> WriteError + '_ {
        move |source| WriteError {
            path: path.to_owned(),
            source,
        }
    }
}

/// Writes `bytes` to `path` whole or not at all.
pub fn write_atomically(path: &Path, bytes: &[u8], access: Access) -> Result<(), WriteError> {
    let mut file = AtomicFile::create(path, access)?;
    file.write_all(bytes).map_err(WriteError::at(path))?;
    file.commit()
}

/// A file being written to its temporary place, for writers that stream
/// (a model fetched in chunks, an archive, an image); it appears at its
/// path only on [`AtomicFile::commit`], and dropping it uncommitted
/// removes it.
pub struct AtomicFile {
    /// The temporary file beside the destination.
    temporary: NamedTempFile,
    /// The destination.
    path: PathBuf,
}

impl AtomicFile {
    /// Starts writing `path`.
    pub fn create(path: &Path, access: Access) -> Result<AtomicFile, WriteError> {
        let directory = directory_of(path);
        let name = path
            .file_name()
            .ok_or_else(|| WriteError {
                path: path.to_owned(),
                source: io::Error::new(io::ErrorKind::InvalidInput, "names no file"),
            })?
            .to_string_lossy();
        let temporary = tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".partial")
            .permissions(Permissions::from_mode(access.mode()))
            .tempfile_in(directory)
            .map_err(WriteError::at(directory))?;
        Ok(AtomicFile {
            temporary,
            path: path.to_owned(),
        })
    }

    /// The temporary file, for writers that need a `File` (or its
    /// `Seek`).
    pub fn file(&mut self) -> &mut File {
        self.temporary.as_file_mut()
    }

    /// Syncs the bytes, renames them over the destination and syncs the
    /// directory.
    pub fn commit(self) -> Result<(), WriteError> {
        let AtomicFile { temporary, path } = self;
        temporary
            .as_file()
            .sync_all()
            .map_err(WriteError::at(&path))?;
        temporary.persist(&path).map_err(|error| WriteError {
            path: path.clone(),
            source: error.error,
        })?;
        sync_directory(directory_of(&path))
    }
}

impl io::Seek for AtomicFile {
    fn seek(&mut self, position: io::SeekFrom) -> io::Result<u64> {
        self.temporary.seek(position)
    }
}

impl Write for AtomicFile {
    fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        self.temporary.write(bytes)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.temporary.flush()
    }
}

/// Syncs a directory, so that the renames and creations in it survive a
/// power cut.
pub fn sync_directory(directory: &Path) -> Result<(), WriteError> {
    File::open(directory)
        .and_then(|directory| directory.sync_all())
        .map_err(WriteError::at(directory))
}

/// The directory `path` is in (a bare file name is in `.`).
fn directory_of(path: &Path) -> &Path {
    match path.parent() {
        Some(parent) if !parent.as_os_str().is_empty() => parent,
        _ => Path::new("."),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::MetadataExt;

    fn names(directory: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(directory)
            .unwrap()
            .map(|entry| entry.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn a_write_replaces_the_file_whole_with_its_access_and_leaves_nothing_beside_it() {
        let directory = tempfile::tempdir().unwrap();
        let path = directory.path().join("model.vtpm");
        write_atomically(&path, b"old", Access::Shared).unwrap();
        write_atomically(&path, b"new bytes", Access::Shared).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new bytes");
        assert_eq!(std::fs::metadata(&path).unwrap().mode() & 0o777, 0o644);
        let secret = directory.path().join("key.pem");
        write_atomically(&secret, b"secret", Access::Private).unwrap();
        assert_eq!(std::fs::metadata(&secret).unwrap().mode() & 0o777, 0o600);
        assert_eq!(names(directory.path()), ["key.pem", "model.vtpm"]);
    }

    #[test]
    fn an_uncommitted_file_never_appears_and_the_old_one_stays() {
        let directory = tempfile::tempdir().unwrap();
        let path = directory.path().join("state");
        write_atomically(&path, b"kept", Access::Shared).unwrap();
        let mut streaming = AtomicFile::create(&path, Access::Shared).unwrap();
        streaming.write_all(b"half of it").unwrap();
        // A temporary file exists while it is written, under another name.
        assert_eq!(names(directory.path()).len(), 2);
        drop(streaming);
        assert_eq!(std::fs::read(&path).unwrap(), b"kept");
        assert_eq!(names(directory.path()), ["state"]);
    }

    #[test]
    fn a_write_that_cannot_happen_says_where_and_changes_nothing() {
        let directory = tempfile::tempdir().unwrap();
        let missing = directory.path().join("no-such-directory/file");
        let error = write_atomically(&missing, b"x", Access::Shared).unwrap_err();
        assert!(error.to_string().contains("no-such-directory"), "{error}");
        let error = write_atomically(Path::new("/"), b"x", Access::Shared).unwrap_err();
        assert!(error.to_string().contains("names no file"), "{error}");
        // A bare file name is written in the current directory's terms.
        assert_eq!(directory_of(Path::new("file")), Path::new("."));
    }

    #[test]
    fn two_writers_of_one_file_do_not_share_a_temporary_file() {
        let directory = tempfile::tempdir().unwrap();
        let path = directory.path().join("artifact");
        let mut first = AtomicFile::create(&path, Access::Shared).unwrap();
        let mut second = AtomicFile::create(&path, Access::Shared).unwrap();
        first.write_all(b"first").unwrap();
        second.write_all(b"second").unwrap();
        second.commit().unwrap();
        first.commit().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"first");
        assert_eq!(names(directory.path()), ["artifact"]);
    }
}
