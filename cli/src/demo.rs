//! `vtp demo`: the teach-train-playback loop on simulated cells, through
//! the same services and paths as separate machines would use, reproducing
//! the paper's experiments side by side with its numbers.
//!
//! The run is a sequence of phases, each returning what it produced:
//! [`services::start_services`] (every Zenoh session and service: the
//! back-end's router with the trainer and the registry, and per cell a
//! session, spool, uploader and deployment agent), teaching on cell 1
//! ([`teach_demonstrations`]), streaming to the trainer
//! ([`wait_for_demonstrations`]), four training jobs ([`train_models`]),
//! push@1 rolled out as a canary ([`roll_out_first`]), the playback series
//! of the paper's figures and tables ([`play_series`], typed rows
//! [`RowKind`]), the fleet story ([`fleet_story`]: a demonstration on cell
//! 2, retraining, push@2 as a canary, a rollback), then
//! [`services::Services::stop`], the targets ([`targets`]) and the report
//! ([`report`]).
//!
//! Playback runs the product's 30 Hz loop on fresh simulated cells
//! (`vtp_edge::evaluation`, as `vtp eval` does), from the starts of
//! `vtp_edge::scenario`.

mod figure4;
mod figures;
pub(crate) mod fleet;
mod report;
mod rows;
pub(crate) mod services;
mod tables;
mod targets;

use crate::progress::{Bars, Progress};
use anyhow::{Context, Result, bail};
/// The charts' SVG canvas and legend, which the benchmarks' plots share.
pub(crate) use figures::{legend, svg};
use rows::{LampsName, Lighting, NamedStart, Row, RowKind};
use serde::Serialize;
use services::{IngestCounts, Services, TrainerSetup, start_services};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use targets::Target;
use vtp_edge::evaluation::{
    Evaluation, EvaluationConfig, StartPose, TimedEvaluation, evaluate_all, evaluate_model,
    evaluate_replay,
};
use vtp_edge::scenario;
use vtp_edge::simulated::{DriverClock, SimulatedCell, SimulatedCellConfig};
use vtp_edge::spool::{EpisodeSummary, Spool};
use vtp_edge::teach::{TeachConfig, teach};
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::jobs::JobSpec;
use vtp_proto::registry::{ModelVersion, RolloutStrategy, TrainingMetrics};
use vtp_proto::{LightingMeasure, Model};
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_trainer::client::TrainerClient;
use vtp_trainer::store::Store;

#[derive(clap::Args)]
pub struct DemoArgs {
    /// Data directory (trainer database, spools, models).
    #[arg(long, default_value = "vtp-data/demo")]
    data: PathBuf,
    /// Where the HTML report goes.
    #[arg(long, default_value = "report")]
    report: PathBuf,
    /// A reduced run for tests: fewer spread starts.
    #[arg(long)]
    quick: bool,
    /// Print the summary as one JSON object instead of tables.
    #[arg(long)]
    json: bool,
}

/// The fleet story's demonstration on cell 2: from the midpoint of the
/// two on cell 1.
const CELL2_DEMONSTRATION: StartPose = scenario::DEMONSTRATIONS_MIDPOINT;
/// Camera noise and cell variation seed of every playback: the tables
/// compare models and measures, not runs of the cell.
const PLAYBACK_SEED: u64 = 99;
/// The paper's N in every job: eq. 2's dE_S is an RMS over the N
/// components, larger over fewer (the leading ones carry the most), so
/// with N = 20 the paper's T_S was out of reach in darker light.
const COMPONENTS: u32 = 50;
/// How long a demonstration may take from its end to complete at the
/// trainer.
const STREAM_LIMIT: Duration = Duration::from_secs(60);

/// What a trained model is for in the run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelRole {
    /// Both of cell 1's demonstrations: push@1, the tables' model.
    BothDemonstrations,
    /// Demonstration 1 only, under one lighting measure (Table I).
    DemonstrationOne,
    /// Cell 2's demonstration: push@2 of the fleet story.
    Retrained,
}

