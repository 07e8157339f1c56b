//! Keys the fleet's authority withdrew before they expired: a stolen cell
//! key, an operator who left, the old key of a name re-issued with
//! `vtp pki issue --replace`.
//!
//! `vtp pki revoke` adds the key to the authority's signed list
//! ([`REVOCATIONS_FILE`] in the authority directory, copied into every
//! service's identity directory). A service's [`Revocations`] holds the
//! newest list it has checked; its [`crate::Verifier`] refuses a request
//! signed with a listed key, whatever its credential's validity, and
//! [`RevocationFile::poll`] picks up a new list without a restart. A list
//! is taken only if the authority signed it and it is not older than the
//! one held: going back to an older list would give a key back.

use ed25519_dalek::VerifyingKey;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use vtp_proto::auth::{PUBLIC_KEY_LEN, RevocationList, RevokedKey, SignedRevocationList};
use vtp_proto::wire::{self, WireError};

/// The list's file name, in the authority directory and in a bundle.
pub const REVOCATIONS_FILE: &str = "revocations.bin";

/// Why a revocation list is not taken.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RevocationError {
    #[error("{path}: {detail}")]
    Read { path: PathBuf, detail: String },
    #[error("not a revocation list: {0}")]
    Malformed(WireError),
    #[error(
        "the revocation list is not signed by this fleet's authority (from another fleet, or forged): the list held is kept"
    )]
    UnknownAuthority,
    #[error(
        "the revocation list is number {found}, older than number {held} already held (an old copy?): the list held is kept"
    )]
    Older { found: u64, held: u64 },
}

/// The authority's list in `signed`, if the authority signed it.
pub fn verify_list(
    authority: &[u8; PUBLIC_KEY_LEN],
    signed: &SignedRevocationList,
) -> Result<RevocationList, RevocationError> {
    let key = VerifyingKey::from_bytes(authority).map_err(|_| RevocationError::UnknownAuthority)?;
    crate::verify::verify_signature(&key, &signed.list, &signed.authority_signature)
        .map_err(|()| RevocationError::UnknownAuthority)?;
    wire::decode(&signed.list).map_err(RevocationError::Malformed)
}

/// Reads and checks the list at `path`; `None` when there is no file (no
/// key withdrawn yet).
pub fn read_list(
    path: &Path,
    authority: &[u8; PUBLIC_KEY_LEN],
) -> Result<Option<RevocationList>, RevocationError> {
    Ok(read_signed_list(path, authority)?.map(|(_, list)| list))
}

/// [`read_list`], with the file's bytes (the signed list as written, what
/// a router hands on).
pub fn read_signed_list(
    path: &Path,
    authority: &[u8; PUBLIC_KEY_LEN],
) -> Result<Option<(Vec<u8>, RevocationList)>, RevocationError> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(error) => {
            return Err(RevocationError::Read {
                path: path.to_owned(),
                detail: error.to_string(),
            });
        }
    };
    let signed: SignedRevocationList = wire::decode(&bytes).map_err(RevocationError::Malformed)?;
    let list = verify_list(authority, &signed)?;
    Ok(Some((bytes, list)))
}

/// The withdrawn keys a service holds now. Cheap to clone: every clone
/// sees the same list (the verifier reads it, the file watcher replaces it).
#[derive(Clone, Debug, Default)]
pub struct Revocations(Arc<RwLock<Held>>);

#[derive(Debug, Default)]
struct Held {
    /// The sequence number of the list held (0: none).
    sequence: u64,
    /// Its keys.
    keys: HashMap<[u8; PUBLIC_KEY_LEN], RevokedKey>,
}

impl Revocations {
    /// Holds `list` from now on, unless it is older than the one held.
    /// Returns whether anything changed.
    pub fn take(&self, list: RevocationList) -> Result<bool, RevocationError> {
        // A poisoned lock only means a reader panicked; the list is whole.
        let mut held = self.0.write().unwrap_or_else(|poison| poison.into_inner());
        if list.sequence < held.sequence {
            return Err(RevocationError::Older {
                found: list.sequence,
                held: held.sequence,
            });
        }
        if list.sequence == held.sequence {
            return Ok(false);
        }
        held.sequence = list.sequence;
        held.keys = list
            .revoked
            .into_iter()
            .map(|revoked| (revoked.public_key, revoked))
            .collect();
        Ok(true)
    }

    /// The list in a holder's bundle directory (`dir`), checked against
    /// `authority`: what a command or a cell holds when it starts. No file:
    /// nothing withdrawn.
    pub fn of_bundle(
        dir: &Path,
        authority: &[u8; PUBLIC_KEY_LEN],
    ) -> Result<Revocations, RevocationError> {
        let revocations = Revocations::default();
        if let Some(list) = read_list(&dir.join(REVOCATIONS_FILE), authority)? {
            revocations.take(list)?;
        }
        Ok(revocations)
    }

    /// The withdrawal of `key`, if it was withdrawn.
    pub fn lookup(&self, key: &[u8; PUBLIC_KEY_LEN]) -> Option<RevokedKey> {
        let held = self.0.read().unwrap_or_else(|poison| poison.into_inner());
        held.keys.get(key).cloned()
    }

    /// The sequence number of the list held (0: none yet).
    pub fn sequence(&self) -> u64 {
        self.0
            .read()
            .unwrap_or_else(|poison| poison.into_inner())
            .sequence
    }

    /// Keys withdrawn in the list held.
    pub fn len(&self) -> usize {
        self.0
            .read()
            .unwrap_or_else(|poison| poison.into_inner())
            .keys
            .len()
    }

    /// Whether no key is withdrawn.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A list file a service watches: read again whenever its size or time
/// changes.
#[derive(Debug)]
pub struct RevocationFile {
    /// Where the list is, and how it looked when last read.
    file: vtp_files::WatchedFile,
    /// The fleet authority's key, which must have signed it.
    authority: [u8; PUBLIC_KEY_LEN],
}

impl RevocationFile {
    /// Watches `path` for lists signed by `authority`.
    pub fn new(path: PathBuf, authority: [u8; PUBLIC_KEY_LEN]) -> RevocationFile {
        RevocationFile {
            file: vtp_files::WatchedFile::new(path),
            authority,
        }
    }

    /// Where the list is.
    pub fn path(&self) -> &Path {
        self.file.path()
    }

    /// Reads the file if it changed since the last poll and hands a newer
    /// list to `revocations`. `Ok(Some(n))`: list number `n` is held now.
    /// A missing file changes nothing (a deleted list gives no key back);
    /// a bad one is an error and the list held stays.
    pub fn poll(&mut self, revocations: &Revocations) -> Result<Option<u64>, RevocationError> {
        // Remembered before reading: a bad file is reported once, not on
        // every poll, until it changes again.
        if !self.file.changed() {
            return Ok(None);
        }
        match read_list(self.file.path(), &self.authority)? {
            Some(list) => {
                let sequence = list.sequence;
                Ok(revocations.take(list)?.then_some(sequence))
            }
            None => Ok(None),
        }
    }
}

#[cfg(test)]
mod tests;
