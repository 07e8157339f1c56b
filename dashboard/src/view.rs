//! What the page shows, as one serializable value assembled from the
//! registry's and the trainer's answers. Pure: [`assemble`] takes the
//! answers and gives the view, so every rule of what is shown where is
//! tested without a network.
//!
//! The page's data carries the same fields as the CLI's `--json` (the
//! proto types, serialized as they are), with what the page needs beside
//! them (each history row named rollout or rollback, each cell's last
//! playback and its success per version).

use serde::Serialize;
use std::collections::BTreeMap;
use vtp_proto::ids::CellId;
use vtp_proto::jobs::{EpisodeSummary, JobId, JobProgress, JobStatus};
use vtp_proto::registry::{
    CellStatus, DeploymentRecord, FieldResults, ModelSummary, ModelVersion, PlaybackReport,
    RolloutKind, RolloutStatus,
};

/// Finished rollouts shown beside those in progress.
pub const FINISHED_ROLLOUTS_SHOWN: usize = 5;
/// History rows shown, newest first.
pub const HISTORY_ROWS_SHOWN: usize = 50;
/// Demonstrations shown per cell, newest first.
pub const DEMONSTRATIONS_PER_CELL: usize = 5;
/// Finished jobs shown beside those queued and running.
pub const FINISHED_JOBS_SHOWN: usize = 10;

/// The whole page's data.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct FleetView {
    /// When the answers were gathered (this machine's clock).
    pub taken_unix_ms: u64,
    /// Whether the registry answered, and if not why: its sections then
    /// show what it said last.
    pub registry: SourceState,
    /// The same for the trainer.
    pub trainer: SourceState,
    /// Every cell the registry has seen, by name.
    pub cells: Vec<CellView>,
    /// Rollouts in progress, then the newest finished ones.
    pub rollouts: Vec<RolloutStatus>,
    /// What ran where, newest first.
    pub history: Vec<HistoryRow>,
    /// The training queue: queued and running jobs, then the newest
    /// finished ones.
    pub jobs: Vec<JobView>,
    /// The newest demonstrations and corrections, per cell.
    pub demonstrations: Vec<EpisodeSummary>,
    /// Every model and its newest version.
    pub models: Vec<ModelSummary>,
}

/// Whether a service answered the last gathering.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SourceState {
    /// It answered every request.
    pub answered: bool,
    /// Why not, in words, if it did not.
    pub problem: Option<String>,
    /// When it last answered everything (0: never since the page started).
    pub last_answer_unix_ms: u64,
}

/// One cell, with how its playbacks went.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CellView {
    /// What the registry knows of it (online, running, rollout).
    #[serde(flatten)]
    pub status: CellStatus,
    /// Its newest playback, as it reported it.
    pub last_playback: Option<PlaybackReport>,
    /// Its playbacks per version, newest version first.
    pub field: Vec<VersionField>,
}

/// One cell's playbacks of one version.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct VersionField {
    /// The version.
    pub model: ModelVersion,
    /// Playbacks reported.
    pub playbacks: u64,
    /// Of those, ended by eq. 3.
    pub reached_goal: u64,
    /// Of those, taken over and corrected.
    pub corrected: u64,
    /// `reached_goal / playbacks`.
    pub success_rate: f64,
}

/// One job, with its newest progress (heard live, or as the trainer last
/// listed it).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct JobView {
    /// What the trainer lists, as `vtp jobs --json` has it.
    #[serde(flatten)]
    pub status: JobStatus,
    /// What it is doing, in words (`training the network`).
    pub phase: Option<String>,
}

/// One history row, named as what ordered it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct HistoryRow {
    /// The record, as `vtp history --json` gives it.
    #[serde(flatten)]
    pub record: DeploymentRecord,
    /// `rollout 3` or `rollback 4`.
    pub ordered_by: String,
}

/// The registry's answers.
#[derive(Clone, Debug, Default)]
pub struct RegistryAnswers {
    /// Every cell.
    pub cells: Vec<CellStatus>,
    /// Every rollout, newest first.
    pub rollouts: Vec<RolloutStatus>,
    /// Every deployment record, oldest first.
    pub history: Vec<DeploymentRecord>,
    /// Every model.
    pub models: Vec<ModelSummary>,
    /// Each model's field results.
    pub field: Vec<(ModelSummary, Vec<FieldResults>)>,
    /// The newest playbacks, newest first.
    pub playbacks: Vec<PlaybackReport>,
}