/// A model trained by a job of the trainer.
#[derive(Clone, Debug, Serialize)]
struct TrainedModel {
    name: String,
    #[serde(skip)]
    role: ModelRole,
    job: u64,
    file: PathBuf,
    lighting: Lighting,
    episodes: Vec<u64>,
    frames: u64,
    pca_seconds: f64,
    bpm_seconds: f64,
    epochs: u32,
    final_residual: f32,
    /// (epoch, residual) as the job's progress reported them.
    residual_curve: Vec<(u32, f32)>,
    #[serde(skip)]
    model: Model,
    /// The job's parameters and how it went, for the registry's lineage.
    #[serde(skip)]
    spec: JobSpec,
    #[serde(skip)]
    metrics: TrainingMetrics,
    /// The registry version it became, if it was registered.
    version: Option<String>,
}

/// The playback series' tables.
#[derive(Serialize)]
struct PlaybackTables {
    /// Fig. 6 and 7: demonstration starts and their midpoint, model vs replay.
    demonstration_starts: Vec<Row>,
    /// Fig. 8: a spread of starts inside and outside the demonstrations.
    spread: Vec<Row>,
    /// Table I: demonstration 1 only, three lighting measures, two lamps.
    lighting: Vec<Row>,
    /// The trust spread: seeded random starts inside and around the
    /// demonstrations' range, turned up to +-10 deg, half from the home
    /// pose; what false successes and stops are counted on.
    trust: Vec<Row>,
}

#[derive(Serialize)]
struct Summary {
    seconds: f64,
    models: Vec<TrainedModel>,
    #[serde(flatten)]
    tables: PlaybackTables,
    /// Teaching hand paths, for Fig. 12.
    teaching_paths: Vec<Vec<[f32; 2]>>,
    targets: Vec<Target>,
    report: PathBuf,
    ingest: IngestCounts,
    /// Registry, rollouts, rollback and history.
    fleet: fleet::FleetSummary,
    /// The cell-2 playback of push@2 before it was rolled back.
    fleet_playback: Vec<Row>,
}

pub fn run(args: &DemoArgs) -> Result<()> {
    if std::env::var_os("VTP_LOG").is_some() {
        // The services' own log, when asked for (as `vtp improve`): the
        // demo prints its own account either way.
        crate::service_cmd::init_logging();
    }
    let runtime = crate::service_cmd::runtime()?;
    let summary = runtime.block_on(demo(args))?;
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        tables::print_tables(&summary);
    }
    Ok(())
}

async fn demo(args: &DemoArgs) -> Result<Summary> {
    let started = Instant::now();
    let progress = Bars::new(args.json);
    clear_data(&args.data)?;
    let mut services = start_services(&args.data, &TrainerSetup::default()).await?;
    let task: TaskId = "push".parse()?;
    let mut teaching_paths = teach_demonstrations(&services, &task, &progress).await?;
    let stream_bar = progress.spinner("streaming");
    wait_for_demonstrations(
        services.trainer.store(),
        &services.cells[0].id,
        &task,
        2,
        |n| stream_bar.set_message(format!("{n} of 2 complete at the trainer")),
    )
    .await?;
    stream_bar.finish_with_message("both demonstrations stored at the trainer");
    let client = services.trainer_client()?;
    let mut models =
        train_models(&client, &services.cells[0].id, &task, &args.data, &progress).await?;
    let model_name: ModelName = "push".parse()?;
    let v1 = roll_out_first(&mut services, &model_name, &task, &mut models[0], &progress).await?;
    let tables = play_series(&services, &models, args.quick, &progress).await?;
    let story = fleet_story(
        &mut services,
        &client,
        &model_name,
        &task,
        &v1,
        &args.data,
        &progress,
    )
    .await?;
    teaching_paths.push(story.teaching_path);
    models.push(story.retrained);
    let (ingest, fleet) = services.stop().await?;

    let targets = targets::targets(&tables, &story.playback);
    let mut summary = Summary {
        seconds: 0.0,
        models,
        tables,
        teaching_paths,
        targets,
        report: args.report.join("index.html"),
        ingest,
        fleet,
        fleet_playback: story.playback,
    };
    report::write(&args.report, &summary).context("writing the report")?;
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(summary)
}

