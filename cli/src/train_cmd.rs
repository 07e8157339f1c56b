//! `vtp train` and `vtp jobs`: the trainer's job queue from anywhere on the
//! Zenoh network.

use crate::fit_cmd::Lighting;
use crate::progress::Bars;
use crate::service_cmd::BusArgs;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use vtp_bus::BusMode;
use vtp_proto::LightingMeasure;
use vtp_proto::ids::{CellId, TaskId};
use vtp_proto::jobs::{JobId, JobSpec, JobState, JobStatus, Publication};
use vtp_proto::registry::ModelVersion;
use vtp_trainer::client::{TrainerClient, WaitNotice};

/// `vtp train`.
#[derive(clap::Args)]
pub struct TrainArgs {
    /// The cell whose demonstrations to train on.
    #[arg(long)]
    cell: String,
    /// The task to learn: the job trains on the cell's complete
    /// demonstrations of it.
    #[arg(long, default_value = "push")]
    task: String,
    /// Episode numbers to use (default: every complete demonstration of
    /// the cell and task when the job starts).
    #[arg(long, value_delimiter = ',', value_name = "N,...")]
    episodes: Option<Vec<u64>>,
    /// Lighting measure: none, normalize (eq. 5) or diversify (eq. 6).
    #[arg(long, value_enum, default_value = "none")]
    lighting: Lighting,
    /// Gammas of diversification.
    #[arg(long, value_delimiter = ',', default_value = "0.8,0.9,1.1,1.2")]
    gammas: Vec<f32>,
    /// Number of principal components N (the paper: 50).
    #[arg(long, default_value_t = 50)]
    components: u32,
    /// BPM's time budget, seconds (the paper: 300).
    #[arg(long, default_value_t = 300.0)]
    time_budget: f32,
    /// Wait for the job, showing its progress, and print the result.
    #[arg(long)]
    wait: bool,
    /// With --wait: write the model here (a file `vtp play` takes).
    #[arg(long, value_name = "MODEL.vtpm", requires = "wait")]
    out: Option<PathBuf>,
    /// Who asks, for a trainer without a fleet authority. With --identity
    /// the trainer records the key's holder instead.
    #[arg(long = "as", default_value = "operator")]
    requested_by: String,
    /// One JSON object at the end instead of text.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    bus: BusArgs,
}

/// `vtp jobs`.
#[derive(clap::Args)]
pub struct JobsArgs {
    /// Only this cell's jobs.
    #[arg(long)]
    cell: Option<String>,
    /// Also finished jobs.
    #[arg(long)]
    all: bool,
    /// Cancel this job (queued: at once; running: at its next BPM epoch).
    #[arg(long, value_name = "JOB")]
    cancel: Option<u64>,
    /// Follow this job until it finishes, showing its progress (as `vtp
    /// train --wait` does; it keeps waiting while the trainer restarts).
    #[arg(long, value_name = "JOB", conflicts_with_all = ["cancel", "fetch"])]
    watch: Option<u64>,
    /// Fetch this finished job's model into --out.
    #[arg(long, value_name = "JOB", requires = "out", conflicts_with = "cancel")]
    fetch: Option<u64>,
    /// With --fetch or --watch: write the job's model here.
    #[arg(long, value_name = "MODEL.vtpm")]
    out: Option<PathBuf>,
    /// Who asks (for --cancel).
    #[arg(long = "as", default_value = "operator")]
    requested_by: String,
    /// One JSON array instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    bus: BusArgs,
}

async fn client(bus: &BusArgs) -> Result<(zenoh::Session, TrainerClient)> {
    let config = bus.config(BusMode::Client, &[], &["tcp/127.0.0.1:7447"])?;
    let identity = bus.load_identity()?.map(std::sync::Arc::new);
    let session = vtp_bus::open(&config).await?;
    Ok((
        session.clone(),
        TrainerClient::new(session, config.keys()).with_identity(identity),
    ))
}

pub fn train(args: &TrainArgs) -> Result<()> {
    let cell: CellId = args.cell.parse().context("--cell")?;
    let task: TaskId = args.task.parse().context("--task")?;
    let mut spec = JobSpec::paper(cell, task);
    spec.episodes = args.episodes.clone();
    spec.components = args.components;
    spec.training.time_budget_s = args.time_budget;
    spec.lighting = match args.lighting {
        Lighting::None => LightingMeasure::None,
        Lighting::Normalize => LightingMeasure::Normalize,
        Lighting::Diversify => LightingMeasure::Diversify {
            gammas: args.gammas.clone(),
        },
    };
    spec.validate().context("the job's parameters")?;
    crate::service_cmd::runtime()?.block_on(async {
        let (session, trainer) = client(&args.bus).await?;
        let job = trainer.submit(spec, &args.requested_by).await?;
        if !args.wait {
            if args.json {
                println!("{}", serde_json::json!({ "job": job.0, "state": "queued" }));
            } else {
                println!(
                    "job {} queued; follow it with `vtp jobs` or `vtp train ... --wait`",
                    job.0
                );
            }
            return Ok(());
        }
        follow(&trainer, job, args.out.as_deref(), args.json).await?;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(())
    })
}

