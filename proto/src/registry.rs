//! The model registry's messages: signed deployment orders, the edge's
//! reports, lineage, and the registry's queryable.
//!
//! **Signed payloads are canonical bytes.** A [`SignedOrder`] carries the
//! encoded [`DeploymentOrder`] (tag, version, postcard body) exactly as the
//! registry signed it, and the signature covers those bytes. A verifier
//! checks the signature over the bytes it received and only then decodes
//! them; nothing is ever re-encoded to be verified, so two encoders that
//! disagree on a byte can never make a valid order look tampered with (or
//! the reverse). The same holds for [`SignedArtifactHash`]. Because the
//! signed bytes start with the message tag (`VDOR`, `VAID`), a signature over
//! one kind of statement can never pass for the other.
//!
//! The registry's queryable answers [`RegistryRequest`] with
//! [`RegistryResponse`]; its record types are in [`status`].

use crate::ids::{CellId, ModelName, TaskId};
use crate::jobs::{JobId, JobResult, JobSpec};
use crate::model::{ContentHash, StopReason};
use crate::wire::WireMessage;
use serde::{Deserialize, Serialize};
use std::fmt;

pub mod status;

pub use status::{
    AuditEntry, CellStatus, DeploymentRecord, DeploymentState, ModelSummary, RolloutCellState,
    RolloutCellStatus, RolloutKind, RolloutState, RolloutStatus, RolloutStrategy, UnknownName,
    VersionInfo,
};

/// Length of an ed25519 public key.
pub const PUBLIC_KEY_LEN: usize = 32;
/// Length of an ed25519 signature.
pub const SIGNATURE_LEN: usize = 64;

// `NAME@VERSION` lives with the other IDs, where the jobs' messages reach
// it without depending on the registry's.
pub use crate::ids::{ModelVersion, ModelVersionError};

/// A rollout's number in the registry (a rollback is a rollout too), never
/// reused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct RolloutId(pub u64);

impl fmt::Display for RolloutId {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(formatter, "rollout {}", self.0)
    }
}

/// An ed25519 signature (64 bytes, raw on the wire: serde derives stop at
/// 32-element arrays, hence the hand-written impls).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Signature(pub [u8; SIGNATURE_LEN]);

impl fmt::Debug for Signature {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(formatter, "Signature(")?;
        for byte in &self.0[..8] {
            write!(formatter, "{byte:02x}")?;
        }
        write!(formatter, "...)")
    }
}

impl Serialize for Signature {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let mut tuple = serializer.serialize_tuple(SIGNATURE_LEN)?;
        for byte in &self.0 {
            tuple.serialize_element(byte)?;
        }
        tuple.end()
    }
}

impl<'de> Deserialize<'de> for Signature {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Signature, D::Error> {
        struct Bytes;
        impl<'de> serde::de::Visitor<'de> for Bytes {
            type Value = Signature;
            fn expecting(&self, formatter: &mut fmt::Formatter) -> fmt::Result {
                write!(formatter, "{SIGNATURE_LEN} signature bytes")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<Signature, A::Error> {
                let mut bytes = [0u8; SIGNATURE_LEN];
                for (index, byte) in bytes.iter_mut().enumerate() {
                    *byte = seq
                        .next_element()?
                        .ok_or_else(|| serde::de::Error::invalid_length(index, &self))?;
                }
                Ok(Signature(bytes))
            }
        }
        deserializer.deserialize_tuple(SIGNATURE_LEN, Bytes)
    }
}

/// "Cell X: run this version, whose artifact has this hash." Signed by the
/// registry; the edge acts only on a [`SignedOrder`] that verifies.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeploymentOrder {
    /// The only cell that may act on it: another cell refuses it.
    pub cell: CellId,
    /// The version to run.
    pub model: ModelVersion,
    /// blake3 of the artifact: the edge runs only bytes with this hash.
    pub artifact_hash: ContentHash,
    /// Size of the artifact, so the edge knows how much to fetch and can
    /// refuse an oversized transfer early.
    pub artifact_bytes: u64,
    /// The rollout (or rollback) this order belongs to; the edge's report
    /// names it.
    pub rollout: RolloutId,
    /// When the registry issued it (ms since the Unix epoch, registry clock;
    /// strictly increasing per cell). The edge's replay guard refuses
    /// orders older than the newest it accepted.
    pub issued_unix_ms: u64,
    /// Random, unique per order: the same order delivered twice is refused.
    pub nonce: [u8; 16],
}

