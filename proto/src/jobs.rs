//! Training jobs: what a cell asks the trainer to fit, how the job stands,
//! what it produced, and the trainer's jobs queryable.
//!
//! ```text
//! NS/trainer/jobs               queryable  JobRequest -> JobResponse
//! NS/trainer/jobs/JOB/progress  publisher  JobProgress
//! ```
//!
//! A job moves `Queued -> Running -> Succeeded | Failed | Cancelled`; a
//! running job goes back to `Queued` when the trainer stops (gracefully or
//! not) before it finished, and the next trainer start runs it again.
//!
//! [`JobSpec`] and [`JobResult`] are [`WireMessage`]s too, although they never
//! travel alone: the trainer stores them in its database with the same
//! tagged, versioned encoding, so a row written by older software is
//! refused by name instead of misread.

use crate::episode::EpisodeClass;
use crate::ids::ModelVersion;
use crate::ids::{CellId, TaskId};
use crate::model::{BpmParams, ContentHash, LightingMeasure, StopReason};
use crate::wire::WireMessage;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// N, factor scores, as in the paper.
pub const PAPER_COMPONENTS: u32 = 50;

/// A training job's number, unique for the trainer's lifetime (never
/// reused, also not after a restart).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct JobId(pub u64);

impl fmt::Display for JobId {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(formatter, "job {}", self.0)
    }
}

/// Back-propagation parameters of a job (the network's hidden units and the
/// seed are [`JobSpec`] fields of their own).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingParams {
    /// Step size on the standardised problem.
    pub learning_rate: f32,
    /// Momentum factor (the paper: 0.9).
    pub momentum: f32,
    /// Samples per weight update; at least the sample count means full batch.
    pub batch_size: u32,
    /// Upper bound on epochs.
    pub max_epochs: u32,
    /// Wall-clock budget of BPM in seconds (the paper: 300).
    pub time_budget_s: f32,
    /// Converged when the best residual improved by less than this fraction
    /// over `patience` epochs.
    pub relative_tolerance: f32,
    /// Window, in epochs, of the convergence test.
    pub patience: u32,
}

impl Default for TrainingParams {
    /// The trainer's defaults ([`BpmParams::default`]: the paper's momentum
    /// and time budget).
    fn default() -> Self {
        let bpm = BpmParams::default();
        TrainingParams {
            learning_rate: bpm.learning_rate,
            momentum: bpm.momentum,
            batch_size: bpm.batch_size,
            max_epochs: bpm.max_epochs,
            time_budget_s: bpm.time_budget_s,
            relative_tolerance: bpm.relative_tolerance,
            patience: bpm.patience,
        }
    }
}

/// What to train: one cell's task, from which demonstrations, how.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobSpec {
    /// The cell whose demonstrations are fitted (and whose queue share the
    /// job uses).
    pub cell: CellId,
    /// The task taught in those demonstrations.
    pub task: TaskId,
    /// Episode numbers of the cell to fit; `None` means every complete
    /// demonstration of this cell and task when the job starts.
    pub episodes: Option<Vec<u64>>,
    /// Lighting measure (none, eq. 5, eq. 6).
    pub lighting: LightingMeasure,
    /// N, factor scores (the paper: 50).
    pub components: u32,
    /// Hidden units of the network (the paper: 50).
    pub hidden: u32,
    /// Back-propagation parameters.
    pub training: TrainingParams,
    /// Seed of weight initialisation and sample order: the same spec on the
    /// same demonstrations gives the same network.
    pub seed: u64,
}

/// Why a job spec cannot run.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum JobSpecError {
    #[error("the episode list is empty: name at least one episode, or none to use them all")]
    NoEpisodes,
    #[error("episode {0} is listed twice")]
    DuplicateEpisode(u64),
    #[error("components must be at least 1")]
    NoComponents,
    #[error("hidden units must be at least 1")]
    NoHiddenUnits,
    #[error("lighting: gamma {0} must be a positive number")]
    BadGamma(f32),
    #[error("training parameter: {0}")]
    Training(&'static str),
}