/// A demo run starts from nothing; say so rather than mix runs.
pub(crate) fn clear_data(data: &Path) -> Result<()> {
    if data.exists() {
        std::fs::remove_dir_all(data)
            .with_context(|| format!("cannot clear {}", data.display()))?;
    }
    std::fs::create_dir_all(data.join("models"))?;
    Ok(())
}

/// Teaches the two demonstrations on cell 1 (Fig. 5); returns their hand
/// paths.
async fn teach_demonstrations(
    services: &Services,
    task: &TaskId,
    progress: &Bars,
) -> Result<Vec<Vec<[f32; 2]>>> {
    let teach_bar = progress.bar("teaching", 2);
    let cell = &services.cells[0];
    let mut paths = Vec::new();
    for (index, start) in scenario::DEMONSTRATION_STARTS.iter().enumerate() {
        teach_bar.set_message(format!("demonstration {}", index + 1));
        let (spool, id, task, start) = (cell.spool.clone(), cell.id.clone(), task.clone(), *start);
        let path = tokio::task::spawn_blocking(move || {
            teach_one(&spool, &id, &task, &start, index as u64 + 1)
        })
        .await??
        .hand_path;
        paths.push(path);
        teach_bar.inc(1);
    }
    teach_bar.finish_with_message("2 demonstrations recorded");
    Ok(paths)
}

/// Waits until `count` of `cell`'s demonstrations of `task` are complete
/// at the trainer, telling `seen` each count it sees.
async fn wait_for_demonstrations(
    store: &Store,
    cell: &CellId,
    task: &TaskId,
    count: usize,
    mut seen: impl FnMut(usize),
) -> Result<()> {
    let arrived = vtp_bus::wait::until_ok(STREAM_LIMIT, Duration::from_millis(50), async || {
        let complete = store.complete_episodes(cell, task).await?.len();
        seen(complete);
        Ok::<_, vtp_trainer::store::StoreError>((complete >= count).then_some(()))
    })
    .await;
    match arrived {
        Ok(()) => Ok(()),
        Err(vtp_bus::wait::Waited::Failed(error)) => Err(error.into()),
        Err(vtp_bus::wait::Waited::TimedOut(_)) => bail!(
            "{cell}'s demonstrations did not reach the trainer within {} s",
            STREAM_LIMIT.as_secs()
        ),
    }
}

/// Trains over Zenoh the model of both demonstrations and the lighting
/// models of demonstration 1 (Table I).
async fn train_models(
    client: &TrainerClient,
    cell: &CellId,
    task: &TaskId,
    data: &Path,
    progress: &Bars,
) -> Result<Vec<TrainedModel>> {
    let gammas = vec![0.8, 0.9, 1.1, 1.2];
    let plans: Vec<(&str, ModelRole, Option<Vec<u64>>, LightingMeasure)> = vec![
        (
            "both-demos",
            ModelRole::BothDemonstrations,
            None,
            LightingMeasure::None,
        ),
        (
            "demo1-none",
            ModelRole::DemonstrationOne,
            Some(vec![0]),
            LightingMeasure::None,
        ),
        (
            "demo1-normalize",
            ModelRole::DemonstrationOne,
            Some(vec![0]),
            LightingMeasure::Normalize,
        ),
        (
            "demo1-diversify",
            ModelRole::DemonstrationOne,
            Some(vec![0]),
            LightingMeasure::Diversify { gammas },
        ),
    ];
    let mut models = Vec::new();
    for (name, role, episodes, lighting) in plans {
        let mut spec = JobSpec::paper(cell.clone(), task.clone());
        spec.episodes = episodes;
        spec.lighting = lighting;
        spec.components = COMPONENTS;
        models.push(train_with_bar(client, spec, name, role, data, progress).await?);
    }
    Ok(models)
}

