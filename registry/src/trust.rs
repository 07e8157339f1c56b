//! Signing and verifying what the registry says (ARCHITECTURE.md, the
//! invariant "A cell acts only on what the registry signed").
//!
//! The registry signs with its [`RegistryKey`]; an edge pins the registry's
//! public key and calls [`verify_order`] on every order it receives and
//! [`verify_artifact_bytes`] on the artifact it fetched for it. This module
//! depends only on `vtp-proto`, `ed25519-dalek` and `getrandom`: an edge
//! depends on `vtp-registry` with `default-features = false` and gets this
//! module without the SQLite registry.
//!
//! What [`verify_order`] checks, in this order:
//! 1. the signature (ed25519, strict: no malleable signatures, no weak
//!    keys) over the bytes received, before anything is decoded;
//! 2. the bytes decode as a [`DeploymentOrder`];
//! 3. the order names this cell;
//! 4. the [`ReplayGuard`]: the nonce was not accepted before and the order
//!    is not older than the newest accepted (minus a window).
//!
//! Only an order that passes all four is recorded in the guard. The edge
//! must persist the guard ([`ReplayGuard::to_bytes`]) before it acts on the
//! order, or an order accepted just before a crash could be replayed after
//! the restart.
//!
//! **Why the default window is 0.** The registry issues a cell's orders
//! with strictly increasing `issued_unix_ms` (it keeps the last per cell),
//! so an older order arriving after a newer one is never legitimate: it is
//! a replay or a stale retry, and acting on it could undo a rollback. A
//! positive window tolerates reordering of orders in flight at the price of
//! accepting such a delayed order.

use ed25519_dalek::{Signer, SigningKey, VerifyingKey};
use std::fmt;
use vtp_proto::ContentHash;
use vtp_proto::ids::CellId;
use vtp_proto::registry::{
    ArtifactIdentity, DeploymentOrder, PUBLIC_KEY_LEN, ReplayGuardState, Signature,
    SignedArtifactHash, SignedOrder,
};
use vtp_proto::wire::{self, WireError};

/// See the module docs: orders older than the newest accepted are refused.
pub const DEFAULT_REPLAY_WINDOW_MS: u64 = 0;

/// Length of the registry's secret key file's content.
pub const SECRET_KEY_LEN: usize = 32;

/// The operating system gave no random bytes.
#[derive(Debug, thiserror::Error)]
#[error("no random bytes from the operating system: {0}")]
pub struct RandomnessError(String);

fn random_bytes<const N: usize>() -> Result<[u8; N], RandomnessError> {
    let mut bytes = [0u8; N];
    getrandom::fill(&mut bytes).map_err(|error| RandomnessError(error.to_string()))?;
    Ok(bytes)
}

/// A fresh order nonce.
pub fn new_nonce() -> Result<[u8; 16], RandomnessError> {
    random_bytes()
}

/// The registry's ed25519 signing key.
pub struct RegistryKey {
    /// The secret key; never leaves the registry's data directory.
    signing: SigningKey,
}

impl fmt::Debug for RegistryKey {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        // The secret stays out of logs.
        write!(formatter, "RegistryKey(public {})", hex(&self.public_key()))
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

impl RegistryKey {
    /// A new key from the operating system's randomness.
    pub fn generate() -> Result<RegistryKey, RandomnessError> {
        Ok(RegistryKey::from_secret_bytes(&random_bytes()?))
    }

    /// The key with this 32-byte secret (as kept in the key file).
    pub fn from_secret_bytes(secret: &[u8; SECRET_KEY_LEN]) -> RegistryKey {
        RegistryKey {
            signing: SigningKey::from_bytes(secret),
        }
    }

    /// The 32-byte secret, to be kept in the key file.
    pub fn secret_bytes(&self) -> [u8; SECRET_KEY_LEN] {
        self.signing.to_bytes()
    }

    /// The public key an edge pins.
    pub fn public_key(&self) -> [u8; PUBLIC_KEY_LEN] {
        self.signing.verifying_key().to_bytes()
    }

    /// The public key as hex, for showing and comparing out of band.
    pub fn public_key_hex(&self) -> String {
        hex(&self.public_key())
    }

    /// Signs the order's exact encoded bytes.
    pub fn sign_order(&self, order: &DeploymentOrder) -> SignedOrder {
        let order = wire::encode(order);
        SignedOrder {
            signature: Signature(self.signing.sign(&order).to_bytes()),
            order,
        }
    }

