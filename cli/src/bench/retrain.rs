//! `vtp bench retrain`: from the end of a demonstration on a cell to the
//! model retrained on it running on that cell, on loopback through the
//! fleet's own services (the demo's: router with mutual TLS, trainer,
//! registry, two cells).
//!
//! The trainer retrains by itself when an episode is complete
//! (`auto_train`) and registers what it fits (`publish`); the benchmark
//! plays the operator, who teaches, and the fleet manager, who rolls each
//! new version out with cell-1 as the canary (its health check) the moment
//! it is registered. After `--demos` demonstrations are in (untimed), each
//! of `--runs` more is timed from its end to cell-1 running the version
//! fitted on it, and split by the job's and the version's own times
//! (`improve::retrain_latency`): streaming, queue, fit, publication and
//! rollout. Each run adds a demonstration, so the fit grows run by run.
//! The timed demonstrations are taught at a real cell's 30 Hz (the untimed
//! ones faster): taught faster than real time, the recorder outran the
//! stream, and the last second of the measured "stream" was that backlog.

use crate::demo::fleet::FLEET_MANAGER;
use crate::demo::services::{TrainerSetup, start_services};
use crate::demo::{clear_data, teach_one_at};
use crate::fleet_wait::{ROLLOUT_LIMIT, rollout_finished, slot_runs};
use crate::improve::{RetrainLatency, published_with, retrain_latency, retraining_job};
use crate::progress::Bars;
use anyhow::{Context, Result};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;
use vtp_edge::playback::percentile;
use vtp_edge::scenario;
use vtp_edge::simulated::DriverClock;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::registry::{RolloutStrategy, VersionInfo};

/// How long the trainer may take to finish the untimed demonstrations'
/// jobs, and how often it is asked.
const IDLE_LIMIT: Duration = Duration::from_secs(600);
const IDLE_POLL: Duration = Duration::from_millis(100);
/// Seed of the demonstrations' starts (hand at home, block at random).
const STARTS_SEED: u64 = 21;

/// `vtp bench retrain`.
#[derive(clap::Args)]
pub struct RetrainArgs {
    /// Demonstrations the task has before the timed ones (untimed).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..))]
    demos: u32,
    /// Timed demonstrations, one more each; the median is reported.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    runs: u32,
    /// Data directory (emptied first).
    #[arg(long, default_value = "vtp-data/bench-retrain")]
    data: PathBuf,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

/// The benchmark's result, as `--json` prints it.
#[derive(Clone, Debug, Serialize)]
pub struct RetrainReport {
    /// Demonstrations before the first timed one.
    pub demos_before: u32,
    pub runs: Vec<RetrainRun>,
    /// Median over the runs of the whole time, s.
    pub median_s: f64,
    /// The worst run, s.
    pub worst_s: f64,
}

/// One timed demonstration.
#[derive(Clone, Debug, Serialize)]
pub struct RetrainRun {
    /// The version fitted on it.
    pub version: String,
    /// Episodes and captured frames that version was fitted on.
    pub episodes: usize,
    pub frames: u64,
    /// From the demonstration's end to the canary running the version, s.
    pub total_s: f64,
    pub latency: RetrainLatency,
    /// Of the fit: PCA and BPM, s, and BPM's epochs (the rest is reading
    /// the episodes and writing the model).
    pub pca_s: f64,
    pub bpm_s: f64,
    pub epochs: u32,
}

pub fn run(args: &RetrainArgs) -> Result<()> {
    // The services' log lines only when asked for (VTP_LOG=info): they
    // would bury the table.
    if std::env::var_os("VTP_LOG").is_some() {
        crate::service_cmd::init_logging();
    }
    let runtime = crate::service_cmd::runtime()?;
    let report = runtime.block_on(measure(args))?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_report(&report);
    }
    Ok(())
}