/// [`train`] with a progress bar of its own.
async fn train_with_bar(
    client: &TrainerClient,
    spec: JobSpec,
    name: &str,
    role: ModelRole,
    data: &Path,
    progress: &Bars,
) -> Result<TrainedModel> {
    let bar = progress.bar(name, 1000);
    let trained = train(client, spec, name, role, data, &bar).await?;
    bar.finish_with_message(format!(
        "PCA {:.2} s, BPM {:.2} s, {} epochs",
        trained.pca_seconds, trained.bpm_seconds, trained.epochs
    ));
    Ok(trained)
}

/// The model of both demonstrations becomes push@1 and goes to cell 1 as
/// the canary, then to cell 2.
async fn roll_out_first(
    services: &mut Services,
    name: &ModelName,
    task: &TaskId,
    both: &mut TrainedModel,
    progress: &Bars,
) -> Result<ModelVersion> {
    let fleet_bar = progress.spinner("fleet");
    fleet_bar.set_message("registering push@1");
    let v1 = register(&mut services.fleet, name, task, both).await?;
    fleet_bar.set_message(format!("canary rollout of {v1}: cell-1, then cell-2"));
    let cells: Vec<CellId> = services.cells.iter().map(|c| c.id.clone()).collect();
    services
        .fleet
        .rollout(
            "canary rollout: cell-1 first, cell-2 after its health check",
            &v1,
            &cells,
            RolloutStrategy::Canary {
                canary: cells[0].clone(),
            },
        )
        .await?;
    fleet_bar.finish_with_message(format!("{v1} active on cell-1 and cell-2"));
    Ok(v1)
}

/// How the demo plays a model under `lamps`: lockstep, one seed for all.
fn playback_config(lamps: LampsName) -> EvaluationConfig {
    EvaluationConfig::lockstep(scenario::GOAL, lamps.lamps(), PLAYBACK_SEED)
}

/// Plays `model` from `start` on a fresh simulated cell under `lamps`.
async fn play(model: Arc<Model>, start: StartPose, lamps: LampsName) -> Result<Evaluation> {
    Ok(
        tokio::task::spawn_blocking(move || evaluate_model(&model, start, &playback_config(lamps)))
            .await??,
    )
}

/// Plays `model` from each start, side by side on fresh simulated cells
/// ([`evaluate_all`]), each counted on `bar` as it ends; in `runs`' order,
/// with each playback's start time.
async fn play_all(
    model: Arc<Model>,
    runs: Vec<(StartPose, EvaluationConfig)>,
    bar: &Progress,
) -> Result<Vec<TimedEvaluation>> {
    let bar = bar.clone();
    Ok(tokio::task::spawn_blocking(move || evaluate_all(&model, &runs, &|| bar.inc(1))).await?)
}

