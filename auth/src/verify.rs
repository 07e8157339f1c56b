//! Checking a signed envelope: who sent it, and that it is fresh.
//!
//! [`Verifier::check`] does, in this order, and stops at the first failure:
//! 1. the bytes decode as a [`SignedEnvelope`] (strictly);
//! 2. the fleet authority's signature over the credential's exact bytes
//!    (ed25519 strict), then the credential decodes;
//! 3. the credential is valid now, and its key is not on the
//!    [`Revocations`] list held;
//! 4. the holder's signature over the stamped bytes, then the stamp decodes;
//! 5. the stamp names this namespace;
//! 6. it was signed within [`REPLAY_WINDOW_MS`] of now (either way: clocks
//!    differ) and after the [`NonceCache`]'s floor;
//! 7. its nonce was not accepted before.
//!
//! Only an envelope that passes everything has its nonce remembered, so a
//! flood of forgeries cannot push real nonces out of the cache.

use crate::revocation::Revocations;
use ed25519_dalek::{Signature as DalekSignature, VerifyingKey};
use std::collections::{HashSet, VecDeque};
use vtp_proto::auth::{Credential, NONCE_LEN, PUBLIC_KEY_LEN, SignedEnvelope, Stamp};
use vtp_proto::keys::Namespace;
use vtp_proto::registry::Signature;
use vtp_proto::wire::{self, WireError, WireMessage};

/// How far a signature's time may be from the receiver's clock, either way.
/// Two minutes covers unsynchronised clocks on a plant network; a replay
/// later than that is refused by time, one within it by its nonce.
pub const REPLAY_WINDOW_MS: u64 = 120_000;

/// Nonces remembered. Full: the oldest is forgotten and the cache's floor
/// rises to its signing time, so that anything signed at or before it is
/// refused as stale (a forgotten nonce can never be replayed). At the
/// fleet's request rates (a few per second) the floor stays far below the
/// window.
pub const MAX_REMEMBERED_NONCES: usize = 100_000;

/// Why a signed envelope is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error("not a signed request: {0}")]
    Malformed(WireError),
    #[error(
        "the credential is not signed by this fleet's authority (a certificate from another fleet, or forged)"
    )]
    UnknownAuthority,
    #[error("{name}'s credential expired {ago_s} s ago: issue a new one with `vtp pki issue`")]
    Expired { name: String, ago_s: u64 },
    #[error("{name}'s credential is not valid for another {in_s} s (check the clocks)")]
    NotYetValid { name: String, in_s: u64 },
    #[error(
        "{name}'s key was revoked by the fleet authority {ago_s} s ago: requests signed with it are refused (`vtp pki issue --replace` gives {name} a new one)"
    )]
    Revoked { name: String, ago_s: u64 },
    #[error("the signature is not {name}'s")]
    BadSignature { name: String },
    #[error("signed for namespace {found:?}, not this fleet's {expected:?}")]
    WrongNamespace { expected: String, found: String },
    #[error(
        "signed {age_s} s from this clock, beyond the {window_s} s replay window (a replay, or clocks apart)"
    )]
    Stale { age_s: u64, window_s: u64 },
    #[error("already accepted once (a replayed request)")]
    Replayed,
    #[error("the signed message is not what this key takes: {0}")]
    WrongMessage(WireError),
}

impl AuthError {
    /// A short name of the kind of refusal, for counters and logs.
    pub fn kind(&self) -> &'static str {
        match self {
            AuthError::Malformed(_) => "malformed",
            AuthError::UnknownAuthority => "unknown_authority",
            AuthError::Expired { .. } => "expired",
            AuthError::NotYetValid { .. } => "not_yet_valid",
            AuthError::Revoked { .. } => "revoked",
            AuthError::BadSignature { .. } => "bad_signature",
            AuthError::WrongNamespace { .. } => "wrong_namespace",
            AuthError::Stale { .. } => "stale",
            AuthError::Replayed => "replayed",
            AuthError::WrongMessage(_) => "wrong_message",
        }
    }
}

/// What a checked envelope says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Verified {
    /// Who signed, as the authority vouched.
    pub credential: Credential,
    /// The message's wire bytes.
    pub message: Vec<u8>,
    /// When it was signed, by the signer's clock.
    pub signed_unix_ms: u64,
}

impl Verified {
    /// The message, decoded as `M`.
    pub fn decode<M: WireMessage>(&self) -> Result<M, AuthError> {
        wire::decode(&self.message).map_err(AuthError::WrongMessage)
    }
}

/// Nonces accepted within the replay window (see [`MAX_REMEMBERED_NONCES`]).
#[derive(Debug, Default)]
pub struct NonceCache {
    /// Remembered nonces, for the membership test.
    seen: HashSet<[u8; NONCE_LEN]>,
    /// The same nonces with their signing time, oldest accepted first, for
    /// forgetting.
    order: VecDeque<([u8; NONCE_LEN], u64)>,
    /// Signed at or before this (ms) is refused: it may be forgotten.
    floor_unix_ms: u64,
}

impl NonceCache {
    /// Whether `nonce` signed at `signed` may be accepted now.
    fn admits(&self, nonce: &[u8; NONCE_LEN], signed_unix_ms: u64) -> Result<(), AuthError> {
        if signed_unix_ms <= self.floor_unix_ms && self.floor_unix_ms > 0 {
            return Err(AuthError::Replayed);
        }
        if self.seen.contains(nonce) {
            return Err(AuthError::Replayed);
        }
        Ok(())
    }

