//! What the registry answers about models, cells, rollouts and history,
//! and the names of its states as they are shown and stored.

use super::{Lineage, ModelVersion, RolloutId};
use crate::ids::{CellId, ModelName, TaskId};
use crate::model::ContentHash;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// A string that is not the name of one of a state type's values.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{value:?} is not a {kind} (one of: {names})")]
pub struct UnknownName {
    /// The state type.
    pub kind: &'static str,
    /// The string.
    pub value: String,
    /// The accepted names, comma-separated.
    pub names: String,
}

/// `as_str`, `Display`, `FromStr` and `ALL` for a field-less enum, each
/// value's name written once.
macro_rules! named_states {
    ($type:ident, $kind:literal, { $($variant:ident => $name:literal),+ $(,)? }) => {
        impl $type {
            /// Every value.
            pub const ALL: &'static [$type] = &[$($type::$variant),+];

            /// The name, as shown and as stored.
            pub fn as_str(self) -> &'static str {
                match self {
                    $($type::$variant => $name),+
                }
            }
        }

        impl fmt::Display for $type {
            fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
                formatter.write_str(self.as_str())
            }
        }

        impl FromStr for $type {
            type Err = UnknownName;
            fn from_str(value: &str) -> Result<$type, UnknownName> {
                $type::ALL
                    .iter()
                    .copied()
                    .find(|state| state.as_str() == value)
                    .ok_or_else(|| UnknownName {
                        kind: $kind,
                        value: value.to_owned(),
                        names: [$($name),+].join(", "),
                    })
            }
        }
    };
}

/// Which cells a rollout tells, and when.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RolloutStrategy {
    /// Exactly one cell.
    Single,
    /// Every listed cell at once.
    List,
    /// This cell first; the others only after it reported `Activated`
    /// (its health check passed).
    Canary {
        /// The first cell, one of the rollout's cells.
        canary: CellId,
    },
    /// This cell first; the others only after it has played the new
    /// version to the goal (eq. 3) `successes` times, as its playback
    /// reports tell. Once it has played it `successes` times, a success
    /// rate below the one it had with the version it replaced rolls the
    /// rollout back by itself.
    CanaryPlaybacks {
        /// The first cell, one of the rollout's cells.
        canary: CellId,
        /// Successful playbacks that release the other cells.
        successes: u32,
    },
}

impl RolloutStrategy {
    /// The cell told first, if the strategy has one.
    pub fn canary(&self) -> Option<&CellId> {
        match self {
            RolloutStrategy::Canary { canary }
            | RolloutStrategy::CanaryPlaybacks { canary, .. } => Some(canary),
            RolloutStrategy::Single | RolloutStrategy::List => None,
        }
    }
}

/// A forward rollout or one that puts cells back.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum RolloutKind {
    /// A fleet manager's rollout of a version.
    Rollout,
    /// A rollback of a cell or of a whole rollout.
    Rollback,
}

named_states!(RolloutKind, "rollout kind", {
    Rollout => "rollout",
    Rollback => "rollback",
});

/// Where a rollout is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum RolloutState {
    /// Telling cells and waiting for their reports.
    Active,
    /// A cell failed: the rollout is aborted and the cells it switched are
    /// being put back on their previous versions.
    Reverting,
    /// Every cell activated the target.
    Succeeded,
    /// Aborted, and every switched cell is back (see the cells' states for
    /// one that could not be).
    Aborted,
}

named_states!(RolloutState, "rollout state", {
    Active => "active",
    Reverting => "reverting",
    Succeeded => "succeeded",
    Aborted => "aborted",
});

impl RolloutState {
    /// The rollout holds its cells: no other rollout may include them.
    pub fn holds_cells(self) -> bool {
        matches!(self, RolloutState::Active | RolloutState::Reverting)
    }
}

/// Where one cell of a rollout is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum RolloutCellState {
    /// Not told yet: waiting for the canary, or offline.
    Pending,
    /// Order issued, report awaited.
    Ordered,
    /// Runs the target.
    Activated,
    /// Failed the target's health check (and is back on its
    /// last-known-good): this aborted the rollout.
    HealthCheckFailed,
    /// Refused the order (runs what it ran): this aborted the rollout.
    Refused,
    /// Never told: the rollout was aborted first.
    Skipped,
    /// To be put back on its previous version; not told yet (offline).
    RevertPending,
    /// Told to go back; report awaited.
    Reverting,
    /// Back on its previous version.
    Reverted,
    /// Did not go back: its report said why.
    RevertFailed,
    /// Ran nothing before this rollout, so there is nothing to go back to;
    /// it keeps the target.
    NoPrevious,
}