impl JobSpec {
    /// The paper's job: all complete demonstrations, no lighting measure,
    /// N = 50, a 52-50-2 network, momentum 0.9, a 300 s budget.
    pub fn paper(cell: CellId, task: TaskId) -> JobSpec {
        let bpm = BpmParams::default();
        JobSpec {
            cell,
            task,
            episodes: None,
            lighting: LightingMeasure::None,
            components: PAPER_COMPONENTS,
            hidden: bpm.hidden,
            training: TrainingParams::default(),
            seed: bpm.seed,
        }
    }

    /// The BPM parameters this spec asks for.
    pub fn bpm_params(&self) -> BpmParams {
        let training = &self.training;
        BpmParams {
            hidden: self.hidden,
            learning_rate: training.learning_rate,
            momentum: training.momentum,
            batch_size: training.batch_size,
            seed: self.seed,
            max_epochs: training.max_epochs,
            time_budget_s: training.time_budget_s,
            relative_tolerance: training.relative_tolerance,
            patience: training.patience,
        }
    }

    /// Checks what can be checked without the demonstrations, so a bad
    /// request is refused when submitted rather than when it runs.
    pub fn validate(&self) -> Result<(), JobSpecError> {
        if let Some(episodes) = &self.episodes {
            if episodes.is_empty() {
                return Err(JobSpecError::NoEpisodes);
            }
            let mut seen = std::collections::BTreeSet::new();
            for &episode in episodes {
                if !seen.insert(episode) {
                    return Err(JobSpecError::DuplicateEpisode(episode));
                }
            }
        }
        if self.components == 0 {
            return Err(JobSpecError::NoComponents);
        }
        if self.hidden == 0 {
            return Err(JobSpecError::NoHiddenUnits);
        }
        if let LightingMeasure::Diversify { gammas } = &self.lighting
            && let Some(&gamma) = gammas.iter().find(|g| !(g.is_finite() && **g > 0.0))
        {
            return Err(JobSpecError::BadGamma(gamma));
        }
        let training = &self.training;
        let problems = [
            (
                !(training.learning_rate.is_finite() && training.learning_rate > 0.0),
                "learning_rate must be positive",
            ),
            (
                !(0.0..1.0).contains(&training.momentum),
                "momentum must be in [0, 1)",
            ),
            (training.batch_size == 0, "batch_size must be at least 1"),
            (training.max_epochs == 0, "max_epochs must be at least 1"),
            (
                !(training.time_budget_s.is_finite() && training.time_budget_s > 0.0),
                "time_budget_s must be positive",
            ),
            (
                !(training.relative_tolerance.is_finite() && training.relative_tolerance >= 0.0),
                "relative_tolerance must be at least 0",
            ),
            (training.patience == 0, "patience must be at least 1"),
        ];
        match problems.iter().find(|(bad, _)| *bad) {
            Some((_, what)) => Err(JobSpecError::Training(what)),
            None => Ok(()),
        }
    }
}

impl WireMessage for JobSpec {
    const TAG: [u8; 4] = *b"VJSP";
    const VERSION: u16 = 1;
}

/// Where a job is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum JobState {
    /// Waiting for a free training slot.
    Queued,
    /// Being fitted.
    Running,
    /// Finished with a model artifact.
    Succeeded,
    /// Finished without one; the status says why.
    Failed,
    /// Stopped at someone's request.
    Cancelled,
}

impl JobState {
    /// Every state, in life order.
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];

    /// Nothing more will happen to the job.
    pub fn is_finished(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }

    /// The state's name, as shown and as stored.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }
}

impl fmt::Display for JobState {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(self.as_str())
    }
}

/// A string that is not a job state's name.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0:?} is not a job state (queued, running, succeeded, failed, cancelled)")]
pub struct UnknownJobState(pub String);

impl FromStr for JobState {
    type Err = UnknownJobState;
    fn from_str(name: &str) -> Result<JobState, UnknownJobState> {
        JobState::ALL
            .into_iter()
            .find(|state| state.as_str() == name)
            .ok_or_else(|| UnknownJobState(name.to_owned()))
    }
}

