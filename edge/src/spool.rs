//! The durable spool: where a cell's demonstrations live from the moment
//! they are recorded.
//!
//! Layout: `ROOT/CELL/EPISODE/records` (episode numbers zero-padded to 8
//! digits) holds framed, checksummed [`Record`]s, append-only: a `Start`,
//! one `Step` per frame, and an `End` for a complete episode. `COMPLETE`
//! beside it, created atomically after the `End` record is synced, marks
//! the episode complete. `UPLOADED` beside it records that the trainer
//! confirmed it holds the whole episode (the spool keeps it regardless:
//! deleting demonstrations is an operator's decision, not the uploader's).
//!
//! Durability: every record is written to the operating system as soon as
//! it is appended (so a killed process loses nothing appended), and synced
//! to the disk at least every [`SYNC_INTERVAL`] and at the end. A scan
//! stops at the first damaged frame, so a crash leaves a readable prefix
//! and an episode without `COMPLETE`: incomplete, not lost.
//!
//! Reading rule: whoever uses an episode as a demonstration (fitting,
//! replay, evaluation) opens it with [`EpisodeReader::open_complete`]
//! (or [`Spool::read`]), which refuses it unless it is whole, and says
//! whether it was interrupted or damaged (which record, how many steps are
//! readable). [`EpisodeReader::open`] (and [`Spool::scan`]) read what is
//! there, for listing and diagnosis.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use vtp_proto::episode::{EpisodeEnd, EpisodeStart, Record, RecordError, Step};
use vtp_proto::ids::CellId;

/// Longest time appended records may sit unsynced.
pub const SYNC_INTERVAL: Duration = Duration::from_secs(1);
const RECORDS_FILE: &str = "records";
const COMPLETE_MARKER: &str = "COMPLETE";
const UPLOADED_MARKER: &str = "UPLOADED";

mod log;
pub use log::RecordLog;

/// Why the spool cannot do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    #[error("spool I/O on {path}: {source}{}", full_disk_hint(source))]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("step {found} appended where step {expected} was due: steps must be consecutive")]
    Sequence { expected: u64, found: u64 },
    #[error("step {sequence} has a frame of {found} bytes, the episode's image has {expected}")]
    FrameSize {
        sequence: u64,
        found: usize,
        expected: usize,
    },
    #[error(
        "spool {0} is a file, not a directory: give a directory (it is created if it does not exist)"
    )]
    NotADirectory(PathBuf),
    #[error("episode {0} already exists in the spool")]
    Exists(PathBuf),
    #[error("{path} is not an episode: {reason}")]
    NotAnEpisode { path: PathBuf, reason: String },
    #[error(
        "episode {path} is incomplete ({steps} readable steps, {reason}): it was interrupted; record it again or leave it out"
    )]
    Incomplete {
        path: PathBuf,
        steps: u64,
        reason: &'static str,
    },
    #[error(
        "episode {path}: record {record} is damaged ({reason}); {steps} steps readable before it. The file changed after it was written (disk or copy fault): record the episode again or leave it out"
    )]
    Damaged {
        path: PathBuf,
        /// Index of the record in the file (0 is the `Start`, step s is
        /// record s + 1).
        record: u64,
        reason: String,
        steps: u64,
    },
    #[error(
        "{path} reads {text:?}, not the {steps} steps of the episode's records: the marker is damaged; record the episode again or leave it out"
    )]
    BadMarker {
        path: PathBuf,
        text: String,
        steps: u64,
    },
    #[error("step {sequence} is not in the episode (it has {steps} readable steps)")]
    NoSuchStep { sequence: u64, steps: u64 },
    #[error("the episode's writer failed earlier and accepts nothing more: {0}")]
    Broken(String),
}

fn full_disk_hint(error: &io::Error) -> &'static str {
    if error.raw_os_error() == Some(28) {
        " (the disk is full: free space; everything recorded before this point is kept)"
    } else {
        ""
    }
}

fn io_error(path: &Path) -> impl FnOnce(io::Error) -> SpoolError + '_ {
    move |source| SpoolError::Io {
        path: path.to_owned(),
        source,
    }
}

/// A file the writer appends to and syncs.
pub trait SpoolFile: Write + Send {
    /// Makes appended bytes durable.
    fn sync(&mut self) -> io::Result<()>;
}

impl SpoolFile for File {
    fn sync(&mut self) -> io::Result<()> {
        self.sync_data()
    }
}

/// A spool directory.
#[derive(Clone, Debug)]
pub struct Spool {
    root: PathBuf,
}