/// The trainer's answers.
#[derive(Clone, Debug, Default)]
pub struct TrainerAnswers {
    /// Every job, oldest first.
    pub jobs: Vec<JobStatus>,
    /// The newest episodes, newest first.
    pub episodes: Vec<EpisodeSummary>,
}

/// The view of the answers; `live_progress` is the newest progress heard
/// of each job since the trainer was asked (newer than its list).
pub fn assemble(
    registry: &RegistryAnswers,
    trainer: &TrainerAnswers,
    live_progress: &BTreeMap<JobId, JobProgress>,
    (registry_state, trainer_state): (SourceState, SourceState),
    taken_unix_ms: u64,
) -> FleetView {
    let mut last_playback: BTreeMap<&CellId, &PlaybackReport> = BTreeMap::new();
    for playback in &registry.playbacks {
        // Newest first: the first seen of a cell is its last.
        last_playback.entry(&playback.cell).or_insert(playback);
    }
    let mut field: BTreeMap<&CellId, Vec<VersionField>> = BTreeMap::new();
    for (model, results) in &registry.field {
        for result in results {
            field.entry(&result.cell).or_default().push(VersionField {
                model: ModelVersion::new(model.name.clone(), result.version),
                playbacks: result.playbacks,
                reached_goal: result.reached_goal,
                corrected: result.corrected,
                success_rate: if result.playbacks == 0 {
                    0.0
                } else {
                    result.reached_goal as f64 / result.playbacks as f64
                },
            });
        }
    }
    let mut cells: Vec<CellView> = registry
        .cells
        .iter()
        .map(|status| {
            let mut versions = field.remove(&status.cell).unwrap_or_default();
            versions.sort_by(|a, b| {
                (b.model.name.as_str(), b.model.version)
                    .cmp(&(a.model.name.as_str(), a.model.version))
            });
            CellView {
                status: status.clone(),
                last_playback: last_playback.get(&status.cell).map(|p| (*p).clone()),
                field: versions,
            }
        })
        .collect();
    cells.sort_by(|a, b| a.status.cell.cmp(&b.status.cell));

    let mut rollouts: Vec<RolloutStatus> = registry
        .rollouts
        .iter()
        .filter(|r| r.state.holds_cells())
        .cloned()
        .collect();
    rollouts.extend(
        registry
            .rollouts
            .iter()
            .filter(|r| !r.state.holds_cells())
            .take(FINISHED_ROLLOUTS_SHOWN)
            .cloned(),
    );

    let kinds: BTreeMap<_, _> = registry.rollouts.iter().map(|r| (r.id, r.kind)).collect();
    let history = registry
        .history
        .iter()
        .rev()
        .take(HISTORY_ROWS_SHOWN)
        .map(|record| HistoryRow {
            ordered_by: match kinds.get(&record.rollout) {
                Some(RolloutKind::Rollback) => format!("rollback {}", record.rollout.0),
                _ => format!("rollout {}", record.rollout.0),
            },
            record: record.clone(),
        })
        .collect();

    let job_view = |status: &JobStatus| {
        let mut status = status.clone();
        if !status.state.is_finished()
            && let Some(progress) = live_progress.get(&status.id)
        {
            status.progress = Some(progress.clone());
        }
        JobView {
            phase: status.progress.as_ref().map(|p| p.phase.to_string()),
            status,
        }
    };
    let mut jobs: Vec<JobView> = trainer
        .jobs
        .iter()
        .filter(|j| !j.state.is_finished())
        .map(job_view)
        .collect();
    jobs.extend(
        trainer
            .jobs
            .iter()
            .rev()
            .filter(|j| j.state.is_finished())
            .take(FINISHED_JOBS_SHOWN)
            .map(job_view),
    );

    let mut per_cell: BTreeMap<&CellId, usize> = BTreeMap::new();
    let demonstrations = trainer
        .episodes
        .iter()
        .filter(|e| {
            let shown = per_cell.entry(&e.cell).or_default();
            *shown += 1;
            *shown <= DEMONSTRATIONS_PER_CELL
        })
        .cloned()
        .collect();

    FleetView {
        taken_unix_ms,
        registry: registry_state,
        trainer: trainer_state,
        cells,
        rollouts,
        history,
        jobs,
        demonstrations,
        models: registry.models.clone(),
    }
}

#[cfg(test)]
mod tests;
