//! `vtp bench`: the figures of the foundation issue, measured on generated
//! teaching data, optionally beside the Python peers in the same run.
//!
//! Data: `vtp_trainer::synthetic` renders the paper's shape of teaching
//! data, two pushing demonstrations (336 + 481 = 817 frames, 640 x 480
//! grey) of a bright block, a dark hand and arm over a textured table, with
//! +-2 gray levels of noise per frame, seeded and deterministic.
//!
//! Figures:
//! - PCA fit (N = 50) of the 817 raw frames: median wall time of `repeat`
//!   fits and the process's peak RSS during them (frames included);
//! - BPM: the model is fitted with gray-level normalization; its
//!   817-sample 52-50-2 problem is trained `repeat` times (median time);
//! - per-frame playback compute: `Policy::step` (normalization, projection,
//!   MLP, termination and novelty) over the 817 frames in turn, one call
//!   path, int8 and f32 component storage.

mod coverage;
mod fleet;
mod ingest;
mod loop_bench;
mod peer;
mod report;
mod retrain;
mod rollout;

use crate::process;
use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use report::{BenchReport, BpmSettings, Data, Int8Error, Machine, Playback, SimTiming, StepTiming};
use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use vtp_policy::lighting;
use vtp_policy::{ComponentPrecision, Policy, Projector};
use vtp_proto::{ImageSize, LightingMeasure};
use vtp_trainer::bpm;
use vtp_trainer::fit::{self, Demonstration, FitConfig};
use vtp_trainer::synthetic;

/// Issue targets, printed beside the measurements (the speed issue's:
/// the playback step with every model feature of today, PCA at this
/// machine's f32 limit).
pub(crate) const PCA_TARGET_S: f64 = 0.65;
const PCA_PEER_RATIO_TARGET: f64 = 3.0;
pub(crate) const PCA_PEAK_TARGET_BYTES: u64 = 1_500_000_000;
pub(crate) const FRAME_MEDIAN_TARGET_MS: f64 = 0.3;
pub(crate) const FRAME_P99_TARGET_MS: f64 = 0.6;
pub(crate) const BPM_TARGET_S: f64 = 0.5;
pub(crate) const RENDER_TARGET_MS: f64 = 5.0;

/// Steps timed at the loop's 30 Hz pace (10 s of the bench's time).
const PACED_STEPS: usize = 300;

/// `vtp bench`: the policy math by default, or one service benchmark.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct BenchCommand {
    #[command(subcommand)]
    target: Option<BenchTarget>,
    #[command(flatten)]
    policy: BenchArgs,
}

#[derive(clap::Subcommand)]
enum BenchTarget {
    /// Many simulated cells stream VGA demonstrations at 30 Hz into one
    /// trainer over Zenoh on loopback; counts records sent, committed,
    /// lost and duplicated, and the throughput.
    Ingest(ingest::IngestArgs),
    /// A registry and many cells' deployment agents over Zenoh on
    /// loopback: a model of the paper's size (33 MB) rolled out to every
    /// cell (time until all passed their health check), then one cell
    /// rolled back to the model it holds on disk.
    Rollout(rollout::RolloutArgs),
    /// From the end of a demonstration on a cell to the model retrained on
    /// it running there, through the fleet's services on loopback (the
    /// trainer retrains and publishes by itself, a canary rollout with its
    /// health check), split into streaming, queue, fit, publication and
    /// rollout.
    Retrain(retrain::RetrainArgs),
    /// How held-out success grows with episodes on the simulated cell:
    /// corrections from failed playbacks against fresh demonstrations (the
    /// paper's remedy), beside conventional replay of the nearest
    /// demonstration; `--plot FILE.svg` draws the curves.
    Coverage(coverage::CoverageArgs),
}

/// Runs the benchmark asked for.
pub fn run_command(command: &BenchCommand) -> Result<()> {
    match &command.target {
        Some(BenchTarget::Ingest(args)) => ingest::run(args),
        Some(BenchTarget::Rollout(args)) => rollout::run(args),
        Some(BenchTarget::Retrain(args)) => retrain::run(args),
        Some(BenchTarget::Coverage(args)) => coverage::run(args),
        None => run(&command.policy),
    }
}

