//! Every Zenoh key expression vtp uses, built in one place.
//!
//! All keys live under a configurable [`Namespace`] (default `vtp`), so two
//! fleets, or two test runs, can share one Zenoh network without hearing
//! each other. Layout:
//!
//! ```text
//! NS/cell/CELL/records     edge -> trainer   EpisodeRecord, as recorded
//! NS/cell/CELL/announce    edge -> trainer   EpisodeAnnounce, what the spool holds
//! NS/cell/CELL/spool       edge queryable    BackfillRequest -> EpisodeRecord replies
//! NS/cell/CELL/commit      trainer -> edge   Commit, what the trainer has stored
//! NS/cell/CELL/alive       edge liveliness token
//! NS/trainer/jobs          trainer queryable JobRequest -> JobResponse
//! NS/trainer/jobs/JOB/progress  trainer -> anyone   JobProgress
//! NS/trainer/alive         trainer liveliness token
//! NS/registry              registry queryable RegistryRequest -> RegistryResponse
//! NS/registry/alive        registry liveliness token
//! NS/registry/versions     registry -> anyone  VersionRegistered, a new version
//! NS/cell/CELL/orders      registry -> edge  SignedOrder
//! NS/cell/CELL/report      edge -> registry  DeploymentReport
//! ```
//!
//! A cell ID is one key chunk by construction ([`CellId`]'s grammar), so a
//! key never gains a level or a wildcard from data.

use crate::ids::{CellId, IdError};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The prefix of every key: one or more `/`-separated chunks, each in the
/// ID grammar (`a-z 0-9 - _`), at most 128 bytes.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Namespace(String);

/// Longest namespace accepted, in bytes.
pub const MAX_NAMESPACE_LEN: usize = 128;

/// Why a string is not a namespace.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum NamespaceError {
    #[error("namespace {0:?} is longer than {MAX_NAMESPACE_LEN} bytes")]
    TooLong(String),
    #[error("namespace {value:?}: chunk {chunk:?} is not valid ({reason})")]
    BadChunk {
        value: String,
        chunk: String,
        reason: IdError,
    },
}

impl Namespace {
    /// The namespace as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl Default for Namespace {
    fn default() -> Self {
        Namespace("vtp".into())
    }
}

impl FromStr for Namespace {
    type Err = NamespaceError;
    fn from_str(value: &str) -> Result<Self, NamespaceError> {
        if value.len() > MAX_NAMESPACE_LEN {
            return Err(NamespaceError::TooLong(value.into()));
        }
        for chunk in value.split('/') {
            // The ID grammar is exactly "safe as one key chunk".
            if let Err(reason) = chunk.parse::<CellId>() {
                return Err(NamespaceError::BadChunk {
                    value: value.into(),
                    chunk: chunk.into(),
                    reason,
                });
            }
        }
        Ok(Namespace(value.into()))
    }
}

impl TryFrom<String> for Namespace {
    type Error = NamespaceError;
    fn try_from(value: String) -> Result<Self, NamespaceError> {
        value.parse()
    }
}

impl From<Namespace> for String {
    fn from(namespace: Namespace) -> String {
        namespace.0
    }
}

impl fmt::Display for Namespace {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(&self.0)
    }
}

/// Builds the keys of one namespace.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Keys {
    /// Prefix of every key built.
    namespace: Namespace,
}

impl Keys {
    /// Keys under `namespace`.
    pub fn new(namespace: Namespace) -> Keys {
        Keys { namespace }
    }

    /// The namespace.
    pub fn namespace(&self) -> &Namespace {
        &self.namespace
    }

    fn cell_key(&self, cell: &CellId, leaf: &str) -> String {
        format!("{}/cell/{cell}/{leaf}", self.namespace)
    }

    /// Where a cell publishes its episode records.
    pub fn records(&self, cell: &CellId) -> String {
        self.cell_key(cell, "records")
    }

    /// Every cell's episode records.
    pub fn all_records(&self) -> String {
        format!("{}/cell/*/records", self.namespace)
    }

    /// Where a cell announces what its spool holds.
    pub fn announce(&self, cell: &CellId) -> String {
        self.cell_key(cell, "announce")
    }

    /// Every cell's announcements.
    pub fn all_announcements(&self) -> String {
        format!("{}/cell/*/announce", self.namespace)
    }

    /// The queryable a cell serves its spool on.
    pub fn spool(&self, cell: &CellId) -> String {
        self.cell_key(cell, "spool")
    }

    /// Where the trainer tells a cell what it has stored.
    pub fn commit(&self, cell: &CellId) -> String {
        self.cell_key(cell, "commit")
    }

