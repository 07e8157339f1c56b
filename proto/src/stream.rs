//! Demonstrations on their way from a cell's spool to the trainer.
//!
//! An episode is a sequence of framed [`crate::episode::Record`]s, indexed
//! from 0: index 0 is the `Start`, 1..=N the N steps, N + 1 the `End` of a
//! complete episode. The bytes on the wire are the spool's bytes verbatim
//! (`framed`), so the record checksum written at the cell is the one checked
//! at the trainer, and the trainer stores what the cell stored, byte for
//! byte.
//!
//! The protocol (see ARCHITECTURE.md, "no demonstration is lost"):
//! - the edge publishes each record as it is recorded ([`EpisodeRecord`])
//!   and announces, about once a second and at every episode's end, what its
//!   spool holds that the trainer has not confirmed ([`EpisodeAnnounce`]);
//! - the trainer stores records strictly in index order; a record past the
//!   next expected index means a gap, which it fills by querying the edge's
//!   spool ([`BackfillRequest`]) rather than buffering;
//! - the trainer publishes what it has stored ([`Commit`]); an episode is
//!   complete there when its `End` is stored and the digest of all its
//!   records equals the one the edge announced.

use crate::episode::FRAME_HEADER_LEN;
use crate::ids::CellId;
use crate::wire::WireMessage;
use serde::{Deserialize, Serialize};

/// Most records one back-fill query asks for (about 10 MB of VGA frames),
/// so a reply stream stays short and a slow link shows progress.
pub const MAX_BACKFILL_RECORDS: u32 = 32;

/// blake3 over the frame headers (magic, length, body checksum) of an
/// episode's records, in order. The headers pin the whole episode: every
/// record's body is checked against its checksum wherever it is read or
/// received (the spool's scan, the trainer's store), so equal digests mean
/// the same records in the same order. Hashing the headers rather than the
/// records spares each side a second pass over every frame (at 16 cells of
/// VGA, 147 MB/s each way).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct EpisodeDigest(pub [u8; 32]);

impl EpisodeDigest {
    /// The digest as lowercase hex.
    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// Computes an [`EpisodeDigest`] record by record.
#[derive(Default)]
pub struct EpisodeHasher(blake3::Hasher);

impl EpisodeHasher {
    /// Adds the next framed record (one whose frame was checked): its
    /// header, or all of it if it is shorter than a header.
    pub fn add(&mut self, framed: &[u8]) {
        self.0
            .update(framed.get(..FRAME_HEADER_LEN).unwrap_or(framed));
    }

    /// The digest of the records added.
    pub fn finish(&self) -> EpisodeDigest {
        EpisodeDigest(*self.0.finalize().as_bytes())
    }
}

/// One framed record of an episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The cell that recorded it.
    pub cell: CellId,
    /// Episode number, unique per cell.
    pub episode: u64,
    /// Position in the episode: 0 `Start`, 1..=N steps, N + 1 `End`.
    pub index: u64,
    /// The record as framed in the spool (magic, length, checksum, body).
    #[serde(with = "crate::byte_string")]
    pub framed: Vec<u8>,
}

impl WireMessage for EpisodeRecord {
    const TAG: [u8; 4] = *b"VREC";
    const VERSION: u16 = 1;

    fn body_size_hint(&self) -> usize {
        // The cell's name, three varints and the record's length prefix.
        self.framed.len() + self.cell.as_str().len() + 40
    }
}

impl EpisodeRecord {
    /// The message's encoding as two parts, `head` then the record's bytes
    /// as they are: the same bytes as [`crate::wire::encode`], for a sender
    /// that hands both buffers to Zenoh without joining them (a copy of
    /// every frame, 147 MB/s at 16 cells of VGA). `framed` is the last field
    /// and is encoded as its length then its bytes, so the head is the
    /// encoding of the record without its bytes, its length prefix (0)
    /// replaced by the real one.
    pub fn into_wire_parts(self) -> (Vec<u8>, Vec<u8>) {
        let EpisodeRecord {
            cell,
            episode,
            index,
            framed,
        } = self;
        let mut head = crate::wire::encode(&EpisodeRecord {
            cell,
            episode,
            index,
            framed: Vec::new(),
        });
        // `framed` is the last field: an empty one is encoded as the
        // single byte 0, its length, at the very end.
        let empty_length = head.pop();
        assert_eq!(empty_length, Some(0), "an empty byte string's length");
        let mut length = framed.len() as u64;
        // Postcard's length prefix: LEB128, 7 bits a byte, low bits first.
        loop {
            let low = (length & 0x7f) as u8;
            length >>= 7;
            if length == 0 {
                head.push(low);
                break;
            }
            head.push(low | 0x80);
        }
        (head, framed)
    }
}

/// One episode as a cell's spool holds it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SpoolEpisode {
    /// Episode number.
    pub episode: u64,
    /// Readable records, `Start` and `End` included.
    pub records: u64,
    /// The digest of all records, once the episode is complete.
    pub complete: Option<EpisodeDigest>,
}

/// What a cell's spool holds that the trainer has not confirmed complete.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeAnnounce {
    /// The cell that recorded the episode (episode numbers are per cell).
    pub cell: CellId,
    /// Its unconfirmed episodes, oldest first.
    pub episodes: Vec<SpoolEpisode>,
}

impl WireMessage for EpisodeAnnounce {
    const TAG: [u8; 4] = *b"VANN";
    /// 2: the digest is over the records' frame headers (1: over the whole
    /// records), so a cell and a trainer of different versions refuse each
    /// other's announcements rather than disagree on every digest.
    const VERSION: u16 = 2;
}

/// A `get` on a cell's spool: "send records `from_index..` of `episode`".
/// Replies are [`EpisodeRecord`]s in index order, at most `max_records`
/// (capped at [`MAX_BACKFILL_RECORDS`]), fewer if the spool holds fewer.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BackfillRequest {
    /// Episode number.
    pub episode: u64,
    /// First record wanted.
    pub from_index: u64,
    /// Most records wanted.
    pub max_records: u32,
}

impl WireMessage for BackfillRequest {
    const TAG: [u8; 4] = *b"VBFQ";
    const VERSION: u16 = 1;
}

/// What the trainer has durably stored of one episode.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Commit {
    /// The cell whose episode the trainer holds.
    pub cell: CellId,
    /// Episode number.
    pub episode: u64,
    /// Records stored, from index 0 without a gap.
    pub committed_records: u64,
    /// Every record stored and the digest verified: the cell may stop
    /// announcing this episode.
    pub complete: bool,
}

impl WireMessage for Commit {
    const TAG: [u8; 4] = *b"VCOM";
    const VERSION: u16 = 1;
}

#[cfg(test)]
mod tests;
