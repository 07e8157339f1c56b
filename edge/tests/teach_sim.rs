//! Teaching on the simulated cell through the product's own interfaces:
//! the scripted operator as a teleop device, the RV-1A driver over UDP to
//! the controller simulator, the simulated camera, the recorder and spool.

use vtp_edge::simulated::{DriverClock, SimulatedCell, SimulatedCellConfig};
use vtp_edge::spool::Spool;
use vtp_edge::teach::{TeachConfig, teach};
use vtp_sim::camera::CameraConfig;
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_sim::world::BlockPose;

/// A simulated cell in the original light, its driver on the lockstep
/// clock (the hand reaches each target before the next frame).
fn lockstep_cell(
    block: BlockPose,
    hand_mm: [f32; 2],
) -> (SimulatedCell, vtp_edge::robot::RobotDriver) {
    SimulatedCell::start_with_driver(
        &SimulatedCellConfig {
            block,
            hand_mm,
            lamps: Lamps::original(),
            camera: CameraConfig::default(),
            variation: None,
        },
        DriverClock::Lockstep,
    )
    .unwrap()
}

/// A spool in a directory of its own (kept while the directory lives).
fn empty_spool() -> (tempfile::TempDir, Spool) {
    let directory = tempfile::tempdir().unwrap();
    let spool = Spool::open(directory.path()).unwrap();
    (directory, spool)
}

/// The scripted operator's settings for teaching `push` on `cell-1`.
fn push_on_cell_1(operator: &OperatorConfig) -> TeachConfig {
    TeachConfig::scripted("cell-1".parse().unwrap(), "push".parse().unwrap(), operator)
}

#[test]
fn a_scripted_demonstration_lands_complete_in_the_spool() {
    let goal = vtp_sim::scenario::GOAL_MM;
    let block = BlockPose {
        x_mm: 265.0,
        y_mm: -10.0,
        theta_rad: 0.0,
    };
    let (cell, driver) = lockstep_cell(block, [200.0, -30.0]);
    let operator = OperatorConfig::default();
    let mut teleop = cell.scripted_operator(operator.clone(), goal);
    let mut camera = cell.camera();
    let (_directory, spool) = empty_spool();
    let config = push_on_cell_1(&operator);
    let summary = teach(&config, &mut camera, &mut teleop, &driver, &spool).unwrap();
    driver.stop().unwrap();
    assert!(summary.complete);
    assert!(
        (100..900).contains(&summary.steps),
        "{} steps",
        summary.steps
    );
    let truth = cell.ground_truth();
    let goal_pose = BlockPose {
        x_mm: goal[0],
        y_mm: goal[1],
        theta_rad: 0.0,
    };
    assert!(
        truth.block.distance_mm(&goal_pose) <= 1.0,
        "block ended at {:?}",
        truth.block
    );
    assert_eq!(cell.controller().status().alarm, 0);

    let reader = spool.read(&config.cell, summary.episode).unwrap();
    let first = reader.step(0).unwrap();
    let last = reader.step(reader.steps() - 1).unwrap();
    assert_eq!(first.frame.len(), 640 * 480);
    assert_eq!(first.hand_mm[..2], [200.0, -30.0]);
    // The recorded hand path follows the recorded movements (the driver
    // reached every target before the next frame).
    let moved: f32 = (0..reader.steps() - 1)
        .map(|s| reader.step(s).unwrap().movement_mm[0])
        .sum();
    assert!(
        (last.hand_mm[0] - first.hand_mm[0] - moved).abs() < 2.0,
        "hand {} vs movements {moved}",
        last.hand_mm[0] - first.hand_mm[0]
    );
}

/// Pushes the stick one way for a number of ticks, then ends the episode.
struct PushingTeleop {
    ticks: u64,
    pushed: u64,
    stick: [f32; 2],
}

impl vtp_edge::teleop::Teleop for PushingTeleop {
    fn name(&self) -> &str {
        "pushing"
    }

    fn poll(&mut self) -> Result<vtp_edge::teleop::TeleopInput, vtp_edge::teleop::TeleopError> {
        self.pushed += 1;
        Ok(vtp_edge::teleop::TeleopInput {
            stick: self.stick,
            start_episode: self.pushed == 1,
            stop_episode: self.pushed > self.ticks,
            ..Default::default()
        })
    }
}

#[test]
fn teaching_into_the_reach_limit_holds_the_hand_there_and_keeps_the_episode() {
    // The hand starts 202 mm from the base axis and is pushed towards it,
    // diagonally, for far longer than it takes to reach the arm's nearest
    // 120 mm: the push past the limit is held, sliding along it where one
    // axis still fits, and the episode ends complete.
    let start = [200.0, -30.0];
    let block = BlockPose {
        x_mm: 300.0,
        y_mm: 60.0,
        theta_rad: 0.0,
    };
    let (cell, driver) = lockstep_cell(block, start);
    let operator = OperatorConfig::default();
    let mut teleop = PushingTeleop {
        ticks: 120,
        pushed: 0,
        stick: [-1.0, -0.2],
    };
    let (_directory, spool) = empty_spool();
    let config = push_on_cell_1(&operator);
    let summary = teach(&config, &mut cell.camera(), &mut teleop, &driver, &spool)
        .expect("the reach limit does not end the episode");
    driver.stop().unwrap();
    assert!(summary.complete);
    // Every tick is a step, the one that ends the episode too.
    assert_eq!(summary.steps, 121);
    assert_eq!(cell.controller().status().alarm, 0, "no workspace alarm");

    // Every recorded movement kept the target inside the reach, the hand
    // ended at its edge, and the recorded movements add up to where the
    // target went: the labels are the motion the arm was given.
    let reader = spool.read(&config.cell, summary.episode).unwrap();
    let mut target = start;
    // Where the hand was sent before the last step's movement: the last
    // frame shows it there (the last movement goes out after it).
    let mut before_last = start;
    let mut held = 0;
    let free = reader.step(0).unwrap().movement_mm;
    assert!(
        free[0] < 0.0 && free[1] < 0.0,
        "the first step moves freely: {free:?}"
    );
    for step in 0..reader.steps() {
        let movement = reader.step(step).unwrap().movement_mm;
        if movement != free {
            held += 1;
        }
        before_last = target;
        target = [target[0] + movement[0], target[1] + movement[1]];
        let radius = target[0].hypot(target[1]);
        assert!(
            radius >= 120.0 + vtp_edge::teach::REACH_MARGIN_MM - 1e-3,
            "step {step}: target {target:?} at {radius} mm, inside the margin"
        );
    }
    assert!(held > 20, "only {held} steps were held at the limit");
    let radius = target[0].hypot(target[1]);
    assert!(
        radius < 120.0 + vtp_edge::teach::REACH_MARGIN_MM + operator.full_speed_mm * 1.1,
        "ended {radius} mm out"
    );
    let hand = reader.step(reader.steps() - 1).unwrap().hand_mm;
    assert!(
        (hand[0] - before_last[0]).hypot(hand[1] - before_last[1]) < 1.0,
        "hand {hand:?}, target {before_last:?}"
    );
}