/// Follows `job` to its end with a progress bar (or silently for JSON),
/// through trainer restarts; fetches its model into `out`; reports; fails
/// if the job did not succeed.
async fn follow(trainer: &TrainerClient, job: JobId, out: Option<&Path>, json: bool) -> Result<()> {
    let bars = Bars::new(json);
    let bar = bars.bar(&format!("job {}", job.0), 1000);
    bar.set_message("queued");
    let status = trainer
        .follow(job, |notice| match notice {
            WaitNotice::Progress(report) => {
                bar.set_position((report.fraction * 1000.0) as u64);
                bar.set_message(progress_words(report));
            }
            WaitNotice::Unreachable(error) => bar.note(&format!(
                "job {}: the trainer does not answer ({error}); still waiting: the job stays in its queue (Ctrl-C stops waiting, `vtp jobs --watch {}` follows it again)",
                job.0, job.0
            )),
            WaitNotice::Back => bar.note(&format!("job {}: the trainer answers again", job.0)),
        })
        .await?;
    bar.finish_with_message(status.state.to_string());
    // A trainer that publishes registers the model a moment later: wait
    // for it, so that the report says which version it became.
    let status = if matches!(status.publication, Some(Publication::Pending { .. })) {
        let registry = bars.spinner("registry");
        let settled = trainer
            .until_published(job, PUBLICATION_WAIT, |pending| {
                registry.set_message(format!("the model is {pending}"))
            })
            .await?;
        registry.finish_with_message(match &settled.publication {
            Some(Publication::Pending { .. }) => format!(
                "still pending after {} s; `vtp jobs --watch {}` follows it",
                PUBLICATION_WAIT.as_secs(),
                job.0
            ),
            Some(Publication::Registered(version)) => format!("registered as {version}"),
            Some(publication) => publication.to_string(),
            None => "not published".into(),
        });
        settled
    } else {
        status
    };
    let written = match (out, &status.result) {
        (Some(out), Some(_)) => Some((out.to_owned(), fetch(trainer, job, out, &bars).await?)),
        _ => None,
    };
    report(&status, written.as_ref(), json)?;
    if status.state != JobState::Succeeded {
        anyhow::bail!(
            "job {} ended {}: {}",
            job.0,
            status.state,
            status.error.as_deref().unwrap_or("no reason recorded")
        );
    }
    Ok(())
}

/// How long `vtp train --wait` and `vtp jobs --watch` wait for a finished
/// job's model to be registered before they report it as pending.
const PUBLICATION_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// A progress report in words: the phase, BPM's epoch and residual, and
/// the bound on the time left (BPM may converge sooner: it is a bound,
/// not a forecast, and says so).
pub fn progress_words(report: &vtp_proto::jobs::JobProgress) -> String {
    let mut words = report.phase.to_string();
    if let Some(epoch) = report.epoch {
        words += &format!(", epoch {epoch}");
    }
    if let Some(residual) = report.residual {
        words += &format!(", residual {residual:.2e}");
    }
    if let Some(eta) = report.eta_seconds {
        words += &format!(", at most {:.0} s more", eta.ceil());
    }
    words
}

/// Fetches a finished job's model into `out` with a progress bar; its size.
async fn fetch(trainer: &TrainerClient, job: JobId, out: &Path, bars: &Bars) -> Result<u64> {
    let bar = bars.bar("model", 0);
    bar.set_message("fetching");
    let size = trainer
        .download(job, out, |done, total| {
            bar.set_length(total);
            bar.set_position(done);
        })
        .await?;
    bar.finish_with_message(format!("{size} bytes fetched"));
    Ok(size)
}

/// The version a job's model was registered as, if it was.
fn registered_as(status: &JobStatus) -> Option<&ModelVersion> {
    match &status.publication {
        Some(Publication::Registered(version)) => Some(version),
        _ => None,
    }
}

/// The `registry` column of `vtp jobs`: the version, or where it stands.
fn publication_cell(status: &JobStatus) -> String {
    match &status.publication {
        None => "-".into(),
        Some(Publication::Registered(version)) => version.to_string(),
        Some(other) => other.as_str().into(),
    }
}