/// What a successful job produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobResult {
    /// blake3 of the artifact's bytes, as the registry and the edge check it.
    pub model_hash: ContentHash,
    /// Size of the artifact.
    pub model_bytes: u64,
    /// The artifact file, relative to the trainer's data directory.
    pub model_path: String,
    /// The episodes fitted, in the order fitted: the model's lineage,
    /// resolved when the job started (also when the spec said "all").
    pub episodes: Vec<u64>,
    /// Captured frames fitted.
    pub frames: u64,
    /// Images PCA and BPM saw (captured plus fabricated by diversification).
    pub training_images: u64,
    /// Seconds in PCA.
    pub pca_seconds: f64,
    /// Seconds in BPM.
    pub bpm_seconds: f64,
    /// Epochs BPM ran.
    pub epochs: u32,
    /// Final mean squared error per output (standardised units).
    pub final_residual: f32,
    /// Why BPM stopped.
    pub stop_reason: StopReason,
}

impl WireMessage for JobResult {
    const TAG: [u8; 4] = *b"VJRE";
    const VERSION: u16 = 1;
}

/// One job as the queue holds it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobStatus {
    /// Its number in the trainer's queue.
    pub id: JobId,
    /// What it trains.
    pub spec: JobSpec,
    /// Where it is.
    pub state: JobState,
    /// Who submitted it (an operator, a policy, a fleet manager).
    pub submitted_by: String,
    /// When it was queued, ms since the Unix epoch.
    pub submitted_unix_ms: u64,
    /// When its latest attempt started.
    pub started_unix_ms: Option<u64>,
    /// When it finished, for a finished job.
    pub finished_unix_ms: Option<u64>,
    /// Times it was started, not counting runs handed back at a graceful
    /// shutdown; capped, so a job that kills the trainer cannot loop.
    pub attempts: u32,
    /// Who asked to cancel it, once someone has.
    pub cancel_requested_by: Option<String>,
    /// Why it failed (or was not run), for a failed job.
    pub error: Option<String>,
    /// What it produced, for a succeeded job.
    pub result: Option<JobResult>,
    /// Its latest progress report, kept across trainer restarts.
    pub progress: Option<JobProgress>,
    /// Where its model stands in the registry, for a job that succeeded
    /// while the trainer published models (`None`: not to be published).
    pub publication: Option<Publication>,
}

/// A succeeded job's model on its way into the registry (see the trainer's
/// `publish` module for the retry rule).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Publication {
    /// Not registered yet: the registry has not been reached, or the
    /// attempts so far failed.
    Pending {
        /// Attempts made so far.
        attempts: u32,
        /// Why the latest attempt failed, once one has.
        last_error: Option<String>,
    },
    /// Registered as this version.
    Registered(ModelVersion),
    /// The registry refused it every time it was asked; it is not asked
    /// again (`vtp register --job` registers it by hand).
    Refused {
        /// Attempts made.
        attempts: u32,
        /// The registry's latest reason.
        reason: String,
    },
}

impl Publication {
    /// The state's name, as shown and as stored.
    pub fn as_str(&self) -> &'static str {
        match self {
            Publication::Pending { .. } => "pending",
            Publication::Registered(_) => "registered",
            Publication::Refused { .. } => "refused",
        }
    }
}

impl fmt::Display for Publication {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Publication::Pending { attempts: 0, .. } => formatter.write_str("pending"),
            Publication::Pending {
                attempts,
                last_error,
            } => write!(
                formatter,
                "pending after {attempts} attempts: {}",
                last_error.as_deref().unwrap_or("no reason recorded")
            ),
            Publication::Registered(version) => write!(formatter, "{version}"),
            Publication::Refused { attempts, reason } => {
                write!(formatter, "refused {attempts} times: {reason}")
            }
        }
    }
}

/// Which part of a job is running.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum JobPhase {
    /// Waiting (again): the trainer stopped while it ran and handed it back.
    Queued,
    /// Reading demonstrations from the store.
    Loading,
    /// Fitting PCA.
    Pca,
    /// Training the network.
    Bpm,
    /// Writing the artifact.
    Saving,
    /// Finished with a model.
    Done,
    /// Finished without one.
    Failed,
    /// Stopped at someone's request.
    Cancelled,
}