named_states!(RolloutCellState, "rollout cell state", {
    Pending => "pending",
    Ordered => "ordered",
    Activated => "activated",
    HealthCheckFailed => "health_check_failed",
    Refused => "refused",
    Skipped => "skipped",
    RevertPending => "revert_pending",
    Reverting => "reverting",
    Reverted => "reverted",
    RevertFailed => "revert_failed",
    NoPrevious => "no_previous",
});

/// What became of one deployment order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum DeploymentState {
    /// Issued; no report yet.
    Ordered,
    /// The cell runs it (from `since`).
    Activated,
    /// It failed its health check; the cell stayed on its last-known-good.
    HealthCheckFailed,
    /// The cell refused it.
    Refused,
    /// A newer order for the same cell replaced it before any report.
    Superseded,
}

named_states!(DeploymentState, "deployment state", {
    Ordered => "ordered",
    Activated => "activated",
    HealthCheckFailed => "health_check_failed",
    Refused => "refused",
    Superseded => "superseded",
});

/// One model and its newest version.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelSummary {
    /// Which model the row is about.
    pub name: ModelName,
    /// The task its versions play.
    pub task: TaskId,
    /// Its newest version number.
    pub latest_version: u32,
    /// When its first version was registered.
    pub created_unix_ms: u64,
    /// Who registered the first version.
    pub created_by: String,
}

/// One registered version.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VersionInfo {
    /// Name and number.
    pub model: ModelVersion,
    /// The task it plays.
    pub task: TaskId,
    /// blake3 of its artifact.
    pub artifact_hash: ContentHash,
    /// Size of its artifact.
    pub artifact_bytes: u64,
    /// Where it came from.
    pub lineage: Lineage,
    /// When it was registered.
    pub created_unix_ms: u64,
    /// Who registered it.
    pub created_by: String,
}

/// A cell as the registry knows it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CellStatus {
    /// Which cell this row is about (the registry lists every cell it has
    /// seen).
    pub cell: CellId,
    /// Its liveliness token is present.
    pub online: bool,
    /// When presence last changed or the cell last reported.
    pub last_seen_unix_ms: u64,
    /// The version it last reported activated, if any.
    pub running: Option<ModelVersion>,
    /// The rollout that holds it now, if any.
    pub active_rollout: Option<RolloutId>,
}

/// One cell of a rollout.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RolloutCellStatus {
    /// The cell this part of the rollout orders.
    pub cell: CellId,
    /// The version this rollout puts on it.
    pub target: ModelVersion,
    /// What it ran when the rollout started: where a revert takes it.
    pub previous: Option<ModelVersion>,
    /// Where it is.
    pub state: RolloutCellState,
    /// What its report said, for a failure or refusal.
    pub reason: Option<String>,
    /// When `state` last changed (registry clock).
    pub updated_unix_ms: u64,
}

/// One rollout and its cells.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RolloutStatus {
    /// Its number.
    pub id: RolloutId,
    /// Forward or rollback.
    pub kind: RolloutKind,
    /// The version for every cell; `None` for a rollback whose cells go to
    /// different versions (see the cells).
    pub target: Option<ModelVersion>,
    /// Who is told when.
    pub strategy: RolloutStrategy,
    /// Where it is.
    pub state: RolloutState,
    /// Who asked for it.
    pub requested_by: String,
    /// When it was asked for.
    pub created_unix_ms: u64,
    /// When it finished.
    pub finished_unix_ms: Option<u64>,
    /// Why it was aborted.
    pub reason: Option<String>,
    /// For a rollback of a whole rollout: that rollout.
    pub undoes: Option<RolloutId>,
    /// Its cells, in the order they are told (a canary first).
    pub cells: Vec<RolloutCellStatus>,
}

/// One deployment order and what became of it: the history of what ran
/// where.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeploymentRecord {
    /// The cell the order went to.
    pub cell: CellId,
    /// The version ordered.
    pub model: ModelVersion,
    /// The rollout that ordered it.
    pub rollout: RolloutId,
    /// Who asked for that rollout.
    pub requested_by: String,
    /// What became of it.
    pub state: DeploymentState,
    /// When it was issued (registry clock).
    pub ordered_unix_ms: u64,
    /// When it entered `state`: for `Activated`, when the cell started
    /// running it (the cell's clock).
    pub since_unix_ms: u64,
    /// What the cell said, for a failure or refusal.
    pub reason: Option<String>,
}

/// One entry of the append-only audit history.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct AuditEntry {
    /// Its position (1, 2, ...; never reused).
    pub id: u64,
    /// When (registry clock).
    pub at_unix_ms: u64,
    /// Who: the person or service that asked, `cell:ID` for an edge's
    /// report, `registry` for what the registry did by itself.
    pub actor: String,
    /// What, e.g. `register`, `rollout.start`, `order.issue`.
    pub action: String,
    /// What it was done to, e.g. `push@3`, `rollout 4`, `cell-1`.
    pub subject: String,
    /// Details in words.
    pub detail: String,
}