fn report(status: &JobStatus, written: Option<&(PathBuf, u64)>, json: bool) -> Result<()> {
    let result = status.result.as_ref();
    if json {
        println!(
            "{}",
            serde_json::json!({
                "job": status.id.0,
                "state": status.state.to_string(),
                "error": status.error,
                "frames": result.map(|r| r.frames),
                "pca_seconds": result.map(|r| r.pca_seconds),
                "bpm_seconds": result.map(|r| r.bpm_seconds),
                "epochs": result.map(|r| r.epochs),
                "final_residual": result.map(|r| r.final_residual),
                "stop_reason": result.map(|r| r.stop_reason.to_string()),
                "model_hash": result.map(|r| r.model_hash.to_string()),
                "model_bytes": result.map(|r| r.model_bytes),
                "model_file": written.map(|(path, _)| path.display().to_string()),
                "publication": status.publication.as_ref().map(Publication::as_str),
                "registered_as": registered_as(status).map(|v| v.to_string()),
                "seconds": match (status.started_unix_ms, status.finished_unix_ms) {
                    (Some(start), Some(end)) => Some((end - start) as f64 / 1e3),
                    _ => None,
                },
            })
        );
        return Ok(());
    }
    println!("job {}: {}", status.id.0, status.state);
    if let Some(result) = result {
        println!(
            "  {} frames of episodes {:?}: PCA {:.2} s, BPM {:.2} s ({} epochs, residual {:.2e}, {})",
            result.frames,
            result.episodes,
            result.pca_seconds,
            result.bpm_seconds,
            result.epochs,
            result.final_residual,
            result.stop_reason
        );
        println!(
            "  model {} ({} bytes)",
            result.model_hash, result.model_bytes
        );
    }
    if let Some((path, _)) = written {
        println!(
            "  written to {} (play it with `vtp play --model {}`)",
            path.display(),
            path.display()
        );
    }
    if let Some(publication) = &status.publication {
        println!("  registry: {publication} (`vtp jobs --all` shows it later)");
    }
    if let Some(error) = &status.error {
        println!("  error: {error}");
    }
    Ok(())
}

pub fn jobs(args: &JobsArgs) -> Result<()> {
    let cell = crate::cell_args::cell_filter(args.cell.as_deref())?;
    crate::service_cmd::runtime()?.block_on(async {
        let (session, trainer) = client(&args.bus).await?;
        if let Some(job) = args.watch {
            let result = follow(&trainer, JobId(job), args.out.as_deref(), args.json).await;
            session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
            return result;
        }
        if let Some(job) = args.fetch {
            let out = args.out.as_deref().context("--fetch needs --out FILE")?;
            let status = trainer.status(JobId(job)).await?;
            if status.result.is_none() {
                anyhow::bail!(
                    "job {job} has no model to fetch: it is {}{}",
                    status.state,
                    status
                        .error
                        .as_deref()
                        .map_or(String::new(), |error| format!(" ({error})"))
                );
            }
            let size = fetch(&trainer, JobId(job), out, &Bars::new(args.json)).await?;
            session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
            report(&status, Some(&(out.to_owned(), size)), args.json)?;
            return Ok(());
        }
        if let Some(job) = args.cancel {
            trainer
                .cancel(vtp_proto::jobs::JobId(job), &args.requested_by)
                .await?;
            println!("job {job}: cancelled (a running job stops at its next BPM epoch)");
        }
        let jobs = trainer.list(cell, args.all).await?;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        if args.json {
            let rows: Vec<_> = jobs
                .iter()
                .map(|j| {
                    serde_json::json!({
                        "job": j.id.0,
                        "cell": j.spec.cell.as_str(),
                        "task": j.spec.task.as_str(),
                        "state": j.state.to_string(),
                        "submitted_by": j.submitted_by,
                        "attempts": j.attempts,
                        "phase": j.progress.as_ref().map(|p| p.phase.to_string()),
                        "error": j.error,
                        "publication": j.publication.as_ref().map(Publication::as_str),
                        "registered_as": registered_as(j).map(|v| v.to_string()),
                        "publication_detail": j.publication.as_ref().map(|p| p.to_string()),
                    })
                })
                .collect();
            println!("{}", serde_json::to_string_pretty(&rows)?);
            return Ok(());
        }
        if jobs.is_empty() {
            println!(
                "no jobs{}",
                if args.all {
                    ""
                } else {
                    " queued or running (--all shows finished ones)"
                }
            );
            return Ok(());
        }
        println!(
            "{:>5}  {:<16} {:<12} {:<10} {:<12} {:>8}  {:<16}",
            "job", "cell", "task", "state", "asked by", "attempts", "registry"
        );
        for j in &jobs {
            println!(
                "{:>5}  {:<16} {:<12} {:<10} {:<12} {:>8}  {:<16}",
                j.id.0,
                j.spec.cell.as_str(),
                j.spec.task.as_str(),
                j.state.to_string(),
                j.submitted_by,
                j.attempts,
                publication_cell(j)
            );
        }
        for j in &jobs {
            if let Some(
                publication @ (Publication::Pending { attempts: 1.., .. }
                | Publication::Refused { .. }),
            ) = &j.publication
            {
                println!("job {}: registry {publication}", j.id.0);
            }
        }
        Ok(())
    })
}
