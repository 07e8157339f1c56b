//! Episode records: what a cell records while an operator teaches, in the
//! spool file on disk and (later) on the wire to the trainer.
//!
//! A spool file is a sequence of framed records:
//!
//! ```text
//! u32 LE  magic "VTPC"
//! u32 LE  body length
//! u32 LE  CRC-32 (IEEE) of the body, then 4 zero bytes
//! body    u16 LE format version, then the postcard encoding of `Record`
//! ```
//!
//! Records framed before the CRC have the magic "VTPR" and the first
//! 8 bytes of the body's blake3 in place of CRC and zeros; they are read as
//! they are. The checksum only has to catch a torn or corrupted record
//! (nothing adversarial: the fleet's links are authenticated), and every
//! frame is checked three times on its way (recorder, uploader, trainer):
//! at 16 cells of VGA, blake3 was a tenth of the machine, the hardware
//! CRC (`crc32fast`) is a fraction of that.
//!
//! A reader stops at the first frame that is short, has the wrong magic or
//! checksum, or does not decode: that is where a crash cut the file.
//! Everything before it is intact, by the checksum.

use crate::ids::{CellId, ModelVersion, TaskId};
use crate::model::{ContentHash, ImageSize};
use serde::{Deserialize, Serialize};

/// First bytes of every framed record this build writes (CRC-32 framing).
pub const RECORD_MAGIC: [u8; 4] = *b"VTPC";
/// First bytes of a record framed with the blake3 checksum (spools and
/// trainer stores written before the CRC); read, never written.
pub const RECORD_MAGIC_BLAKE3: [u8; 4] = *b"VTPR";
/// Version of the record body this build writes. It reads this one,
/// [`RECORD_FORMAT_V2`] and [`RECORD_FORMAT_V1`], so no spool or trainer
/// store written by an earlier build is lost.
pub const RECORD_FORMAT_VERSION: u16 = 3;
/// The format before retakes ([`EpisodeKind::Retake`]): the same fields,
/// one kind fewer, so it decodes as this build's records, and a format-2
/// record that claims a retake is refused.
pub const RECORD_FORMAT_V2: u16 = 2;
/// The first record format: an [`EpisodeStart`] without its
/// [`EpisodeKind`] (written before corrections existed: its episodes are
/// demonstrations).
pub const RECORD_FORMAT_V1: u16 = 1;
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
    /// What was taught: a model is fitted on one task's episodes.
    pub task: TaskId,
    /// Episode number, unique per cell.
    pub episode: u64,
    /// Size of every frame.
    pub image: ImageSize,
    /// Who taught it.
    pub operator: String,
    /// Wall-clock start, ms since the Unix epoch.
    pub started_unix_ms: u64,
    /// Taught from the start, or a takeover of a playback that stopped
    /// short: what trains on it and how it is counted depend on it.
    pub kind: EpisodeKind,
}

/// Who drove the hand in an episode, and from where.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub enum EpisodeKind {
    /// An operator taught it from the start: every step is the operator's.
    #[default]
    Demonstration,
    /// An operator took over a playback that stopped short and drove on
    /// from where the hand and the part were to the goal.
    Correction(Takeover),
    /// An operator taught again, from its beginning, the start a playback
    /// failed from: the hand back where the playback started it, the part
    /// put back where the playback found it, every step the operator's.
    /// A whole demonstration of exactly the case the model failed on
    /// (a takeover from the failed state is long, and shows views no
    /// playback from a start sees).
    Retake(Takeover),
}

/// The playback a correction took over from: the failure it fixes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Takeover {
    /// The registered version whose playback stopped (the lineage of the
    /// version that learns from this correction names it); `None` for a
    /// model played from a file.
    pub model: Option<ModelVersion>,
    /// The played model's artifact: the bytes that failed, registered or
    /// not.
    pub artifact: ContentHash,
    /// When that playback started, ms since the Unix epoch: with the cell,
    /// it names the playback (its outcome report carries the same time).
    pub playback_started_unix_ms: u64,
    /// Steps the policy drove before it stopped.
    pub policy_steps: u64,
    /// Why it stopped: a short stable name (e.g. `no progress`), for
    /// tallies.
    pub stop_kind: String,
    /// Why it stopped, in words, with its numbers.
    pub stop_reason: String,
    /// How many of this episode's first steps are the policy's own (its
    /// frames before the takeover, kept so that what trains on a
    /// correction can be chosen and measured); every later step is the
    /// operator's. 0: only the takeover was recorded.
    pub policy_steps_recorded: u64,
}