/// The playback series: the model cell 1's agent activated (push@1) from
/// the demonstrations' starts and their midpoint beside the open-loop
/// replay of a demonstration (Fig. 6, 7), over the Fig. 8 grid and the
/// trust spread, and demonstration 1's lighting models under both lamps
/// (Table I).
async fn play_series(
    services: &Services,
    models: &[TrainedModel],
    quick: bool,
    progress: &Bars,
) -> Result<PlaybackTables> {
    let cell = &services.cells[0];
    let mut starts: Vec<(NamedStart, StartPose, usize)> = scenario::DEMONSTRATION_STARTS
        .iter()
        .enumerate()
        .map(|(i, start)| (NamedStart::Demonstration(i), *start, i))
        .collect();
    starts.push((NamedStart::Midpoint, scenario::DEMONSTRATIONS_MIDPOINT, 0));
    let spread = scenario::spread_starts(quick);
    let trust = scenario::trust_starts(
        scenario::TRUST_SEED,
        if quick {
            scenario::TRUST_STARTS_QUICK
        } else {
            scenario::TRUST_STARTS
        },
    );
    let lighting_models: Vec<&TrainedModel> = models
        .iter()
        .filter(|m| m.role == ModelRole::DemonstrationOne)
        .collect();
    let lamps = [LampsName::Original, LampsName::Darker];
    let total = starts.len() * 2 + spread.len() + lighting_models.len() * lamps.len() + trust.len();
    let play_bar = progress.bar("playback", total as u64);
    // Cell 1 plays what its agent activated, held for the whole series.
    let lease = services.fleet.lease(&cell.id)?;
    let both = lease.model.model.clone();
    let mut demonstration_starts = Vec::new();
    for (from, start, demonstration) in starts {
        // The start time names a playback in its report; two playbacks of
        // one cell never share a millisecond here (each takes a fresh
        // simulated cell).
        let started_unix_ms = vtp_auth::now_unix_ms();
        let played = play(both.clone(), start, LampsName::Original).await?;
        services
            .fleet
            .report_playback(&cell.id, &lease, started_unix_ms, &played, false)
            .await?;
        demonstration_starts.push(Row::new(
            RowKind::Played(from),
            LampsName::Original,
            &played,
        ));
        let reader = cell.spool.read(&cell.id, demonstration as u64)?;
        let replayed = tokio::task::spawn_blocking(move || {
            evaluate_replay(
                &reader,
                start,
                &EvaluationConfig::lockstep(scenario::GOAL, Lamps::original(), PLAYBACK_SEED),
            )
        })
        .await??;
        demonstration_starts.push(Row::new(
            RowKind::Replayed {
                from,
                demonstration,
            },
            LampsName::Original,
            &replayed,
        ));
        play_bar.inc(2);
        play_bar.set_message("from the demonstrations' starts");
    }
    play_bar.set_message("from starts across the demonstrations' range");
    let spread_runs: Vec<(StartPose, EvaluationConfig)> = spread
        .iter()
        .map(|(start, _)| (*start, playback_config(LampsName::Original)))
        .collect();
    let mut spread_rows = Vec::new();
    let played_spread = play_all(both.clone(), spread_runs, &play_bar).await?;
    for ((_, inside), (started_unix_ms, played)) in spread.iter().zip(played_spread) {
        let played = played?;
        services
            .fleet
            .report_playback(&cell.id, &lease, started_unix_ms, &played, false)
            .await?;
        spread_rows.push(Row::new(
            RowKind::Spread { inside: *inside },
            LampsName::Original,
            &played,
        ));
    }
    play_bar.set_message("from starts it must refuse (trust)");
    let trust_runs: Vec<(StartPose, EvaluationConfig)> = trust
        .iter()
        .map(|start| (*start, playback_config(LampsName::Original)))
        .collect();
    let mut trust_rows = Vec::new();
    for (start, (_, played)) in trust
        .iter()
        .zip(play_all(both.clone(), trust_runs, &play_bar).await?)
    {
        let hand_at_home = start.hand_mm == scenario::HOME_HAND_MM;
        trust_rows.push(Row::new(
            RowKind::Trust { hand_at_home },
            LampsName::Original,
            &played?,
        ));
    }
    play_bar.set_message("under other lamps");
    let mut lighting = Vec::new();
    for trained in lighting_models {
        let model = Arc::new(trained.model.clone());
        let runs: Vec<(StartPose, EvaluationConfig)> = lamps
            .iter()
            .map(|lamps| (scenario::DEMONSTRATION_STARTS[0], playback_config(*lamps)))
            .collect();
        for (lamps, (_, played)) in lamps.iter().zip(play_all(model, runs, &play_bar).await?) {
            lighting.push(Row::new(
                RowKind::Lighting(trained.lighting),
                *lamps,
                &played?,
            ));
        }
    }
    play_bar.finish_with_message(format!("{total} playbacks"));
    drop(lease);
    Ok(PlaybackTables {
        demonstration_starts,
        spread: spread_rows,
        lighting,
        trust: trust_rows,
    })
}

