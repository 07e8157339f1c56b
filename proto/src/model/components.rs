//! How a model's principal components are stored: IEEE half floats
//! (format 5), read back as f32.
//!
//! The components are 96 % of an artifact (50 x 307,200 values at VGA), and
//! every byte of them is uploaded, hashed, stored, sent to every cell and
//! written to its disk. Half precision halves all of that. It costs nothing
//! a cell can see: a half float keeps 11 significant bits, so a score moves
//! by about 3e-4 of the view's distance from the mean, some 40 times less
//! than the int8 projection playback already uses; and the trainer rounds
//! the components with [`round_to_stored`] before it computes anything
//! from them (goal residual, probes), so what the cell replays is exactly
//! what the trainer checked.
//!
//! Formats 1 to 4 stored f32. Their byte string is twice as long for the
//! same number of values, so the reader tells the two apart by length
//! (the count, N x D, is known from the fields before it), and any other
//! length is refused.

use super::PcaBasis;
use half::f16;
use half::slice::HalfFloatSliceExt;
use serde::de::{self, SeqAccess, Visitor};
use serde::ser::SerializeStruct;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::borrow::Cow;
use std::fmt;

/// Values converted at a time: the conversions are vector instructions
/// over a small stack buffer, never a second copy of the whole basis.
const BLOCK: usize = 4096;

/// Rounds `values` to the precision they are stored in (half floats,
/// nearest even): what a model's components become when encoded.
pub fn round_to_stored(values: &mut [f32]) {
    let mut halves = [f16::ZERO; BLOCK];
    for block in values.chunks_mut(BLOCK) {
        let halves = &mut halves[..block.len()];
        halves.convert_from_f32_slice(block);
        halves.convert_to_f32_slice(block);
    }
}

/// Little-endian half floats of `values`.
fn to_half_bytes(values: &[f32]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(values.len() * 2);
    let mut halves = [f16::ZERO; BLOCK];
    for block in values.chunks(BLOCK) {
        let halves = &mut halves[..block.len()];
        halves.convert_from_f32_slice(block);
        for half in halves.iter() {
            bytes.extend_from_slice(&half.to_le_bytes());
        }
    }
    bytes
}

/// The values of a little-endian half-float byte string (even length).
fn from_half_bytes(bytes: &[u8]) -> Vec<f32> {
    let mut values = vec![0f32; bytes.len() / 2];
    let mut halves = [f16::ZERO; BLOCK];
    for (block, out) in bytes.chunks(2 * BLOCK).zip(values.chunks_mut(BLOCK)) {
        let halves = &mut halves[..out.len()];
        for (half, pair) in halves.iter_mut().zip(block.chunks_exact(2)) {
            *half = f16::from_le_bytes([pair[0], pair[1]]);
        }
        halves.convert_to_f32_slice(out);
    }
    values
}

/// The fields in the order they are encoded (postcard writes a struct as
/// its fields in sequence, without names).
const FIELDS: [&str; 5] = [
    "component_count",
    "mean",
    "components",
    "eigenvalues",
    "total_variance",
];

/// The mean, as an f32 byte string (unchanged since format 1).
#[derive(Serialize)]
struct Mean<'a>(#[serde(serialize_with = "crate::f32_bytes::serialize")] &'a [f32]);

#[derive(Deserialize)]
struct MeanOwned(#[serde(deserialize_with = "crate::f32_bytes::deserialize")] Vec<f32>);

/// The components' byte string as it arrived; its width is decided once
/// the count is known. Borrowed from the artifact where the decoder can:
/// at VGA it is 30 MB that every cell's health check would otherwise copy
/// before converting.
#[derive(Deserialize)]
struct RawBytes<'a>(
    #[serde(borrow, deserialize_with = "crate::byte_string::deserialize_borrowed")] Cow<'a, [u8]>,
);

/// A byte slice that serializes as one byte string (not a sequence of
/// numbers).
#[derive(Serialize)]
struct ByteString<'a>(#[serde(serialize_with = "crate::byte_string::serialize")] &'a [u8]);

impl Serialize for PcaBasis {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut fields = serializer.serialize_struct("PcaBasis", FIELDS.len())?;
        fields.serialize_field(FIELDS[0], &self.component_count)?;
        fields.serialize_field(FIELDS[1], &Mean(&self.mean))?;
        fields.serialize_field(FIELDS[2], &ByteString(&to_half_bytes(&self.components)))?;
        fields.serialize_field(FIELDS[3], &self.eigenvalues)?;
        fields.serialize_field(FIELDS[4], &self.total_variance)?;
        fields.end()
    }
}

impl<'de> Deserialize<'de> for PcaBasis {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        deserializer.deserialize_struct("PcaBasis", &FIELDS, BasisVisitor)
    }
}

struct BasisVisitor;

impl<'de> Visitor<'de> for BasisVisitor {
    type Value = PcaBasis;

    fn expecting(&self, formatter: &mut fmt::Formatter) -> fmt::Result {
        formatter.write_str("a PCA basis")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<PcaBasis, A::Error> {
        let missing = |index: usize| de::Error::invalid_length(index, &self);
        let component_count: u32 = seq.next_element()?.ok_or_else(|| missing(0))?;
        let MeanOwned(mean) = seq.next_element()?.ok_or_else(|| missing(1))?;
        let RawBytes(bytes) = seq.next_element()?.ok_or_else(|| missing(2))?;
        let eigenvalues: Vec<f32> = seq.next_element()?.ok_or_else(|| missing(3))?;
        let total_variance: f32 = seq.next_element()?.ok_or_else(|| missing(4))?;
        let count = (component_count as usize)
            .checked_mul(mean.len())
            .ok_or_else(|| de::Error::custom("the component count overflows"))?;
        let components = if count.checked_mul(2) == Some(bytes.len()) {
            from_half_bytes(&bytes)
        } else if count.checked_mul(4) == Some(bytes.len()) {
            crate::f32_bytes::from_le_bytes(&bytes)
        } else {
            // Neither width: one value too many, which `Model::validate`
            // refuses by name ("components length vs N x pixels"). An
            // error here would reach a person without its words: postcard
            // keeps no message of a custom serde error.
            vec![0.0; count.saturating_add(1)]
        };
        Ok(PcaBasis {
            component_count,
            mean,
            components,
            eigenvalues,
            total_variance,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_what_encoding_keeps() {
        let values: Vec<f32> = (0..10_000)
            .map(|i| ((i as f32) * 0.37).sin() * 0.01)
            .collect();
        let mut rounded = values.clone();
        round_to_stored(&mut rounded);
        assert_eq!(from_half_bytes(&to_half_bytes(&values)), rounded);
        // Rounded once is rounded for good.
        assert_eq!(from_half_bytes(&to_half_bytes(&rounded)), rounded);
        // Eleven significant bits: within half a unit in the last place.
        for (value, kept) in values.iter().zip(&rounded) {
            assert!((value - kept).abs() <= value.abs() * 2f32.powi(-11) + 1e-7);
        }
        assert_ne!(values, rounded, "the values were not exactly representable");
    }

    #[test]
    fn half_floats_are_little_endian() {
        assert_eq!(
            to_half_bytes(&[0.5, -0.5, 1.0, 0.0]),
            [0x00, 0x38, 0x00, 0xb8, 0x00, 0x3c, 0, 0]
        );
    }
}
