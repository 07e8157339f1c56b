//! Serde helper: a `Vec<f32>` as one little-endian byte string.
//!
//! A model holds ~15 million floats; serialising them one by one through
//! serde is slow and gains nothing, so large arrays travel as a single
//! length-prefixed byte string (postcard's `bytes`), little-endian on every
//! platform.

use serde::de::{self, Visitor};
use serde::{Deserializer, Serializer};
use std::fmt;

pub fn serialize<S: Serializer>(values: &[f32], serializer: S) -> Result<S::Ok, S::Error> {
    let mut bytes = Vec::with_capacity(values.len() * 4);
    for value in values {
        bytes.extend_from_slice(&value.to_le_bytes());
    }
    serializer.serialize_bytes(&bytes)
}

pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<f32>, D::Error> {
    deserializer.deserialize_bytes(F32Visitor)
}

struct F32Visitor;

impl F32Visitor {
    fn convert<E: de::Error>(bytes: &[u8]) -> Result<Vec<f32>, E> {
        if !bytes.len().is_multiple_of(4) {
            return Err(E::custom(format_args!(
                "f32 array of {} bytes is not a multiple of 4",
                bytes.len()
            )));
        }
        Ok(from_le_bytes(bytes))
    }
}

/// The values of little-endian f32 bytes (a trailing partial value is
/// ignored: callers check the length).
pub(crate) fn from_le_bytes(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|chunk| f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]))
        .collect()
}

impl<'de> Visitor<'de> for F32Visitor {
    type Value = Vec<f32>;

    fn expecting(&self, formatter: &mut fmt::Formatter) -> fmt::Result {
        formatter.write_str("a little-endian f32 byte string")
    }

    fn visit_bytes<E: de::Error>(self, bytes: &[u8]) -> Result<Self::Value, E> {
        Self::convert(bytes)
    }

    fn visit_borrowed_bytes<E: de::Error>(self, bytes: &'de [u8]) -> Result<Self::Value, E> {
        Self::convert(bytes)
    }

    fn visit_byte_buf<E: de::Error>(self, bytes: Vec<u8>) -> Result<Self::Value, E> {
        Self::convert(&bytes)
    }
}
