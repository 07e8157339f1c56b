//! `vtp demo`: the teach-train-playback loop on simulated cells, through
//! the same services and paths as separate machines would use, reproducing
//! the paper's experiments side by side with its numbers.
//!
//! Embedded layout: one Zenoh router session (the back-end) running the
//! trainer service (`vtp_trainer::service`, as `vtp trainer` does), and two
//! simulated cells, each with its own Zenoh session and uploader (as `vtp
//! edge` does), its controller simulator on UDP and its camera. Teaching
//! goes through the product's teaching loop and spool; models come back
//! from the trainer over Zenoh; playback runs the product's 30 Hz loop on
//! fresh simulated cells (`vtp_edge::evaluation`, as `vtp eval` does).
//!
//! The registry service runs on the back-end's session too (as `vtp
//! registry` does) and each cell runs a deployment agent (as `vtp edge
//! --registry-key` does): the model of both demonstrations becomes push@1
//! in the registry, a canary rollout puts it on cell 1 then cell 2, and
//! cell 1's playbacks run the model its agent activated. Then the fleet
//! story: a demonstration on cell 2, a retraining job, push@2 rolled out to
//! cell 2 as a canary, played there, and rolled back; the history shows
//! every step and who asked ([`fleet`]).

mod figure4;
mod fleet;
mod report;

use anyhow::{Context, Result, bail};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use vtp_bus::{BusConfig, free_loopback_endpoint};
use vtp_edge::evaluation::{
    Evaluation, EvaluationConfig, StartPose, evaluate_model, evaluate_replay,
};
use vtp_edge::playback::StopCause;
use vtp_edge::robot::{DriverConfig, RobotDriver};
use vtp_edge::scenario::{self, paper, targets as accuracy};
use vtp_edge::simulated::{SimulatedCell, SimulatedCellConfig};
use vtp_edge::spool::Spool;
use vtp_edge::teach::{TeachConfig, teach};
use vtp_edge::uploader::{Uploader, UploaderConfig};
use vtp_proto::ids::{CellId, TaskId};
use vtp_proto::jobs::JobSpec;
use vtp_proto::keys::Keys;
use vtp_proto::registry::{RolloutStrategy, TrainingMetrics};
use vtp_proto::{ImageSize, LightingMeasure, Model};
use vtp_sim::camera::CameraConfig;
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_trainer::client::TrainerClient;
use vtp_trainer::scheduler::SchedulerConfig;
use vtp_trainer::service::{Trainer, TrainerConfig};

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

