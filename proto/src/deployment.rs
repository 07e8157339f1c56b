//! What a cell's deployment agent keeps on its own disk between runs: the
//! model it plays (as the signed order that put it there), the one before
//! it (last-known-good), and its replay guard.
//!
//! Keeping the *signed order* rather than a version number means a cell
//! that starts with no link re-checks, offline, that the registry signed
//! what it is about to play: the signature covers cell, version, hash and
//! size, and the model file's hash is checked against it.

use crate::registry::{ReplayGuardState, SignedOrder};
use crate::wire::WireMessage;
use serde::{Deserialize, Serialize};

/// One installed model: the order that installed it and when.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct InstalledModel {
    /// The registry's signed order, exactly as received.
    pub order: SignedOrder,
    /// When the cell switched to it (ms since the Unix epoch, cell clock).
    pub activated_unix_ms: u64,
}

/// A cell's deployment state file.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CellDeployment {
    /// What playback uses; `None` before the first activation.
    pub active: Option<InstalledModel>,
    /// What ran before `active`, kept on disk: a failed health check or a
    /// rollback returns to it without a download.
    pub previous: Option<InstalledModel>,
    /// The replay guard, so an order replayed after a restart is refused.
    pub replay_guard: ReplayGuardState,
}

impl WireMessage for CellDeployment {
    const TAG: [u8; 4] = *b"VCDP";
    const VERSION: u16 = 1;
}

#[cfg(test)]
mod tests;