/// One episode as listed.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeSummary {
    /// Its directory.
    pub path: PathBuf,
    /// Cell.
    pub cell: CellId,
    /// Episode number.
    pub episode: u64,
    /// Readable steps.
    pub steps: u64,
    /// Ended and marked complete.
    pub complete: bool,
}

impl Spool {
    /// Opens (creating) a spool directory.
    pub fn open(root: impl Into<PathBuf>) -> Result<Spool, SpoolError> {
        let root = root.into();
        if root.exists() && !root.is_dir() {
            return Err(SpoolError::NotADirectory(root));
        }
        fs::create_dir_all(&root).map_err(io_error(&root))?;
        Ok(Spool { root })
    }

    /// The spool's root directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    fn episode_dir(&self, cell: &CellId, episode: u64) -> PathBuf {
        self.root.join(cell.as_str()).join(format!("{episode:08}"))
    }

    /// The number the next episode of `cell` gets.
    pub fn next_episode(&self, cell: &CellId) -> Result<u64, SpoolError> {
        let directory = self.root.join(cell.as_str());
        if !directory.exists() {
            return Ok(0);
        }
        let mut next = 0;
        for entry in fs::read_dir(&directory).map_err(io_error(&directory))? {
            let entry = entry.map_err(io_error(&directory))?;
            if let Some(number) = entry
                .file_name()
                .to_str()
                .and_then(|name| name.parse::<u64>().ok())
            {
                next = next.max(number + 1);
            }
        }
        Ok(next)
    }

    /// Starts a new episode (its directory must not exist).
    pub fn begin(&self, start: EpisodeStart) -> Result<EpisodeWriter, SpoolError> {
        let directory = self.episode_dir(&start.cell, start.episode);
        if directory.exists() {
            return Err(SpoolError::Exists(directory));
        }
        fs::create_dir_all(&directory).map_err(io_error(&directory))?;
        let path = directory.join(RECORDS_FILE);
        let file = OpenOptions::new()
            .create_new(true)
            .append(true)
            .open(&path)
            .map_err(io_error(&path))?;
        sync_directory(&directory)?;
        EpisodeWriter::new(directory, Box::new(file), start)
    }

    /// Every episode in the spool, by cell and number.
    pub fn episodes(&self) -> Result<Vec<EpisodeSummary>, SpoolError> {
        let mut episodes = Vec::new();
        for cell_entry in fs::read_dir(&self.root).map_err(io_error(&self.root))? {
            let cell_entry = cell_entry.map_err(io_error(&self.root))?;
            let Some(cell) = cell_entry
                .file_name()
                .to_str()
                .and_then(|name| name.parse::<CellId>().ok())
            else {
                continue;
            };
            let cell_dir = cell_entry.path();
            let mut numbers: Vec<u64> = fs::read_dir(&cell_dir)
                .map_err(io_error(&cell_dir))?
                .filter_map(|entry| entry.ok()?.file_name().to_str()?.parse().ok())
                .collect();
            numbers.sort_unstable();
            for episode in numbers {
                let reader = EpisodeReader::open(self.episode_dir(&cell, episode))?;
                episodes.push(reader.summary(cell.clone(), episode));
            }
        }
        episodes.sort_by(|a, b| (&a.cell, a.episode).cmp(&(&b.cell, b.episode)));
        Ok(episodes)
    }

    /// The episode numbers of `cell` in the spool, ascending.
    pub fn episode_numbers(&self, cell: &CellId) -> Result<Vec<u64>, SpoolError> {
        let directory = self.root.join(cell.as_str());
        if !directory.exists() {
            return Ok(Vec::new());
        }
        let mut numbers: Vec<u64> = fs::read_dir(&directory)
            .map_err(io_error(&directory))?
            .filter_map(|entry| entry.ok()?.file_name().to_str()?.parse().ok())
            .collect();
        numbers.sort_unstable();
        Ok(numbers)
    }

    /// An episode's records by index, for streaming while it is written.
    pub fn record_log(&self, cell: &CellId, episode: u64) -> RecordLog {
        RecordLog::open(self.episode_dir(cell, episode))
    }

    /// The episodes of `cell` the trainer has not yet confirmed holding
    /// whole, ascending.
    pub fn unconfirmed(&self, cell: &CellId) -> Result<Vec<u64>, SpoolError> {
        Ok(self
            .episode_numbers(cell)?
            .into_iter()
            .filter(|&episode| {
                !self
                    .episode_dir(cell, episode)
                    .join(UPLOADED_MARKER)
                    .exists()
            })
            .collect())
    }

    /// Records that the trainer confirmed it holds the whole episode.
    pub fn mark_uploaded(&self, cell: &CellId, episode: u64) -> Result<(), SpoolError> {
        let directory = self.episode_dir(cell, episode);
        let marker = directory.join(UPLOADED_MARKER);
        fs::write(&marker, b"").map_err(io_error(&marker))?;
        sync_directory(&directory)
    }

    /// Opens one episode as a demonstration: whole, or refused saying why
    /// ([`EpisodeReader::open_complete`], the one reading rule).
    pub fn read(&self, cell: &CellId, episode: u64) -> Result<EpisodeReader, SpoolError> {
        EpisodeReader::open_complete(self.episode_dir(cell, episode))
    }

    /// Scans one episode as it is, interrupted or damaged: its readable
    /// prefix and where it stops ([`EpisodeReader::open`]).
    pub fn scan(&self, cell: &CellId, episode: u64) -> Result<EpisodeReader, SpoolError> {
        EpisodeReader::open(self.episode_dir(cell, episode))
    }
}