#[derive(clap::Args)]
pub struct BenchArgs {
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
    /// Directory of the Python peers (pca_peer.py, bpm_peer.py): run them on
    /// the same frames and training set in this run and report ratios.
    /// Needs python3 with numpy (and scikit-learn for BPM).
    #[arg(long, value_name = "DIR")]
    peer: Option<PathBuf>,
    /// Let the PCA peer also time scikit-learn's randomized PCA (~10 s).
    #[arg(long)]
    peer_sklearn: bool,
    /// Timing repetitions of PCA and BPM; the median is reported.
    #[arg(long, default_value_t = 3, value_name = "R", value_parser = at_least_one)]
    repeat: usize,
    /// Timed playback steps per component precision.
    #[arg(long, default_value_t = 2000, value_name = "STEPS", value_parser = at_least_one)]
    steps: usize,
    /// Small and fast (160 x 120 frames, N = 20, one repetition): checks
    /// that the benchmark runs, measures nothing worth quoting.
    #[arg(long)]
    quick: bool,
    /// Write the fitted benchmark model here (a file `vtp model` takes).
    #[arg(long, value_name = "MODEL.vtpm")]
    save_model: Option<PathBuf>,
    /// Seed of the generated data.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Also run the edge loop in real time on the simulated cell for this
    /// many seconds (issue target: 600) and report its period error,
    /// missed controller cycles and emergency-stop latency.
    #[arg(long, default_value_t = 0.0, value_name = "SECONDS")]
    loop_seconds: f64,
}

fn spinner(message: &str) -> ProgressBar {
    let bar = ProgressBar::new_spinner().with_message(message.to_owned());
    bar.enable_steady_tick(Duration::from_millis(100));
    bar
}

use vtp_edge::playback::percentile;

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    percentile(values, 0.5)
}

/// A count of at least one (a benchmark of nothing measures nothing).
fn at_least_one(text: &str) -> Result<usize, String> {
    match text.trim().parse::<usize>() {
        Ok(count) if count >= 1 => Ok(count),
        _ => Err(format!("{text:?} is not a count of at least 1")),
    }
}