impl WireMessage for DeploymentOrder {
    const TAG: [u8; 4] = *b"VDOR";
    const VERSION: u16 = 1;
}

/// A deployment order with the registry's signature over its exact bytes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SignedOrder {
    /// The encoded [`DeploymentOrder`], exactly as signed: decode it only
    /// after the signature verified.
    #[serde(with = "crate::byte_string")]
    pub order: Vec<u8>,
    /// ed25519 over `order`, by the registry's key.
    pub signature: Signature,
}

impl WireMessage for SignedOrder {
    const TAG: [u8; 4] = *b"VSOR";
    const VERSION: u16 = 1;
}

/// "These bytes are an artifact the registry holds": what the registry
/// signs about an artifact, independent of any order (so the edge can
/// re-check its model cache at start).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ArtifactIdentity {
    /// blake3 of the artifact's bytes.
    pub hash: ContentHash,
    /// Their length.
    pub bytes: u64,
}

impl WireMessage for ArtifactIdentity {
    const TAG: [u8; 4] = *b"VAID";
    const VERSION: u16 = 1;
}

/// An [`ArtifactIdentity`] with the registry's signature over its exact
/// bytes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SignedArtifactHash {
    /// The encoded [`ArtifactIdentity`], exactly as signed.
    #[serde(with = "crate::byte_string")]
    pub identity: Vec<u8>,
    /// ed25519 over `identity`, by the registry's key.
    pub signature: Signature,
}

impl WireMessage for SignedArtifactHash {
    const TAG: [u8; 4] = *b"VSAH";
    const VERSION: u16 = 1;
}

/// What the edge did with an order.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum DeploymentOutcome {
    /// The version is installed, passed its health check and is the one the
    /// cell plays back.
    Activated,
    /// The version was installed but failed its health check; the cell is
    /// back on its last-known-good version. The text says what failed.
    HealthCheckFailed(String),
    /// The cell did not install it (bad signature, replay, other cell,
    /// hash mismatch, fetch failed, ...); the cell runs what it ran before.
    Refused(String),
}

/// An edge's report about one order, sent to the registry
/// ([`RegistryRequest::Report`]; a registry also takes it published on
/// `NS/cell/CELL/report`, unacknowledged, as edges sent it before).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeploymentReport {
    /// The reporting cell.
    pub cell: CellId,
    /// The order's rollout.
    pub rollout: RolloutId,
    /// The order's version.
    pub model: ModelVersion,
    /// The nonce of the order answered: a failure answers only that order
    /// (a replayed old copy refused by the cell cannot fail the order the
    /// registry issued since); an activation answers every copy.
    pub order_nonce: [u8; 16],
    /// What happened.
    pub outcome: DeploymentOutcome,
    /// When it happened, ms since the Unix epoch by the cell's clock: the
    /// history's "since" for an activation (consistent per cell).
    pub at_unix_ms: u64,
}

impl WireMessage for DeploymentReport {
    const TAG: [u8; 4] = *b"VDRP";
    /// 2: `order_nonce`.
    const VERSION: u16 = 2;
}

/// How one playback on a cell ended, as the cell reports it: what each
/// version's field results (success rate per cell) are made of.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlaybackReport {
    /// The cell that played.
    pub cell: CellId,
    /// The version it played.
    pub model: ModelVersion,
    /// When the playback started, ms since the Unix epoch by the cell's
    /// clock: with the cell, it names the playback (a correction of it
    /// carries the same time), and the registry keeps each once.
    pub started_unix_ms: u64,
    /// Ticks run (30 per second).
    pub steps: u64,
    /// How long it ran, ms.
    pub duration_ms: u64,
    /// Eq. 3 ended it: the cell's "done". Anything else is a stop short.
    pub reached_goal: bool,
    /// Why it stopped: a short stable name (`no progress`, `reached the
    /// goal`...), for tallies.
    pub stop_kind: String,
    /// Why it stopped, in words, with its numbers.
    pub stop_reason: String,
    /// Where the part really ended from its goal, mm: known only on a
    /// simulated cell (a real cell cannot see it; `None`).
    pub true_error_mm: Option<f32>,
    /// The operator took over and a correction was recorded.
    pub corrected: bool,
}

