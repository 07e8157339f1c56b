//! Episode records: what a cell records while an operator teaches, in the
//! spool file on disk and (later) on the wire to the trainer.
//!
//! A spool file is a sequence of framed records:
//!
//! ```text
//! u32 LE  magic "VTPR"
//! u32 LE  body length
//! 8 bytes blake3 of the body, first 8 bytes
//! body    u16 LE format version, then the postcard encoding of `Record`
//! ```
//!
//! A reader stops at the first frame that is short, has the wrong magic or
//! checksum, or does not decode: that is where a crash cut the file.
//! Everything before it is intact, by the checksum.

use crate::ids::{CellId, TaskId};
use crate::model::ImageSize;
use serde::{Deserialize, Serialize};

/// First bytes of every framed record.
pub const RECORD_MAGIC: [u8; 4] = *b"VTPR";
/// Version of the record body this build writes and reads.
pub const RECORD_FORMAT_VERSION: u16 = 1;
/// Bytes before a record's body: magic, length, checksum.
pub const FRAME_HEADER_LEN: usize = 16;
/// Largest body accepted (a VGA frame is 300 KiB; this leaves room for
/// larger cameras and refuses absurd lengths from a corrupt header).
pub const MAX_RECORD_BODY: usize = 64 << 20;

/// One record of an episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Record {
    /// First record of every episode.
    Start(EpisodeStart),
    /// One 1/30 s step: what was seen and what was commanded.
    Step(Step),
    /// Last record of a complete episode.
    End(EpisodeEnd),
}

/// What an episode is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStart {
    /// The cell that recorded it.
    pub cell: CellId,
    /// The task taught.
    pub task: TaskId,
    /// Episode number, unique per cell.
    pub episode: u64,
    /// Size of every frame.
    pub image: ImageSize,
    /// Who taught it.
    pub operator: String,
    /// Wall-clock start, ms since the Unix epoch.
    pub started_unix_ms: u64,
}

/// One step of teaching.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// 0, 1, 2, ... within the episode, without gaps.
    pub sequence: u64,
    /// When the frame was captured, ns since the episode started.
    pub capture_ns: u64,
    /// The grey frame, row-major, `image.pixels()` bytes.
    #[serde(with = "crate::byte_string")]
    pub frame: Vec<u8>,
    /// Movement(t) commanded after this frame, mm (eq. 4).
    pub movement_mm: [f32; 2],
    /// Hand position read back from the robot when the frame was taken, mm.
    pub hand_mm: [f32; 3],
}

/// How an episode ended.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEnd {
    /// Steps recorded.
    pub steps: u64,
    /// Duration, ns.
    pub duration_ns: u64,
}

/// Why bytes are not a record.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RecordError {
    #[error("record frame is cut short ({available} bytes, {needed} needed)")]
    Short { available: usize, needed: usize },
    #[error("record frame has the wrong magic bytes")]
    BadMagic,
    #[error("record body length {0} exceeds the limit")]
    TooLong(usize),
    #[error("record checksum does not match: the record is corrupt")]
    Checksum,
    #[error(
        "record format version {0} is not supported (this build reads {RECORD_FORMAT_VERSION})"
    )]
    Version(u16),
    #[error("record body does not decode: {0}")]
    Malformed(String),
}

fn checksum(body: &[u8]) -> [u8; 8] {
    let hash = blake3::hash(body);
    let mut first = [0u8; 8];
    first.copy_from_slice(&hash.as_bytes()[..8]);
    first
}

impl Record {
    /// The framed record.
    pub fn encode(&self) -> Vec<u8> {
        let mut body = Vec::with_capacity(64);
        body.extend_from_slice(&RECORD_FORMAT_VERSION.to_le_bytes());
        let body = postcard::to_extend(self, body).expect("encoding to a Vec cannot fail");
        let mut framed = Vec::with_capacity(FRAME_HEADER_LEN + body.len());
        framed.extend_from_slice(&RECORD_MAGIC);
        framed.extend_from_slice(&(body.len() as u32).to_le_bytes());
        framed.extend_from_slice(&checksum(&body));
        framed.extend_from_slice(&body);
        framed
    }

    /// Decodes the framed record at the start of `bytes`; returns it and
    /// the bytes it used.
    pub fn decode(bytes: &[u8]) -> Result<(Record, usize), RecordError> {
        if bytes.len() < FRAME_HEADER_LEN {
            return Err(RecordError::Short {
                available: bytes.len(),
                needed: FRAME_HEADER_LEN,
            });
        }
        if bytes[..4] != RECORD_MAGIC {
            return Err(RecordError::BadMagic);
        }
        let body_len = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
        if body_len > MAX_RECORD_BODY {
            return Err(RecordError::TooLong(body_len));
        }
        let total = FRAME_HEADER_LEN + body_len;
        if bytes.len() < total {
            return Err(RecordError::Short {
                available: bytes.len(),
                needed: total,
            });
        }
        let body = &bytes[FRAME_HEADER_LEN..total];
        if checksum(body) != bytes[8..16] {
            return Err(RecordError::Checksum);
        }
        if body.len() < 2 {
            return Err(RecordError::Malformed(
                "body shorter than its version".into(),
            ));
        }
        let version = u16::from_le_bytes([body[0], body[1]]);
        if version != RECORD_FORMAT_VERSION {
            return Err(RecordError::Version(version));
        }
        let (record, rest) = postcard::take_from_bytes::<Record>(&body[2..])
            .map_err(|error| RecordError::Malformed(error.to_string()))?;
        if !rest.is_empty() {
            return Err(RecordError::Malformed(format!(
                "{} trailing bytes",
                rest.len()
            )));
        }
        Ok((record, total))
    }
}

#[cfg(test)]
mod tests;