pub fn run(args: &BenchArgs) -> Result<()> {
    let (image, components, repeat, steps) = if args.quick {
        (
            ImageSize {
                width: 160,
                height: 120,
            },
            20,
            1,
            args.steps.min(200),
        )
    } else {
        (ImageSize::VGA, 50, args.repeat.max(1), args.steps.max(1))
    };
    let d = image.pixels();

    let bar = spinner("rendering 817 teaching frames");
    let started = Instant::now();
    let demos = synthetic::demonstrations(image, &synthetic::paper_plans(), args.seed);
    let mut frames = Vec::with_capacity(817 * d);
    let mut lengths = Vec::new();
    let mut motion = Vec::new();
    for demo in demos {
        lengths.push(demo.frames.len());
        for frame in &demo.frames {
            frames.extend_from_slice(frame);
        }
        motion.push((demo.movements, demo.hand_mm));
    }
    let render_s = started.elapsed().as_secs_f64();
    let rows: Vec<&[u8]> = frames.chunks_exact(d).collect();
    let m = rows.len();
    bar.finish_and_clear();

    // PCA on the raw frames.
    let bar = spinner(&format!("PCA of {m} frames of {image}, N = {components}"));
    let peak_reset = process::reset_peak_rss();
    let mut pca_runs = Vec::new();
    let mut pca_timings = Vec::new();
    for _ in 0..repeat {
        let started = Instant::now();
        let fit = vtp_trainer::pca::fit(&rows, components)?;
        pca_runs.push(started.elapsed().as_secs_f64());
        pca_timings.push(fit.timings);
    }
    let pca_peak = process::peak_rss_bytes();
    let pca_fit_seconds = median(&mut pca_runs.clone());
    let typical = pca_timings
        .iter()
        .min_by(|a, b| {
            (a.total_s - pca_fit_seconds)
                .abs()
                .total_cmp(&(b.total_s - pca_fit_seconds).abs())
        })
        .copied()
        .unwrap_or_default();
    bar.finish_and_clear();

    // The model: fit with normalization, BPM with a progress bar.
    let mut demonstrations = Vec::new();
    let mut offset = 0;
    for (length, (movements, hand_mm)) in lengths.iter().zip(&motion) {
        demonstrations.push(Demonstration {
            frames: rows[offset..offset + length].to_vec(),
            movements: movements.clone(),
            hand_mm: hand_mm.clone(),
        });
        offset += length;
    }
    let config = FitConfig {
        components,
        lighting: LightingMeasure::Normalize,
        ..FitConfig::default()
    };
    let bar = ProgressBar::new(config.bpm.max_epochs as u64).with_style(
        ProgressStyle::with_template("BPM {bar:30} epoch {pos} {msg}").expect("valid template"),
    );
    let outcome = fit::fit_model(image, &demonstrations, &config, &mut |report| {
        bar.set_position(report.epoch as u64);
        bar.set_message(format!("residual {:.4}", report.residual));
        ControlFlow::Continue(())
    })?;
    bar.finish_and_clear();
    let mut bpm_runs = vec![outcome.bpm.seconds];
    for _ in 1..repeat {
        let again = bpm::train(&outcome.training_set, &config.bpm, &mut |_| {
            ControlFlow::Continue(())
        })?;
        bpm_runs.push(again.seconds);
    }
    let bpm_seconds = median(&mut bpm_runs.clone());
    let model = outcome.model;
    if let Some(path) = &args.save_model {
        vtp_files::write_atomically(path, &model.encode(), vtp_files::Access::Shared)?;
    }

    // Playback steps, both storages, and what int8 changes.
    let bar = spinner("timing playback steps");
    let mut int8_policy = Policy::new(&model, ComponentPrecision::Int8)?;
    let mut f32_policy = Policy::new(&model, ComponentPrecision::F32)?;
    let step_inputs: Vec<([f32; 2], [f32; 2])> = motion
        .iter()
        .flat_map(|(movements, hands)| {
            (0..movements.len())
                .map(move |t| (if t == 0 { [0.0, 0.0] } else { movements[t - 1] }, hands[t]))
        })
        .collect();
    // `pace`: each step after that much idle, as the 30 Hz loop calls it
    // (the helper thread has parked by then and is woken by the step);
    // without, back to back.
    let time_steps =
        |policy: &mut Policy, steps: usize, pace: Option<Duration>| -> Result<StepTiming> {
            let warmup = 50.min(steps);
            let mut times = Vec::with_capacity(steps);
            let mut residual_times = Vec::new();
            for call in 0..steps + warmup {
                let index = call % m;
                let (previous, hand) = step_inputs[index];
                if let Some(pace) = pace {
                    std::thread::sleep(pace);
                }
                let started = Instant::now();
                let step = policy.step(rows[index], previous, hand)?;
                let elapsed = started.elapsed().as_secs_f64() * 1e3;
                let measured_residual = step.termination.residual.is_some();
                std::hint::black_box(step);
                if call >= warmup {
                    times.push(elapsed);
                    if measured_residual {
                        residual_times.push(elapsed);
                    }
                }
            }
            times.sort_by(f64::total_cmp);
            residual_times.sort_by(f64::total_cmp);
            Ok(StepTiming {
                median_ms: percentile(&times, 0.5),
                p99_ms: percentile(&times, 0.99),
                max_ms: times.last().copied().unwrap_or(f64::NAN),
                steps: times.len(),
                residual_steps: residual_times.len(),
                two_cores: policy.two_cores(),
                residual_median_ms: if residual_times.is_empty() {
                    f64::NAN
                } else {
                    percentile(&residual_times, 0.5)
                },
            })
        };
    let playback = Playback {
        int8: time_steps(&mut int8_policy, steps, None)?,
        // A fresh policy, as each playback starts with: it times both
        // ways of stepping again, at the loop's pace.
        int8_paced: time_steps(
            &mut int8_policy.for_next_playback(&model),
            if args.quick { 20 } else { PACED_STEPS },
            Some(Duration::from_secs_f64(1.0 / 30.0)),
        )?,
        f32: time_steps(&mut f32_policy, steps, None)?,
    };
    let error = int8_error(
        &model,
        &rows,
        &step_inputs,
        &mut int8_policy,
        &mut f32_policy,
    )?;
    bar.finish_and_clear();

    let bar = spinner("timing the simulated cell");
    let simulator = sim_timing(if args.quick { 60 } else { 600 });
    bar.finish_and_clear();

    let loop_timing = if args.loop_seconds > 0.0 {
        let bar = ProgressBar::new(args.loop_seconds.ceil() as u64).with_style(
            ProgressStyle::with_template("real-time edge loop {bar:30} {pos}/{len} s")
                .expect("valid template"),
        );
        let result = loop_bench::run(&model, args.loop_seconds, &|elapsed| {
            bar.set_position(elapsed as u64)
        })?;
        bar.finish_and_clear();
        Some(result)
    } else {
        None
    };

    let peer = match &args.peer {
        Some(directory) => {
            let bar = spinner("running the Python peers on the same data");
            let standardised = bpm::standardise_set(&outcome.training_set);
            let result = peer::run(
                directory,
                &frames,
                m,
                image,
                &standardised.set,
                args.peer_sklearn,
            );
            bar.finish_and_clear();
            Some(result)
        }
        None => None,
    };

    let frame_median = playback.int8.median_ms;
    let frame_p99 = playback.int8.p99_ms;
    let mut targets = vec![
        (
            format!("sim frame render <= {RENDER_TARGET_MS} ms on one core"),
            simulator.render_ms_median <= RENDER_TARGET_MS,
        ),
        (
            format!("PCA fit <= {PCA_TARGET_S} s"),
            pca_fit_seconds <= PCA_TARGET_S,
        ),
        (
            format!(
                "PCA peak memory <= {:.1} GB",
                PCA_PEAK_TARGET_BYTES as f64 / 1e9
            ),
            pca_peak <= PCA_PEAK_TARGET_BYTES,
        ),
        (
            format!("frame median <= {FRAME_MEDIAN_TARGET_MS} ms"),
            frame_median <= FRAME_MEDIAN_TARGET_MS,
        ),
        (
            format!("frame p99 <= {FRAME_P99_TARGET_MS} ms"),
            frame_p99 <= FRAME_P99_TARGET_MS,
        ),
        (
            format!("BPM converged in <= {BPM_TARGET_S} s"),
            bpm_seconds <= BPM_TARGET_S
                && model.training.stop_reason == vtp_proto::StopReason::Converged,
        ),
    ];
    let (peer_figures, ratios) = match &peer {
        Some(Ok(peer)) => {
            let ratios = peer.ratios(pca_fit_seconds, frame_median, bpm_seconds);
            if let Some(Some(ratio)) = ratios.get("pca_speedup_vs_numpy_gram") {
                targets.push((
                    format!("PCA >= {PCA_PEER_RATIO_TARGET}x faster than numpy Gram peer"),
                    *ratio >= PCA_PEER_RATIO_TARGET,
                ));
            }
            (Some(peer.to_json()), Some(ratios))
        }
        Some(Err(error)) => (
            Some(serde_json::json!({ "skipped": format!("{error:#}") })),
            None,
        ),
        None => (None, None),
    };
    if let Some(timing) = &loop_timing {
        targets.push((
            "loop period error p99 <= 1 ms".to_owned(),
            timing.loop_period_error_ms_p99 <= 1.0,
        ));
        targets.push((
            "zero missed controller cycles".to_owned(),
            timing.missed_controller_cycles == 0,
        ));
        targets.push((
            "worst controller cycle lateness under half a cycle".to_owned(),
            timing.max_cycle_lateness_ms < timing.controller_cycle_ms / 2.0,
        ));
        targets.push((
            "e-stop latency <= one cycle".to_owned(),
            timing.estop_latency_ms_max <= timing.controller_cycle_ms,
        ));
    }
    let report = BenchReport {
        machine: Machine {
            cpu_kernels: vtp_policy::cpu::describe(),
            threads: rayon::current_num_threads(),
            quick: args.quick,
        },
        data: Data {
            frames: m,
            width: image.width,
            height: image.height,
            demonstrations: lengths,
            generator: "vtp_trainer::synthetic (block pushed by hand over textured table, +-2 gray noise)",
            seed: args.seed,
            render_seconds: render_s,
        },
        pca_fit_seconds,
        pca_fit_seconds_runs: pca_runs,
        pca_gram_seconds: typical.gram_s,
        pca_eigen_seconds: typical.eigen_s,
        pca_backproject_seconds: typical.backproject_s,
        pca_peak_rss_bytes: pca_peak,
        pca_peak_rss_covers: if peak_reset {
            "PCA fits (frames resident)"
        } else {
            "whole process"
        },
        components,
        frame_compute_ms_median: frame_median,
        frame_compute_ms_p99: frame_p99,
        frame_compute_path: "Policy::step: normalization LUT + int8 projection + MLP + termination + novelty, 2 threads",
        playback,
        int8_error: error,
        bpm_seconds,
        bpm_seconds_runs: bpm_runs,
        bpm_final_residual: model.training.final_residual,
        bpm_epochs: model.training.epochs,
        bpm_stop_reason: model.training.stop_reason.to_string(),
        sim_render_ms_median: simulator.render_ms_median,
        sim_render_ms_p99: simulator.render_ms_p99,
        sim_physics_ms_median: simulator.physics_ms_median,
        simulator,
        bpm_params: BpmSettings {
            hidden: config.bpm.hidden,
            learning_rate: config.bpm.learning_rate,
            momentum: config.bpm.momentum,
            batch_size: config.bpm.batch_size,
            relative_tolerance: config.bpm.relative_tolerance,
            patience: config.bpm.patience,
        },
        peer: peer_figures,
        ratios,
        edge_loop: loop_timing,
        targets: targets.into_iter().collect::<BTreeMap<_, _>>(),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        report.print();
    }
    Ok(())
}

