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

#[test]
fn a_block_left_level_with_the_goal_but_to_one_side_is_pushed_across_from_that_side() {
    // Where a playback that stopped short leaves it: the block in the
    // cradle, level with the goal along x, 4 mm off across.
    for across in [4.0f32, -4.0] {
        let block = BlockPose {
            x_mm: GOAL[0],
            y_mm: GOAL[1] + across,
            theta_rad: 0.0,
        };
        let hand_x = block.x_mm - BLOCK_SIZE_MM[0] / 2.0 - HAND_THICKNESS_MM / 2.0;
        let task = Task {
            block,
            hand_mm: [hand_x, block.y_mm],
            goal_mm: GOAL,
        };
        let demo = demonstrate(
            &WorldConfig::default(),
            None,
            task,
            &OperatorConfig::default(),
            0,
        );
        let goal = BlockPose {
            x_mm: GOAL[0],
            y_mm: GOAL[1],
            theta_rad: 0.0,
        };
        assert!(
            demo.reached,
            "{across} mm across: gave up after {} frames at {:?}",
            demo.movements.len(),
            demo.final_block
        );
        let error = demo.final_block.distance_mm(&goal);
        assert!(error <= 1.3, "{across} mm across: ended {error} mm off");
        assert!(
            demo.final_block.theta_rad.to_degrees().abs() < 3.0,
            "{across} mm across: turned {} deg",
            demo.final_block.theta_rad.to_degrees()
        );
    }
}

#[test]
fn an_operator_held_to_square_placements_squares_a_turned_block_before_ending() {
    // The block in the cradle just short of the goal but turned 20 deg:
    // pushed home it stays turned. Teaching accepts that end; a correction
    // does not.
    let block = BlockPose {
        x_mm: GOAL[0] - 2.0,
        y_mm: GOAL[1],
        theta_rad: 20f32.to_radians(),
    };
    let [half_along, _] = ScriptedOperator::half_extents(block);
    let task = Task {
        block,
        hand_mm: [
            block.x_mm - half_along - HAND_THICKNESS_MM / 2.0,
            block.y_mm,
        ],
        goal_mm: GOAL,
    };
    let teaching = demonstrate(
        &WorldConfig::default(),
        None,
        task,
        &OperatorConfig::default(),
        0,
    );
    let held = OperatorConfig {
        accept_turn_deg: 3.0,
        ..OperatorConfig::default()
    };
    let correcting = demonstrate(&WorldConfig::default(), None, task, &held, 0);
    let turned =
        |demo: &crate::teach::SimDemonstration| ScriptedOperator::turn_deg(demo.final_block);
    assert!(
        turned(&teaching) > 3.0,
        "the push squared it: {}",
        turned(&teaching)
    );
    assert!(teaching.reached, "teaching accepts the end");
    // A correction goes round to the front, pushes it back (squaring it
    // against the plate) and home again.
    assert!(
        correcting.reached,
        "gave up after {} frames at {:?}",
        correcting.movements.len(),
        correcting.final_block
    );
    assert!(
        turned(&correcting) <= 3.0,
        "ended turned {}",
        turned(&correcting)
    );
}

#[test]
fn a_block_pushed_past_the_goal_and_turned_is_pushed_back_squared_and_home() {
    // Where a playback that overran leaves it: a few mm past the goal,
    // turned, the cradle behind it.
    for (past, turn) in [(5.0f32, 12.0f32), (4.0, -15.0), (3.0, 0.0)] {
        let block = BlockPose {
            x_mm: GOAL[0] + past,
            y_mm: GOAL[1] + 2.0,
            theta_rad: turn.to_radians(),
        };
        let [half_along, _] = ScriptedOperator::half_extents(block);
        let task = Task {
            block,
            hand_mm: [
                block.x_mm - half_along - HAND_THICKNESS_MM / 2.0,
                block.y_mm,
            ],
            goal_mm: GOAL,
        };
        let held = OperatorConfig {
            accept_turn_deg: 3.0,
            ..OperatorConfig::default()
        };
        let demo = demonstrate(&WorldConfig::default(), None, task, &held, 0);
        let goal = BlockPose {
            x_mm: GOAL[0],
            y_mm: GOAL[1],
            theta_rad: 0.0,
        };
        assert!(
            demo.reached,
            "{past} mm past, {turn} deg: gave up after {} frames at {:?}",
            demo.movements.len(),
            demo.final_block
        );
        let error = demo.final_block.distance_mm(&goal);
        assert!(
            error <= 1.3,
            "{past} mm past, {turn} deg: ended {error} mm off"
        );
        let turned = ScriptedOperator::turn_deg(demo.final_block);
        assert!(
            turned <= 3.0,
            "{past} mm past, {turn} deg: ended turned {turned}"
        );
    }
}
