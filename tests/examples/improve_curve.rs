//! Diagnostic, not a test: how fast coverage grows with corrections
//! against the paper's remedy (fresh full demonstrations), on the
//! simulated cell through the edge's own loops (teaching, playback,
//! takeover) and the trainer's fit.
//!
//!     cargo run --release -p vtp-tests --example improve_curve
//!
//! Two demonstrations taught with the hand at home; then per round, from
//! the next ROUND_STARTS training starts (seeded, never the held-out
//! ones): (a) corrections: the current model plays, and a playback that
//! stops short is taken over by the scripted operator; (b) remedy: the
//! operator teaches a full demonstration from that start. After each
//! round both arms refit and play the held-out starts. Environment:
//! ROUNDS (default 5), ROUND_STARTS (2), HELD_OUT (12), COMPONENTS (50).

use std::ops::ControlFlow;
use std::time::Instant;
use vtp_edge::evaluation::{
    CorrectBy, EvaluationConfig, StartPose, TakeoverConfig, evaluate_and_correct, evaluate_model,
};
use vtp_edge::scenario::{GOAL, HOME_HAND_MM};
use vtp_edge::simulated::{DriverClock, SimulatedCell, SimulatedCellConfig};
use vtp_edge::spool::{EpisodeSummary, Spool};
use vtp_edge::takeover::PlayedModel;
use vtp_edge::teach::{TeachConfig, teach};
use vtp_proto::Model;
use vtp_proto::episode::Step;
use vtp_proto::model::ContentHash;
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_sim::world::BlockPose;
use vtp_trainer::fit::{Demonstration, FitConfig, fit_model};

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Seeded starts with the hand at home: blocks in x 255-275, y -20-50 mm,
/// turned up to +-5 deg.
fn starts(seed: u64, count: usize) -> Vec<StartPose> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| StartPose {
            block: BlockPose {
                x_mm: rng.random_range(255.0..275.0),
                y_mm: rng.random_range(-20.0..50.0),
                theta_rad: rng.random_range(-5.0f32..5.0).to_radians(),
            },
            hand_mm: HOME_HAND_MM,
        })
        .collect()
}

fn operator(seed: u64) -> OperatorConfig {
    OperatorConfig {
        seed,
        ..OperatorConfig::default()
    }
}

fn teach_from(start: StartPose, seed: u64, spool: &Spool) -> Option<EpisodeSummary> {
    let (cell, driver) = SimulatedCell::start_with_driver(
        &SimulatedCellConfig::nominal(start.block, start.hand_mm, seed),
        DriverClock::Lockstep,
    )
    .unwrap();
    let operator = operator(seed);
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

fn fit(spool: &Spool, episodes: &[EpisodeSummary]) -> (Model, f64, usize) {
    let steps: Vec<Vec<Step>> = episodes
        .iter()
        .map(|e| spool.read(&e.cell, e.episode).unwrap().all_steps().unwrap())
        .collect();
    let demonstrations: Vec<Demonstration> = steps
        .iter()
        .map(|episode| Demonstration::from_steps(episode))
        .collect();
    let frames = demonstrations.iter().map(|d| d.frames.len()).sum();
    let config = FitConfig {
        components: env("COMPONENTS", 50),
        ..FitConfig::default()
    };
    let started = Instant::now();
    let model = fit_model(
        vtp_proto::ImageSize::VGA,
        &demonstrations,
        &config,
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap()
    .model;
    (model, started.elapsed().as_secs_f64(), frames)
}

/// Held-out success and false successes of `model`.
fn held_out(model: &Model, starts: &[StartPose]) -> (usize, usize) {
    let mut placed = 0;
    let mut false_successes = 0;
    for (index, start) in starts.iter().enumerate() {
        let config = EvaluationConfig::lockstep(GOAL, Lamps::original(), 500 + index as u64);
        match evaluate_model(model, *start, &config) {
            Ok(result) => {
                placed += usize::from(result.terminated && result.placed());
                false_successes += usize::from(result.false_success());
            }
            Err(error) => eprintln!("  held-out start {index}: {error}"),
        }
    }
    (placed, false_successes)
}

fn main() {
    let rounds: usize = env("ROUNDS", 5);
    let per_round: usize = env("ROUND_STARTS", 2);
    let held_out_starts = starts(7, env("HELD_OUT", 12));
    let training = starts(11, rounds * per_round);
    let spool_dir = tempfile::tempdir().unwrap();
    let spool = Spool::open(spool_dir.path()).unwrap();
    let mut base = Vec::new();
    for (index, y) in [-10.0f32, 40.0].into_iter().enumerate() {
        let start = StartPose {
            block: BlockPose {
                x_mm: 265.0,
                y_mm: y,
                theta_rad: 0.0,
            },
            hand_mm: HOME_HAND_MM,
        };
        base.push(teach_from(start, index as u64 + 1, &spool).expect("a demonstration"));
    }
    let mut corrections_arm = base.clone();
    let mut remedy_arm = base.clone();
    println!("arm         round  episodes  frames  held-out placed  false successes  fit s");
    for round in 0..=rounds {
        let (corrected_model, fit_s, frames) = fit(&spool, &corrections_arm);
        let (placed, false_successes) = held_out(&corrected_model, &held_out_starts);
        println!(
            "corrections {round:>5}  {:>8}  {frames:>6}  {placed:>6} of {:<5}  {false_successes:>15}  {fit_s:>5.1}",
            corrections_arm.len(),
            held_out_starts.len()
        );
        if round > 0 {
            let (remedy_model, fit_s, frames) = fit(&spool, &remedy_arm);
            let (placed, false_successes) = held_out(&remedy_model, &held_out_starts);
            println!(
                "remedy      {round:>5}  {:>8}  {frames:>6}  {placed:>6} of {:<5}  {false_successes:>15}  {fit_s:>5.1}",
                remedy_arm.len(),
                held_out_starts.len()
            );
        }
        if round == rounds {
            break;
        }
        for (offset, start) in training[round * per_round..(round + 1) * per_round]
            .iter()
            .enumerate()
        {
            let seed = 100 + (round * per_round + offset) as u64;
            let takeover = TakeoverConfig {
                teach: TeachConfig::scripted(
                    "cell-1".parse().unwrap(),
                    "push".parse().unwrap(),
                    &operator(seed),
                ),
                operator: operator(seed),
                played: PlayedModel {
                    version: None,
                    artifact: ContentHash::of(&corrected_model.encode()),
                    started_unix_ms: 0,
                },
                by: CorrectBy::TakingOver,
                inspect: false,
            };
            let config = EvaluationConfig::lockstep(GOAL, Lamps::original(), seed);
            match evaluate_and_correct(&corrected_model, *start, &config, &takeover, &spool) {
                Ok(result) => {
                    let placed = result.correction.as_ref().map(|c| {
                        format!(
                            "{:.1} mm {:.1} deg",
                            c.positional_error_mm, c.orientational_error_deg
                        )
                    });
                    eprintln!(
                        "  round {round} start {:?}: {} -> correction {:?}",
                        [
                            start.block.x_mm,
                            start.block.y_mm,
                            start.block.theta_rad.to_degrees()
                        ],
                        result.evaluation.cause.name(),
                        placed
                    );
                    if let Some(correction) = result.correction.filter(|c| c.placed()) {
                        corrections_arm.push(correction.episode);
                    }
                }
                Err(error) => eprintln!("  round {round}: {error}"),
            }
            if let Some(episode) = teach_from(*start, seed, &spool) {
                remedy_arm.push(episode);
            }
        }
    }
}