/// Per-frame cost of the simulated cell while the scripted operator
/// pushes the block: camera render (one thread) and physics step.
fn sim_timing(frames: usize) -> SimTiming {
    use vtp_sim::camera::{Camera, CameraConfig, HEIGHT, WIDTH};
    use vtp_sim::lamps::Lamps;
    use vtp_sim::operator::{OperatorConfig, ScriptedOperator};
    use vtp_sim::world::{BlockPose, World, WorldConfig};

    let start = BlockPose {
        x_mm: 255.0,
        y_mm: -35.0,
        theta_rad: 0.0,
    };
    let mut world = World::new(&WorldConfig::default(), start, [200.0, -90.0]);
    let mut camera = Camera::new(CameraConfig::default(), Lamps::original());
    let mut operator = ScriptedOperator::new(OperatorConfig::default(), vtp_sim::scenario::GOAL_MM);
    let mut frame = vec![0u8; WIDTH * HEIGHT];
    let (mut render, mut physics) = (Vec::with_capacity(frames), Vec::with_capacity(frames));
    for index in 0..frames {
        let started = Instant::now();
        camera.render_into(&world, index as u64, &mut frame);
        render.push(started.elapsed().as_secs_f64() * 1e3);
        let hand = world.hand_mm();
        let command = operator.decide(world.block(), hand);
        let started = Instant::now();
        world.step([
            hand[0] + command.movement_mm[0],
            hand[1] + command.movement_mm[1],
        ]);
        physics.push(started.elapsed().as_secs_f64() * 1e3);
    }
    render.sort_by(f64::total_cmp);
    physics.sort_by(f64::total_cmp);
    SimTiming {
        frames,
        render_ms_median: percentile(&render, 0.5),
        render_ms_p99: percentile(&render, 0.99),
        physics_ms_median: percentile(&physics, 0.5),
        physics_ms_p99: percentile(&physics, 0.99),
        physics_substeps: WorldConfig::default().substeps,
    }
}