fn sync_directory(directory: &Path) -> Result<(), SpoolError> {
    File::open(directory)
        .and_then(|handle| handle.sync_all())
        .map_err(io_error(directory))
}

/// Appends the records of one episode.
pub struct EpisodeWriter {
    directory: PathBuf,
    file: Box<dyn SpoolFile>,
    start: EpisodeStart,
    steps: u64,
    started: Instant,
    last_sync: Instant,
    /// Set on the first write error: the episode takes nothing more.
    broken: Option<String>,
}

impl EpisodeWriter {
    /// Writes the `Start` record to `file` (which must be empty).
    pub fn new(
        directory: PathBuf,
        file: Box<dyn SpoolFile>,
        start: EpisodeStart,
    ) -> Result<Self, SpoolError> {
        let mut writer = EpisodeWriter {
            directory,
            file,
            start: start.clone(),
            steps: 0,
            started: Instant::now(),
            last_sync: Instant::now(),
            broken: None,
        };
        writer.write(&Record::Start(start))?;
        writer.sync()?;
        Ok(writer)
    }

    /// Steps appended so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    fn records_path(&self) -> PathBuf {
        self.directory.join(RECORDS_FILE)
    }

    fn write(&mut self, record: &Record) -> Result<(), SpoolError> {
        if let Some(reason) = &self.broken {
            return Err(SpoolError::Broken(reason.clone()));
        }
        let bytes = record.encode();
        if let Err(source) = self.file.write_all(&bytes).and_then(|()| self.file.flush()) {
            self.broken = Some(source.to_string());
            return Err(SpoolError::Io {
                path: self.records_path(),
                source,
            });
        }
        Ok(())
    }

    fn sync(&mut self) -> Result<(), SpoolError> {
        if let Err(source) = self.file.sync() {
            self.broken = Some(source.to_string());
            return Err(SpoolError::Io {
                path: self.records_path(),
                source,
            });
        }
        self.last_sync = Instant::now();
        Ok(())
    }

    /// Appends the next step (its sequence must be [`steps`](Self::steps)).
    pub fn append(&mut self, step: &Step) -> Result<(), SpoolError> {
        if step.sequence != self.steps {
            return Err(SpoolError::Sequence {
                expected: self.steps,
                found: step.sequence,
            });
        }
        let expected = self.start.image.pixels();
        if step.frame.len() != expected {
            return Err(SpoolError::FrameSize {
                sequence: step.sequence,
                found: step.frame.len(),
                expected,
            });
        }
        // Record::Step owns its data; clone the frame once into it.
        self.write(&Record::Step(step.clone()))?;
        self.steps += 1;
        if self.last_sync.elapsed() >= SYNC_INTERVAL {
            self.sync()?;
        }
        Ok(())
    }

    /// Ends the episode: `End` record, sync, `COMPLETE` marker.
    pub fn finish(mut self) -> Result<EpisodeSummary, SpoolError> {
        let end = EpisodeEnd {
            steps: self.steps,
            duration_ns: self.started.elapsed().as_nanos() as u64,
        };
        self.write(&Record::End(end))?;
        self.sync()?;
        let marker = self.directory.join(COMPLETE_MARKER);
        vtp_files::write_atomically(
            &marker,
            format!("{}\n", self.steps).as_bytes(),
            vtp_files::Access::Shared,
        )
        .map_err(|error| io_error(&error.path)(error.source))?;
        Ok(EpisodeSummary {
            path: self.directory.clone(),
            cell: self.start.cell.clone(),
            episode: self.start.episode,
            steps: self.steps,
            complete: true,
        })
    }
}

