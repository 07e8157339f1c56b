//! `vtp improve --sim`: the corrections loop run unattended on simulated
//! cells, through the product's own services, as a fleet would run it.
//!
//! The fleet is the demo's (`demo::services`): a router with mutual TLS,
//! the trainer, the registry, and two cells with their spools, uploaders
//! and deployment agents. The trainer retrains on its own whenever one of
//! cell-1's episodes is complete (`auto_train`) and publishes every model
//! it fits to the registry, its lineage naming the corrections it learned
//! from. This module only plays the parts people play: the operator who
//! teaches two demonstrations and takes over failed playbacks, and the
//! fleet manager whose policy rolls each new version out as a canary on
//! cell-1, released to cell-2 by the canary's successful playbacks
//! ([`RolloutStrategy::CanaryPlaybacks`], rolled back by the registry if
//! it does worse than the version it replaced).
//!
//! Each round places the block at random with the hand at home
//! (`scenario::home_starts`), plays what cell-1 runs, and on a stop the
//! scripted operator takes over from the true state of the cell; the
//! correction streams to the trainer, the retrained version is rolled
//! out, and it is scored on held-out starts from the same distribution
//! (never trained on) played on cell-1 and reported as its field results:
//! the evaluation from fixed starts that gates its release.

use crate::demo::fleet::FLEET_MANAGER;
use crate::demo::services::{Services, TrainerSetup, start_services};
use crate::demo::{clear_data, teach_one};
use crate::fleet_wait::{ROLLOUT_LIMIT, rollout_finished, slot_runs};
use crate::progress::Bars;
use anyhow::{Context, Result, bail};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use vtp_edge::deploy::installed::PlaybackLease;
use vtp_edge::evaluation::{
    CorrectBy, EvaluationConfig, StartPose, TakeoverConfig, evaluate_and_correct, evaluate_model,
};
use vtp_edge::scenario::{self, GOAL, HOME_DEMONSTRATION_STARTS};
use vtp_edge::takeover::PlayedModel;
use vtp_edge::teach::TeachConfig;
use vtp_proto::Model;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::jobs::JobStatus;
use vtp_proto::registry::{ModelVersion, RolloutId, RolloutStrategy, VersionInfo};
use vtp_registry::client::RegistryClient;
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_trainer::client::TrainerClient;

mod report;

use report::print_run;
pub use report::{
    CorrectionRecord, CurvePoint, ImprovementRun, RetrainLatency, RolloutRecord, RoundRecord,
};

/// How long the trainer may take from a complete episode to the version
/// fitted on it being registered (streaming, queue, fit, publication).
const RETRAIN_LIMIT: Duration = Duration::from_secs(600);
/// How often the registry is asked for the version awaited (a retrain
/// takes seconds; asking more often only adds to the registry's queue).
const VERSION_POLL: Duration = Duration::from_millis(250);

/// `vtp improve`.
#[derive(clap::Args)]
pub struct ImproveArgs {
    /// Run the loop on simulated cells: cell-1 plays and is corrected by
    /// the scripted operator, cell-2 gets each version once cell-1's
    /// playbacks release it. (On a real cell the same loop is `vtp play
    /// --take-over SPOOL --retake --inspect`, `vtp trainer --auto-train
    /// --publish` and `vtp rollout --canary-successes`.)
    #[arg(long)]
    sim: bool,
    /// The task taught and corrected; the model is named after it.
    #[arg(long, default_value = "push")]
    task: TaskId,
    /// Rounds: each places the block at random with the hand at home,
    /// plays, and corrects a failure.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    rounds: u32,
    /// Seed of the rounds' starts (the held-out starts derive from it).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Held-out starts every new version is scored on (never trained on).
    #[arg(long, default_value_t = 12, value_parser = clap::value_parser!(u32).range(1..))]
    held_out: u32,
    /// How the operator corrects a stopped playback: `retake` sends the
    /// hand back to the playback's start, the part is put back, and the
    /// start is taught again from its beginning (measured the better: see
    /// `vtp bench coverage --retake-failures`); `takeover` drives on from
    /// where the hand and the part are.
    #[arg(long, value_enum, default_value_t = CorrectByArg::Retake)]
    correct_by: CorrectByArg,
    /// Whether the scripted operator also looks at every round's playback
    /// that eq. 3 ended and rejects one that left the part off (beyond
    /// 2 mm or 3 deg), as a person at the cell would; a rejected playback
    /// is corrected like a stopped one and reported as not reaching the
    /// goal. Measured the better (`vtp bench coverage --operator-inspects`);
    /// `false` corrects safety stops only.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set, value_name = "true|false")]
    operator_inspects: bool,
    /// Successful playbacks on cell-1 (the canary) that release a version
    /// to cell-2.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    canary_successes: u32,
    /// Data directory (trainer, registry, spools, the fleet's authority);
    /// emptied first.
    #[arg(long, default_value = "vtp-data/improve")]
    data: PathBuf,
    /// Print the run as one JSON object instead of tables.
    #[arg(long)]
    json: bool,
}