/// What kind an episode is, without the failure it corrects: what the
/// trainer's listing carries and its store keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum EpisodeClass {
    /// Taught from a start by an operator.
    Demonstration,
    /// A takeover: an operator drove on from where a playback stopped.
    Correction,
    /// A failed playback's start taught again from its beginning.
    Retake,
}

impl EpisodeClass {
    /// `demonstration`, `correction` or `retake`, as listings and the
    /// trainer's store name it.
    pub fn name(self) -> &'static str {
        match self {
            EpisodeClass::Demonstration => "demonstration",
            EpisodeClass::Correction => "correction",
            EpisodeClass::Retake => "retake",
        }
    }

    /// The class [`name`](Self::name) names.
    pub fn from_name(name: &str) -> Option<EpisodeClass> {
        [
            EpisodeClass::Demonstration,
            EpisodeClass::Correction,
            EpisodeClass::Retake,
        ]
        .into_iter()
        .find(|class| class.name() == name)
    }
}

impl EpisodeKind {
    /// Its class: what a listing says it is.
    pub fn class(&self) -> EpisodeClass {
        match self {
            EpisodeKind::Demonstration => EpisodeClass::Demonstration,
            EpisodeKind::Correction(_) => EpisodeClass::Correction,
            EpisodeKind::Retake(_) => EpisodeClass::Retake,
        }
    }

    /// `demonstration`, `correction` or `retake`, as listings and the
    /// trainer's store name it.
    pub fn name(&self) -> &'static str {
        self.class().name()
    }

    /// What the episode corrects, in words, as listings and lineage name
    /// it: `push@3 (no progress)` for a takeover, `push@3 (no progress),
    /// taught again from its start` for a retake; `None` for a
    /// demonstration.
    pub fn corrects(&self) -> Option<String> {
        match self {
            EpisodeKind::Demonstration => None,
            EpisodeKind::Correction(takeover) => Some(takeover.corrects()),
            EpisodeKind::Retake(takeover) => {
                Some(format!("{}, {RETAKE_WORDS}", takeover.corrects()))
            }
        }
    }
}

/// How a retake's `corrects` words end.
pub const RETAKE_WORDS: &str = "taught again from its start";

impl Takeover {
    /// What the correction corrects, in words: `push@3 (no progress)`,
    /// or the artifact for a model played from a file.
    pub fn corrects(&self) -> String {
        match &self.model {
            Some(model) => format!("{model} ({})", self.stop_kind),
            None => format!("model {} ({})", self.artifact, self.stop_kind),
        }
    }
}

impl EpisodeStart {
    /// Whether step `sequence` of this episode was driven by an operator
    /// (not by a policy).
    pub fn operator_drove(&self, sequence: u64) -> bool {
        match &self.kind {
            EpisodeKind::Demonstration | EpisodeKind::Retake(_) => true,
            EpisodeKind::Correction(takeover) => sequence >= takeover.policy_steps_recorded,
        }
    }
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
        "record format version {0} is not supported (this build reads {RECORD_FORMAT_V1} to {RECORD_FORMAT_VERSION})"
    )]
    Version(u16),
    #[error("record body does not decode: {0}")]
    Malformed(String),
}

/// The checksum field of a record framed with `magic` (one of the two).
fn checksum(magic: &[u8], body: &[u8]) -> [u8; 8] {
    let mut field = [0u8; 8];
    if magic == RECORD_MAGIC_BLAKE3 {
        field.copy_from_slice(&blake3::hash(body).as_bytes()[..8]);
    } else {
        field[..4].copy_from_slice(&crc32fast::hash(body).to_le_bytes());
    }
    field
}

