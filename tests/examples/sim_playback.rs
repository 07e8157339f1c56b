//! Diagnostic, not a test: teach two demonstrations on the simulated cell
//! with the scripted operator, fit a model, and play it back in-process
//! (policy -> world, no edge agent, no MXT) from the demonstrations'
//! starts, their midpoint and a start outside them, under `original` and
//! `darker` lamps. Prints what happened.
//!
//!     cargo run --release -p vtp-tests --example sim_playback [none|normalize|diversify]
//!
//! Environment: TOL and PAT set BPM's relative tolerance and patience;
//! PSEED the playback camera's noise seed (1 = the teaching seed); TRACE
//! prints demonstration 1's playback beside its teaching every 10 steps;
//! BEHIND starts the demonstrations with the hand on the goal line behind
//! the block; CRISP makes the operator's stick crisp (no lag, no
//! acceleration bound, no jitter).
//! The real evaluation (`vtp eval`, the demo's tables) replaces this.

use std::ops::ControlFlow;
use vtp_policy::{ComponentPrecision, Policy};
use vtp_proto::{ImageSize, LightingMeasure};
use vtp_sim::camera::{Camera, CameraConfig};
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_sim::teach::{Task, demonstrate};
use vtp_sim::world::{BlockPose, World, WorldConfig};
use vtp_trainer::fit::{Demonstration, FitConfig, fit_model};

const GOAL: [f32; 2] = [335.0, 15.0];

fn main() {
    let tasks = [
        Task {
            block: BlockPose {
                x_mm: 265.0,
                y_mm: -10.0,
                theta_rad: 0.0,
            },
            hand_mm: if std::env::var_os("BEHIND").is_some() {
                [219.3, -26.3]
            } else {
                [200.0, -30.0]
            },
            goal_mm: GOAL,
        },
        Task {
            block: BlockPose {
                x_mm: 265.0,
                y_mm: 40.0,
                theta_rad: 0.0,
            },
            hand_mm: if std::env::var_os("BEHIND").is_some() {
                [219.3, 56.3]
            } else {
                [200.0, 50.0]
            },
            goal_mm: GOAL,
        },
    ];
    let mut camera = Camera::new(CameraConfig::default(), Lamps::original());
    let mut demos = Vec::new();
    let mut first = 0;
    for (i, task) in tasks.iter().enumerate() {
        let demo = demonstrate(
            &WorldConfig::default(),
            Some(&mut camera),
            *task,
            &OperatorConfig {
                seed: i as u64 + 1,
                responsiveness: if std::env::var_os("CRISP").is_some() {
                    1.0
                } else {
                    0.35
                },
                max_stick_change: if std::env::var_os("CRISP").is_some() {
                    1.0
                } else {
                    0.08
                },
                jitter: if std::env::var_os("CRISP").is_some() {
                    0.0
                } else {
                    0.02
                },
                ..OperatorConfig::default()
            },
            first,
        );
        first += demo.frames.len() as u64;
        eprintln!(
            "demo {i}: {} frames, reached {}, final {:?}",
            demo.frames.len(),
            demo.reached,
            demo.final_block
        );
        demos.push(demo);
    }
    let lighting = match std::env::args().nth(1).as_deref() {
        Some("normalize") => LightingMeasure::Normalize,
        Some("diversify") => LightingMeasure::Diversify {
            gammas: vec![0.8, 0.9, 1.1, 1.2],
        },
        _ => LightingMeasure::None,
    };
    let borrowed: Vec<Demonstration> = demos
        .iter()
        .map(|d| Demonstration {
            frames: d.frames.iter().map(Vec::as_slice).collect(),
            movements: d.movements.clone(),
            hand_mm: d.hand_mm.clone(),
        })
        .collect();
    let t = std::time::Instant::now();
    let outcome = fit_model(
        ImageSize::VGA,
        &borrowed,
        &FitConfig {
            lighting,
            bpm: vtp_proto::BpmParams {
                relative_tolerance: std::env::var("TOL")
                    .ok()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(0.01),
                patience: std::env::var("PAT")
                    .ok()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(25),
                max_epochs: 20000,
                ..Default::default()
            },
            ..FitConfig::default()
        },
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    eprintln!(
        "fit {:.2} s, bpm epochs {} residual {} stop {:?}",
        t.elapsed().as_secs_f64(),
        outcome.bpm.epochs,
        outcome.bpm.final_residual,
        outcome.bpm.stop_reason
    );
    let model = outcome.model;
    let mid = |a: f32, b: f32| (a + b) / 2.0;
    let starts = [
        ("demo1", tasks[0]),
        ("demo2", tasks[1]),
        (
            "middle",
            Task {
                block: BlockPose {
                    x_mm: 265.0,
                    y_mm: mid(-10.0, 40.0),
                    theta_rad: 0.0,
                },
                hand_mm: [200.0, mid(-30.0, 50.0)],
                goal_mm: GOAL,
            },
        ),
        (
            "outside",
            Task {
                block: BlockPose {
                    x_mm: 265.0,
                    y_mm: -50.0,
                    theta_rad: 0.0,
                },
                hand_mm: [200.0, -70.0],
                goal_mm: GOAL,
            },
        ),
    ];
    for lamps in [Lamps::original(), Lamps::darker()] {
        for (name, task) in starts {
            let mut world = World::new(&WorldConfig::default(), task.block, task.hand_mm);
            let mut camera = Camera::new(
                CameraConfig {
                    seed: std::env::var("PSEED")
                        .ok()
                        .and_then(|v| v.parse().ok())
                        .unwrap_or(99),
                    ..CameraConfig::default()
                },
                lamps,
            );
            let mut policy = Policy::new(&model, ComponentPrecision::Int8).unwrap();
            let mut previous = [0.0f32, 0.0];
            let mut steps = 0;
            let mut terminated = false;
            let mut max_novelty = 0f32;
            for step in 0..1500 {
                let frame = camera.render(&world, step);
                let hand = world.hand_mm();
                let decision = policy.step(&frame, previous, hand).unwrap();
                max_novelty = max_novelty.max(decision.novelty);
                if std::env::var_os("TRACE").is_some()
                    && name == "demo1"
                    && lamps == Lamps::original()
                    && (step as usize) < demos[0].movements.len()
                    && step % 10 == 0
                {
                    eprintln!(
                        "  t={step} out {:?} taught {:?} hand {:?} taught {:?} novelty {:.3} dES {:.0}",
                        decision.movement,
                        demos[0].movements[step as usize],
                        hand,
                        demos[0].hand_mm[step as usize],
                        decision.novelty,
                        decision.termination.score_error
                    );
                }
                steps = step;
                if decision.termination.terminated {
                    terminated = true;
                    break;
                }
                let mut m = decision.movement;
                let len = m[0].hypot(m[1]);
                if len > 1.5 {
                    m = [m[0] * 1.5 / len, m[1] * 1.5 / len];
                }
                world.step([hand[0] + m[0], hand[1] + m[1]]);
                previous = m;
            }
            let block = world.block();
            let goal = BlockPose {
                x_mm: GOAL[0],
                y_mm: GOAL[1],
                theta_rad: 0.0,
            };
            eprintln!(
                "{lamps} {name}: terminated {terminated} after {steps} steps, error {:.2} mm, block {:?}, max novelty {:.2}",
                block.distance_mm(&goal),
                block,
                max_novelty
            );
        }
    }
}