/// `--correct-by`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum CorrectByArg {
    /// Drive on from where the playback stopped.
    Takeover,
    /// Teach the failed start again from its beginning.
    Retake,
}

impl From<CorrectByArg> for CorrectBy {
    fn from(arg: CorrectByArg) -> CorrectBy {
        match arg {
            CorrectByArg::Takeover => CorrectBy::TakingOver,
            CorrectByArg::Retake => CorrectBy::Retaking,
        }
    }
}

pub fn run(args: &ImproveArgs) -> Result<()> {
    if !args.sim {
        bail!(
            "vtp improve runs the loop on simulated cells only: add --sim. On a real cell the \
             loop is `vtp play --take-over SPOOL --retake --inspect`, a trainer with --auto-train \
             and --publish, and \
             `vtp rollout --canary CELL --canary-successes N`"
        );
    }
    if std::env::var_os("VTP_LOG").is_some() {
        // The services' own log, when asked for (the run prints its own
        // account either way).
        crate::service_cmd::init_logging();
    }
    let runtime = crate::service_cmd::runtime()?;
    let run = runtime.block_on(improve(args))?;
    if args.json {
        println!("{}", serde_json::to_string(&run)?);
    } else {
        print_run(&run);
    }
    Ok(())
}

/// The parts the run plays, and what it has seen.
struct Loop<'a> {
    args: &'a ImproveArgs,
    services: Services,
    model_name: ModelName,
    canary: CellId,
    /// Every cell of the fleet, the canary first.
    cells: Vec<CellId>,
    held_out: Vec<StartPose>,
    progress: &'a Bars,
    /// Every rollout started, oldest first; only the last may still hold
    /// the cells.
    rollouts: Vec<(RolloutId, ModelVersion)>,
    /// The rollouts this run stopped itself to start a newer version's,
    /// so that the report says "superseded" and not just "aborted".
    superseded: Vec<RolloutId>,
}

