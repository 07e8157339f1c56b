//! Who sent a message: the fleet's credentials and signed envelopes.
//!
//! Every person and machine of a fleet holds an ed25519 key. The fleet's
//! certificate authority (`vtp pki init`) vouches for a key by signing a
//! [`Credential`]: the holder's [`PrincipalName`], its [`Role`] and the
//! public key, valid for a stated time. A request that changes state, and
//! every report a cell makes, travels as a [`SignedEnvelope`]: the sender's
//! issued credential, the request's exact bytes stamped with time, nonce and
//! namespace, and the sender's signature over those bytes. A receiver that
//! pins the authority's public key can then tell who sent it and what that
//! holder may do, without trusting any name the request itself claims.
//!
//! The same key is the one in the holder's X.509 certificate for Zenoh's
//! TLS links (its common name is the principal name), so the router's access
//! control and the services' checks agree on who is who.
//!
//! This module defines bytes only; signing and checking live in `vtp-auth`.

use crate::ids::IdError;
use crate::registry::Signature;
use crate::wire::WireMessage;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Length of an ed25519 public key.
pub const PUBLIC_KEY_LEN: usize = 32;

/// Length of a request nonce.
pub const NONCE_LEN: usize = 16;

/// What a holder of a credential may do. The table of which request needs
/// which role is in `vtp-auth` (one place); the router's access control is
/// generated from the same roles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Role {
    /// A person who teaches, trains and registers models.
    Operator,
    /// A person who rolls models out to cells and back.
    FleetManager,
    /// A robot cell's edge agent: streams its own demonstrations and
    /// reports on its own deployments.
    Cell,
    /// The trainer service: serves jobs, publishes models it trained.
    Trainer,
    /// The registry service: serves the registry, signs and sends orders.
    Registry,
    /// The router the fleet connects to: routes, holds no application role.
    Router,
    /// Reads the fleet's state and nothing else (a dashboard, an auditor).
    Viewer,
}

impl Role {
    /// Every role, in a stable order (for help texts and the ACL).
    pub const ALL: [Role; 7] = [
        Role::Operator,
        Role::FleetManager,
        Role::Cell,
        Role::Trainer,
        Role::Registry,
        Role::Router,
        Role::Viewer,
    ];

    /// The role's name as `vtp pki issue --role` takes it.
    pub fn name(self) -> &'static str {
        match self {
            Role::Operator => "operator",
            Role::FleetManager => "fleet-manager",
            Role::Cell => "cell",
            Role::Trainer => "trainer",
            Role::Registry => "registry",
            Role::Router => "router",
            Role::Viewer => "viewer",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(self.name())
    }
}

/// Text that names no role.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error(
    "{0:?} is not a role: use one of operator, fleet-manager, cell, trainer, registry, router, viewer"
)]
pub struct RoleParseError(pub String);

impl FromStr for Role {
    type Err = RoleParseError;
    fn from_str(text: &str) -> Result<Role, RoleParseError> {
        Role::ALL
            .into_iter()
            .find(|role| role.name() == text)
            .ok_or_else(|| RoleParseError(text.into()))
    }
}

/// The name a credential is issued to, e.g. `cell-3`, `alice`, `registry`:
/// the ID grammar (it is a certificate's common name and, for a cell, its
/// cell ID and key chunk).
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct PrincipalName(String);

impl PrincipalName {
    /// The name as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl FromStr for PrincipalName {
    type Err = IdError;
    fn from_str(text: &str) -> Result<PrincipalName, IdError> {
        // Same grammar as every other ID, reported under its own name.
        crate::ids::validate("principal name", text)?;
        Ok(PrincipalName(text.into()))
    }
}

impl TryFrom<String> for PrincipalName {
    type Error = IdError;
    fn try_from(text: String) -> Result<PrincipalName, IdError> {
        crate::ids::validate("principal name", &text)?;
        Ok(PrincipalName(text))
    }
}

impl From<PrincipalName> for String {
    fn from(name: PrincipalName) -> String {
        name.0
    }
}

impl fmt::Display for PrincipalName {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(&self.0)
    }
}