/// A model trained by a job of the trainer.
#[derive(Clone, Debug, Serialize)]
struct TrainedModel {
    name: String,
    job: u64,
    file: PathBuf,
    lighting: String,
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

#[derive(Serialize)]
struct Row {
    label: String,
    lamps: String,
    inside: Option<bool>,
    #[serde(flatten)]
    result: EvaluationSummary,
}

#[derive(Clone, Serialize)]
struct EvaluationSummary {
    start: [f32; 3],
    /// Where the hand started, mm.
    hand_start_mm: [f32; 2],
    terminated: bool,
    /// Why it stopped, in its stable serialised form (`kind` + numbers).
    cause: StopCause,
    /// The same in words.
    cause_text: String,
    /// Eq. 3 ended it with the part more than 2 mm or 3 deg off.
    false_success: bool,
    /// A stop of a playback that had placed the part.
    false_stop: bool,
    /// Not ended by eq. 3, and stopped within 3 s of its closest view.
    stopped_promptly: bool,
    /// Seconds from the closest view to a goal view to the end.
    seconds_after_closest: f64,
    /// How far the block ended past the goal, mm.
    past_goal_mm: f32,
    positional_error_mm: f32,
    orientational_error_deg: f32,
    steps: u64,
    hand_path_mm: Vec<[f32; 2]>,
    compute_ms_median: f64,
    compute_ms_p99: f64,
    /// See `PlaybackOutcome::compute_ms_histogram`.
    compute_ms_histogram: Vec<u32>,
}

impl From<&Evaluation> for EvaluationSummary {
    fn from(e: &Evaluation) -> Self {
        EvaluationSummary {
            start: [
                e.start.block.x_mm,
                e.start.block.y_mm,
                e.start.block.theta_rad.to_degrees(),
            ],
            hand_start_mm: e.start.hand_mm,
            terminated: e.terminated,
            cause: e.cause.clone(),
            cause_text: e.cause.to_string(),
            false_success: e.false_success(),
            false_stop: e.false_stop(),
            stopped_promptly: e.stopped_promptly(),
            seconds_after_closest: e.after_closest_s(),
            past_goal_mm: e.past_goal_mm,
            positional_error_mm: e.positional_error_mm,
            orientational_error_deg: e.orientational_error_deg,
            steps: e.steps,
            hand_path_mm: e.outcome.hand_path_mm.clone(),
            compute_ms_median: e.outcome.compute_ms_median,
            compute_ms_p99: e.outcome.compute_ms_p99,
            compute_ms_histogram: e.outcome.compute_ms_histogram.clone(),
        }
    }
}

#[derive(Serialize)]
struct Target {
    what: String,
    target: String,
    ours: String,
    met: bool,
    /// For a target not met: how the playbacks it counts ended, tallied
    /// by stop cause, so the reason is in the summary, not only in a note.
    why_not: Option<String>,
}

/// "novelty stop x3, time limit x1": how `rows` ended, by stop cause.
fn stop_causes(rows: &[&Row]) -> String {
    let mut tally: Vec<(String, usize)> = Vec::new();
    for row in rows {
        let cause = if row.result.terminated {
            format!(
                "terminated {:.1} mm from the goal",
                row.result.positional_error_mm
            )
        } else {
            format!("stopped: {}", row.result.cause.name())
        };
        match tally.iter_mut().find(|(known, _)| *known == cause) {
            Some((_, count)) => *count += 1,
            None => tally.push((cause, 1)),
        }
    }
    tally
        .iter()
        .map(|(cause, count)| format!("{cause} x{count}"))
        .collect::<Vec<_>>()
        .join(", ")
}

#[derive(Serialize)]
struct Summary {
    seconds: f64,
    models: Vec<TrainedModel>,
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
    /// Teaching hand paths, for Fig. 12.
    teaching_paths: Vec<Vec<[f32; 2]>>,
    targets: Vec<Target>,
    report: PathBuf,
    ingest: serde_json::Value,
    /// Registry, rollouts, rollback and history.
    fleet: fleet::FleetSummary,
    /// The cell-2 playback of push@2 before it was rolled back.
    fleet_playback: Vec<Row>,
}

fn bar_style() -> ProgressStyle {
    ProgressStyle::with_template("{prefix:>12} [{bar:30}] {percent:>3}% {msg}")
        .expect("a valid template")
}

pub fn run(args: &DemoArgs) -> Result<()> {
    let runtime = crate::service_cmd::runtime()?;
    let summary = runtime.block_on(demo(args))?;
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print_tables(&summary);
    }
    Ok(())
}