async fn measure(args: &RetrainArgs) -> Result<RetrainReport> {
    let progress = Bars::new(args.json);
    clear_data(&args.data)?;
    let cell: CellId = "cell-1".parse()?;
    let task: TaskId = "push".parse()?;
    let name: ModelName = task.as_str().parse()?;
    let services = start_services(
        &args.data,
        &TrainerSetup {
            auto_train: vec![(cell.clone(), task.clone())],
            publish: true,
        },
    )
    .await?;
    let cells: Vec<CellId> = services.cells.iter().map(|c| c.id.clone()).collect();
    let spool = services.cells[0].spool.clone();
    let client = services.fleet.client().clone();
    let trainer = services.trainer_client()?;
    let starts = scenario::home_starts(STARTS_SEED, (args.demos + args.runs) as usize);
    // The untimed demonstrations faster than real time; the timed ones at
    // a real cell's pace, since their end is where the latency starts.
    let untimed = args.demos as usize;
    let teach = async |index: usize| -> Result<(u64, u64)> {
        let (spool, cell, task, start) = (spool.clone(), cell.clone(), task.clone(), starts[index]);
        let clock = if index < untimed {
            DriverClock::Lockstep
        } else {
            DriverClock::RealTime
        };
        let taught = tokio::task::spawn_blocking(move || {
            teach_one_at(&spool, &cell, &task, &start, index as u64 + 1, clock)
        })
        .await??;
        Ok((taught.summary.episode, taught.ended_unix_ms))
    };
    // The fleet manager's canary rollout of `version`, awaited until the
    // canary runs it; returns when, then lets the rollout finish.
    let deploy = async |version: &VersionInfo| -> Result<u64> {
        let rollout = client
            .start_rollout(
                &version.model,
                &cells,
                &RolloutStrategy::Canary {
                    canary: cells[0].clone(),
                },
                FLEET_MANAGER,
            )
            .await?;
        slot_runs(
            services.fleet.slot(&cells[0])?,
            &version.model,
            ROLLOUT_LIMIT,
        )
        .await
        .with_context(|| format!("{} activating {}", cells[0], version.model))?;
        let active = vtp_auth::now_unix_ms();
        rollout_finished(&client, rollout, ROLLOUT_LIMIT).await?;
        Ok(active)
    };
    let bar = progress.bar("before", u64::from(args.demos));
    let mut episodes = Vec::new();
    for index in 0..args.demos as usize {
        episodes.push(teach(index).await?.0);
        bar.inc(1);
    }
    let first = published_with(&client, &name, &cell, &episodes).await?;
    deploy(&first).await?;
    // The timed runs start with the trainer idle (a job the untimed
    // demonstrations queued would otherwise be timed as their queue).
    let idle_by = std::time::Instant::now() + IDLE_LIMIT;
    while !trainer.list(None, false).await?.is_empty() {
        if std::time::Instant::now() > idle_by {
            anyhow::bail!(
                "the trainer still had jobs {} s after the first version",
                IDLE_LIMIT.as_secs()
            );
        }
        tokio::time::sleep(IDLE_POLL).await;
    }
    bar.finish_with_message(format!(
        "{} demonstrations, {} running",
        args.demos, first.model
    ));
    let bar = progress.bar("timed", u64::from(args.runs));
    let mut runs = Vec::new();
    for run in 0..args.runs as usize {
        bar.set_message(format!("demonstration {}", args.demos as usize + run + 1));
        let (episode, ended_unix_ms) = teach(args.demos as usize + run).await?;
        let version = published_with(&client, &name, &cell, &[episode]).await?;
        let active_unix_ms = deploy(&version).await?;
        let total_s = active_unix_ms.saturating_sub(ended_unix_ms) as f64 / 1000.0;
        let job = retraining_job(&trainer, &version).await?;
        let latency = retrain_latency(&job, &version, ended_unix_ms, active_unix_ms);
        let fitted = job
            .result
            .with_context(|| format!("trainer job {} has no result", job.id.0))?;
        runs.push(RetrainRun {
            pca_s: fitted.pca_seconds,
            bpm_s: fitted.bpm_seconds,
            epochs: fitted.epochs,
            version: version.model.to_string(),
            episodes: version.lineage.episodes.len(),
            frames: version.lineage.metrics.as_ref().map_or(0, |m| m.frames),
            total_s,
            latency,
        });
        bar.inc(1);
    }
    bar.finish_with_message(format!("{} timed", args.runs));
    services.stop().await?;
    let mut totals: Vec<f64> = runs.iter().map(|r| r.total_s).collect();
    totals.sort_by(f64::total_cmp);
    Ok(RetrainReport {
        demos_before: args.demos,
        median_s: percentile(&totals, 0.5),
        worst_s: totals.last().copied().unwrap_or_default(),
        runs,
    })
}

fn print_report(report: &RetrainReport) {
    println!(
        "From the end of a demonstration on cell-1 to the version retrained on it running there \
         (auto-train, publish, canary rollout, health check), after {} demonstrations, s",
        report.demos_before
    );
    println!(
        "  {:<8}  {:>8}  {:>6}  {:>7}  {:>6}  {:>6}  {:>5}  {:>5}  {:>6}  {:>8}  {:>8}  {:>6}",
        "version",
        "episodes",
        "frames",
        "stream",
        "queue",
        "fit",
        "PCA",
        "BPM",
        "epochs",
        "publish",
        "rollout",
        "all"
    );
    for run in &report.runs {
        let l = &run.latency;
        println!(
            "  {:<8}  {:>8}  {:>6}  {:>7.2}  {:>6.2}  {:>6.2}  {:>5.2}  {:>5.2}  {:>6}  {:>8.2}  {:>8.2}  {:>6.2}",
            run.version,
            run.episodes,
            run.frames,
            l.stream_s,
            l.queue_s,
            l.fit_s,
            run.pca_s,
            run.bpm_s,
            run.epochs,
            l.publish_s,
            l.rollout_s,
            run.total_s
        );
    }
    println!(
        "  (PCA and BPM are parts of the fit; the rest of it reads the episodes and writes the model)"
    );
    println!(
        "median {:.2} s, worst {:.2} s over {} runs",
        report.median_s,
        report.worst_s,
        report.runs.len()
    );
}