impl Record {
    /// The framed record.
    pub fn encode(&self) -> Vec<u8> {
        // One buffer of about the right size, the body encoded in place
        // behind a header filled in afterwards: a frame is 300 KB at VGA,
        // and growing a small body then copying it into the frame moved it
        // a dozen times per step.
        let body_hint = match self {
            Record::Step(step) => step.frame.len() + 64,
            _ => 256,
        };
        let mut framed = Vec::with_capacity(FRAME_HEADER_LEN + body_hint);
        framed.extend_from_slice(&RECORD_MAGIC);
        framed.extend_from_slice(&[0; FRAME_HEADER_LEN - 4]);
        framed.extend_from_slice(&RECORD_FORMAT_VERSION.to_le_bytes());
        let mut framed = postcard::to_extend(self, framed).expect("encoding to a Vec cannot fail");
        let body_len = (framed.len() - FRAME_HEADER_LEN) as u32;
        let sum = checksum(&RECORD_MAGIC, &framed[FRAME_HEADER_LEN..]);
        framed[4..8].copy_from_slice(&body_len.to_le_bytes());
        framed[8..FRAME_HEADER_LEN].copy_from_slice(&sum);
        framed
    }

    /// The bytes a framed record uses, header included, from its header
    /// (magic and length checked; the body is not seen): how a reader of a
    /// growing file knows how much to read.
    pub fn framed_len(header: &[u8; FRAME_HEADER_LEN]) -> Result<usize, RecordError> {
        if header[..4] != RECORD_MAGIC && header[..4] != RECORD_MAGIC_BLAKE3 {
            return Err(RecordError::BadMagic);
        }
        let body_len = u32::from_le_bytes([header[4], header[5], header[6], header[7]]) as usize;
        if body_len > MAX_RECORD_BODY {
            return Err(RecordError::TooLong(body_len));
        }
        Ok(FRAME_HEADER_LEN + body_len)
    }

    /// Checks the frame of the record at the start of `bytes` (magic,
    /// length, checksum) without decoding its body; returns the body and
    /// the bytes the record uses. What a reader that only passes the
    /// record on needs: a frame that checks was written whole by the
    /// recorder (it was decoded when first read).
    pub fn check_frame(bytes: &[u8]) -> Result<(&[u8], usize), RecordError> {
        let Some(header) = bytes.first_chunk::<FRAME_HEADER_LEN>() else {
            return Err(RecordError::Short {
                available: bytes.len(),
                needed: FRAME_HEADER_LEN,
            });
        };
        let total = Record::framed_len(header)?;
        if bytes.len() < total {
            return Err(RecordError::Short {
                available: bytes.len(),
                needed: total,
            });
        }
        let body = &bytes[FRAME_HEADER_LEN..total];
        if checksum(&header[..4], body) != header[8..] {
            return Err(RecordError::Checksum);
        }
        Ok((body, total))
    }

    /// Decodes the framed record at the start of `bytes`; returns it and
    /// the bytes it used.
    pub fn decode(bytes: &[u8]) -> Result<(Record, usize), RecordError> {
        let (body, total) = Record::check_frame(bytes)?;
        let record = match split_version(body)? {
            (RECORD_FORMAT_VERSION, rest) => decode_whole::<Record>(rest)?,
            (RECORD_FORMAT_V2, rest) => {
                let record = decode_whole::<Record>(rest)?;
                refuse_kind_newer_than_v2(&record)?;
                record
            }
            (RECORD_FORMAT_V1, rest) => decode_whole::<v1::Record>(rest)?.into(),
            (other, _) => return Err(RecordError::Version(other)),
        };
        Ok((record, total))
    }

    /// What kind of record this is.
    pub fn kind(&self) -> RecordKind {
        match self {
            Record::Start(_) => RecordKind::Start,
            Record::Step(step) => RecordKind::Step {
                sequence: step.sequence,
            },
            Record::End(_) => RecordKind::End,
        }
    }
}

/// A format-2 record cannot hold a kind format 3 added.
fn refuse_kind_newer_than_v2(record: &Record) -> Result<(), RecordError> {
    match record {
        Record::Start(EpisodeStart {
            kind: EpisodeKind::Retake(_),
            ..
        }) => Err(RecordError::Malformed(
            "a format-2 record names a retake, which format 2 has not".into(),
        )),
        _ => Ok(()),
    }
}

/// A record body's format version and the rest of it.
fn split_version(body: &[u8]) -> Result<(u16, &[u8]), RecordError> {
    match body {
        [low, high, rest @ ..] => Ok((u16::from_le_bytes([*low, *high]), rest)),
        _ => Err(RecordError::Malformed(
            "body shorter than its version".into(),
        )),
    }
}