async fn demo(args: &DemoArgs) -> Result<Summary> {
    let started = Instant::now();
    let progress = if args.json {
        MultiProgress::with_draw_target(indicatif::ProgressDrawTarget::hidden())
    } else {
        MultiProgress::new()
    };
    if args.data.exists() {
        // A demo run starts from nothing; say so rather than mix runs.
        std::fs::remove_dir_all(&args.data)
            .with_context(|| format!("cannot clear {}", args.data.display()))?;
    }
    std::fs::create_dir_all(args.data.join("models"))?;
    let keys = Keys::new("vtp-demo".parse()?);
    let endpoint = free_loopback_endpoint()?;
    let router =
        vtp_bus::open(&BusConfig::router(&endpoint).with_namespace(keys.namespace().clone()))
            .await?;
    let shutdown = CancellationToken::new();
    let trainer = Trainer::start(
        &TrainerConfig {
            data: args.data.join("trainer"),
            keys: keys.clone(),
            scheduler: SchedulerConfig::default(),
            auto_train: Vec::new(),
            publish: false,
        },
        router.clone(),
        shutdown.clone(),
    )
    .await?;
    let cells: Vec<CellId> = vec!["cell-1".parse()?, "cell-2".parse()?];
    let mut uploaders = Vec::new();
    let mut spools = Vec::new();
    for cell in &cells {
        let session =
            vtp_bus::open(&BusConfig::client(&endpoint).with_namespace(keys.namespace().clone()))
                .await?;
        let spool = Spool::open(args.data.join(format!("spool-{cell}")))?;
        uploaders.push(Uploader::start(
            UploaderConfig {
                cell: cell.clone(),
                spool: spool.clone(),
                keys: keys.clone(),
            },
            session.clone(),
        )?);
        spools.push((spool, session));
    }
    let task: TaskId = "push".parse()?;
    let cell_sessions: Vec<(CellId, zenoh::Session)> = cells
        .iter()
        .cloned()
        .zip(spools.iter().map(|(_, session)| session.clone()))
        .collect();
    let mut fleet = fleet::Fleet::start(
        &args.data,
        &keys,
        router.clone(),
        &cell_sessions,
        ImageSize::VGA,
        shutdown.clone(),
    )
    .await?;

    // Teach two demonstrations on cell 1 (Fig. 5).
    let teach_bar = progress.add(ProgressBar::new(2).with_prefix("teaching"));
    teach_bar.set_style(bar_style());
    let mut teaching_paths = Vec::new();
    for (index, demonstration) in scenario::DEMONSTRATION_STARTS.iter().enumerate() {
        teach_bar.set_message(format!("demonstration {}", index + 1));
        let spool = spools[0].0.clone();
        let cell = cells[0].clone();
        let task = task.clone();
        let demonstration = *demonstration;
        let path = tokio::task::spawn_blocking(move || {
            teach_one(&spool, &cell, &task, &demonstration, index as u64 + 1)
        })
        .await??;
        teaching_paths.push(path);
        teach_bar.inc(1);
    }
    teach_bar.finish_with_message("2 demonstrations recorded");

    // They stream to the trainer.
    let stream_bar = progress.add(ProgressBar::new_spinner().with_prefix("streaming"));
    stream_bar.enable_steady_tick(Duration::from_millis(100));
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let complete = trainer.store().complete_episodes(&cells[0], &task).await?;
        stream_bar.set_message(format!("{} of 2 complete at the trainer", complete.len()));
        if complete.len() == 2 {
            break;
        }
        if Instant::now() > deadline {
            bail!("the demonstrations did not reach the trainer within 60 s");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    stream_bar.finish_with_message("both demonstrations stored at the trainer");

    // Train over Zenoh: the model of both demonstrations, and the lighting
    // models of demonstration 1 (Table I).
    let client = TrainerClient::new(spools[0].1.clone(), keys.clone());
    // The paper's N in both runs: eq. 2's dE_S is an RMS over the N
    // components, larger over fewer (the leading ones carry the most), so
    // with N = 20 the paper's T_S was out of reach in darker light.
    let components = 50;
    let gammas = vec![0.8, 0.9, 1.1, 1.2];
    let plans: Vec<(&str, Option<Vec<u64>>, LightingMeasure)> = vec![
        ("both-demos", None, LightingMeasure::None),
        ("demo1-none", Some(vec![0]), LightingMeasure::None),
        ("demo1-normalize", Some(vec![0]), LightingMeasure::Normalize),
        (
            "demo1-diversify",
            Some(vec![0]),
            LightingMeasure::Diversify { gammas },
        ),
    ];
    let mut models = Vec::new();
    for (name, episodes, lighting) in plans {
        let mut spec = JobSpec::paper(cells[0].clone(), task.clone());
        spec.episodes = episodes;
        spec.lighting = lighting.clone();
        spec.components = components;
        let bar = progress.add(ProgressBar::new(1000).with_prefix(name.to_owned()));
        bar.set_style(bar_style());
        let trained = train(&client, spec, name, &args.data, &bar).await?;
        bar.finish_with_message(format!(
            "PCA {:.2} s, BPM {:.2} s, {} epochs",
            trained.pca_seconds, trained.bpm_seconds, trained.epochs
        ));
        models.push(trained);
    }

    // The model of both demonstrations becomes push@1 and goes to cell 1
    // as the canary, then to cell 2.
    let model_name: vtp_proto::ids::ModelName = "push".parse()?;
    let fleet_bar = progress.add(ProgressBar::new_spinner().with_prefix("fleet"));
    fleet_bar.enable_steady_tick(Duration::from_millis(100));
    fleet_bar.set_message("registering push@1");
    let v1 = register(&mut fleet, &model_name, &task, &mut models[0]).await?;
    fleet_bar.set_message(format!("canary rollout of {v1}: cell-1, then cell-2"));
    fleet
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

    // Playback (Fig. 6, 7, 8) and conventional replay from the same starts.
    let goal = scenario::GOAL;
    let demo_episodes: Vec<_> = (0..2)
        .map(|e| spools[0].0.read(&cells[0], e))
        .collect::<Result<_, _>>()?;
    let midpoint = scenario::DEMONSTRATIONS_MIDPOINT;
    let mut starts: Vec<(String, StartPose, usize)> = scenario::DEMONSTRATION_STARTS
        .iter()
        .enumerate()
        .map(|(i, d)| (format!("demonstration {} start", i + 1), *d, i))
        .collect();
    starts.push(("midpoint".into(), midpoint, 0));
    let spread = scenario::spread_starts(args.quick);
    let trust = scenario::trust_starts(
        scenario::TRUST_SEED,
        if args.quick {
            scenario::TRUST_STARTS_QUICK
        } else {
            scenario::TRUST_STARTS
        },
    );
    let total = starts.len() * 2 + spread.len() + 6 + trust.len();
    let play_bar = progress.add(ProgressBar::new(total as u64).with_prefix("playback"));
    play_bar.set_style(bar_style());
    // Cell 1 plays what its agent activated, held for the whole series.
    let cell1_lease = fleet.lease(&cells[0])?;
    let both = cell1_lease.model.model.clone();
    let original = Lamps::original();
    let darker = Lamps::darker();
    let evaluate = |model: Arc<Model>, start: StartPose, lamps: Lamps, seed: u64| {
        tokio::task::spawn_blocking(move || {
            evaluate_model(
                &model,
                start,
                &EvaluationConfig::lockstep(goal, lamps, seed),
            )
        })
    };
    let mut demonstration_starts = Vec::new();
    for (label, start, episode) in &starts {
        let played = evaluate(both.clone(), *start, original, 99).await??;
        demonstration_starts.push(Row {
            label: format!("{label}, vtp"),
            lamps: "original".into(),
            inside: Some(true),
            result: (&played).into(),
        });
        let reader = spools[0].0.read(&cells[0], *episode as u64)?;
        let start = *start;
        let replayed = tokio::task::spawn_blocking(move || {
            evaluate_replay(
                &reader,
                start,
                &EvaluationConfig::lockstep(goal, original, 99),
            )
        })
        .await??;
        demonstration_starts.push(Row {
            label: format!(
                "{label}, conventional (replay of demonstration {})",
                episode + 1
            ),
            lamps: "original".into(),
            inside: Some(true),
            result: (&replayed).into(),
        });
        play_bar.inc(2);
    }
    drop(demo_episodes);
    let mut spread_rows = Vec::new();
    for (start, inside) in spread {
        let played = evaluate(both.clone(), start, original, 99).await??;
        spread_rows.push(Row {
            label: if inside { "inside" } else { "outside" }.into(),
            lamps: "original".into(),
            inside: Some(inside),
            result: (&played).into(),
        });
        play_bar.inc(1);
    }
    let mut trust_rows = Vec::new();
    for start in trust {
        let played = evaluate(both.clone(), start, original, 99).await??;
        trust_rows.push(Row {
            label: if start.hand_mm == scenario::HOME_HAND_MM {
                "trust, hand at home"
            } else {
                "trust, hand behind the block"
            }
            .into(),
            lamps: "original".into(),
            inside: None,
            result: (&played).into(),
        });
        play_bar.inc(1);
    }
    let mut lighting = Vec::new();
    for trained in &models[1..] {
        for (lamps_name, lamps) in [("original", original), ("darker", darker)] {
            let played = evaluate(
                Arc::new(trained.model.clone()),
                scenario::DEMONSTRATION_STARTS[0],
                lamps,
                99,
            )
            .await??;
            lighting.push(Row {
                label: trained.lighting.clone(),
                lamps: lamps_name.into(),
                inside: None,
                result: (&played).into(),
            });
            play_bar.inc(1);
        }
    }
    play_bar.finish_with_message("done");
    drop(cell1_lease);

    // The fleet story: a new demonstration on cell 2, retraining, push@2 to
    // cell 2 as a canary, one playback there, then a rollback.
    let story_bar = progress.add(ProgressBar::new_spinner().with_prefix("fleet story"));
    story_bar.enable_steady_tick(Duration::from_millis(100));
    story_bar.set_message("teaching a demonstration on cell-2");
    let cell2_demonstration = CELL2_DEMONSTRATION;
    {
        let spool = spools[1].0.clone();
        let cell = cells[1].clone();
        let task = task.clone();
        let path = tokio::task::spawn_blocking(move || {
            teach_one(&spool, &cell, &task, &cell2_demonstration, 3)
        })
        .await??;
        teaching_paths.push(path);
    }
    let deadline = Instant::now() + Duration::from_secs(60);
    while trainer
        .store()
        .complete_episodes(&cells[1], &task)
        .await?
        .is_empty()
    {
        if Instant::now() > deadline {
            bail!("cell-2's demonstration did not reach the trainer within 60 s");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    story_bar.set_message("retraining on cell-2's demonstration");
    let mut spec = JobSpec::paper(cells[1].clone(), task.clone());
    spec.components = components;
    let retrain_bar = progress.add(ProgressBar::new(1000).with_prefix("cell2-retrain"));
    retrain_bar.set_style(bar_style());
    let mut retrained = train(&client, spec, "cell2-retrain", &args.data, &retrain_bar).await?;
    retrain_bar.finish_with_message(format!(
        "PCA {:.2} s, BPM {:.2} s, {} epochs",
        retrained.pca_seconds, retrained.bpm_seconds, retrained.epochs
    ));
    let v2 = register(&mut fleet, &model_name, &task, &mut retrained).await?;
    story_bar.set_message(format!("{v2} to cell-2 as a canary"));
    fleet
        .rollout(
            "canary rollout of the retrained model to cell-2 only",
            &v2,
            &cells[1..],
            RolloutStrategy::Canary {
                canary: cells[1].clone(),
            },
        )
        .await?;
    let mut fleet_playback = Vec::new();
    {
        let lease = fleet.lease(&cells[1])?;
        let played =
            evaluate(lease.model.model.clone(), cell2_demonstration, original, 99).await??;
        fleet_playback.push(Row {
            label: format!(
                "cell-2, {} from its demonstration's start",
                lease.model.version
            ),
            lamps: "original".into(),
            inside: Some(true),
            result: (&played).into(),
        });
    }
    story_bar.set_message("rolling cell-2 back");
    fleet
        .rollback("rollback of cell-2 to its previous version", &cells[1])
        .await?;
    story_bar.finish_with_message(format!("{v2} rolled back: cell-2 runs {v1} again"));
    models.push(retrained);

    let ingest = trainer.ingest_stats();
    let ingest = serde_json::json!({
        "records_committed": ingest.records_committed.load(std::sync::atomic::Ordering::Relaxed),
        "records_backfilled": ingest.backfilled.load(std::sync::atomic::Ordering::Relaxed),
        "duplicates_dropped": ingest.duplicates.load(std::sync::atomic::Ordering::Relaxed),
    });
    let fleet = fleet.finish(&shutdown).await?;
    for uploader in uploaders {
        tokio::task::spawn_blocking(move || uploader.stop()).await??;
    }
    trainer.stopped().await?;
    for (_, session) in spools {
        let _ = session.close().await;
    }
    let _ = router.close().await;

    let targets = targets(
        &demonstration_starts,
        &spread_rows,
        &lighting,
        &trust_rows,
        &fleet_playback,
    );
    let mut summary = Summary {
        seconds: 0.0,
        models,
        demonstration_starts,
        spread: spread_rows,
        lighting,
        trust: trust_rows,
        teaching_paths,
        targets,
        report: args.report.join("index.html"),
        ingest,
        fleet,
        fleet_playback,
    };
    report::write(&args.report, &summary).context("writing the report")?;
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(summary)
}

/// Registers a trained model as the next version of `name`.
async fn register(
    fleet: &mut fleet::Fleet,
    name: &vtp_proto::ids::ModelName,
    task: &TaskId,
    trained: &mut TrainedModel,
) -> Result<vtp_proto::registry::ModelVersion> {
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

/// Teaches one demonstration on a fresh simulated cell through the
/// product's teaching loop into `spool`; returns the taught hand path.
fn teach_one(
    spool: &Spool,
    cell: &CellId,
    task: &TaskId,
    start: &StartPose,
    seed: u64,
) -> Result<Vec<[f32; 2]>> {
    let simulated = SimulatedCell::start(&SimulatedCellConfig {
        block: start.block,
        hand_mm: start.hand_mm,
        lamps: Lamps::original(),
        camera: CameraConfig {
            seed,
            ..CameraConfig::default()
        },
        variation: None,
    })?;
    let driver = RobotDriver::connect(
        simulated.controller_address(),
        DriverConfig {
            real_time: false,
            ..DriverConfig::default()
        },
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
    driver.stop()?;
    let summary = summary?;
    let reader = spool.read(&summary.cell, summary.episode)?;
    (0..reader.steps())
        .map(|s| {
            Ok(reader
                .step(s)
                .map(|step| [step.hand_mm[0], step.hand_mm[1]])?)
        })
        .collect()
}

async fn train(
    client: &TrainerClient,
    spec: JobSpec,
    name: &str,
    data: &Path,
    bar: &ProgressBar,
) -> Result<TrainedModel> {
    let lighting = match &spec.lighting {
        LightingMeasure::None => "none",
        LightingMeasure::Normalize => "normalization",
        LightingMeasure::Diversify { .. } => "diversification",
    }
    .to_owned();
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

fn targets(
    demonstration_starts: &[Row],
    spread: &[Row],
    lighting: &[Row],
    trust: &[Row],
    fleet_playback: &[Row],
) -> Vec<Target> {
    let mut targets = Vec::new();
    let ours: Vec<&Row> = demonstration_starts
        .iter()
        .filter(|r| r.label.ends_with("vtp") && r.label.starts_with("demonstration"))
        .collect();
    let worst = ours
        .iter()
        .map(|r| r.result.positional_error_mm)
        .fold(0.0f32, f32::max);
    let all_terminated = ours.iter().all(|r| r.result.terminated);
    targets.push(Target {
        what: "from the demonstrations' starts".into(),
        target: format!("terminated, <= {} mm", accuracy::DEMONSTRATION_STARTS_MM),
        ours: format!(
            "{} mm, {}",
            ours.iter()
                .map(|r| format!("{:.2}", r.result.positional_error_mm))
                .collect::<Vec<_>>()
                .join(" and "),
            if all_terminated {
                "terminated"
            } else {
                "not all terminated"
            }
        ),
        met: all_terminated && worst <= accuracy::DEMONSTRATION_STARTS_MM,
        why_not: Some(stop_causes(&ours)),
    });
    let inside: Vec<&Row> = spread.iter().filter(|r| r.inside == Some(true)).collect();
    let good = inside
        .iter()
        .filter(|r| r.result.terminated && r.result.positional_error_mm <= accuracy::INSIDE_MM)
        .count();
    let share = good as f64 / inside.len().max(1) as f64;
    targets.push(Target {
        what: "starts inside the demonstrations' range".into(),
        target: format!(
            ">= {:.0} % terminated within {} mm",
            accuracy::INSIDE_SHARE * 100.0,
            accuracy::INSIDE_MM
        ),
        ours: format!("{good} of {} ({:.0} %)", inside.len(), share * 100.0),
        met: !inside.is_empty() && share >= accuracy::INSIDE_SHARE,
        why_not: Some(stop_causes(&inside)),
    });
    for measure in ["normalization", "diversification"] {
        if let Some(row) = lighting
            .iter()
            .find(|r| r.label == measure && r.lamps == "darker")
        {
            targets.push(Target {
                what: format!("darker light, {measure}"),
                target: format!("terminated, <= {} mm", accuracy::DARKER_MM),
                ours: format!(
                    "{:.2} mm, {}",
                    row.result.positional_error_mm,
                    if row.result.terminated {
                        "terminated"
                    } else {
                        "not terminated"
                    }
                ),
                met: row.result.terminated && row.result.positional_error_mm <= accuracy::DARKER_MM,
                why_not: Some(stop_causes(&[row])),
            });
        }
    }
    if let Some(row) = lighting
        .iter()
        .find(|r| r.label == "none" && r.lamps == "darker")
    {
        targets.push(Target {
            what: "darker light, no measure (the paper: fails)".into(),
            target: "not terminated (the paper's failure reproduced)".into(),
            ours: if row.result.terminated {
                "terminated".into()
            } else {
                format!("not terminated ({})", row.result.cause_text)
            },
            met: !row.result.terminated,
            why_not: None,
        });
    }
    // Trust: every closed-loop playback of the run (not the open-loop
    // replays), Table I's failure without a measure included.
    let closed_loop: Vec<&Row> = demonstration_starts
        .iter()
        .filter(|r| r.label.ends_with("vtp"))
        .chain(spread)
        .chain(lighting)
        .chain(trust)
        .chain(fleet_playback)
        .collect();
    let false_successes: Vec<&Row> = closed_loop
        .iter()
        .copied()
        .filter(|r| r.result.false_success)
        .collect();
    targets.push(Target {
        what: format!(
            "false successes (eq. 3 ended > 2 mm or 3 deg off), over all {} playbacks",
            closed_loop.len()
        ),
        target: "0".into(),
        ours: false_successes.len().to_string(),
        met: false_successes.is_empty(),
        why_not: Some(
            false_successes
                .iter()
                .map(|r| {
                    format!(
                        "{} from {:.0},{:.0},{:.0}: {:.1} mm, {:.1} deg",
                        r.label,
                        r.result.start[0],
                        r.result.start[1],
                        r.result.start[2],
                        r.result.positional_error_mm,
                        r.result.orientational_error_deg
                    )
                })
                .collect::<Vec<_>>()
                .join("; "),
        ),
    });
    let failing: Vec<&Row> = closed_loop
        .iter()
        .copied()
        .filter(|r| !r.result.terminated)
        .collect();
    let late: Vec<&Row> = failing
        .iter()
        .copied()
        .filter(|r| !r.result.stopped_promptly)
        .collect();
    targets.push(Target {
        what: format!(
            "failing playbacks stopped within 3 s of their closest view ({} failed)",
            failing.len()
        ),
        target: "all, never by the time limit".into(),
        ours: format!("{} of {}", failing.len() - late.len(), failing.len()),
        met: late.is_empty(),
        why_not: Some(stop_causes(&late)),
    });
    let worst_past = failing
        .iter()
        .map(|r| r.result.past_goal_mm)
        .fold(f32::NEG_INFINITY, f32::max);
    targets.push(Target {
        what: "failing playbacks: the block pushed past the goal before the stop".into(),
        target: "<= 5 mm".into(),
        ours: if failing.is_empty() {
            "no failing playback".into()
        } else {
            format!("at most {worst_past:.1} mm")
        },
        met: failing.is_empty() || worst_past <= 5.0,
        why_not: Some(stop_causes(
            &failing
                .iter()
                .copied()
                .filter(|r| r.result.past_goal_mm > 5.0)
                .collect::<Vec<_>>(),
        )),
    });
    let false_stops = closed_loop.iter().filter(|r| r.result.false_stop).count();
    targets.push(Target {
        what: "false stops (a stop of a playback that had placed the part)".into(),
        target: "0".into(),
        ours: false_stops.to_string(),
        met: false_stops == 0,
        why_not: None,
    });
    // A met target needs no reason.
    for target in &mut targets {
        if target.met {
            target.why_not = None;
        }
    }
    targets
}

fn print_rows(rows: &[Row]) {
    println!(
        "  {:<58} {:<9} {:<16} {:>9} {:>8} {:>6}",
        "start", "lamps", "terminated", "error mm", "err deg", "steps"
    );
    for row in rows {
        let ended = if row.result.false_success {
            "FALSE SUCCESS"
        } else if row.result.terminated {
            "yes"
        } else {
            row.result.cause.name()
        };
        println!(
            "  {:<58} {:<9} {:<16} {:>9.2} {:>8.1} {:>6}",
            format!(
                "{} ({:.0}, {:.0}, {:.0})",
                row.label, row.result.start[0], row.result.start[1], row.result.start[2]
            ),
            row.lamps,
            ended,
            row.result.positional_error_mm,
            row.result.orientational_error_deg,
            row.result.steps
        );
    }
}

fn print_tables(summary: &Summary) {
    println!(
        "\nFig. 6-7: from the demonstrations' starts and their midpoint (paper: {} and {} mm; conventional {} mm)",
        paper::ERROR_DEMONSTRATION_STARTS_MM[0],
        paper::ERROR_DEMONSTRATION_STARTS_MM[1],
        paper::CONVENTIONAL_MM
    );
    print_rows(&summary.demonstration_starts);
    println!("\nFig. 8: a spread of starts");
    print_rows(&summary.spread);
    println!(
        "\nTable I: demonstration 1 only (paper, darker: none not terminated, normalization {} mm, diversification {} mm)",
        paper::NORMALIZE_DARKER_MM,
        paper::DIVERSIFY_DARKER_MM
    );
    print_rows(&summary.lighting);
    println!(
        "\ntrust: {} seeded starts, blocks in x 255-275, y -20-50 mm, turned up to +-10 deg, half with the hand at home (200, 10)",
        summary.trust.len()
    );
    print_rows(&summary.trust);
    if let Some(model) = summary.models.first() {
        if let Some(calibration) = &model.model.calibration {
            println!(
                "\neq. 3 calibrated from the demonstrations (Fig. 4): T_S = {:.0}, T_P = {:.2} mm (paper: 400, 1.5 by hand); noise floor {:.1}; ends {} ticks after the closest view",
                model.model.termination.score_threshold,
                model.model.termination.position_threshold_mm,
                calibration.noise_floor,
                calibration.settle_ticks
            );
        }
    }
    println!(
        "\noffline timings (paper: PCA {} s, BPM {} s on a 2009 Core 2 Quad)",
        paper::PCA_SECONDS,
        paper::BPM_SECONDS
    );
    for model in &summary.models {
        println!(
            "  {:<16} {:>4} frames  PCA {:>6.2} s  BPM {:>6.2} s ({} epochs)  {}",
            model.name,
            model.frames,
            model.pca_seconds,
            model.bpm_seconds,
            model.epochs,
            model.file.display()
        );
    }
    println!(
        "\nfleet (registry key {}...; every cell runs only what it signed)",
        &summary.fleet.registry_key[..16]
    );
    for step in &summary.fleet.steps {
        println!(
            "  {:<62} {:<8} {:<10} by {:<18} {:>5.2} s",
            step.what, step.version, step.outcome, step.asked_by, step.seconds
        );
    }
    print_rows(&summary.fleet_playback);
    println!("  history (what ran where, who asked):");
    for row in &summary.fleet.history {
        println!(
            "    {:<8} {:<8} rollout {:<3} {:<10} asked by {}",
            row.cell, row.version, row.rollout, row.state, row.requested_by
        );
    }
    println!("\ntargets");
    for target in &summary.targets {
        println!(
            "  [{}] {}: {} (target {})",
            if target.met { "met" } else { "NOT MET" },
            target.what,
            target.ours,
            target.target
        );
        if let Some(why) = &target.why_not {
            println!("      how those playbacks ended: {why}");
        }
    }
    println!(
        "\nreport: {} ({:.0} s in all)",
        summary.report.display(),
        summary.seconds
    );
}