    /// Signs the artifact identity's exact encoded bytes.
    pub fn sign_artifact(&self, identity: &ArtifactIdentity) -> SignedArtifactHash {
        let identity = wire::encode(identity);
        SignedArtifactHash {
            signature: Signature(self.signing.sign(&identity).to_bytes()),
            identity,
        }
    }
}

/// Why text is not a registry public key.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error(
    "a registry public key is 64 hex digits (as `vtp registry` prints it); got {length} characters{detail}"
)]
pub struct PublicKeyParseError {
    length: usize,
    detail: &'static str,
}

/// The public key `vtp registry` prints (64 hex digits), for an edge to pin.
pub fn parse_public_key(text: &str) -> Result<[u8; PUBLIC_KEY_LEN], PublicKeyParseError> {
    let text = text.trim();
    let error = |detail| PublicKeyParseError {
        length: text.len(),
        detail,
    };
    if text.len() != 2 * PUBLIC_KEY_LEN || !text.is_ascii() {
        return Err(error(""));
    }
    let mut key = [0u8; PUBLIC_KEY_LEN];
    for (index, byte) in key.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&text[2 * index..2 * index + 2], 16)
            .map_err(|_| error(", not all hex digits"))?;
    }
    VerifyingKey::from_bytes(&key).map_err(|_| error(", not a valid ed25519 key"))?;
    Ok(key)
}

/// Why an edge refuses a deployment order. The text is what the edge shows
/// in its status and sends back in its report.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum OrderRefused {
    #[error("the pinned registry key is not a valid ed25519 public key")]
    BadPublicKey,
    #[error(
        "the order's signature is not the registry's (unsigned, tampered with or signed by another key)"
    )]
    BadSignature,
    #[error("the signed order does not decode: {0}")]
    Malformed(WireError),
    #[error("the order is for cell {order_cell}, this is cell {my_cell}")]
    OtherCell { order_cell: CellId, my_cell: CellId },
    #[error("the order (nonce {nonce}) was already accepted: a replay")]
    Replayed { nonce: String },
    #[error(
        "the order was issued at {issued_unix_ms} ms, older than the newest accepted ({newest_unix_ms} ms) by more than {window_ms} ms: a replay or a stale retry"
    )]
    Stale {
        issued_unix_ms: u64,
        newest_unix_ms: u64,
        window_ms: u64,
    },
}

impl OrderRefused {
    /// A short name of the kind of refusal, for counters and logs.
    pub fn kind(&self) -> &'static str {
        match self {
            OrderRefused::BadPublicKey => "bad_public_key",
            OrderRefused::BadSignature => "bad_signature",
            OrderRefused::Malformed(_) => "malformed",
            OrderRefused::OtherCell { .. } => "other_cell",
            OrderRefused::Replayed { .. } => "replayed",
            OrderRefused::Stale { .. } => "stale",
        }
    }
}

fn verify_signature(
    public_key: &[u8; PUBLIC_KEY_LEN],
    bytes: &[u8],
    signature: &Signature,
) -> Result<(), OrderRefused> {
    let key = VerifyingKey::from_bytes(public_key).map_err(|_| OrderRefused::BadPublicKey)?;
    let signature = ed25519_dalek::Signature::from_bytes(&signature.0);
    key.verify_strict(bytes, &signature)
        .map_err(|_| OrderRefused::BadSignature)
}

/// The order in `signed` if the registry signed it, it is for `my_cell` and
/// it is not a replay; records it in `guard` then (see the module docs).
pub fn verify_order(
    public_key: &[u8; PUBLIC_KEY_LEN],
    signed: &SignedOrder,
    my_cell: &CellId,
    guard: &mut ReplayGuard,
) -> Result<DeploymentOrder, OrderRefused> {
    let order = verify_installed_order(public_key, signed, my_cell)?;
    guard.check(&order)?;
    guard.accept(&order);
    Ok(order)
}

/// The order in `signed` if the registry signed it for `my_cell`, without
/// the replay check: for an order the cell accepted before and kept (its
/// installed model, re-checked at start).
pub fn verify_installed_order(
    public_key: &[u8; PUBLIC_KEY_LEN],
    signed: &SignedOrder,
    my_cell: &CellId,
) -> Result<DeploymentOrder, OrderRefused> {
    verify_signature(public_key, &signed.order, &signed.signature)?;
    let order: DeploymentOrder = wire::decode(&signed.order).map_err(OrderRefused::Malformed)?;
    if &order.cell != my_cell {
        return Err(OrderRefused::OtherCell {
            order_cell: order.cell,
            my_cell: my_cell.clone(),
        });
    }
    Ok(order)
}

