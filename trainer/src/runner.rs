//! Running one training job: demonstrations from the store, PCA + BPM on a
//! blocking thread, the artifact written whole or not at all.
//!
//! ```text
//! Loading  resolve the episodes, read their steps          fraction 0.00-0.10
//! Pca      fit_model: training images, PCA                 fraction 0.10
//! Bpm      fit_model: back-propagation, per epoch          fraction 0.30-0.95
//! Saving   encode, hash, temp file + fsync + rename        fraction 0.95
//! ```
//!
//! The end (`Done`, `Failed`, `Cancelled`) is the caller's to report, once
//! it has recorded it, so that whoever sees it can read the job's final
//! status at once. Fractions are estimates for a progress bar. Progress is reported through
//! a callback that must not block (the service hands it to Zenoh); BPM
//! reports at most every [`PROGRESS_INTERVAL`], however fast its epochs.
//!
//! Cancellation: the token is checked between episodes and after every
//! BPM epoch (PCA itself is not interruptible: on the paper's 817 VGA frames
//! it takes about a second). If the future of [`run_job`] is dropped, the
//! fitting thread stops at its next epoch too, rather than burning a core
//! for a job nobody waits for.

use crate::bpm::EpochReport;
use crate::fit::{Demonstration, FitConfig, FitError, KeptGram, Reuse, fit_model_reusing};
use crate::gram_cache::GramCache;
use crate::lock_ignoring_poison;
use crate::queue::Job;
use crate::queue::JobQueue;
use crate::steps_cache::StepsCache;
use crate::store::{EpisodeInfo, Store, StoreError};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use vtp_proto::episode::Step;
use vtp_proto::ids::{CellId, TaskId};
use vtp_proto::jobs::{JobId, JobPhase, JobProgress, JobResult, JobSpec, JobState};
use vtp_proto::{ContentHash, ImageSize, Model, StopReason};

/// Least time between two BPM progress reports.
pub const PROGRESS_INTERVAL: Duration = Duration::from_millis(250);

/// Extension of model artifact files.
pub const ARTIFACT_EXTENSION: &str = "vtpm";