/// Where and why a scan of an episode's records stopped before its end.
#[derive(Clone, Debug, PartialEq)]
pub enum ScanStop {
    /// The file ends inside this record: the writer was cut off.
    Cut {
        /// Index of the record in the file (0 is the `Start`).
        record: u64,
    },
    /// This record does not check or decode although the file goes on.
    Damaged {
        /// Index of the record in the file (0 is the `Start`).
        record: u64,
        /// What is wrong with it.
        error: RecordError,
    },
    /// This record is whole but out of place (a step out of order, a
    /// second `Start`).
    OutOfPlace {
        /// Index of the record in the file (0 is the `Start`).
        record: u64,
    },
}

/// A short name of what is wrong with a record, for "record K is damaged
/// (checksum)".
fn damage_name(error: &RecordError) -> String {
    match error {
        RecordError::Checksum => "checksum".into(),
        RecordError::BadMagic => "wrong magic bytes".into(),
        RecordError::TooLong(length) => format!("impossible length {length}"),
        RecordError::Version(version) => format!("unknown format version {version}"),
        RecordError::Malformed(reason) => format!("does not decode: {reason}"),
        RecordError::Short { .. } => "its length runs past the end of the file".into(),
    }
}

/// A spooled episode, read back.
#[derive(Debug)]
pub struct EpisodeReader {
    directory: PathBuf,
    /// The `Start` record.
    pub start: EpisodeStart,
    /// The `End` record, if the episode ended.
    pub end: Option<EpisodeEnd>,
    /// `End` present and the `COMPLETE` marker written.
    pub complete: bool,
    /// File offset of each readable step, by sequence number.
    offsets: Vec<u64>,
    /// Bytes after the last readable record (a torn write), 0 if none.
    pub torn_bytes: u64,
    /// Why the scan stopped before the end of the file, if it did (the
    /// bytes counted in `torn_bytes` start there).
    pub stop: Option<ScanStop>,
    /// The `COMPLETE` marker's text (the step count the writer wrote), if
    /// the marker exists.
    marker: Option<Vec<u8>>,
}

impl EpisodeReader {
    /// Scans an episode directory as it is; a damaged or torn record ends
    /// the scan ([`stop`](Self::stop) says where). For listing and
    /// diagnosis: a consumer of a demonstration opens it with
    /// [`open_complete`](Self::open_complete).
    pub fn open(directory: impl Into<PathBuf>) -> Result<EpisodeReader, SpoolError> {
        let directory = directory.into();
        let path = directory.join(RECORDS_FILE);
        let bytes = fs::read(&path).map_err(io_error(&path))?;
        let not_episode = |reason: String| SpoolError::NotAnEpisode {
            path: directory.clone(),
            reason,
        };
        let (first, mut offset) = Record::decode(&bytes).map_err(|e| not_episode(e.to_string()))?;
        let Record::Start(start) = first else {
            return Err(not_episode("first record is not a Start".into()));
        };
        let mut offsets = Vec::new();
        let mut end = None;
        let mut stop = None;
        while offset < bytes.len() && end.is_none() {
            let record = offsets.len() as u64 + 1;
            match Record::decode(&bytes[offset..]) {
                Ok((Record::Step(step), used)) if step.sequence == offsets.len() as u64 => {
                    offsets.push(offset as u64);
                    offset += used;
                }
                Ok((Record::End(record), used)) => {
                    end = Some(record);
                    offset += used;
                }
                // Out-of-order steps, a second Start, or damage: stop.
                Ok(_) => {
                    stop = Some(ScanStop::OutOfPlace { record });
                    break;
                }
                Err(RecordError::Short { .. }) => {
                    stop = Some(ScanStop::Cut { record });
                    break;
                }
                Err(error) => {
                    stop = Some(ScanStop::Damaged { record, error });
                    break;
                }
            }
        }
        let marker = match fs::read(directory.join(COMPLETE_MARKER)) {
            Ok(text) => Some(text),
            Err(error) if error.kind() == io::ErrorKind::NotFound => None,
            Err(error) => return Err(io_error(&directory.join(COMPLETE_MARKER))(error)),
        };
        let complete = end.is_some() && marker.is_some();
        Ok(EpisodeReader {
            torn_bytes: (bytes.len() - offset) as u64,
            directory,
            start,
            end,
            complete,
            offsets,
            stop,
            marker,
        })
    }