/// Why artifact bytes are not the ones signed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ArtifactRefused {
    #[error("the artifact's identity is not signed by the registry: {0}")]
    Unsigned(OrderRefused),
    #[error("the signed artifact identity does not decode: {0}")]
    Malformed(WireError),
    #[error("the artifact is {found} bytes, the signed size is {expected}")]
    WrongSize { expected: u64, found: u64 },
    #[error(
        "the artifact's hash is {found}, the signed hash is {expected}: it was tampered with or damaged"
    )]
    WrongHash {
        expected: ContentHash,
        found: ContentHash,
    },
}

fn check_bytes(hash: &ContentHash, size: u64, bytes: &[u8]) -> Result<(), ArtifactRefused> {
    if bytes.len() as u64 != size {
        return Err(ArtifactRefused::WrongSize {
            expected: size,
            found: bytes.len() as u64,
        });
    }
    let found = ContentHash::of(bytes);
    if &found != hash {
        return Err(ArtifactRefused::WrongHash {
            expected: *hash,
            found,
        });
    }
    Ok(())
}

/// `bytes` are the artifact a verified order names (size and blake3).
pub fn verify_artifact_bytes(order: &DeploymentOrder, bytes: &[u8]) -> Result<(), ArtifactRefused> {
    check_bytes(&order.artifact_hash, order.artifact_bytes, bytes)
}

/// `bytes` are an artifact the registry signed (e.g. a cached model
/// re-checked at start); returns the signed identity.
pub fn verify_artifact(
    public_key: &[u8; PUBLIC_KEY_LEN],
    signed: &SignedArtifactHash,
    bytes: &[u8],
) -> Result<ArtifactIdentity, ArtifactRefused> {
    verify_signature(public_key, &signed.identity, &signed.signature)
        .map_err(ArtifactRefused::Unsigned)?;
    let identity: ArtifactIdentity =
        wire::decode(&signed.identity).map_err(ArtifactRefused::Malformed)?;
    check_bytes(&identity.hash, identity.bytes, bytes)?;
    Ok(identity)
}

/// What an edge remembers of the orders it accepted, to refuse replays
/// (see the module docs). Persist it with [`ReplayGuard::to_bytes`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReplayGuard {
    /// How much older than the newest accepted order an order may be.
    window_ms: u64,
    /// The newest issue time and the nonces still inside the window.
    state: ReplayGuardState,
}

impl ReplayGuard {
    /// A guard that has accepted nothing yet.
    pub fn new(window_ms: u64) -> ReplayGuard {
        ReplayGuard {
            window_ms,
            state: ReplayGuardState::default(),
        }
    }

    /// The guard persisted by [`ReplayGuard::to_bytes`].
    pub fn from_bytes(window_ms: u64, bytes: &[u8]) -> Result<ReplayGuard, WireError> {
        Ok(ReplayGuard {
            window_ms,
            state: wire::decode(bytes)?,
        })
    }

    /// A guard that remembers `state` (kept inside a larger state file).
    pub fn from_state(window_ms: u64, state: ReplayGuardState) -> ReplayGuard {
        ReplayGuard { window_ms, state }
    }

    /// What it remembers, to persist.
    pub fn state(&self) -> &ReplayGuardState {
        &self.state
    }

    /// What to persist.
    pub fn to_bytes(&self) -> Vec<u8> {
        wire::encode(&self.state)
    }

    /// `issued_unix_ms` of the newest order accepted (0 before the first).
    pub fn newest_issued_unix_ms(&self) -> u64 {
        self.state.newest_issued_unix_ms
    }

    fn oldest_accepted(&self) -> u64 {
        self.state
            .newest_issued_unix_ms
            .saturating_sub(self.window_ms)
    }

    /// Whether `order` would be accepted, without recording it.
    pub fn check(&self, order: &DeploymentOrder) -> Result<(), OrderRefused> {
        if self
            .state
            .recent
            .iter()
            .any(|(_, nonce)| nonce == &order.nonce)
        {
            return Err(OrderRefused::Replayed {
                nonce: hex(&order.nonce),
            });
        }
        if order.issued_unix_ms < self.oldest_accepted() {
            return Err(OrderRefused::Stale {
                issued_unix_ms: order.issued_unix_ms,
                newest_unix_ms: self.state.newest_issued_unix_ms,
                window_ms: self.window_ms,
            });
        }
        Ok(())
    }

    fn accept(&mut self, order: &DeploymentOrder) {
        let state = &mut self.state;
        state.newest_issued_unix_ms = state.newest_issued_unix_ms.max(order.issued_unix_ms);
        state.recent.push((order.issued_unix_ms, order.nonce));
        // Older nonces need no memory: their age refuses them.
        let oldest = self.oldest_accepted();
        self.state.recent.retain(|(issued, _)| *issued >= oldest);
    }
}

#[cfg(test)]
mod tests;
