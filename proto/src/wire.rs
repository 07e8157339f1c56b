//! The one encode/decode pair for every Zenoh message.
//!
//! A message on the wire is
//!
//! ```text
//! 4 bytes  tag, one per message type ("VREC", "VJOB", ...)
//! u16 LE   version of that message type
//! body     postcard encoding of the message
//! ```
//!
//! Decoding is strict: a wrong tag, a version other than the one this build
//! speaks, a body that does not decode, or bytes left after it are errors,
//! each its own [`WireError`] variant so that a service can count them by
//! kind. A version newer than ours is [`WireError::FutureVersion`]: the
//! sender is newer software, which a receiver reports rather than guesses at.

use serde::Serialize;
use serde::de::DeserializeOwned;

/// Bytes before a message's body.
pub const WIRE_HEADER_LEN: usize = 6;

/// A type that travels over Zenoh.
pub trait WireMessage: Serialize + DeserializeOwned {
    /// Distinguishes this message type from every other on the wire.
    const TAG: [u8; 4];
    /// Version of the encoding this build writes and the only one it reads.
    const VERSION: u16;

    /// About how many bytes the body encodes to, so that [`encode`]
    /// allocates once: a 300 KB frame grown from a small buffer was copied
    /// a dozen times on its way out. A guess; any value is correct.
    fn body_size_hint(&self) -> usize {
        64
    }
}

/// Why bytes are not the message expected.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    #[error("message is {0} bytes, shorter than its {WIRE_HEADER_LEN}-byte header")]
    Short(usize),
    #[error("message tag {found:?} is not the expected {expected:?}")]
    WrongTag { expected: String, found: String },
    #[error("message version {found} is newer than this build's {supported}: upgrade this service")]
    FutureVersion { found: u16, supported: u16 },
    #[error("message version {found} is older than this build's {supported} and is not read")]
    OldVersion { found: u16, supported: u16 },
    #[error("message body does not decode: {0}")]
    Malformed(String),
    #[error("{0} bytes follow the message body")]
    TrailingBytes(usize),
}

impl WireError {
    /// A short name of the kind of error, for counters and logs.
    pub fn kind(&self) -> &'static str {
        match self {
            WireError::Short(_) => "short",
            WireError::WrongTag { .. } => "wrong_tag",
            WireError::FutureVersion { .. } => "future_version",
            WireError::OldVersion { .. } => "old_version",
            WireError::Malformed(_) => "malformed",
            WireError::TrailingBytes(_) => "trailing_bytes",
        }
    }
}

/// The message's bytes.
pub fn encode<M: WireMessage>(message: &M) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(WIRE_HEADER_LEN + message.body_size_hint());
    bytes.extend_from_slice(&M::TAG);
    bytes.extend_from_slice(&M::VERSION.to_le_bytes());
    postcard::to_extend(message, bytes).expect("encoding to a Vec cannot fail")
}

/// Whether `bytes` start with `M`'s tag: for a receiver that takes one of
/// two message types on one key (a plain request or a signed envelope).
/// Says nothing about the rest; [`decode`] still checks everything.
pub fn has_tag<M: WireMessage>(bytes: &[u8]) -> bool {
    bytes.len() >= 4 && bytes[..4] == M::TAG
}

/// The message in `bytes`, checked strictly.
pub fn decode<M: WireMessage>(bytes: &[u8]) -> Result<M, WireError> {
    if bytes.len() < WIRE_HEADER_LEN {
        return Err(WireError::Short(bytes.len()));
    }
    if bytes[..4] != M::TAG {
        return Err(WireError::WrongTag {
            expected: String::from_utf8_lossy(&M::TAG).into_owned(),
            found: String::from_utf8_lossy(&bytes[..4]).into_owned(),
        });
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version > M::VERSION {
        return Err(WireError::FutureVersion {
            found: version,
            supported: M::VERSION,
        });
    }
    if version < M::VERSION {
        return Err(WireError::OldVersion {
            found: version,
            supported: M::VERSION,
        });
    }
    let (message, rest) = postcard::take_from_bytes::<M>(&bytes[WIRE_HEADER_LEN..])
        .map_err(|error| WireError::Malformed(error.to_string()))?;
    if !rest.is_empty() {
        return Err(WireError::TrailingBytes(rest.len()));
    }
    Ok(message)
}