impl fmt::Display for JobPhase {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(match self {
            JobPhase::Queued => "queued",
            JobPhase::Loading => "loading demonstrations",
            JobPhase::Pca => "principal components",
            JobPhase::Bpm => "training the network",
            JobPhase::Saving => "saving the model",
            JobPhase::Done => "done",
            JobPhase::Failed => "failed",
            JobPhase::Cancelled => "cancelled",
        })
    }
}

/// How far a job is, published while it runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobProgress {
    /// Which job progressed (every job's progress shares one key prefix).
    pub job: JobId,
    /// Its cell, so a cell's operator can follow only their jobs.
    pub cell: CellId,
    /// Its task.
    pub task: TaskId,
    /// What it is doing.
    pub phase: JobPhase,
    /// Estimated part of the job done, 0 to 1.
    pub fraction: f32,
    /// Seconds PCA took (estimated while BPM runs, exact when done).
    pub pca_seconds: Option<f64>,
    /// Latest BPM epoch, 1-based.
    pub epoch: Option<u32>,
    /// That epoch's residual (standardised units).
    pub residual: Option<f32>,
    /// Seconds until BPM stops at the latest (epoch or time limit; it stops
    /// earlier when it converges).
    pub eta_seconds: Option<f64>,
    /// Free text: what failed, who cancelled, what was loaded.
    pub message: Option<String>,
}

impl WireMessage for JobProgress {
    const TAG: [u8; 4] = *b"VJPG";
    const VERSION: u16 = 1;
}

/// A `get` on the trainer's jobs queryable.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum JobRequest {
    /// Queue a job.
    Submit {
        /// What to train.
        spec: JobSpec,
        /// Who asks, for the job's record.
        requested_by: String,
    },
    /// One job's status.
    Status(JobId),
    /// Cancel a queued job now, or stop a running one.
    Cancel {
        /// The job to cancel.
        job: JobId,
        /// Who asks, for the job's record.
        requested_by: String,
    },
    /// Jobs, oldest first.
    List {
        /// Only this cell's jobs.
        cell: Option<CellId>,
        /// Also finished jobs, not only queued and running ones.
        include_finished: bool,
    },
    /// Part of a finished job's model artifact: `max_bytes` (at most
    /// [`MAX_ARTIFACT_CHUNK`]) from `offset`, so that a large model travels
    /// in pieces that show progress and resume after a drop.
    Artifact {
        /// The job whose model is fetched.
        job: JobId,
        /// First byte wanted.
        offset: u64,
        /// Most bytes wanted.
        max_bytes: u32,
    },
    /// The demonstrations and corrections the trainer holds, newest first
    /// ([`JobResponse::Episodes`]): `vtp demos` and the fleet page from any
    /// machine, not only the trainer's.
    Episodes {
        /// Only this cell's.
        cell: Option<CellId>,
        /// Most episodes wanted (capped at [`MAX_EPISODES_LISTED`]).
        limit: u32,
    },
}

/// Most episodes one [`JobRequest::Episodes`] answer lists.
pub const MAX_EPISODES_LISTED: u32 = 2000;

/// Where a stored episode stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum EpisodeArrival {
    /// Every record stored and the cell's digest matched: it trains.
    Complete,
    /// Not complete, and records arrived in the last
    /// [`ARRIVING_WITHIN_MS`]: the stream is in progress.
    Arriving,
    /// Not complete, nothing for a while, and its cell is offline: the
    /// rest arrives from the cell's spool when it is back.
    CellOffline,
    /// Not complete, nothing for a while, its cell online: it was
    /// interrupted (aborted at the cell, or its end is lost); kept, never
    /// trained on.
    Interrupted,
}

/// How recent an incomplete episode's last record must be for it to count
/// as still arriving (10 s).
pub const ARRIVING_WITHIN_MS: u64 = 10_000;

