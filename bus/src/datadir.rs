//! A service's data directory, held by one process at a time.
//!
//! The trainer's restart logic (requeue what was running) and the
//! registry's (sign unanswered orders again) assume they are alone with
//! their database: two processes on one directory would each run the
//! other's jobs and sign each other's orders. So a service takes an
//! exclusive advisory lock (`flock`) on `DIR/LOCK` for as long as it runs
//! and writes its PID and name into it; a second one is refused, naming
//! the first. The operating system drops the lock when the holder exits,
//! however it exits (`kill -9` included), so a stale file never blocks a
//! restart.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Name of the lock file in a data directory.
pub const LOCK_FILE: &str = "LOCK";

/// Why a data directory cannot be held.
#[derive(Debug, thiserror::Error)]
pub enum DataDirError {
    #[error(
        "{0} is a file, not a directory: give a directory (it is created if it does not exist)"
    )]
    NotADirectory(PathBuf),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{directory} is in use by {holder} (it holds {lock}): stop that one first, or give this one another data directory"
    )]
    InUse {
        directory: PathBuf,
        lock: PathBuf,
        /// "vtp trainer (PID 1234)", or what could be read of it.
        holder: String,
    },
}

/// The exclusive hold on a data directory; released when dropped (or when
/// the process ends).
#[derive(Debug)]
pub struct DataDirLock {
    /// Open for as long as the lock is held: closing it releases the lock.
    _file: File,
    /// The lock file, for messages.
    path: PathBuf,
}

impl DataDirLock {
    /// Creates `directory` if it is missing and takes its lock for
    /// `service` (a name a person reads, e.g. "vtp trainer").
    pub fn acquire(directory: &Path, service: &str) -> Result<DataDirLock, DataDirError> {
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| DataDirError::Io { path, source }
        };
        if directory.exists() && !directory.is_dir() {
            return Err(DataDirError::NotADirectory(directory.to_owned()));
        }
        std::fs::create_dir_all(directory).map_err(io(directory))?;
        let path = directory.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut text = String::new();
                let holder = match file.read_to_string(&mut text) {
                    Ok(_) => describe_holder(&text),
                    Err(_) => "another process".to_owned(),
                };
                return Err(DataDirError::InUse {
                    directory: directory.to_owned(),
                    lock: path,
                    holder,
                });
            }
            Err(TryLockError::Error(source)) => return Err(DataDirError::Io { path, source }),
        }
        // Held: say who holds it. The previous holder's line (a process
        // that died) is replaced.
        file.set_len(0)
            .and_then(|()| file.seek(SeekFrom::Start(0)))
            .and_then(|_| writeln!(file, "{} {service}", std::process::id()))
            .and_then(|()| file.sync_data())
            .map_err(io(&path))?;
        Ok(DataDirLock { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// "vtp trainer (PID 1234)" from the holder's line "1234 vtp trainer".
fn describe_holder(text: &str) -> String {
    let line = text.lines().next().unwrap_or("").trim();
    match line.split_once(' ') {
        Some((pid, service)) if pid.parse::<u32>().is_ok() => format!("{service} (PID {pid})"),
        _ if line.parse::<u32>().is_ok() => format!("process {line}"),
        // Between the other's lock and its write: it has not said yet.
        _ => "another process (it has not written its PID yet)".to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_until_it_lets_go() {
        let directory = tempfile::tempdir().unwrap();
        let data = directory.path().join("data");
        let first = DataDirLock::acquire(&data, "vtp trainer").unwrap();
        assert!(data.is_dir());
        // flock conflicts between open file descriptions, so a second
        // acquire in this process stands for a second process.
        let refused = DataDirLock::acquire(&data, "vtp trainer").unwrap_err();
        let text = refused.to_string();
        let pid = format!("vtp trainer (PID {})", std::process::id());
        assert!(text.contains(&pid), "{text}");
        assert!(text.contains("in use"), "{text}");
        drop(first);
        let second = DataDirLock::acquire(&data, "vtp registry").unwrap();
        let line = std::fs::read_to_string(second.path()).unwrap();
        assert_eq!(line, format!("{} vtp registry\n", std::process::id()));
    }

    #[test]
    fn a_file_is_not_a_data_directory() {
        let directory = tempfile::tempdir().unwrap();
        let file = directory.path().join("plain");
        std::fs::write(&file, b"x").unwrap();
        let error = DataDirLock::acquire(&file, "vtp registry").unwrap_err();
        assert!(matches!(error, DataDirError::NotADirectory(_)), "{error}");
        assert!(error.to_string().contains("is a file, not a directory"));
    }

    #[test]
    fn a_holder_line_reads_as_a_person_would_say_it() {
        assert_eq!(describe_holder("42 vtp trainer\n"), "vtp trainer (PID 42)");
        assert_eq!(describe_holder("42"), "process 42");
        assert!(describe_holder("").starts_with("another process"));
    }
}