/// Why a job produced no model.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error("cell {cell} has no complete demonstration of task {task} to train on")]
    NoEpisodes { cell: CellId, task: TaskId },
    #[error("cell {cell} episode {episode} is not in the trainer's store")]
    MissingEpisode { cell: CellId, episode: u64 },
    #[error(
        "cell {cell} episode {episode} is not complete in the trainer's store ({stored_steps} steps so far): wait until its upload completes, or leave it out"
    )]
    IncompleteEpisode {
        cell: CellId,
        episode: u64,
        stored_steps: u64,
    },
    #[error("cell {cell} episode {episode} teaches task {found}, not {expected}")]
    WrongTask {
        cell: CellId,
        episode: u64,
        found: String,
        expected: TaskId,
    },
    #[error("cell {cell} episode {episode} has no steps")]
    EmptyEpisode { cell: CellId, episode: u64 },
    #[error(
        "cell {cell} episode {episode} has {found} frames but episode {first} has {expected}: one model is fitted on one frame size"
    )]
    FrameSizesDiffer {
        cell: CellId,
        episode: u64,
        found: ImageSize,
        first: u64,
        expected: ImageSize,
    },
    #[error("cell {cell} episode {episode} step {step}: frame of {found} bytes, not {image}")]
    FrameLength {
        cell: CellId,
        episode: u64,
        step: usize,
        found: usize,
        image: ImageSize,
    },
    #[error("reading demonstrations: {0}")]
    Store(#[from] StoreError),
    #[error("fitting: {0}")]
    Fit(#[from] FitError),
    #[error("writing the model artifact {path}: {source}")]
    Artifact {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the fitting thread panicked: {0}")]
    Panicked(String),
    #[error("cancelled")]
    Cancelled,
}

/// What a trainer keeps from one job to the next so that a retrain does
/// not pay again for what earlier fits computed. Losing it (a restart)
/// costs time, never a different model.
#[derive(Debug, Default)]
pub struct JobMemory {
    /// Gram blocks of the demonstrations fitted so far, by episode
    /// identity and preprocessing.
    pub gram: Mutex<GramCache>,
    /// The decoded steps of the episodes fitted last, by episode identity.
    pub steps: Mutex<StepsCache>,
}

/// Runs `job` on the demonstrations in `store` and writes its artifact to
/// `store.models_dir()`, reusing what `memory` kept from earlier jobs.
/// `progress` is called from async and blocking threads and must return at
/// once; `cancel` stops the job (see the module docs for when it is seen).
pub async fn run_job(
    store: &Store,
    job: &Job,
    memory: &Arc<JobMemory>,
    progress: impl Fn(JobProgress) + Send + Sync + 'static,
    cancel: CancellationToken,
) -> Result<JobResult, JobError> {
    let reporter = Reporter {
        job: job.clone(),
        sink: Arc::new(progress),
    };
    // Cancelled by `cancel`, and also when this future is dropped.
    let stop = cancel.child_token();
    let _stop_when_dropped = stop.clone().drop_guard();

    reporter.report(JobPhase::Loading, 0.0, |p| {
        p.message = Some(format!("attempt {}", job.attempts));
    });
    let loading_started = Instant::now();
    let episodes = resolve_episodes(store, job).await?;
    let image = common_image(&job.spec.cell, &episodes)?;
    // Episodes fitted lately come from memory (the steps cache); each of
    // the others is read while the one before it is checked, and the
    // earlier model to start BPM from is read beside them.
    let identities: Vec<Option<Arc<str>>> = episodes.iter().map(episode_identity).collect();
    let kept: Vec<Option<Arc<Vec<Step>>>> = {
        let mut cache = lock_ignoring_poison(&memory.steps);
        identities
            .iter()
            .map(|identity| identity.as_deref().and_then(|identity| cache.get(identity)))
            .collect()
    };
    let loading = async {
        let read = |episode: u64| {
            let (store, cell) = (store.clone(), job.spec.cell.clone());
            tokio::spawn(async move { store.read_steps(&cell, episode).await })
        };
        let mut unread = (0..episodes.len()).filter(|&index| kept[index].is_none());
        let mut next = unread.next().map(|index| read(episodes[index].episode));
        let mut loaded = Vec::with_capacity(episodes.len());
        for (index, episode) in episodes.iter().enumerate() {
            let steps = match &kept[index] {
                Some(steps) => steps.clone(),
                None => {
                    let current = next.take().expect("a read per episode not kept");
                    next = unread.next().map(|index| read(episodes[index].episode));
                    let steps = match current.await {
                        Ok(steps) => steps?,
                        Err(join) => return Err(JobError::Panicked(join.to_string())),
                    };
                    if stop.is_cancelled() {
                        return Err(JobError::Cancelled);
                    }
                    check_steps(&job.spec.cell, episode.episode, image, &steps)?;
                    let steps = Arc::new(steps);
                    if let Some(identity) = &identities[index] {
                        lock_ignoring_poison(&memory.steps).insert(identity.clone(), steps.clone());
                    }
                    steps
                }
            };
            loaded.push(steps);
            let fraction = LOADING_END * (index + 1) as f32 / episodes.len() as f32;
            reporter.report(JobPhase::Loading, fraction, |p| {
                p.message = Some(format!(
                    "episode {} loaded ({} of {})",
                    episode.episode,
                    index + 1,
                    episodes.len()
                ));
            });
        }
        Ok(loaded)
    };
    let (loaded, earlier) = tokio::join!(loading, earlier_model(store, job, &episodes));
    let loaded = loaded?;
    if stop.is_cancelled() {
        return Err(JobError::Cancelled);
    }
    let fitting = Fitting {
        reporter,
        image,
        episodes: episodes.iter().map(|e| e.episode).collect(),
        identities,
        memory: memory.clone(),
        earlier,
        steps: loaded,
        loading_s: loading_started.elapsed().as_secs_f64(),
        models_dir: store.models_dir(),
        root: store.root().to_owned(),
        stop: stop.clone(),
    };
    match tokio::task::spawn_blocking(move || fitting.run()).await {
        Ok(outcome) => outcome,
        Err(join) if join.is_panic() => Err(JobError::Panicked(panic_text(join.into_panic()))),
        Err(join) => Err(JobError::Panicked(join.to_string())),
    }
}

/// The artifact file of a job's result.
pub fn artifact_path(store: &Store, result: &JobResult) -> PathBuf {
    store.root().join(&result.model_path)
}

const LOADING_END: f32 = 0.10;
const PCA_FRACTION: f32 = 0.10;
const BPM_START: f32 = 0.30;
const BPM_END: f32 = 0.95;

/// Builds and sends progress reports of one job.
#[derive(Clone)]
struct Reporter {
    /// The job reported on.
    job: Job,
    /// The caller's callback.
    sink: Arc<dyn Fn(JobProgress) + Send + Sync>,
}

impl Reporter {
    fn report(&self, phase: JobPhase, fraction: f32, fill: impl FnOnce(&mut JobProgress)) {
        let mut progress = JobProgress {
            job: self.job.id,
            cell: self.job.spec.cell.clone(),
            task: self.job.spec.task.clone(),
            phase,
            fraction: fraction.clamp(0.0, 1.0),
            pca_seconds: None,
            epoch: None,
            residual: None,
            eta_seconds: None,
            message: None,
        };
        fill(&mut progress);
        (self.sink)(progress);
    }
}

async fn resolve_episodes(store: &Store, job: &Job) -> Result<Vec<EpisodeInfo>, JobError> {
    let (cell, task) = (&job.spec.cell, &job.spec.task);
    let Some(wanted) = &job.spec.episodes else {
        let complete = store.complete_episodes(cell, task).await?;
        if complete.is_empty() {
            return Err(JobError::NoEpisodes {
                cell: cell.clone(),
                task: task.clone(),
            });
        }
        return Ok(complete);
    };
    let stored = store.episodes(Some(cell)).await?;
    let mut chosen = Vec::with_capacity(wanted.len());
    for &number in wanted {
        let info = stored
            .iter()
            .find(|info| info.episode == number)
            .ok_or_else(|| JobError::MissingEpisode {
                cell: cell.clone(),
                episode: number,
            })?;
        if !info.complete {
            return Err(JobError::IncompleteEpisode {
                cell: cell.clone(),
                episode: number,
                stored_steps: info.stored_steps,
            });
        }
        if info.task.as_ref() != Some(task) {
            return Err(JobError::WrongTask {
                cell: cell.clone(),
                episode: number,
                found: info
                    .task
                    .as_ref()
                    .map_or_else(|| "(unknown)".into(), ToString::to_string),
                expected: task.clone(),
            });
        }
        chosen.push(info.clone());
    }
    if chosen.is_empty() {
        return Err(JobError::NoEpisodes {
            cell: cell.clone(),
            task: task.clone(),
        });
    }
    Ok(chosen)
}

/// The newest model this trainer fitted for the same cell and task, with
/// the same parameters, from fewer of these episodes (none it lacks): a
/// retrain after more demonstrations continues from it. `None` when there
/// is none or it cannot be read; BPM then starts from random weights,
/// which costs time, not correctness.
async fn earlier_model(
    store: &Store,
    job: &Job,
    episodes: &[EpisodeInfo],
) -> Option<(JobId, Model)> {
    let jobs = match JobQueue::new(store.pool().clone())
        .list(Some(&job.spec.cell), true)
        .await
    {
        Ok(jobs) => jobs,
        Err(error) => {
            tracing::warn!(job = job.id.0, %error, "cannot look for an earlier model; BPM starts fresh");
            return None;
        }
    };
    let wanted: Vec<u64> = episodes.iter().map(|info| info.episode).collect();
    let same_way = |spec: &JobSpec| {
        spec.task == job.spec.task
            && spec.lighting == job.spec.lighting
            && spec.components == job.spec.components
            && spec.bpm_params() == job.spec.bpm_params()
    };
    let (id, result) = jobs.iter().rev().find_map(|status| {
        let result = status.result.as_ref()?;
        let fewer = result.episodes.len() < wanted.len()
            && result
                .episodes
                .iter()
                .all(|episode| wanted.contains(episode));
        (status.id != job.id
            && status.state == JobState::Succeeded
            && same_way(&status.spec)
            && fewer)
            .then_some((status.id, result))
    })?;
    let path = artifact_path(store, result);
    let read = tokio::task::spawn_blocking(move || -> Result<Model, String> {
        let bytes = std::fs::read(&path).map_err(|error| format!("{}: {error}", path.display()))?;
        Model::decode(&bytes).map_err(|error| format!("{}: {error}", path.display()))
    })
    .await;
    match read {
        Ok(Ok(model)) => Some((id, model)),
        Ok(Err(error)) => {
            tracing::warn!(job = job.id.0, earlier = id.0, %error, "cannot read the earlier model; BPM starts fresh");
            None
        }
        Err(error) => {
            tracing::warn!(job = job.id.0, %error, "reading the earlier model failed; BPM starts fresh");
            None
        }
    }
}

/// What names an episode's frames for as long as they are the same: the
/// cell, the number and the verified digest of its records (`None` before
/// the digest is known: its Gram blocks are not kept).
fn episode_identity(info: &EpisodeInfo) -> Option<Arc<str>> {
    let digest = info.digest.as_ref()?;
    Some(format!("{}/{}/{digest}", info.cell, info.episode).into())
}

/// The one image size of complete episodes (which always have one).
fn common_image(cell: &CellId, episodes: &[EpisodeInfo]) -> Result<ImageSize, JobError> {
    let first = &episodes[0];
    let size = |info: &EpisodeInfo| {
        info.image.ok_or_else(|| JobError::IncompleteEpisode {
            cell: cell.clone(),
            episode: info.episode,
            stored_steps: info.stored_steps,
        })
    };
    let expected = size(first)?;
    for info in &episodes[1..] {
        let found = size(info)?;
        if found != expected {
            return Err(JobError::FrameSizesDiffer {
                cell: cell.clone(),
                episode: info.episode,
                found,
                first: first.episode,
                expected,
            });
        }
    }
    Ok(expected)
}

fn check_steps(
    cell: &CellId,
    episode: u64,
    image: ImageSize,
    steps: &[Step],
) -> Result<(), JobError> {
    if steps.is_empty() {
        return Err(JobError::EmptyEpisode {
            cell: cell.clone(),
            episode,
        });
    }
    if let Some((step, bad)) = steps
        .iter()
        .enumerate()
        .find(|(_, s)| s.frame.len() != image.pixels())
    {
        return Err(JobError::FrameLength {
            cell: cell.clone(),
            episode,
            step,
            found: bad.frame.len(),
            image,
        });
    }
    Ok(())
}

/// Everything the blocking part of a job owns.
struct Fitting {
    /// Reports progress.
    reporter: Reporter,
    /// Frame size of every step.
    image: ImageSize,
    /// The episodes fitted, in order (the result's lineage).
    episodes: Vec<u64>,
    /// Their identities for kept Gram blocks, in the same order.
    identities: Vec<Option<Arc<str>>>,
    /// What earlier jobs kept.
    memory: Arc<JobMemory>,
    /// The model of an earlier job on some of these episodes, fitted the
    /// same way: BPM starts from its network.
    earlier: Option<(JobId, Model)>,
    /// Their steps, in the same order (shared with the steps cache).
    steps: Vec<Arc<Vec<Step>>>,
    /// Seconds spent reading them from the store, for the fit's log line.
    loading_s: f64,
    /// Where the artifact goes.
    models_dir: PathBuf,
    /// The data directory, to which the result's path is relative.
    root: PathBuf,
    /// Stops BPM at its next epoch.
    stop: CancellationToken,
}

impl Fitting {
    fn run(self) -> Result<JobResult, JobError> {
        let spec = &self.reporter.job.spec;
        let demonstrations: Vec<Demonstration<'_>> = self
            .steps
            .iter()
            .map(|steps| Demonstration::from_steps(steps))
            .collect();
        let frames: usize = demonstrations.iter().map(|d| d.frames.len()).sum();
        let config = FitConfig::of_job(spec);
        self.reporter.report(JobPhase::Pca, PCA_FRACTION, |p| {
            let start = match &self.earlier {
                Some((id, _)) => format!("BPM from job {}'s network", id.0),
                None => "BPM from random weights".into(),
            };
            p.message = Some(format!(
                "PCA of {frames} frames of {}, N = {}; {start}",
                self.image, config.components
            ));
        });
        let started = Instant::now();
        let mut epochs = EpochReporter {
            reporter: &self.reporter,
            stop: &self.stop,
            started,
            max_epochs: config.bpm.max_epochs,
            time_budget_s: config.bpm.time_budget_s as f64,
            pca_seconds: None,
            last_report: None,
        };
        let reuse = Reuse {
            gram: Some(KeptGram {
                cache: &self.memory.gram,
                identities: &self.identities,
            }),
            warm_start: self.earlier.as_ref().map(|(_, model)| model),
        };
        let outcome =
            fit_model_reusing(self.image, &demonstrations, &config, reuse, &mut |report| {
                epochs.on_epoch(report)
            })?;
        drop(demonstrations);
        if outcome.bpm.stop_reason == StopReason::Cancelled || self.stop.is_cancelled() {
            // What the cancelled fit had cost, for whoever wonders where
            // the trainer's time went; nothing of it is kept.
            tracing::info!(
                job = self.reporter.job.id.0,
                "fit cancelled after {:.2} s on {frames} frames: PCA {:.2} s, BPM {} epochs in {:.2} s; nothing saved",
                self.loading_s + started.elapsed().as_secs_f64(),
                outcome.pca_timings.total_s,
                outcome.bpm.epochs,
                outcome.bpm.seconds,
            );
            return Err(JobError::Cancelled);
        }
        let pca_seconds = outcome.pca_timings.total_s;
        self.reporter.report(JobPhase::Saving, BPM_END, |p| {
            p.pca_seconds = Some(pca_seconds);
            p.epoch = Some(outcome.bpm.epochs);
            p.residual = Some(outcome.bpm.final_residual);
        });
        let saving_started = Instant::now();
        let bytes = outcome.model.encode();
        let hash = ContentHash::of(&bytes);
        let name = format!(
            "job-{}-{}.{ARTIFACT_EXTENSION}",
            self.reporter.job.id.0,
            &hash.to_string()[..12]
        );
        let path = self.models_dir.join(name);
        write_atomically(&path, &bytes)?;
        let model_path = path
            .strip_prefix(&self.root)
            .unwrap_or(&path)
            .to_string_lossy()
            .into_owned();
        let gram = outcome.gram_reuse;
        let reused_percent = 100.0 * gram.reused_products as f64
            / (gram.reused_products + gram.computed_products).max(1) as f64;
        let stages = outcome.stages;
        tracing::info!(
            job = self.reporter.job.id.0,
            "fitted {frames} frames in {:.2} s: loading {:.2} s, light {:.2} s, PCA {:.2} s (Gram {:.2} s, {reused_percent:.0} % of it kept from earlier jobs; eigen {:.2} s; back-projection {:.2} s), goal residual {:.2} s, training set {:.2} s, BPM {:.2} s ({} epochs{}), termination and probes {:.2} s, saving {:.2} s",
            self.loading_s + started.elapsed().as_secs_f64(),
            self.loading_s,
            stages.preprocess_s,
            outcome.pca_timings.total_s,
            outcome.pca_timings.gram_s,
            outcome.pca_timings.eigen_s,
            outcome.pca_timings.backproject_s,
            stages.goal_residual_s,
            stages.training_set_s,
            outcome.bpm.seconds,
            outcome.bpm.epochs,
            match (&self.earlier, outcome.warm_started) {
                (Some((id, _)), true) => format!(" from job {}'s network", id.0),
                (Some((id, _)), false) => format!(
                    " from random weights: job {}'s network was fitted another way or did not carry over",
                    id.0
                ),
                (None, _) => String::new(),
            },
            stages.termination_s,
            saving_started.elapsed().as_secs_f64(),
        );
        let result = JobResult {
            model_hash: hash,
            model_bytes: bytes.len() as u64,
            model_path,
            episodes: self.episodes.clone(),
            frames: frames as u64,
            training_images: outcome.model.training.training_images as u64,
            pca_seconds,
            bpm_seconds: outcome.bpm.seconds,
            epochs: outcome.bpm.epochs,
            final_residual: outcome.bpm.final_residual,
            stop_reason: outcome.bpm.stop_reason,
        };
        Ok(result)
    }
}

/// BPM's epoch callback: throttled progress, cancellation.
struct EpochReporter<'a> {
    /// Reports progress.
    reporter: &'a Reporter,
    /// Stops BPM.
    stop: &'a CancellationToken,
    /// When fitting (PCA) started.
    started: Instant,
    /// BPM's epoch limit, for the fraction and the ETA.
    max_epochs: u32,
    /// BPM's time budget, for the fraction and the ETA.
    time_budget_s: f64,
    /// Seconds before BPM's first epoch started (PCA and the training set),
    /// measured at the first epoch.
    pca_seconds: Option<f64>,
    /// When progress was last reported.
    last_report: Option<Instant>,
}

impl EpochReporter<'_> {
    fn on_epoch(&mut self, report: &EpochReport) -> ControlFlow<()> {
        if self.stop.is_cancelled() {
            return ControlFlow::Break(());
        }
        let pca_seconds = *self.pca_seconds.get_or_insert_with(|| {
            (self.started.elapsed().as_secs_f64() - report.elapsed_s).max(0.0)
        });
        let due = self
            .last_report
            .is_none_or(|last| last.elapsed() >= PROGRESS_INTERVAL);
        if due {
            self.last_report = Some(Instant::now());
            let by_epochs = report.epoch as f64 / self.max_epochs as f64;
            let by_time = report.elapsed_s / self.time_budget_s;
            let done = by_epochs.max(by_time).min(1.0) as f32;
            let seconds_per_epoch = report.elapsed_s / report.epoch as f64;
            let eta = (self.max_epochs.saturating_sub(report.epoch) as f64 * seconds_per_epoch)
                .min((self.time_budget_s - report.elapsed_s).max(0.0));
            self.reporter.report(
                JobPhase::Bpm,
                BPM_START + (BPM_END - BPM_START) * done,
                |p| {
                    p.pca_seconds = Some(pca_seconds);
                    p.epoch = Some(report.epoch);
                    p.residual = Some(report.residual);
                    p.eta_seconds = Some(eta);
                },
            );
        }
        ControlFlow::Continue(())
    }
}

/// Writes `bytes` to a temporary file beside `path`, syncs it, renames it
/// over `path` and syncs the directory: after a crash `path` holds either
/// nothing or all of `bytes`.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), JobError> {
    vtp_files::write_atomically(path, bytes, vtp_files::Access::Shared).map_err(|error| {
        JobError::Artifact {
            path: error.path,
            source: error.source,
        }
    })
}

fn panic_text(payload: Box<dyn std::any::Any + Send>) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into())
}

#[cfg(test)]
pub(crate) mod tests;