impl WireMessage for PlaybackReport {
    const TAG: [u8; 4] = *b"VPBR";
    const VERSION: u16 = 1;
}

/// One cell's playbacks of one version, as the registry counts them.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FieldResults {
    /// The version's number (of the model asked about).
    pub version: u32,
    /// The cell that played it: field results are kept per cell, so a
    /// canary's are judged on its own playbacks.
    pub cell: CellId,
    /// Playbacks reported.
    pub playbacks: u64,
    /// Of those, ended by eq. 3.
    pub reached_goal: u64,
    /// Of those, taken over and corrected.
    pub corrected: u64,
    /// The newest playback's start, ms since the Unix epoch.
    pub last_unix_ms: u64,
}

/// How a training job went, as far as the registry keeps it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingMetrics {
    /// Captured frames fitted.
    pub frames: u64,
    /// Images PCA and BPM saw (captured plus diversified).
    pub training_images: u64,
    /// BPM epochs run.
    pub epochs: u32,
    /// Final mean squared error per output (standardised units).
    pub final_residual: f32,
    /// Why BPM stopped.
    pub stop_reason: StopReason,
    /// Seconds in PCA.
    pub pca_seconds: f64,
    /// Seconds in BPM.
    pub bpm_seconds: f64,
}

impl From<&JobResult> for TrainingMetrics {
    fn from(result: &JobResult) -> TrainingMetrics {
        TrainingMetrics {
            frames: result.frames,
            training_images: result.training_images,
            epochs: result.epochs,
            final_residual: result.final_residual,
            stop_reason: result.stop_reason,
            pca_seconds: result.pca_seconds,
            bpm_seconds: result.bpm_seconds,
        }
    }
}

/// Where a model version came from (who and when are columns of the
/// version itself).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lineage {
    /// The cell whose demonstrations were fitted.
    pub cell: CellId,
    /// The task they teach.
    pub task: TaskId,
    /// The episode numbers fitted, in the order fitted.
    pub episodes: Vec<u64>,
    /// The trainer's job, when a job made it (not for an imported file).
    pub job: Option<JobId>,
    /// The job's parameters (lighting, N, hidden units, BPM, seed).
    pub parameters: Option<JobSpec>,
    /// How the fit went.
    pub metrics: Option<TrainingMetrics>,
    /// Version of the software that trained it.
    pub trainer_version: String,
    /// The corrections among `episodes` (takeovers of playbacks that
    /// stopped short) and what each corrected: the failures this version
    /// learned from.
    pub corrections: Vec<LineageCorrection>,
}

/// A correction a version was trained on.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LineageCorrection {
    /// Its episode number (one of the lineage's `episodes`, same cell).
    pub episode: u64,
    /// What it corrected, in words (`push@3 (no progress)`).
    pub corrects: String,
}

impl WireMessage for Lineage {
    const TAG: [u8; 4] = *b"VLIN";
    /// 2: `corrections`.
    const VERSION: u16 = 2;
}

impl Lineage {
    /// A lineage as the registry stored it: this format, or format 1
    /// (before corrections; read with none), so no registered version's
    /// lineage is lost.
    pub fn decode_stored(bytes: &[u8]) -> Result<Lineage, crate::wire::WireError> {
        if bytes.len() >= 6 && bytes[..4] == Lineage::TAG && bytes[4..6] == [1, 0] {
            let old: LineageV1 = crate::wire::decode(bytes)?;
            return Ok(Lineage {
                cell: old.cell,
                task: old.task,
                episodes: old.episodes,
                job: old.job,
                parameters: old.parameters,
                metrics: old.metrics,
                trainer_version: old.trainer_version,
                corrections: Vec::new(),
            });
        }
        crate::wire::decode(bytes)
    }
}