async fn improve(args: &ImproveArgs) -> Result<ImprovementRun> {
    let started = Instant::now();
    let progress = Bars::new(args.json);
    clear_data(&args.data)?;
    let canary: CellId = "cell-1".parse()?;
    let services = start_services(
        &args.data,
        &TrainerSetup {
            auto_train: vec![(canary.clone(), args.task.clone())],
            publish: true,
        },
    )
    .await?;
    let cells = services.cells.iter().map(|c| c.id.clone()).collect();
    let mut run = Loop {
        args,
        model_name: args.task.as_str().parse()?,
        services,
        canary,
        cells,
        held_out: scenario::held_out_starts(args.seed, args.held_out as usize),
        progress: &progress,
        rollouts: Vec::new(),
        superseded: Vec::new(),
    };
    let mut curve = Vec::new();
    let mut rounds = Vec::new();
    let first = run.teach_first_demonstrations().await?;
    curve.push(run.deploy_and_score(0, &first, None).await?);
    let starts = scenario::home_starts(args.seed, args.rounds as usize);
    let round_bar = progress.bar("rounds", u64::from(args.rounds));
    for (index, start) in starts.into_iter().enumerate() {
        let round = index as u32 + 1;
        round_bar.set_message(format!("round {round}: playing"));
        let (mut record, corrected) = run.play_round(round, start).await?;
        if let Some((episode, corrected_unix_ms)) = corrected {
            round_bar.set_message(format!("round {round}: retraining on the correction"));
            let version = run.published_with(&[episode]).await?;
            record.retrained = Some(version.model.to_string());
            curve.push(
                run.deploy_and_score(round, &version, Some(corrected_unix_ms))
                    .await?,
            );
        }
        rounds.push(record);
        round_bar.inc(1);
    }
    round_bar.finish_with_message(format!("{} rounds", args.rounds));
    let rollouts = run.rollout_records().await?;
    let held_out_starts = run.held_out.clone();
    let canary = run.canary.to_string();
    let (_, fleet) = run.services.stop().await?;
    Ok(ImprovementRun {
        seed: args.seed,
        corrected_by: CorrectBy::from(args.correct_by).name(),
        canary,
        held_out_starts,
        curve,
        rounds,
        rollouts,
        fleet,
        seconds: started.elapsed().as_secs_f64(),
    })
}