/// What a record is, read without copying a step's frame out of it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecordKind {
    /// The episode's first record.
    Start,
    /// A step, with its sequence number.
    Step { sequence: u64 },
    /// The last record of a complete episode.
    End,
}

impl Record {
    /// What the framed record at the start of `bytes` is, and the bytes it
    /// uses: as strict as [`Record::decode`] (frame, checksum, version,
    /// body with nothing left over), but a step's frame is borrowed, not
    /// copied. For a reader that checks the order of records and passes
    /// their bytes on (the uploader's scan: a copy of every frame only to
    /// drop it was a tenth of the 16-cell ingest's memory copying).
    pub fn peek(bytes: &[u8]) -> Result<(RecordKind, usize), RecordError> {
        let (body, total) = Record::check_frame(bytes)?;
        let kind = match split_version(body)? {
            (version @ (RECORD_FORMAT_VERSION | RECORD_FORMAT_V2), fields) => {
                match decode_whole::<view::Record<'_>>(fields)? {
                    view::Record::Start(start) => {
                        if version == RECORD_FORMAT_V2 {
                            refuse_kind_newer_than_v2(&Record::Start(start))?;
                        }
                        RecordKind::Start
                    }
                    view::Record::Step(step) => RecordKind::Step {
                        sequence: step.sequence,
                    },
                    view::Record::End(_) => RecordKind::End,
                }
            }
            // Older spools (and refused versions) through the decoder, as
            // rare as they are.
            _ => Record::decode(bytes)?.0.kind(),
        };
        Ok((kind, total))
    }
}

/// The current format's records with a step's frame borrowed: the same
/// fields in the same order as [`Record`] and [`Step`] (tested: a record
/// peeked and decoded agree), so the same bytes decode as either.
mod view {
    use serde::Deserialize;

    // End's fields are decoded to be checked, not read.
    #[allow(dead_code)]
    #[derive(Deserialize)]
    pub(super) enum Record<'a> {
        Start(super::EpisodeStart),
        #[serde(borrow)]
        Step(Step<'a>),
        End(super::EpisodeEnd),
    }

    #[derive(Deserialize)]
    pub(super) struct Step<'a> {
        pub sequence: u64,
        pub _capture_ns: u64,
        pub _frame: &'a [u8],
        pub _movement_mm: [f32; 2],
        pub _hand_mm: [f32; 3],
    }
}

/// `bytes` as one `T`, with nothing left over (`T` may borrow from them).
fn decode_whole<'a, T: serde::Deserialize<'a>>(bytes: &'a [u8]) -> Result<T, RecordError> {
    let (value, rest) = postcard::take_from_bytes::<T>(bytes)
        .map_err(|error| RecordError::Malformed(error.to_string()))?;
    if !rest.is_empty() {
        return Err(RecordError::Malformed(format!(
            "{} trailing bytes",
            rest.len()
        )));
    }
    Ok(value)
}

/// The records of format 1, read so that nothing recorded before
/// corrections existed is lost. Only the start differs.
mod v1 {
    use super::{EpisodeEnd, EpisodeKind, Step};
    use crate::ids::{CellId, TaskId};
    use crate::model::ImageSize;
    use serde::Deserialize;

    #[derive(Deserialize)]
    pub(super) enum Record {
        Start(EpisodeStart),
        Step(Step),
        End(EpisodeEnd),
    }

    #[derive(Deserialize)]
    pub(super) struct EpisodeStart {
        cell: CellId,
        task: TaskId,
        episode: u64,
        image: ImageSize,
        operator: String,
        started_unix_ms: u64,
    }

    impl From<Record> for super::Record {
        fn from(record: Record) -> super::Record {
            match record {
                Record::Start(start) => super::Record::Start(super::EpisodeStart {
                    cell: start.cell,
                    task: start.task,
                    episode: start.episode,
                    image: start.image,
                    operator: start.operator,
                    started_unix_ms: start.started_unix_ms,
                    kind: EpisodeKind::Demonstration,
                }),
                Record::Step(step) => super::Record::Step(step),
                Record::End(end) => super::Record::End(end),
            }
        }
    }
}

#[cfg(test)]
mod tests;