    /// Opens an episode as a demonstration: the one reading rule of every
    /// consumer of a spooled episode (`vtp fit`, `vtp play --replay`, the
    /// evaluation's replay). It must be whole: every record checks, the
    /// `End` record counts exactly the steps read, nothing follows it, and
    /// the `COMPLETE` marker says the same count. Anything else is refused,
    /// saying whether the episode was interrupted (a crash or a stop: the
    /// file ends early, no marker) or damaged after it was written (which
    /// record, and how many steps are readable).
    pub fn open_complete(directory: impl Into<PathBuf>) -> Result<EpisodeReader, SpoolError> {
        let reader = EpisodeReader::open(directory)?;
        reader.check_complete()?;
        Ok(reader)
    }

    /// The reading rule of [`open_complete`](Self::open_complete) on a
    /// scanned episode.
    pub fn check_complete(&self) -> Result<(), SpoolError> {
        let steps = self.steps();
        let path = self.directory.clone();
        let damaged = |record: u64, reason: String| SpoolError::Damaged {
            path: path.clone(),
            record,
            reason,
            steps,
        };
        let incomplete = |reason: &'static str| SpoolError::Incomplete {
            path: path.clone(),
            steps,
            reason,
        };
        match &self.stop {
            Some(ScanStop::Damaged { record, error }) => {
                return Err(damaged(*record, damage_name(error)));
            }
            Some(ScanStop::OutOfPlace { record }) => {
                return Err(damaged(*record, "a whole record out of place".into()));
            }
            // The marker is written only after the End record is synced:
            // with it, a short record is damage, not a crash.
            Some(ScanStop::Cut { record }) if self.marker.is_some() => {
                return Err(damaged(
                    *record,
                    damage_name(&RecordError::Short {
                        available: 0,
                        needed: 0,
                    }),
                ));
            }
            Some(ScanStop::Cut { .. }) => return Err(incomplete("the file ends inside a record")),
            None => {}
        }
        let Some(end) = &self.end else {
            return Err(incomplete("no end record"));
        };
        let end_record = steps + 1;
        if self.torn_bytes > 0 {
            return Err(damaged(
                end_record + 1,
                format!("{} bytes after the end record", self.torn_bytes),
            ));
        }
        if end.steps != steps {
            return Err(damaged(
                end_record,
                format!("the end record counts {} steps", end.steps),
            ));
        }
        let Some(marker) = &self.marker else {
            return Err(incomplete(
                "ended but never marked complete: it stopped just before the marker was written",
            ));
        };
        let counted = std::str::from_utf8(marker)
            .ok()
            .and_then(|text| text.strip_suffix('\n'))
            .and_then(|text| text.parse::<u64>().ok());
        if counted != Some(steps) {
            return Err(SpoolError::BadMarker {
                path: path.join(COMPLETE_MARKER),
                text: String::from_utf8_lossy(marker).into_owned(),
                steps,
            });
        }
        Ok(())
    }

    /// Readable steps.
    pub fn steps(&self) -> u64 {
        self.offsets.len() as u64
    }

    fn summary(&self, cell: CellId, episode: u64) -> EpisodeSummary {
        EpisodeSummary {
            path: self.directory.clone(),
            cell,
            episode,
            steps: self.steps(),
            complete: self.complete,
        }
    }

    /// Every readable step, in order (what a fit or a comparison takes).
    pub fn all_steps(&self) -> Result<Vec<Step>, SpoolError> {
        (0..self.steps())
            .map(|sequence| self.step(sequence))
            .collect()
    }

    /// Step `sequence`, read from disk and checked again.
    pub fn step(&self, sequence: u64) -> Result<Step, SpoolError> {
        let offset = *self
            .offsets
            .get(sequence as usize)
            .ok_or(SpoolError::NoSuchStep {
                sequence,
                steps: self.steps(),
            })?;
        let path = self.directory.join(RECORDS_FILE);
        let mut file = File::open(&path).map_err(io_error(&path))?;
        file.seek(SeekFrom::Start(offset))
            .map_err(io_error(&path))?;
        let mut header = [0u8; vtp_proto::episode::FRAME_HEADER_LEN];
        file.read_exact(&mut header).map_err(io_error(&path))?;
        let body_len = u32::from_le_bytes([header[4], header[5], header[6], header[7]]) as usize;
        let mut framed = header.to_vec();
        framed.resize(header.len() + body_len, 0);
        file.read_exact(&mut framed[header.len()..])
            .map_err(io_error(&path))?;
        match Record::decode(&framed) {
            Ok((Record::Step(step), _)) => Ok(step),
            Ok(_) => Err(SpoolError::NotAnEpisode {
                path: path.clone(),
                reason: format!("record at step {sequence}'s offset is not a step"),
            }),
            Err(error) => Err(SpoolError::NotAnEpisode {
                path,
                reason: format!("step {sequence} changed on disk since it was scanned: {error}"),
            }),
        }
    }
}

#[cfg(test)]
mod tests;
