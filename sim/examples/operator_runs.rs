//! Diagnostic, not a test: the scripted operator alone (no camera) on the
//! demonstration tasks over seeds and run-to-run variations; prints per run
//! whether it reached the goal, its frames, the block's end pose and how
//! often it changed its mind (push -> approach), which a network cannot
//! learn from one view.
//!
//!     cargo run --release -p vtp-sim --example operator_runs
//!
//! Runs with seed > 2 use a seeded run-to-run `Variation` of the world.
//! TASKS="x,y,theta,hand_x,hand_y;..." replaces the task list
//! (theta in radians); TRACE=task,seed prints that run every 5 frames
//! (block, hand, movement, the hand in the block's frame); RELAPSES prints
//! where each push gave up; JITTER sets the operator's stick jitter.

use vtp_sim::operator::{OperatorConfig, Phase, ScriptedOperator};
use vtp_sim::world::{BlockPose, Variation, World, WorldConfig};

use vtp_sim::scenario::GOAL_MM as GOAL;

fn main() {
    let tasks = [
        ((265.0, -10.0, 0.0), [200.0, -30.0]),
        ((265.0, 40.0, 0.0), [200.0, 50.0]),
        ((265.0, 15.0, 0.0), [200.0, 10.0]),
        ((255.0, -35.0, 0.0), [200.0, -90.0]),
        ((260.0, 55.0, 0.2), [190.0, 40.0]),
        ((240.0, 0.0, -0.4), [190.0, -20.0]),
    ];
    // TRACE=task,seed prints that run every 5 frames.
    let trace: Option<(usize, u64)> = std::env::var("TRACE").ok().and_then(|v| {
        let (task, seed) = v.split_once(',')?;
        Some((task.parse().ok()?, seed.parse().ok()?))
    });
    // TASKS="x,y,theta,hand_x,hand_y;..." replaces the list.
    let tasks: Vec<((f32, f32, f32), [f32; 2])> = match std::env::var("TASKS") {
        Ok(list) => list
            .split(';')
            .map(|task| {
                let v: Vec<f32> = task.split(',').map(|n| n.parse().unwrap()).collect();
                ((v[0], v[1], v[2]), [v[3], v[4]])
            })
            .collect(),
        Err(_) => tasks.to_vec(),
    };
    for (index, ((x, y, theta), hand)) in tasks.into_iter().enumerate() {
        for seed in 1..=4u64 {
            let variation = Variation::of(seed + 100);
            let world_config = if seed > 2 {
                variation.apply(&WorldConfig::default())
            } else {
                WorldConfig::default()
            };
            let block = BlockPose {
                x_mm: x,
                y_mm: y,
                theta_rad: theta,
            };
            let mut world = World::new(&world_config, block, hand);
            let mut operator = ScriptedOperator::new(
                OperatorConfig {
                    seed,
                    jitter: std::env::var("JITTER")
                        .ok()
                        .and_then(|v| v.parse().ok())
                        .unwrap_or(OperatorConfig::default().jitter),
                    ..OperatorConfig::default()
                },
                GOAL,
            );
            let mut previous = Phase::Approach;
            let mut relapses = 0;
            let mut max_theta = 0f32;
            loop {
                let block = world.block();
                let hand = world.hand_mm();
                max_theta = max_theta.max(block.theta_rad.abs());
                let command = operator.decide(block, hand);
                if previous == Phase::Push && command.phase == Phase::Approach {
                    relapses += 1;
                    if std::env::var_os("RELAPSES").is_some() {
                        println!(
                            "  relapse at t={}: block [{:.1}, {:.1}, {:+.1} deg] hand [{:.1}, {:.1}]",
                            operator.frames(),
                            block.x_mm,
                            block.y_mm,
                            block.theta_rad.to_degrees(),
                            hand[0],
                            hand[1]
                        );
                    }
                }
                previous = command.phase;
                if trace == Some((index, seed)) && operator.frames().is_multiple_of(5) {
                    println!(
                        "  t={} {:?} block [{:.1}, {:.1}, {:+.1} deg] hand [{:.1}, {:.1}] move [{:.2}, {:.2}] hand in block frame [{:.1}, {:.1}]",
                        operator.frames(),
                        command.phase,
                        block.x_mm,
                        block.y_mm,
                        block.theta_rad.to_degrees(),
                        hand[0],
                        hand[1],
                        command.movement_mm[0],
                        command.movement_mm[1],
                        (hand[0] - block.x_mm) * block.theta_rad.cos()
                            + (hand[1] - block.y_mm) * block.theta_rad.sin(),
                        -(hand[0] - block.x_mm) * block.theta_rad.sin()
                            + (hand[1] - block.y_mm) * block.theta_rad.cos(),
                    );
                }
                world.step([
                    hand[0] + command.movement_mm[0],
                    hand[1] + command.movement_mm[1],
                ]);
                if matches!(command.phase, Phase::Done | Phase::GaveUp) {
                    break;
                }
            }
            let end = world.block();
            println!(
                "task {index} seed {seed}: {:?} after {} frames, error {:.2} mm, theta {:+.1} deg (max {:.1}), relapses {relapses}",
                operator.phase(),
                operator.frames(),
                (end.x_mm - GOAL[0]).hypot(end.y_mm - GOAL[1]),
                end.theta_rad.to_degrees(),
                max_theta.to_degrees(),
            );
        }
    }
}
