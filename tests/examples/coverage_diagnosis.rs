//! Diagnostic, not a test: why held-out playbacks of the coverage task
//! fail. Teaches the two home demonstrations and then fresh
//! demonstrations from the benchmark's training starts, fits the
//! trainer's model on them, and plays every held-out start, printing how
//! each one ended (cause, where the block ended, the errors).
//!
//!     DEMOS=8 HELD_OUT=20 cargo run --release -p vtp-tests --example coverage_diagnosis
//!
//! Environment: DEMOS (all demonstrations, default 8), HELD_OUT (20), SEED
//! (1, as `vtp bench coverage`), COMPONENTS (50).

use std::ops::ControlFlow;
use std::time::Instant;
use vtp_edge::evaluation::StartPose;
use vtp_edge::scenario::{self, GOAL, HOME_DEMONSTRATION_STARTS};
use vtp_edge::simulated::{DriverClock, SimulatedCell, SimulatedCellConfig};
use vtp_edge::spool::{EpisodeSummary, Spool};
use vtp_edge::teach::{TeachConfig, teach};
use vtp_proto::episode::Step;
use vtp_proto::jobs::JobSpec;
use vtp_sim::operator::OperatorConfig;
use vtp_trainer::fit::{Demonstration, FitConfig, fit_model};

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn teach_from(start: StartPose, seed: u64, spool: &Spool) -> Option<EpisodeSummary> {
    let (cell, driver) = SimulatedCell::start_with_driver(
        &SimulatedCellConfig::nominal(start.block, start.hand_mm, seed),
        DriverClock::Lockstep,
    )
    .unwrap();
    let operator = OperatorConfig {
        seed,
        ..OperatorConfig::default()
    };
    let mut teleop = cell.scripted_operator(operator.clone(), GOAL.position_mm);
    let config = TeachConfig::scripted(
        "cell-1".parse().unwrap(),
        "push".parse().unwrap(),
        &operator,
    );
    let taught = teach(&config, &mut cell.camera(), &mut teleop, &driver, spool);
    driver.stop().ok();
    taught.ok()
}