/// [`Lineage`] as format 1 wrote it.
#[derive(Deserialize, Serialize)]
struct LineageV1 {
    cell: CellId,
    task: TaskId,
    episodes: Vec<u64>,
    job: Option<JobId>,
    parameters: Option<JobSpec>,
    metrics: Option<TrainingMetrics>,
    trainer_version: String,
}

impl WireMessage for LineageV1 {
    const TAG: [u8; 4] = *b"VLIN";
    const VERSION: u16 = 1;
}

/// "A new version was registered": what the registry publishes on
/// `NS/registry/versions` after each registration, whoever asked for it
/// (the trainer publishing a job's model, `vtp register`). A notice only:
/// it is not stored, and one missed (no subscriber then, a dropped link) is
/// found with [`RegistryRequest::Versions`].
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct VersionRegistered {
    /// The new version.
    pub model: ModelVersion,
    /// The task it plays.
    pub task: TaskId,
    /// blake3 of its artifact, what a cell will be ordered to run.
    pub artifact_hash: ContentHash,
    /// Size of its artifact.
    pub artifact_bytes: u64,
    /// The cell whose demonstrations it was fitted on (its lineage).
    pub cell: CellId,
    /// The trainer's job that made it, if a job did.
    pub job: Option<JobId>,
    /// Who registered it.
    pub created_by: String,
    /// When, ms since the Unix epoch (registry clock).
    pub created_unix_ms: u64,
}

impl From<&VersionInfo> for VersionRegistered {
    fn from(info: &VersionInfo) -> VersionRegistered {
        VersionRegistered {
            model: info.model.clone(),
            task: info.task.clone(),
            artifact_hash: info.artifact_hash,
            artifact_bytes: info.artifact_bytes,
            cell: info.lineage.cell.clone(),
            job: info.lineage.job,
            created_by: info.created_by.clone(),
            created_unix_ms: info.created_unix_ms,
        }
    }
}

impl WireMessage for VersionRegistered {
    const TAG: [u8; 4] = *b"VVRG";
    const VERSION: u16 = 1;
}

/// Largest artifact chunk one reply carries (4 MiB, as the trainer's).
pub const MAX_ARTIFACT_CHUNK: u32 = crate::jobs::MAX_ARTIFACT_CHUNK;