/// What the fleet story produced.
struct FleetStory {
    /// Cell 2's demonstration's hand path.
    teaching_path: Vec<[f32; 2]>,
    /// The model retrained on it (push@2).
    retrained: TrainedModel,
    /// Its playback on cell 2 before the rollback.
    playback: Vec<Row>,
}

/// The fleet story: a new demonstration on cell 2, retraining, push@2 to
/// cell 2 as a canary, one playback there, then a rollback to `v1`.
async fn fleet_story(
    services: &mut Services,
    client: &TrainerClient,
    model_name: &ModelName,
    task: &TaskId,
    v1: &ModelVersion,
    data: &Path,
    progress: &Bars,
) -> Result<FleetStory> {
    let story_bar = progress.spinner("fleet story");
    story_bar.set_message("teaching a demonstration on cell-2");
    let cell2 = services.cells[1].id.clone();
    let teaching_path = {
        let (spool, cell, task) = (services.cells[1].spool.clone(), cell2.clone(), task.clone());
        tokio::task::spawn_blocking(move || {
            teach_one(&spool, &cell, &task, &CELL2_DEMONSTRATION, 3)
        })
        .await??
        .hand_path
    };
    wait_for_demonstrations(services.trainer.store(), &cell2, task, 1, |_| {}).await?;
    story_bar.set_message("retraining on cell-2's demonstration");
    let mut spec = JobSpec::paper(cell2.clone(), task.clone());
    spec.components = COMPONENTS;
    let mut retrained = train_with_bar(
        client,
        spec,
        "cell2-retrain",
        ModelRole::Retrained,
        data,
        progress,
    )
    .await?;
    let v2 = register(&mut services.fleet, model_name, task, &mut retrained).await?;
    story_bar.set_message(format!("{v2} to cell-2 as a canary"));
    services
        .fleet
        .rollout(
            "canary rollout of the retrained model to cell-2 only",
            &v2,
            std::slice::from_ref(&cell2),
            RolloutStrategy::Canary {
                canary: cell2.clone(),
            },
        )
        .await?;
    let playback = {
        let lease = services.fleet.lease(&cell2)?;
        let started_unix_ms = vtp_auth::now_unix_ms();
        let played = play(
            lease.model.model.clone(),
            CELL2_DEMONSTRATION,
            LampsName::Original,
        )
        .await?;
        services
            .fleet
            .report_playback(&cell2, &lease, started_unix_ms, &played, false)
            .await?;
        vec![Row::new(
            RowKind::FleetStory {
                cell: cell2.clone(),
                version: lease.model.version.to_string(),
            },
            LampsName::Original,
            &played,
        )]
    };
    story_bar.set_message("rolling cell-2 back");
    services
        .fleet
        .rollback("rollback of cell-2 to its previous version", &cell2)
        .await?;
    story_bar.finish_with_message(format!("{v2} rolled back: cell-2 runs {v1} again"));
    Ok(FleetStory {
        teaching_path,
        retrained,
        playback,
    })
}

/// Registers a trained model as the next version of `name`.
async fn register(
    fleet: &mut fleet::Fleet,
    name: &ModelName,
    task: &TaskId,
    trained: &mut TrainedModel,
) -> Result<ModelVersion> {
    let version = fleet
        .register(
            name,
            task,
            &trained.file,
            trained.job,
            &trained.spec,
            &trained.episodes,
            trained.metrics.clone(),
        )
        .await?;
    trained.version = Some(version.to_string());
    Ok(version)
}

