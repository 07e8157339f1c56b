//! A file a long-running process reads again when it changes: a revocation
//! list, the authority's roster. Written whole by [`crate::write_atomically`]
//! (a rename), so a change shows as a new size or modification time.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// A file's size and modification time as last seen by [`WatchedFile::changed`].
#[derive(Debug)]
pub struct WatchedFile {
    /// Where the file is.
    path: PathBuf,
    /// Size and modification time at the last look that found the file
    /// (`None`: not yet, or never there).
    seen: Option<(u64, Option<SystemTime>)>,
}

impl WatchedFile {
    /// Watches `path`; its first [`changed`](Self::changed) is `true` if the
    /// file is there.
    pub fn new(path: PathBuf) -> WatchedFile {
        WatchedFile { path, seen: None }
    }

    /// Where the file is.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the file's size or time differs from the last look (and
    /// remembers them). A missing file is no change: what was read from it
    /// stays in force.
    pub fn changed(&mut self) -> bool {
        let Ok(metadata) = std::fs::metadata(&self.path) else {
            return false;
        };
        let stamp = (metadata.len(), metadata.modified().ok());
        let changed = self.seen != Some(stamp);
        self.seen = Some(stamp);
        changed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_is_a_change_when_it_appears_and_when_it_is_rewritten_only() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("roster.json");
        let mut watched = WatchedFile::new(path.clone());
        assert!(!watched.changed(), "absent");
        std::fs::write(&path, b"[]").unwrap();
        assert!(watched.changed(), "appeared");
        assert!(!watched.changed(), "unchanged");
        std::fs::write(&path, b"[1]").unwrap();
        assert!(watched.changed(), "rewritten");
        std::fs::remove_file(&path).unwrap();
        assert!(!watched.changed(), "removed: no change");
    }
}