/// What the fleet's authority vouches for: this key belongs to this name,
/// which has this role, for this time.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Credential {
    /// Who holds the key (a certificate's common name).
    pub name: PrincipalName,
    /// What the holder may do.
    pub role: Role,
    /// The holder's ed25519 public key.
    pub public_key: [u8; PUBLIC_KEY_LEN],
    /// Valid from, ms since the Unix epoch.
    pub not_before_unix_ms: u64,
    /// Valid until, ms since the Unix epoch: a stolen key stops working.
    pub not_after_unix_ms: u64,
}

impl WireMessage for Credential {
    const TAG: [u8; 4] = *b"VCRD";
    const VERSION: u16 = 1;
}

/// A [`Credential`] as the authority signed it: the credential's exact
/// encoded bytes (checked before they are decoded) and the signature.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct IssuedCredential {
    /// `wire::encode(&Credential)`.
    #[serde(with = "crate::byte_string")]
    pub credential: Vec<u8>,
    /// The authority's signature over `credential`.
    pub authority_signature: Signature,
}

impl WireMessage for IssuedCredential {
    const TAG: [u8; 4] = *b"VICR";
    const VERSION: u16 = 1;
}

/// What a sender signs: the message and what makes a copy of it useless
/// elsewhere or later.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Stamp {
    /// When it was signed, ms since the Unix epoch by the sender's clock:
    /// receivers refuse what is older than their replay window.
    pub signed_unix_ms: u64,
    /// Random, never reused: receivers refuse a nonce they accepted before.
    pub nonce: [u8; NONCE_LEN],
    /// The namespace the message is for, so that a request signed for a
    /// test fleet does nothing in the production one.
    pub namespace: String,
    /// The message itself, wire-encoded (its tag says what it is).
    #[serde(with = "crate::byte_string")]
    pub message: Vec<u8>,
}

impl WireMessage for Stamp {
    const TAG: [u8; 4] = *b"VSTP";
    const VERSION: u16 = 1;
}

/// A message signed by a credential holder.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SignedEnvelope {
    /// Who signs, as the authority vouched for them.
    pub credential: IssuedCredential,
    /// `wire::encode(&Stamp)`, the exact bytes signed.
    #[serde(with = "crate::byte_string")]
    pub stamped: Vec<u8>,
    /// The holder's signature over `stamped`.
    pub signature: Signature,
}

impl WireMessage for SignedEnvelope {
    const TAG: [u8; 4] = *b"VSEN";
    const VERSION: u16 = 1;
}

/// One key the fleet's authority withdrew before it expired.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RevokedKey {
    /// The withdrawn key: what verifiers refuse (a name may hold a new
    /// key after `vtp pki issue --replace`).
    pub public_key: [u8; PUBLIC_KEY_LEN],
    /// Who held it, for people and refusal messages.
    pub name: PrincipalName,
    /// When it was withdrawn, ms since the Unix epoch.
    pub revoked_unix_ms: u64,
}

/// Every key the authority withdrew (`vtp pki revoke`). Lists only grow,
/// and each has a higher `sequence` than the one before it, so that a
/// service never goes back to an older list (which would restore a key).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RevocationList {
    /// 1 for the first list, one more for each that follows.
    pub sequence: u64,
    /// When this list was signed, ms since the Unix epoch.
    pub issued_unix_ms: u64,
    /// The withdrawn keys, oldest first.
    pub revoked: Vec<RevokedKey>,
}

impl WireMessage for RevocationList {
    const TAG: [u8; 4] = *b"VRVL";
    const VERSION: u16 = 1;
}

/// A [`RevocationList`] as the authority signed it (its exact encoded
/// bytes, checked before they are decoded).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SignedRevocationList {
    /// `wire::encode(&RevocationList)`.
    #[serde(with = "crate::byte_string")]
    pub list: Vec<u8>,
    /// The authority's signature over `list`.
    pub authority_signature: Signature,
}

impl WireMessage for SignedRevocationList {
    const TAG: [u8; 4] = *b"VSRL";
    const VERSION: u16 = 1;
}

#[cfg(test)]
mod tests;