impl Loop<'_> {
    fn client(&self) -> &RegistryClient {
        self.services.fleet.client()
    }

    /// The operator teaches the first two demonstrations on cell-1, the
    /// hand at home; returns the version the trainer published of both.
    async fn teach_first_demonstrations(&mut self) -> Result<VersionInfo> {
        let bar = self.progress.bar("teaching", 2);
        let cell = &self.services.cells[0];
        let mut episodes = Vec::new();
        for (index, start) in HOME_DEMONSTRATION_STARTS.iter().enumerate() {
            let (spool, id, task, start) = (
                cell.spool.clone(),
                cell.id.clone(),
                self.args.task.clone(),
                *start,
            );
            let seed = self.args.seed * 10 + index as u64 + 1;
            let taught =
                tokio::task::spawn_blocking(move || teach_one(&spool, &id, &task, &start, seed))
                    .await??;
            episodes.push(taught.summary.episode);
            bar.inc(1);
        }
        bar.finish_with_message("2 demonstrations recorded; the trainer retrains on its own");
        self.published_with(&episodes).await
    }

    /// Waits for the trainer to publish a version fitted on `episodes` of
    /// the canary (among others).
    async fn published_with(&self, episodes: &[u64]) -> Result<VersionInfo> {
        published_with(self.client(), &self.model_name, &self.canary, episodes).await
    }

    /// The fleet manager's policy: `version` goes to the canary first,
    /// released to the rest by its successful playbacks; a rollout still
    /// waiting for its successes is stopped first (the newer version
    /// supersedes it). Then the version is scored from the held-out
    /// starts on the canary, each playback reported as its field results.
    async fn deploy_and_score(
        &mut self,
        round: u32,
        version: &VersionInfo,
        corrected_unix_ms: Option<u64>,
    ) -> Result<CurvePoint> {
        let spinner = self.progress.spinner("rollout");
        spinner.set_message(format!(
            "{} to {} as the canary",
            version.model, self.canary
        ));
        self.free_the_cells().await?;
        let rollout = self
            .client()
            .start_rollout(
                &version.model,
                &self.cells,
                &RolloutStrategy::CanaryPlaybacks {
                    canary: self.canary.clone(),
                    successes: self.args.canary_successes,
                },
                FLEET_MANAGER,
            )
            .await?;
        self.rollouts.push((rollout, version.model.clone()));
        slot_runs(
            self.services.fleet.slot(&self.canary)?,
            &version.model,
            ROLLOUT_LIMIT,
        )
        .await
        .with_context(|| format!("{} activating {}", self.canary, version.model))?;
        let active_unix_ms = vtp_auth::now_unix_ms();
        // One clock for the whole and its parts (`latency_parts`).
        let correction_to_active_seconds = corrected_unix_ms
            .map(|ended_unix_ms| active_unix_ms.saturating_sub(ended_unix_ms) as f64 / 1000.0);
        let latency = match corrected_unix_ms {
            Some(ended_unix_ms) => {
                Some(self.latency(version, ended_unix_ms, active_unix_ms).await?)
            }
            None => None,
        };
        spinner.finish_with_message(format!("{} active on {}", version.model, self.canary));
        let (placed, false_successes) = self.score_held_out(&version.model).await?;
        let lineage = &version.lineage;
        let metrics = lineage.metrics.as_ref();
        Ok(CurvePoint {
            round,
            version: version.model.to_string(),
            demonstrations: lineage.episodes.len() - lineage.corrections.len(),
            corrections: lineage.corrections.len(),
            frames: metrics.map_or(0, |m| m.frames),
            placed,
            held_out: self.held_out.len(),
            false_successes,
            fit_seconds: metrics.map_or(0.0, |m| m.pca_seconds + m.bpm_seconds),
            correction_to_active_seconds,
            latency,
        })
    }

    async fn latency(
        &self,
        version: &VersionInfo,
        ended_unix_ms: u64,
        active_unix_ms: u64,
    ) -> Result<RetrainLatency> {
        let trainer = self.services.trainer_client()?;
        let status = retraining_job(&trainer, version).await?;
        Ok(retrain_latency(
            &status,
            version,
            ended_unix_ms,
            active_unix_ms,
        ))
    }

    /// Stops the last rollout if it still holds the cells (a canary that
    /// has not had its successes), and waits until it let them go.
    async fn free_the_cells(&mut self) -> Result<()> {
        let Some(&(rollout, _)) = self.rollouts.last() else {
            return Ok(());
        };
        let status = self.client().rollout(rollout).await?;
        if status.state == vtp_proto::registry::RolloutState::Active {
            self.client()
                .rollback_rollout(rollout, FLEET_MANAGER)
                .await
                .with_context(|| format!("stopping rollout {rollout}"))?;
            self.superseded.push(rollout);
        }
        rollout_finished(self.client(), rollout, ROLLOUT_LIMIT).await?;
        Ok(())
    }

    /// Plays `expected` (what the canary must run) from every held-out
    /// start, reporting each playback; returns the starts placed and the
    /// false successes.
    async fn score_held_out(&self, expected: &ModelVersion) -> Result<(usize, usize)> {
        let bar = self.progress.bar("held-out", self.held_out.len() as u64);
        bar.set_message(format!("{expected} from held-out starts"));
        let lease = self.lease()?;
        if &lease.model.version != expected {
            bail!(
                "{} runs {}, not {expected}, when its held-out playbacks begin",
                self.canary,
                lease.model.version
            );
        }
        let (mut placed, mut false_successes) = (0, 0);
        let mut last_start = 0;
        for (index, start) in self.held_out.iter().enumerate() {
            // A playback is named by its cell and start time: never two
            // in one millisecond.
            let started_unix_ms = vtp_auth::now_unix_ms().max(last_start + 1);
            last_start = started_unix_ms;
            let model = lease.model.model.clone();
            let config = scenario::held_out_playback(index);
            let start = *start;
            let played =
                tokio::task::spawn_blocking(move || evaluate_model(&model, start, &config))
                    .await??;
            self.services
                .fleet
                .report_playback(&self.canary, &lease, started_unix_ms, &played, false)
                .await?;
            placed += usize::from(played.terminated && played.placed());
            false_successes += usize::from(played.false_success());
            bar.inc(1);
        }
        bar.finish_with_message(format!(
            "{expected}: {placed} of {} held-out starts placed",
            self.held_out.len()
        ));
        Ok((placed, false_successes))
    }

    fn lease(&self) -> Result<PlaybackLease> {
        self.services.fleet.lease(&self.canary)
    }

    /// One round: the canary plays from `start`; a stop is taken over by
    /// the scripted operator from the true state of the cell, recorded as
    /// a correction in the cell's spool (its uploader streams it).
    /// Returns the round, and the correction's episode with when the
    /// operator ended it (ms since the Unix epoch).
    async fn play_round(
        &self,
        round: u32,
        start: StartPose,
    ) -> Result<(RoundRecord, Option<(u64, u64)>)> {
        let lease = self.lease()?;
        let started_unix_ms = vtp_auth::now_unix_ms();
        let seed = self.args.seed * 1000 + u64::from(round);
        let operator = OperatorConfig {
            seed,
            ..OperatorConfig::default()
        };
        let takeover = TakeoverConfig {
            teach: TeachConfig::scripted(self.canary.clone(), self.args.task.clone(), &operator),
            operator,
            played: PlayedModel {
                version: Some(lease.model.version.clone()),
                artifact: lease.model.hash,
                started_unix_ms,
            },
            by: self.args.correct_by.into(),
            inspect: self.args.operator_inspects,
        };
        let model: Arc<Model> = lease.model.model.clone();
        let spool = self.services.cells[0].spool.clone();
        let config = EvaluationConfig::lockstep(GOAL, Lamps::original(), seed);
        let result = tokio::task::spawn_blocking(move || {
            evaluate_and_correct(&model, start, &config, &takeover, &spool)
        })
        .await??;
        let played = &result.evaluation;
        self.services
            .fleet
            .report_playback(
                &self.canary,
                &lease,
                started_unix_ms,
                played,
                result.correction.is_some(),
            )
            .await?;
        let correction = result.correction.as_ref().map(|c| CorrectionRecord {
            kind: c.kind.to_owned(),
            episode: c.episode.episode,
            steps: c.episode.steps,
            positional_error_mm: c.positional_error_mm,
            orientational_error_deg: c.orientational_error_deg,
        });
        // Timed from when the operator ended it, not from now (the cell was
        // torn down since, while the uploader streamed the correction).
        let corrected = result
            .correction
            .as_ref()
            .map(|c| (c.episode.episode, c.ended_unix_ms));
        Ok((
            RoundRecord {
                round,
                start,
                played: lease.model.version.to_string(),
                ended: played.cause.name().into(),
                reason: played.cause.to_string(),
                placed: played.terminated && played.placed(),
                block_at_stop: played.block_end,
                correction,
                abandoned: result.abandoned.clone(),
                retrained: None,
            },
            corrected,
        ))
    }

    /// How each rollout stands at the end, once the last has put back
    /// any cells it was putting back.
    async fn rollout_records(&self) -> Result<Vec<RolloutRecord>> {
        if let Some((rollout, _)) = self.rollouts.last() {
            let status = self.client().rollout(*rollout).await?;
            if status.state == vtp_proto::registry::RolloutState::Reverting {
                rollout_finished(self.client(), *rollout, ROLLOUT_LIMIT).await?;
            }
        }
        let mut records = Vec::new();
        for (index, (rollout, version)) in self.rollouts.iter().enumerate() {
            let status = self.client().rollout(*rollout).await?;
            let superseded_by = self
                .superseded
                .contains(rollout)
                .then(|| self.rollouts.get(index + 1))
                .flatten()
                .map(|(_, newer)| newer.to_string());
            records.push(RolloutRecord {
                rollout: rollout.0,
                version: version.to_string(),
                state: status.state.as_str().into(),
                reason: status.reason,
                superseded_by,
            });
        }
        Ok(records)
    }
}

