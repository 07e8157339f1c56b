//! Reading an episode's records by index while its writer may still be
//! appending: what the uploader streams and serves back-fill from.

use super::{COMPLETE_MARKER, RECORDS_FILE, SpoolError, UPLOADED_MARKER, io_error};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::os::unix::fs::FileExt;
use std::path::PathBuf;
use vtp_proto::episode::{FRAME_HEADER_LEN, Record, RecordKind};
use vtp_proto::stream::{EpisodeDigest, EpisodeHasher};

/// The readable records of one spooled episode, indexed from 0 (`Start`)
/// without a gap, extended by [`refresh`](RecordLog::refresh) as the
/// writer appends. Holds offsets, not data.
pub struct RecordLog {
    /// The episode's directory.
    directory: PathBuf,
    /// (file offset, length) of each readable record, by index.
    records: Vec<(u64, u32)>,
    /// File offset just past the last readable record.
    scanned: u64,
    /// Digest of the readable records so far, in order.
    hasher: EpisodeHasher,
    /// The `End` record has been read: nothing more will be appended.
    ended: bool,
    /// The bytes after `scanned` are damaged (not merely unfinished): a
    /// crash cut the episode there and it will never grow again.
    torn: bool,
}

impl RecordLog {
    /// Opens the episode in `directory` with nothing scanned yet.
    pub fn open(directory: impl Into<PathBuf>) -> RecordLog {
        RecordLog {
            directory: directory.into(),
            records: Vec::new(),
            scanned: 0,
            hasher: EpisodeHasher::default(),
            ended: false,
            torn: false,
        }
    }

    /// Readable records, `Start` and (once written) `End` included.
    pub fn len(&self) -> u64 {
        self.records.len() as u64
    }

    /// No record readable yet.
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// The `End` record is readable.
    pub fn ended(&self) -> bool {
        self.ended
    }

    /// The episode ended, was synced and marked complete by its writer.
    pub fn complete(&self) -> bool {
        self.ended && self.directory.join(COMPLETE_MARKER).exists()
    }

    /// The trainer confirmed it holds the whole episode.
    pub fn uploaded(&self) -> bool {
        self.directory.join(UPLOADED_MARKER).exists()
    }

    /// A crash cut this episode: it will not grow.
    pub fn torn(&self) -> bool {
        self.torn
    }

    /// The digest of every record, once the episode is complete.
    pub fn digest(&self) -> Option<EpisodeDigest> {
        self.complete().then(|| self.hasher.finish())
    }

    /// Reads records appended since the last call, handing each new one
    /// (its index and framed bytes) to `on_record`. A record still being
    /// written is left for the next call.
    pub fn refresh(&mut self, mut on_record: impl FnMut(u64, Vec<u8>)) -> Result<(), SpoolError> {
        if self.ended || self.torn {
            return Ok(());
        }
        let path = self.directory.join(RECORDS_FILE);
        let mut file = File::open(&path).map_err(io_error(&path))?;
        // What the writer had appended when looked at; a record that ends
        // past it is still being written and waits for the next call.
        let length = file.metadata().map_err(io_error(&path))?.len();
        while length.saturating_sub(self.scanned) >= FRAME_HEADER_LEN as u64 {
            let mut header = [0u8; FRAME_HEADER_LEN];
            file.read_exact_at(&mut header, self.scanned)
                .map_err(io_error(&path))?;
            let Ok(total) = Record::framed_len(&header) else {
                self.torn = true;
                return Ok(());
            };
            if length - self.scanned < total as u64 {
                return Ok(());
            }
            // Each record read into a buffer of its own size, which then
            // travels as it is: growing one scan buffer and copying every
            // record out of it cost more than the reading (16 cells of VGA
            // at 30 Hz).
            let mut framed = Vec::with_capacity(total);
            file.seek(SeekFrom::Start(self.scanned))
                .map_err(io_error(&path))?;
            (&mut file)
                .take(total as u64)
                .read_to_end(&mut framed)
                .map_err(io_error(&path))?;
            if framed.len() < total {
                return Ok(());
            }
            // Peeked, not decoded: the frame is checked, the body not copied.
            let kind = match Record::peek(&framed) {
                Ok((kind, used)) if used == total => kind,
                _ => {
                    self.torn = true;
                    return Ok(());
                }
            };
            let index = self.records.len() as u64;
            let in_order = match (kind, index) {
                (RecordKind::Start, 0) => true,
                (RecordKind::Step { sequence }, i) if i > 0 => sequence == i - 1,
                (RecordKind::End, i) => i > 0,
                _ => false,
            };
            if !in_order {
                self.torn = true;
                return Ok(());
            }
            self.records.push((self.scanned, total as u32));
            self.scanned += total as u64;
            self.hasher.add(&framed);
            on_record(index, framed);
            if kind == RecordKind::End {
                self.ended = true;
                return Ok(());
            }
        }
        Ok(())
    }

    /// Framed records `from..` (at most `max`) as they are on disk, each
    /// checked again; fewer if fewer are readable.
    pub fn read(&self, from: u64, max: u32) -> Result<Vec<(u64, Vec<u8>)>, SpoolError> {
        let path = self.directory.join(RECORDS_FILE);
        let file = File::open(&path).map_err(io_error(&path))?;
        let mut out = Vec::new();
        for index in from..(from + max as u64).min(self.len()) {
            let (offset, length) = self.records[index as usize];
            let mut framed = vec![0u8; length as usize];
            file.read_exact_at(&mut framed, offset)
                .map_err(io_error(&path))?;
            // The checksum tells a changed record; decoding it again
            // would copy the frame only to drop it.
            if let Err(error) = Record::check_frame(&framed) {
                return Err(SpoolError::NotAnEpisode {
                    path,
                    reason: format!("record {index} changed on disk since it was scanned: {error}"),
                });
            }
            out.push((index, framed));
        }
        Ok(out)
    }
}
