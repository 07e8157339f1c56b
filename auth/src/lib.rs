//! Who may do what in a vtp fleet.
//!
//! - [`authority`]: the fleet's certificate authority (`vtp pki init`), what
//!   it issues (`vtp pki issue`: a key, a vtp [`Credential`] and an X.509
//!   certificate for Zenoh's TLS, all for the same key) and its roster;
//! - [`identity`]: one holder's bundle as a service or the CLI loads it, and
//!   signing a request with it;
//! - [`verify`]: checking a [`SignedEnvelope`]: the authority's signature on
//!   the credential, validity, the holder's signature, namespace, time and
//!   nonce (no replays);
//! - [`policy`]: the one table of which role may do what;
//! - [`revocation`]: the keys the authority withdrew (`vtp pki revoke`),
//!   which verifiers refuse;
//! - [`acl`]: the router's Zenoh access control, generated from the roster
//!   and the same roles.
//!
//! Everything here is synchronous and does no network I/O; the services
//! call it on the bytes they received.
//!
//! [`Credential`]: vtp_proto::auth::Credential
//! [`SignedEnvelope`]: vtp_proto::auth::SignedEnvelope

pub mod acl;
pub mod authority;
pub mod gate;
pub mod identity;
pub mod policy;
pub mod revocation;
pub mod verify;

pub use authority::{Authority, PkiError, RosterEntry};
pub use gate::{Admitted, Gate, Refusal};
pub use identity::{Identity, IdentityError, TlsFiles};
pub use policy::{Action, Forbidden, authorize};
pub use revocation::{RevocationError, RevocationFile, Revocations};
pub use verify::{AuthError, Verified, Verifier};

use std::time::{SystemTime, UNIX_EPOCH};

/// Now, ms since the Unix epoch (0 if the clock is before it).
pub fn now_unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|elapsed| elapsed.as_millis() as u64)
        .unwrap_or(0)
}

/// The operating system gave no random bytes.
#[derive(Debug, thiserror::Error)]
#[error("no random bytes from the operating system: {0}")]
pub struct RandomnessError(String);

pub(crate) fn random_bytes<const N: usize>() -> Result<[u8; N], RandomnessError> {
    let mut bytes = [0u8; N];
    getrandom::fill(&mut bytes).map_err(|error| RandomnessError(error.to_string()))?;
    Ok(bytes)
}

/// Lower-case hex, for keys shown to people and kept in text files.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|byte| format!("{byte:02x}")).collect()
}

/// 32 bytes from 64 hex digits.
pub fn parse_key_hex(text: &str) -> Option<[u8; 32]> {
    let text = text.trim();
    if text.len() != 64 || !text.is_ascii() {
        return None;
    }
    let mut key = [0u8; 32];
    for (index, byte) in key.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&text[2 * index..2 * index + 2], 16).ok()?;
    }
    Some(key)
}