/// One demonstration taught by [`teach_one`].
pub(crate) struct Taught {
    /// The episode, complete in the spool.
    pub summary: EpisodeSummary,
    /// The hand's taught path, mm.
    pub hand_path: Vec<[f32; 2]>,
    /// When the episode was marked complete, ms since the Unix epoch:
    /// taken before the simulated cell is torn down and the episode read
    /// back, so a latency measured from it (the uploader streams the
    /// episode meanwhile) does not count that work.
    pub ended_unix_ms: u64,
}

/// Teaches one demonstration on a fresh simulated cell through the
/// product's teaching loop into `spool`, faster than real time.
pub(crate) fn teach_one(
    spool: &Spool,
    cell: &CellId,
    task: &TaskId,
    start: &StartPose,
    seed: u64,
) -> Result<Taught> {
    teach_one_at(spool, cell, task, start, seed, DriverClock::Lockstep)
}

/// The same at `clock`'s pace: `RealTime` records at a real cell's 30 Hz,
/// for a latency measured from the episode's end (faster than real time,
/// the recorder outruns the stream and the end finds a backlog no real
/// cell makes).
pub(crate) fn teach_one_at(
    spool: &Spool,
    cell: &CellId,
    task: &TaskId,
    start: &StartPose,
    seed: u64,
    clock: DriverClock,
) -> Result<Taught> {
    let (simulated, driver) = SimulatedCell::start_with_driver(
        &SimulatedCellConfig::nominal(start.block, start.hand_mm, seed),
        clock,
    )?;
    let operator = OperatorConfig {
        seed,
        ..OperatorConfig::default()
    };
    let mut teleop = simulated.scripted_operator(operator.clone(), scenario::GOAL_MM);
    let config = TeachConfig::scripted(cell.clone(), task.clone(), &operator);
    let summary = teach(
        &config,
        &mut simulated.camera(),
        &mut teleop,
        &driver,
        spool,
    );
    let ended_unix_ms = vtp_auth::now_unix_ms();
    driver.stop()?;
    let summary = summary?;
    let reader = spool.read(&summary.cell, summary.episode)?;
    let hand_path = reader
        .all_steps()?
        .iter()
        .map(|step| [step.hand_mm[0], step.hand_mm[1]])
        .collect();
    Ok(Taught {
        summary,
        hand_path,
        ended_unix_ms,
    })
}

/// Runs one training job over Zenoh, following its progress on `bar`,
/// and downloads its model into `DATA/models/NAME.vtpm`.
async fn train(
    client: &TrainerClient,
    spec: JobSpec,
    name: &str,
    role: ModelRole,
    data: &Path,
    bar: &Progress,
) -> Result<TrainedModel> {
    let lighting = Lighting::of(&spec.lighting);
    let job = client.submit(spec.clone(), fleet::OPERATOR).await?;
    let mut curve = Vec::new();
    let status = client
        .wait(job, |report| {
            bar.set_position((report.fraction * 1000.0) as u64);
            bar.set_message(report.phase.to_string());
            if let (Some(epoch), Some(residual)) = (report.epoch, report.residual) {
                curve.push((epoch, residual));
            }
        })
        .await?;
    let Some(result) = status.result else {
        bail!(
            "training job {} ({name}) ended {}: {}",
            job.0,
            status.state,
            status.error.unwrap_or_default()
        );
    };
    let file = data.join("models").join(format!("{name}.vtpm"));
    client.download(job, &file, |_, _| {}).await?;
    let model = Model::decode(&std::fs::read(&file)?)?;
    let metrics = TrainingMetrics::from(&result);
    Ok(TrainedModel {
        spec,
        metrics,
        version: None,
        name: name.into(),
        role,
        job: job.0,
        file,
        lighting,
        episodes: result.episodes,
        frames: result.frames,
        pca_seconds: result.pca_seconds,
        bpm_seconds: result.bpm_seconds,
        epochs: result.epochs,
        final_residual: result.final_residual,
        residual_curve: curve,
        model,
    })
}