/// Waits for the trainer to publish a version of `name` fitted on
/// `episodes` of `cell` (among others), asking the registry.
pub(crate) async fn published_with(
    client: &RegistryClient,
    name: &ModelName,
    cell: &CellId,
    episodes: &[u64],
) -> Result<VersionInfo> {
    let mut last_error = None;
    let published = vtp_bus::wait::until_some(RETRAIN_LIMIT, VERSION_POLL, async || {
        match client.versions(name).await {
            Ok(versions) => versions.into_iter().rev().find(|v| {
                &v.lineage.cell == cell && episodes.iter().all(|e| v.lineage.episodes.contains(e))
            }),
            // No version of the model yet: the registry says so.
            Err(error) => {
                last_error = Some(error.to_string());
                None
            }
        }
    })
    .await;
    published.map_err(|_| {
        anyhow::anyhow!(
            "no version of {name} fitted on episodes {} of {cell} was published \
             within {} s{}: see `vtp jobs` for the trainer's side",
            vtp_bus::words::list(episodes),
            RETRAIN_LIMIT.as_secs(),
            last_error
                .as_ref()
                .map(|e| format!(" ({e})"))
                .unwrap_or_default()
        )
    })
}

/// The trainer's job that fitted `version`, as the trainer holds it now.
pub(crate) async fn retraining_job(
    trainer: &TrainerClient,
    version: &VersionInfo,
) -> Result<JobStatus> {
    let job = version
        .lineage
        .job
        .with_context(|| format!("{} names no trainer job", version.model))?;
    Ok(trainer.status(job).await?)
}