/// Largest effect of int8 storage over all frames: on the factor scores
/// (measured, and the proven bound) and on the commanded movement.
fn int8_error(
    model: &vtp_proto::Model,
    rows: &[&[u8]],
    step_inputs: &[([f32; 2], [f32; 2])],
    int8_policy: &mut Policy,
    f32_policy: &mut Policy,
) -> Result<Int8Error> {
    let int8_projector = Projector::new(&model.pca, model.image, ComponentPrecision::Int8)?;
    let (mut worst_score, mut worst_bound, mut worst_movement) = (0f64, 0f64, 0f64);
    let mut score_sum_squares = 0f64;
    for (row, &(previous, hand)) in rows.iter().zip(step_inputs) {
        let fast = int8_policy.step(row, previous, hand)?;
        let exact = f32_policy.step(row, previous, hand)?;
        for (a, b) in int8_policy.scores().iter().zip(f32_policy.scores()) {
            worst_score = worst_score.max((a - b).abs() as f64);
            score_sum_squares += (*b as f64).powi(2);
        }
        for axis in 0..2 {
            worst_movement =
                worst_movement.max((fast.movement[axis] - exact.movement[axis]).abs() as f64);
        }
        let normalized = lighting::normalize(row);
        worst_bound = worst_bound.max(int8_projector.error_bound(&normalized));
    }
    let score_rms = (score_sum_squares / (rows.len() * model.component_count()) as f64).sqrt();
    Ok(Int8Error {
        max_score_error: worst_score,
        max_score_error_bound: worst_bound,
        score_rms,
        max_score_error_over_t_s: worst_score / model.termination.score_threshold as f64,
        max_movement_difference_mm: worst_movement,
    })
}