impl EpisodeArrival {
    /// Its stable name (`--json`, the fleet page).
    pub fn as_str(self) -> &'static str {
        match self {
            EpisodeArrival::Complete => "complete",
            EpisodeArrival::Arriving => "arriving",
            EpisodeArrival::CellOffline => "cell_offline",
            EpisodeArrival::Interrupted => "interrupted",
        }
    }

    /// The state as a person reads it.
    pub fn describe(self) -> &'static str {
        match self {
            EpisodeArrival::Complete => "yes",
            EpisodeArrival::Arriving => "no: arriving",
            EpisodeArrival::CellOffline => {
                "no: its cell is offline; the rest comes when it is back"
            }
            EpisodeArrival::Interrupted => "no: interrupted (kept, not trained on)",
        }
    }
}

/// One stored episode, as the trainer lists it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// The cell that recorded it.
    pub cell: CellId,
    /// Its number within the cell.
    pub episode: u64,
    /// The task taught (known once its start record is stored).
    pub task: Option<TaskId>,
    /// Who taught it.
    pub operator: Option<String>,
    /// When it started at the cell, ms since the Unix epoch.
    pub started_unix_ms: Option<u64>,
    /// Steps stored so far.
    pub steps: u64,
    /// Its length, once its end record is stored, ms.
    pub duration_ms: Option<u64>,
    /// Where it stands.
    pub arrival: EpisodeArrival,
    /// Demonstration, correction or retake (a demonstration until its
    /// start record is stored).
    pub kind: EpisodeClass,
    /// For a correction or a retake, what it corrects, in words (`push@3
    /// (no progress)`); `None` for a demonstration.
    pub corrects: Option<String>,
}

/// Largest artifact chunk one reply carries (4 MiB).
pub const MAX_ARTIFACT_CHUNK: u32 = 4 << 20;

impl JobRequest {
    /// Whether carrying it out changes the queue (then it must be signed,
    /// in a fleet with an authority); the rest only read.
    pub fn changes_state(&self) -> bool {
        matches!(self, JobRequest::Submit { .. } | JobRequest::Cancel { .. })
    }
}

impl WireMessage for JobRequest {
    const TAG: [u8; 4] = *b"VJRQ";
    /// 2: `Episodes`.
    const VERSION: u16 = 2;
}

/// The trainer's reply to a [`JobRequest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum JobResponse {
    /// The job is queued under this number.
    Submitted(JobId),
    /// The job asked about.
    Status(Box<JobStatus>),
    /// The job is cancelled (it was queued) or being stopped (it ran).
    Cancelled(JobId),
    /// The jobs asked for.
    List(Vec<JobStatus>),
    /// The request was not carried out, and why.
    Refused(String),
    /// A piece of a job's model artifact.
    ArtifactChunk {
        /// The job whose model this is a piece of (the asker may fetch
        /// several at once).
        job: JobId,
        /// Where in the artifact `bytes` start.
        offset: u64,
        /// The artifact's whole size.
        total: u64,
        /// The piece.
        #[serde(with = "crate::byte_string")]
        bytes: Vec<u8>,
    },
    /// For `Episodes`: newest first.
    Episodes(Vec<EpisodeSummary>),
}

impl JobResponse {
    /// What kind of answer it is, in words (for an error that says the
    /// answer did not fit the question, without dumping it).
    pub fn kind(&self) -> &'static str {
        match self {
            JobResponse::Submitted { .. } => "a submitted job",
            JobResponse::Status { .. } => "a job's status",
            JobResponse::Cancelled { .. } => "a cancelled job",
            JobResponse::List { .. } => "a list of jobs",
            JobResponse::Refused { .. } => "a refusal",
            JobResponse::ArtifactChunk { .. } => "an artifact chunk",
            JobResponse::Episodes { .. } => "episodes",
        }
    }
}

impl WireMessage for JobResponse {
    const TAG: [u8; 4] = *b"VJRS";
    /// 2: [`JobStatus::publication`]. 3: `Episodes`. 4: an episode's
    /// [`EpisodeSummary::kind`].
    const VERSION: u16 = 4;
}

#[cfg(test)]
mod tests;