    /// Remembers an accepted nonce; forgets what the window made useless.
    fn remember(&mut self, nonce: [u8; NONCE_LEN], signed_unix_ms: u64, now_unix_ms: u64) {
        let expired_before = now_unix_ms.saturating_sub(REPLAY_WINDOW_MS);
        while let Some(&(old, signed)) = self.order.front() {
            // Anything signed before the window is refused by time anyway.
            let useless = signed < expired_before;
            let full = self.order.len() >= MAX_REMEMBERED_NONCES;
            if !useless && !full {
                break;
            }
            self.order.pop_front();
            self.seen.remove(&old);
            if full && !useless {
                self.floor_unix_ms = self.floor_unix_ms.max(signed);
            }
        }
        self.seen.insert(nonce);
        self.order.push_back((nonce, signed_unix_ms));
    }

    /// Nonces remembered now.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// Whether none is remembered.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }
}

/// Checks envelopes for one fleet (authority key and namespace).
#[derive(Debug)]
pub struct Verifier {
    /// The fleet authority's public key, pinned at installation.
    authority: VerifyingKey,
    /// The namespace signed requests must name.
    namespace: String,
    /// Accepted nonces.
    nonces: NonceCache,
    /// Keys withdrawn before they expired (shared with whoever keeps the
    /// list up to date).
    revocations: Revocations,
}

/// The bytes are not an ed25519 public key.
#[derive(Debug, Clone, thiserror::Error)]
#[error("the fleet authority's public key is not a valid ed25519 key")]
pub struct BadAuthorityKey;

impl Verifier {
    /// A verifier trusting `authority` for `namespace`.
    pub fn new(
        authority: &[u8; PUBLIC_KEY_LEN],
        namespace: &Namespace,
    ) -> Result<Verifier, BadAuthorityKey> {
        Ok(Verifier {
            authority: VerifyingKey::from_bytes(authority).map_err(|_| BadAuthorityKey)?,
            namespace: namespace.as_str().to_owned(),
            nonces: NonceCache::default(),
            revocations: Revocations::default(),
        })
    }

    /// The same verifier, refusing the keys `revocations` holds (now and
    /// as it is updated).
    pub fn with_revocations(mut self, revocations: Revocations) -> Verifier {
        self.revocations = revocations;
        self
    }

    /// Checks `bytes` (see the module docs) at `now_unix_ms`.
    pub fn check(&mut self, bytes: &[u8], now_unix_ms: u64) -> Result<Verified, AuthError> {
        let envelope: SignedEnvelope = wire::decode(bytes).map_err(AuthError::Malformed)?;
        let credential = verify_credential(
            &self.authority,
            &envelope.credential.credential,
            &envelope.credential.authority_signature,
            now_unix_ms,
        )?;
        if let Some(revoked) = self.revocations.lookup(&credential.public_key) {
            return Err(AuthError::Revoked {
                name: credential.name.to_string(),
                ago_s: now_unix_ms.saturating_sub(revoked.revoked_unix_ms) / 1000,
            });
        }
        let holder = VerifyingKey::from_bytes(&credential.public_key).map_err(|_| {
            AuthError::BadSignature {
                name: credential.name.to_string(),
            }
        })?;
        verify_signature(&holder, &envelope.stamped, &envelope.signature).map_err(|()| {
            AuthError::BadSignature {
                name: credential.name.to_string(),
            }
        })?;
        let stamp: Stamp = wire::decode(&envelope.stamped).map_err(AuthError::Malformed)?;
        if stamp.namespace != self.namespace {
            return Err(AuthError::WrongNamespace {
                expected: self.namespace.clone(),
                found: stamp.namespace,
            });
        }
        let age_ms = now_unix_ms.abs_diff(stamp.signed_unix_ms);
        if age_ms > REPLAY_WINDOW_MS {
            return Err(AuthError::Stale {
                age_s: age_ms / 1000,
                window_s: REPLAY_WINDOW_MS / 1000,
            });
        }
        self.nonces.admits(&stamp.nonce, stamp.signed_unix_ms)?;
        self.nonces
            .remember(stamp.nonce, stamp.signed_unix_ms, now_unix_ms);
        Ok(Verified {
            credential,
            message: stamp.message,
            signed_unix_ms: stamp.signed_unix_ms,
        })
    }

    /// The nonces remembered now (for tests and the service's counters).
    pub fn nonces(&self) -> &NonceCache {
        &self.nonces
    }
}

/// Checks an issued credential's bytes against the authority, and its
/// validity at `now_unix_ms`.
pub fn verify_credential(
    authority: &VerifyingKey,
    credential_bytes: &[u8],
    authority_signature: &Signature,
    now_unix_ms: u64,
) -> Result<Credential, AuthError> {
    verify_signature(authority, credential_bytes, authority_signature)
        .map_err(|()| AuthError::UnknownAuthority)?;
    let credential: Credential = wire::decode(credential_bytes).map_err(AuthError::Malformed)?;
    if now_unix_ms > credential.not_after_unix_ms {
        return Err(AuthError::Expired {
            name: credential.name.to_string(),
            ago_s: (now_unix_ms - credential.not_after_unix_ms) / 1000,
        });
    }
    if now_unix_ms < credential.not_before_unix_ms {
        return Err(AuthError::NotYetValid {
            name: credential.name.to_string(),
            in_s: (credential.not_before_unix_ms - now_unix_ms) / 1000,
        });
    }
    Ok(credential)
}

/// Whether `signature` is `key`'s over `bytes` (ed25519, strict).
pub(crate) fn verify_signature(
    key: &VerifyingKey,
    bytes: &[u8],
    signature: &Signature,
) -> Result<(), ()> {
    key.verify_strict(bytes, &DalekSignature::from_bytes(&signature.0))
        .map_err(|_| ())
}

#[cfg(test)]
mod tests;
