use super::*;
use crate::teach::{Task, demonstrate};
use crate::world::WorldConfig;

use crate::scenario::GOAL_MM as GOAL;

/// The paper's Fig. 5: two demonstrations from different starts to one goal.
fn paper_tasks() -> [Task; 2] {
    [
        Task {
            block: BlockPose {
                x_mm: 255.0,
                y_mm: -35.0,
                theta_rad: 0.0,
            },
            hand_mm: [200.0, -90.0],
            goal_mm: GOAL,
        },
        Task {
            block: BlockPose {
                x_mm: 260.0,
                y_mm: 55.0,
                theta_rad: 0.2,
            },
            hand_mm: [190.0, 40.0],
            goal_mm: GOAL,
        },
    ]
}

#[test]
fn two_seeded_demonstrations_reach_the_goal() {
    for (index, task) in paper_tasks().into_iter().enumerate() {
        let config = OperatorConfig {
            seed: index as u64 + 1,
            ..OperatorConfig::default()
        };
        let demo = demonstrate(&WorldConfig::default(), None, task, &config, 0);
        let goal = BlockPose {
            x_mm: GOAL[0],
            y_mm: GOAL[1],
            theta_rad: 0.0,
        };
        let error = demo.final_block.distance_mm(&goal);
        assert!(
            demo.reached,
            "demo {index} gave up after {} frames at {:?}",
            demo.movements.len(),
            demo.final_block
        );
        assert!(error <= 1.0, "demo {index} ended {error} mm from the goal");
        assert!(
            demo.movements.len() < 1500,
            "demo {index} took {} frames",
            demo.movements.len()
        );
    }
}

#[test]
fn movements_are_bounded_like_a_thumbstick() {
    let config = OperatorConfig::default();
    let demo = demonstrate(&WorldConfig::default(), None, paper_tasks()[0], &config, 0);
    let full = config.full_speed_mm;
    for pair in demo.movements.windows(2) {
        for axis in 0..2 {
            assert!(pair[1][axis].abs() <= full + 1e-6);
            let change = (pair[1][axis] - pair[0][axis]).abs();
            // Acceleration bound, except letting go of the stick at the end.
            assert!(change <= config.max_stick_change * full + 1e-5 || pair[1][axis] == 0.0);
        }
    }
    // It is not a straight line: the operator corrects (jitter, steering).
    let reversals = demo
        .movements
        .windows(2)
        .filter(|pair| pair[0][1] * pair[1][1] < 0.0)
        .count();
    assert!(reversals > 0, "no corrections at all");
}

#[test]
fn many_seeds_and_starts_all_reach_the_goal() {
    let starts = [
        (255.0, -35.0, 0.0),
        (260.0, 55.0, 0.2),
        (265.0, -10.0, 0.0),
        (265.0, 40.0, 0.0),
        (240.0, 0.0, -0.4),
    ];
    for (index, (x, y, theta)) in starts.into_iter().enumerate() {
        for seed in 1..=4 {
            let task = Task {
                block: BlockPose {
                    x_mm: x,
                    y_mm: y,
                    theta_rad: theta,
                },
                hand_mm: [190.0, y - 20.0],
                goal_mm: GOAL,
            };
            let config = OperatorConfig {
                seed,
                ..OperatorConfig::default()
            };
            let demo = demonstrate(&WorldConfig::default(), None, task, &config, 0);
            let goal = BlockPose {
                x_mm: GOAL[0],
                y_mm: GOAL[1],
                theta_rad: 0.0,
            };
            assert!(demo.reached, "start {index} seed {seed} gave up");
            assert!(
                demo.final_block.distance_mm(&goal) <= 1.0,
                "start {index} seed {seed}: {:?}",
                demo.final_block
            );
        }
    }
}

#[test]
fn seeded_and_deterministic() {
    let task = paper_tasks()[1];
    let run = |seed| {
        let config = OperatorConfig {
            seed,
            ..OperatorConfig::default()
        };
        demonstrate(&WorldConfig::default(), None, task, &config, 0).movements
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
}