/// A `get` on the registry's queryable. New variants go at the end, so
/// that the encoding of the existing ones (their golden bytes) never
/// changes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum RegistryRequest {
    /// Every model, by name.
    Models,
    /// Every version of one model, oldest first.
    Versions(ModelName),
    /// Every cell the registry has seen.
    Cells,
    /// Deployments, oldest first: of one cell or all; with `at_unix_ms`,
    /// only what ran at that moment (one record per cell at most).
    History {
        /// Only this cell.
        cell: Option<CellId>,
        /// Only what was running then.
        at_unix_ms: Option<u64>,
    },
    /// Audit entries with an ID above `after`, oldest first, at most
    /// `limit`.
    Audit {
        /// The last entry already seen (0 for the start).
        after: u64,
        /// Most entries wanted.
        limit: u32,
    },
    /// One rollout.
    Rollout(RolloutId),
    /// Rollouts, newest first.
    Rollouts {
        /// Only those not finished.
        active_only: bool,
    },
    /// Start a rollout.
    StartRollout {
        /// The version to run.
        target: ModelVersion,
        /// The cells (for a canary, it is among them).
        cells: Vec<CellId>,
        /// All at once, or a canary first.
        strategy: RolloutStrategy,
        /// Who asks, for the audit history.
        requested_by: String,
    },
    /// Put one cell back on an earlier version.
    RollbackCell {
        /// The cell to put back.
        cell: CellId,
        /// This version; `None` for the one before the current in its
        /// history.
        to: Option<ModelVersion>,
        /// Who asks.
        requested_by: String,
    },
    /// Put every cell of a rollout back on what it ran before: a succeeded
    /// one as a new rollout, one still under way by stopping it.
    RollbackRollout {
        /// The rollout to undo.
        rollout: RolloutId,
        /// Who asks.
        requested_by: String,
    },
    /// The registry's ed25519 public key (for pinning at an edge's
    /// installation: compare it out of band).
    PublicKey,
    /// Part of an artifact: `max_bytes` (at most [`MAX_ARTIFACT_CHUNK`])
    /// from `offset`.
    Artifact {
        /// The artifact.
        hash: ContentHash,
        /// First byte wanted.
        offset: u64,
        /// Most bytes wanted.
        max_bytes: u32,
    },
    /// Part of an artifact to register, sent in order from offset 0 (at
    /// most [`MAX_ARTIFACT_CHUNK`] each). The registry answers
    /// [`RegistryResponse::Uploaded`] with how much it holds, so a sender
    /// that lost an answer (or the registry's restart) continues from
    /// there; the artifact is stored once the bytes up to `total` hash to
    /// `hash`.
    UploadArtifact {
        /// blake3 of the whole artifact.
        hash: ContentHash,
        /// The artifact's whole size.
        total: u64,
        /// Where in the artifact `bytes` start.
        offset: u64,
        /// The piece.
        #[serde(with = "crate::byte_string")]
        bytes: Vec<u8>,
    },
    /// Register an uploaded artifact as the next version of `name`.
    Register {
        /// The model this becomes the next version of.
        name: ModelName,
        /// The task it plays (the same for every version of a model).
        task: TaskId,
        /// The artifact, uploaded before with `UploadArtifact`.
        artifact: ContentHash,
        /// Where it came from (boxed: the largest variant by far).
        lineage: Box<Lineage>,
        /// Who registers it, for the audit history.
        created_by: String,
    },
    /// The registry's signature over an artifact's hash and size (an edge
    /// re-checks its model cache with it).
    ArtifactSignature(ContentHash),
    /// The registry's fleet credential: the authority vouching that the
    /// registry's signing key is a registry's (what a CLI checks a fetched
    /// model's signature against, instead of trusting whoever answered).
    Credential,
    /// A cell's report, acknowledged: the registry answers
    /// [`RegistryResponse::ReportRecorded`] once it has recorded it (or
    /// found it recorded already: sending one report again changes
    /// nothing), so the cell keeps it until then. Signed by the cell.
    Report(DeploymentReport),
    /// How a playback ended, acknowledged like [`RegistryRequest::Report`]
    /// ([`RegistryResponse::ReportRecorded`]; a playback is recorded once).
    /// Signed by the cell.
    PlaybackReport(PlaybackReport),
    /// Every version's playbacks of the model, per cell
    /// ([`RegistryResponse::FieldResults`]).
    FieldResults(ModelName),
    /// The newest playbacks as the cells reported them, newest first
    /// ([`RegistryResponse::Playbacks`]): what a fleet page shows as each
    /// cell's last playback.
    Playbacks {
        /// Only this cell's.
        cell: Option<CellId>,
        /// Most playbacks wanted (the registry caps it at
        /// [`MAX_PLAYBACKS_LISTED`]).
        limit: u32,
    },
}

/// Most playbacks one [`RegistryRequest::Playbacks`] answer lists, so that
/// one reply stays small however long the fleet has run.
pub const MAX_PLAYBACKS_LISTED: u32 = 1000;

impl RegistryRequest {
    /// Whether carrying it out changes the registry (then it must be
    /// signed, in a fleet with an authority); the rest only read.
    pub fn changes_state(&self) -> bool {
        matches!(
            self,
            RegistryRequest::StartRollout { .. }
                | RegistryRequest::RollbackCell { .. }
                | RegistryRequest::RollbackRollout { .. }
                | RegistryRequest::UploadArtifact { .. }
                | RegistryRequest::Register { .. }
                | RegistryRequest::Report(_)
                | RegistryRequest::PlaybackReport(_)
        )
    }
}

impl WireMessage for RegistryRequest {
    const TAG: [u8; 4] = *b"VRRQ";
    /// 2: a registration's lineage names its corrections. 3: `Playbacks`.
    const VERSION: u16 = 3;
}