fn main() {
    let demos: usize = env("DEMOS", 8);
    let seed: u64 = env("SEED", 1);
    let held_out = scenario::held_out_starts(seed, env("HELD_OUT", 20));
    let training = scenario::home_starts(seed, demos.saturating_sub(2) * 2);
    let spool_dir = tempfile::tempdir().unwrap();
    let spool = Spool::open(spool_dir.path()).unwrap();
    let mut episodes = Vec::new();
    for (index, start) in HOME_DEMONSTRATION_STARTS.iter().enumerate() {
        episodes.push(teach_from(*start, index as u64 + 1, &spool).expect("a demonstration"));
    }
    for (index, start) in training.iter().enumerate() {
        if episodes.len() >= demos {
            break;
        }
        if let Some(episode) = teach_from(*start, 101 + index as u64, &spool) {
            episodes.push(episode);
        }
    }
    let steps: Vec<Vec<Step>> = episodes
        .iter()
        .map(|e| spool.read(&e.cell, e.episode).unwrap().all_steps().unwrap())
        .collect();
    let demonstrations: Vec<Demonstration> = steps
        .iter()
        .map(|episode| Demonstration::from_steps(episode))
        .collect();
    let frames: usize = demonstrations.iter().map(|d| d.frames.len()).sum();
    let spec = JobSpec::paper("cell-1".parse().unwrap(), "push".parse().unwrap());
    let config = FitConfig {
        components: env("COMPONENTS", 50),
        ..FitConfig::of_job(&spec)
    };
    let config = FitConfig {
        previous_noise_mm: env("NOISE", config.previous_noise_mm),
        previous_noise_copies: env("NOISE_COPIES", config.previous_noise_copies),
        score_noise: env("SCORE_NOISE", config.score_noise),
        ..config
    };
    let mut config = config;
    config.bpm.hidden = env("HIDDEN", config.bpm.hidden);
    config.bpm.seed = env("FIT_SEED", config.bpm.seed);
    let started = Instant::now();
    let ensemble: u64 = env("ENSEMBLE", 1);
    let fits: Vec<vtp_proto::Model> = (0..ensemble)
        .map(|member| {
            let mut config = config.clone();
            config.bpm.seed += member;
            fit_model(
                vtp_proto::ImageSize::VGA,
                &demonstrations,
                &config,
                &mut |_| ControlFlow::Continue(()),
            )
            .unwrap()
            .model
        })
        .collect();
    let mut model = fits[0].clone();
    if fits.len() > 1 {
        // The mean of networks with a linear output layer is one wider
        // network: hidden units side by side, output weights over K.
        let k = fits.len() as f32;
        let net = &mut model.network;
        let (inputs, outputs) = (net.inputs as usize, net.outputs as usize);
        net.hidden_weights.clear();
        net.hidden_bias.clear();
        let mut output_weights = vec![Vec::new(); outputs];
        let mut output_bias = vec![0f32; outputs];
        let (m0, s0) = (net.input_mean.clone(), net.input_scale.clone());
        let (om0, os0) = (net.output_mean.clone(), net.output_scale.clone());
        for fit in &fits {
            let member = &fit.network;
            // Each member's standardisation folded into its weights, then
            // re-expressed in the first member's.
            for (unit, weights) in member.hidden_weights.chunks_exact(inputs).enumerate() {
                let mut bias = member.hidden_bias[unit];
                for i in 0..inputs {
                    let w = weights[i] * member.input_scale[i] / s0[i];
                    bias += -weights[i] * member.input_scale[i] * member.input_mean[i]
                        + w * s0[i] * m0[i];
                    net.hidden_weights.push(w);
                }
                net.hidden_bias.push(bias);
            }
            let hidden = member.hidden as usize;
            for o in 0..outputs {
                let ratio = member.output_scale[o] / (k * os0[o]);
                output_weights[o].extend(
                    member.output_weights[o * hidden..(o + 1) * hidden]
                        .iter()
                        .map(|w| w * ratio),
                );
                output_bias[o] += (member.output_bias[o] * member.output_scale[o]
                    + member.output_mean[o]
                    - om0[o])
                    / (k * os0[o]);
            }
        }
        net.hidden = (net.hidden_bias.len()) as u32;
        net.output_weights = output_weights.concat();
        net.output_bias = output_bias;
        assert_eq!(net.hidden_weights.len(), net.hidden as usize * inputs);
    }
    println!(
        "{} demonstrations, {frames} frames, fitted in {:.1} s",
        episodes.len(),
        started.elapsed().as_secs_f64()
    );
    println!(
        "start (x y deg)        ended  cause                       mm     deg   block end          steps"
    );
    let runs: Vec<_> = held_out
        .iter()
        .enumerate()
        .map(|(index, start)| (*start, scenario::held_out_playback(index)))
        .collect();
    if std::env::var("COMPARE").is_ok() {
        let few = &runs[..6];
        let one_by_one = Instant::now();
        for (start, config) in few {
            vtp_edge::evaluation::evaluate_model(&model, *start, config).unwrap();
        }
        let one_by_one = one_by_one.elapsed().as_secs_f64();
        let side_by_side = Instant::now();
        vtp_edge::evaluation::evaluate_all(&model, few, &|| {});
        println!(
            "6 playbacks: {one_by_one:.1} s one by one, {:.1} s side by side",
            side_by_side.elapsed().as_secs_f64()
        );
    }
    let evaluated = Instant::now();
    let results = vtp_edge::evaluation::evaluate_all(&model, &runs, &|| {});
    let evaluation_seconds = evaluated.elapsed().as_secs_f64();
    let paths = std::env::var("PATHS").is_ok();
    let path = |hands: &[[f32; 2]]| -> String {
        hands
            .iter()
            .step_by(15)
            .map(|h| format!("({:.0},{:.0})", h[0], h[1]))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let mut placed = 0;
    let mut false_successes = 0;
    for (start, played) in held_out.iter().zip(results) {
        let played = played.1.unwrap();
        let good = played.terminated && played.placed();
        placed += usize::from(good);
        false_successes += usize::from(played.terminated && !played.placed());
        println!(
            "{:6.1} {:6.1} {:5.1}   {:5}  {:26} {:6.1} {:5.1}   {:6.1} {:6.1} {:5.1}  {:5}{}",
            start.block.x_mm,
            start.block.y_mm,
            start.block.theta_rad.to_degrees(),
            played.terminated,
            played.cause.name(),
            played.positional_error_mm,
            played.orientational_error_deg,
            played.block_end[0],
            played.block_end[1],
            played.block_end[2],
            played.steps,
            if good { "  placed" } else { "" }
        );
        if paths && !good {
            println!("    policy:   {}", path(&played.outcome.hand_path_mm));
            if let Some(taught) = teach_from(*start, 999, &spool) {
                let steps = spool
                    .read(&taught.cell, taught.episode)
                    .unwrap()
                    .all_steps()
                    .unwrap();
                let hands: Vec<[f32; 2]> =
                    steps.iter().map(|s| [s.hand_mm[0], s.hand_mm[1]]).collect();
                println!("    operator: {}", path(&hands));
            } else {
                println!("    operator: gave up");
            }
        }
    }
    println!("held-out playbacks in {evaluation_seconds:.1} s");
    println!(
        "placed {placed} of {}, {false_successes} false successes",
        held_out.len()
    );
}
