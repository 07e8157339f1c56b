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

#[test]
fn a_scripted_demonstration_lands_complete_in_the_spool() {
    let goal = vtp_sim::scenario::GOAL_MM;
    let block = BlockPose {
        x_mm: 265.0,
        y_mm: -10.0,
        theta_rad: 0.0,
    };
    let (cell, driver) = SimulatedCell::start_with_driver(
        &SimulatedCellConfig {
            block,
            hand_mm: [200.0, -30.0],
            lamps: Lamps::original(),
            camera: CameraConfig::default(),
            variation: None,
        },
        DriverClock::Lockstep,
    )
    .unwrap();
    let operator = OperatorConfig::default();
    let mut teleop = cell.scripted_operator(operator.clone(), goal);
    let mut camera = cell.camera();
    let directory = tempfile::tempdir().unwrap();
    let spool = Spool::open(directory.path()).unwrap();
    let config = TeachConfig::scripted(
        "cell-1".parse().unwrap(),
        "push".parse().unwrap(),
        &operator,
    );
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