/// Where the time from `ended_unix_ms` (the end of the episode `version`
/// was retrained on) to `active_unix_ms` (the cell running `version`)
/// went, by the job's (`status`, [`retraining_job`]) and the version's own
/// times.
pub(crate) fn retrain_latency(
    status: &JobStatus,
    version: &VersionInfo,
    ended_unix_ms: u64,
    active_unix_ms: u64,
) -> RetrainLatency {
    let started = status.started_unix_ms.unwrap_or(status.submitted_unix_ms);
    let finished = status.finished_unix_ms.unwrap_or(started);
    latency_parts(
        ended_unix_ms,
        [
            status.submitted_unix_ms,
            started,
            finished,
            version.created_unix_ms,
        ],
        active_unix_ms,
    )
}

/// The parts of the time from `ended_unix_ms` to `active_unix_ms`, split
/// at the job's submission, start and finish and the version's creation
/// (`between`, in that order). Each instant is clamped between the one
/// before it and the cell's activation, so the parts add up to the whole:
/// a job queued before the episode ended (one it joined, since a job reads
/// its episodes when it starts) is counted as queued from then, and an end
/// noted late takes its lead out of the first parts, never beyond the
/// whole.
fn latency_parts(ended_unix_ms: u64, between: [u64; 4], active_unix_ms: u64) -> RetrainLatency {
    let mut at = ended_unix_ms;
    let mut until = |instant: u64| {
        let instant = instant.clamp(at, active_unix_ms.max(at));
        let seconds = (instant - at) as f64 / 1000.0;
        at = instant;
        seconds
    };
    let [submitted, started, finished, created] = between;
    RetrainLatency {
        stream_s: until(submitted),
        queue_s: until(started),
        fit_s: until(finished),
        publish_s: until(created),
        rollout_s: until(active_unix_ms),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parts(latency: &RetrainLatency) -> [f64; 5] {
        [
            latency.stream_s,
            latency.queue_s,
            latency.fit_s,
            latency.publish_s,
            latency.rollout_s,
        ]
    }

    #[test]
    fn the_latency_parts_add_up_to_the_whole_even_when_the_end_is_noted_late() {
        // In order: each part is its own span.
        let ordered = latency_parts(1_000, [1_500, 2_000, 5_000, 5_500], 7_000);
        assert_eq!(parts(&ordered), [0.5, 0.5, 3.0, 0.5, 1.5]);
        // A job queued before the episode ended: queued from the end.
        let joined = latency_parts(1_000, [400, 2_000, 5_000, 5_500], 7_000);
        assert_eq!(parts(&joined), [0.0, 1.0, 3.0, 0.5, 1.5]);
        // The end noted after the job had started (the episode streamed
        // while the cell was torn down): the lead comes out of the fit,
        // and the parts still make the whole.
        let late = latency_parts(2_300, [1_500, 2_000, 5_000, 5_500], 7_000);
        assert_eq!(parts(&late), [0.0, 0.0, 2.7, 0.5, 1.5]);
        for (latency, whole) in [(ordered, 6.0), (joined, 6.0), (late, 4.7)] {
            let sum: f64 = parts(&latency).iter().sum();
            assert!((sum - whole).abs() < 1e-9, "{sum} of {whole}");
        }
    }
}