    /// A cell's liveliness token.
    pub fn cell_alive(&self, cell: &CellId) -> String {
        self.cell_key(cell, "alive")
    }

    /// Every cell's liveliness token.
    pub fn all_cells_alive(&self) -> String {
        format!("{}/cell/*/alive", self.namespace)
    }

    /// The trainer's job queryable.
    pub fn jobs(&self) -> String {
        format!("{}/trainer/jobs", self.namespace)
    }

    /// Progress of one job.
    pub fn job_progress(&self, job: u64) -> String {
        format!("{}/trainer/jobs/{job}/progress", self.namespace)
    }

    /// Progress of every job.
    pub fn all_job_progress(&self) -> String {
        format!("{}/trainer/jobs/*/progress", self.namespace)
    }

    /// The trainer's liveliness token.
    pub fn trainer_alive(&self) -> String {
        format!("{}/trainer/alive", self.namespace)
    }

    /// The registry's queryable.
    pub fn registry(&self) -> String {
        format!("{}/registry", self.namespace)
    }

    /// The registry's liveliness token.
    pub fn registry_alive(&self) -> String {
        format!("{}/registry/alive", self.namespace)
    }

    /// Where the registry announces newly registered versions.
    pub fn registry_versions(&self) -> String {
        format!("{}/registry/versions", self.namespace)
    }

    /// Where the registry sends a cell its signed deployment orders.
    pub fn orders(&self, cell: &CellId) -> String {
        self.cell_key(cell, "orders")
    }

    /// Where a cell reports what it did with an order.
    pub fn report(&self, cell: &CellId) -> String {
        self.cell_key(cell, "report")
    }

    /// Every cell's reports.
    pub fn all_reports(&self) -> String {
        format!("{}/cell/*/report", self.namespace)
    }

    /// The queryable the fleet's router serves the authority's newest
    /// signed revocation list on: every service asks it, so a key revoked
    /// with `vtp pki revoke` reaches them without a copy by hand.
    pub fn revocations(&self) -> String {
        format!("{}/revocations", self.namespace)
    }

    /// The cell a per-cell key belongs to, if `key` is one of this
    /// namespace's per-cell keys.
    pub fn cell_of(&self, key: &str) -> Option<CellId> {
        let rest = key.strip_prefix(self.namespace.as_str())?;
        let rest = rest.strip_prefix("/cell/")?;
        let (cell, _leaf) = rest.split_once('/')?;
        cell.parse().ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell() -> CellId {
        "cell-7".parse().unwrap()
    }

    #[test]
    fn keys_have_the_documented_layout() {
        let keys = Keys::new("fleet/site-a".parse().unwrap());
        assert_eq!(keys.records(&cell()), "fleet/site-a/cell/cell-7/records");
        assert_eq!(keys.all_records(), "fleet/site-a/cell/*/records");
        assert_eq!(keys.spool(&cell()), "fleet/site-a/cell/cell-7/spool");
        assert_eq!(keys.commit(&cell()), "fleet/site-a/cell/cell-7/commit");
        assert_eq!(
            keys.job_progress(12),
            "fleet/site-a/trainer/jobs/12/progress"
        );
        assert_eq!(Keys::default().trainer_alive(), "vtp/trainer/alive");
        assert_eq!(keys.orders(&cell()), "fleet/site-a/cell/cell-7/orders");
        assert_eq!(keys.all_reports(), "fleet/site-a/cell/*/report");
        assert_eq!(Keys::default().registry(), "vtp/registry");
        assert_eq!(keys.revocations(), "fleet/site-a/revocations");
    }

    #[test]
    fn the_cell_comes_back_out_of_its_keys() {
        let keys = Keys::default();
        assert_eq!(keys.cell_of(&keys.records(&cell())), Some(cell()));
        assert_eq!(keys.cell_of(&keys.announce(&cell())), Some(cell()));
        assert_eq!(keys.cell_of("other/cell/cell-7/records"), None);
        assert_eq!(keys.cell_of("vtp/cell/Bad/records"), None);
        assert_eq!(keys.cell_of("vtp/trainer/jobs"), None);
    }

    #[test]
    fn namespaces_cannot_smuggle_wildcards_or_levels() {
        for bad in [
            "",
            "a//b",
            "a/*",
            "a/**",
            "/a",
            "a/",
            "A",
            "a$b",
            &"x".repeat(129),
        ] {
            assert!(bad.parse::<Namespace>().is_err(), "{bad:?}");
        }
        for ok in ["vtp", "fleet/site-a", "t-1/x_2"] {
            assert!(ok.parse::<Namespace>().is_ok(), "{ok:?}");
        }
    }
}