/// The registry's reply to a [`RegistryRequest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum RegistryResponse {
    /// For `Models`.
    Models(Vec<ModelSummary>),
    /// For `Versions`.
    Versions(Vec<VersionInfo>),
    /// For `Cells`.
    Cells(Vec<CellStatus>),
    /// For `History`.
    History(Vec<DeploymentRecord>),
    /// For `Audit`.
    Audit(Vec<AuditEntry>),
    /// For `Rollout`.
    Rollout(Box<RolloutStatus>),
    /// For `Rollouts`.
    Rollouts(Vec<RolloutStatus>),
    /// A rollout or rollback was started under this number.
    Started(RolloutId),
    /// For `PublicKey`.
    PublicKey([u8; PUBLIC_KEY_LEN]),
    /// A piece of an artifact.
    ArtifactChunk {
        /// The artifact.
        hash: ContentHash,
        /// Where in the artifact `bytes` start.
        offset: u64,
        /// The artifact's whole size.
        total: u64,
        /// The piece.
        #[serde(with = "crate::byte_string")]
        bytes: Vec<u8>,
    },
    /// The request was not carried out, and why.
    Refused(String),
    /// For `UploadArtifact`: how many bytes of the artifact the registry
    /// holds (`total` once it is stored).
    Uploaded {
        /// The artifact.
        hash: ContentHash,
        /// Bytes held from offset 0: where the next piece starts.
        received: u64,
    },
    /// For `Register`: the new version.
    Registered(Box<VersionInfo>),
    /// For `ArtifactSignature`.
    ArtifactSignature(SignedArtifactHash),
    /// The registry's fleet credential (see [`RegistryRequest::Credential`]).
    Credential(crate::auth::IssuedCredential),
    /// For `Report`: recorded, with what it did, in words (moved the
    /// rollout, recorded only, ignored and why, or a repeat of a report
    /// already recorded).
    ReportRecorded(String),
    /// For `FieldResults`: by version, then cell.
    FieldResults(Vec<FieldResults>),
    /// For `Playbacks`: newest first.
    Playbacks(Vec<PlaybackReport>),
}

impl RegistryResponse {
    /// What kind of answer it is, in words (for an error that says the
    /// answer did not fit the question, without dumping it).
    pub fn kind(&self) -> &'static str {
        match self {
            RegistryResponse::Models { .. } => "models",
            RegistryResponse::Versions { .. } => "versions",
            RegistryResponse::Cells { .. } => "cells",
            RegistryResponse::History { .. } => "history",
            RegistryResponse::Audit { .. } => "audit entries",
            RegistryResponse::Rollout { .. } => "a rollout",
            RegistryResponse::Rollouts { .. } => "rollouts",
            RegistryResponse::Started { .. } => "a started rollout",
            RegistryResponse::PublicKey { .. } => "a public key",
            RegistryResponse::ArtifactChunk { .. } => "an artifact chunk",
            RegistryResponse::Refused { .. } => "a refusal",
            RegistryResponse::Uploaded { .. } => "an upload's progress",
            RegistryResponse::Registered { .. } => "a registered version",
            RegistryResponse::ArtifactSignature { .. } => "an artifact signature",
            RegistryResponse::Credential { .. } => "a credential",
            RegistryResponse::ReportRecorded { .. } => "a recorded report",
            RegistryResponse::FieldResults { .. } => "field results",
            RegistryResponse::Playbacks { .. } => "playbacks",
        }
    }
}

impl WireMessage for RegistryResponse {
    const TAG: [u8; 4] = *b"VRRS";
    /// 2: a version's lineage names its corrections. 3: `Playbacks`.
    const VERSION: u16 = 3;
}

/// What an edge's replay guard remembers, persisted by the edge between
/// runs (see `vtp_registry::trust::ReplayGuard`).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReplayGuardState {
    /// `issued_unix_ms` of the newest order accepted.
    pub newest_issued_unix_ms: u64,
    /// Nonces of the accepted orders that are still inside the window
    /// (older ones are refused by their age anyway), with their issue times.
    pub recent: Vec<(u64, [u8; 16])>,
}

impl WireMessage for ReplayGuardState {
    const TAG: [u8; 4] = *b"VRPG";
    const VERSION: u16 = 1;
}

#[cfg(test)]
mod tests;
