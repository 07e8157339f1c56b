//! `vtp teach`: record a demonstration into the spool.

use crate::sim_cmd::numbers;
use anyhow::{Context, Result, bail};
use indicatif::ProgressBar;
use std::path::Path;
use std::time::Duration;
use vtp_edge::spool::Spool;
use vtp_edge::teach::{TeachConfig, teach};
use vtp_edge::teleop::StickScaling;
use vtp_sim::operator::OperatorConfig;

pub struct TeachArgs<'a> {
    pub place: &'a crate::cell_args::CellArgs,
    pub task: &'a str,
    pub spool: &'a Path,
    pub operator: &'a str,
    pub goal: &'a str,
    pub seed: u64,
    /// A gamepad instead of the keyboard on a real cell.
    pub gamepad: bool,
}

pub fn run(args: &TeachArgs<'_>) -> Result<()> {
    if !args.place.sim {
        return run_on_hardware(args);
    }
    let goal = numbers::<2>(args.goal, "--goal")?;
    let (cell, driver) = args.place.simulated(args.seed)?;
    let operator = OperatorConfig {
        seed: args.seed,
        ..OperatorConfig::default()
    };
    let mut teleop = cell.scripted_operator(operator.clone(), goal);
    let mut camera = cell.camera();
    let spool = Spool::open(args.spool)?;
    let config = TeachConfig {
        cell: args.place.cell.parse()?,
        task: args.task.parse()?,
        operator: args.operator.to_owned(),
        scaling: StickScaling {
            full_speed_mm: operator.full_speed_mm,
            deadzone: 0.0,
        },
        max_steps: 30 * 120,
        max_wait_ticks: 30 * 10,
        kind: vtp_proto::episode::EpisodeKind::Demonstration,
        lockstep: !args.place.real_time,
    };
    let bar = ProgressBar::new_spinner()
        .with_message("teaching on the simulated cell (scripted operator)");
    bar.enable_steady_tick(Duration::from_millis(100));
    let result = teach(&config, &mut camera, &mut teleop, &driver, &spool);
    bar.finish_and_clear();
    let stopped = driver.stop();
    let summary = result.context("teaching stopped")?;
    stopped.context("the robot stopped with an error")?;
    let truth = cell.ground_truth();
    println!(
        "episode {} of {}: {} steps, complete, in {}",
        summary.episode,
        summary.cell,
        summary.steps,
        summary.path.display()
    );
    println!(
        "block ended at {:.1}, {:.1} mm ({:.1} deg); goal {:.1}, {:.1}",
        truth.block.x_mm,
        truth.block.y_mm,
        truth.block.theta_rad.to_degrees(),
        goal[0],
        goal[1]
    );
    Ok(())
}

/// The teleop device of a real cell, with a line on how to use it: the
/// first connected gamepad, or the terminal's keyboard.
pub fn hardware_teleop(gamepad: bool) -> Result<Box<dyn vtp_edge::teleop::Teleop>> {
    use vtp_edge::teleop::gamepad::GamepadTeleop;
    use vtp_edge::teleop::keyboard::KeyboardTeleop;
    Ok(if gamepad {
        let pad = GamepadTeleop::open().context("cannot open the gamepad")?;
        eprintln!(
            "{}: left stick moves the hand, A or Start starts and ends the episode, B or Select stops; asked, X answers yes and Y no",
            pad.pad_name()
        );
        Box::new(pad)
    } else {
        let keyboard =
            KeyboardTeleop::open().context("the keyboard teleop needs an interactive terminal")?;
        eprint!(
            "arrows or W/A/S/D move the hand (Shift: half speed), Space starts and ends the episode, Esc stops; asked, Y or Enter answers yes and N no\r\n"
        );
        Box::new(keyboard)
    })
}

/// Teaching on a real cell: a camera, the controller, the keyboard or a
/// gamepad.
fn run_on_hardware(args: &TeachArgs<'_>) -> Result<()> {
    use vtp_edge::camera::opencv::OpenCvCamera;
    use vtp_edge::robot::{DriverConfig, RobotDriver};
    let (Some(source), Some(controller)) = (
        args.place.camera.as_deref(),
        args.place.controller.as_deref(),
    ) else {
        bail!(
            "give --sim, or both --camera SOURCE and --controller ADDR (the keyboard, or --gamepad, is the teleop device)"
        );
    };
    let mut camera = OpenCvCamera::open(source, vtp_proto::ImageSize::VGA, args.place.resize)
        .with_context(|| format!("cannot open camera {source}"))?;
    let mut teleop = hardware_teleop(args.gamepad)?;
    let driver = RobotDriver::connect(controller, DriverConfig::default())
        .with_context(|| format!("cannot take control of the robot at {controller}"))?;
    let spool = Spool::open(args.spool)?;
    let config = TeachConfig {
        cell: args.place.cell.parse()?,
        task: args.task.parse()?,
        operator: args.operator.to_owned(),
        scaling: StickScaling::default(),
        max_steps: 30 * 600,
        max_wait_ticks: 30 * 600,
        kind: vtp_proto::episode::EpisodeKind::Demonstration,
        lockstep: false,
    };
    let result = teach(&config, &mut camera, teleop.as_mut(), &driver, &spool);
    drop(teleop);
    let stopped = driver.stop();
    let summary = result.context("teaching stopped")?;
    stopped.context("the robot stopped with an error")?;
    println!(
        "episode {} of {}: {} steps, complete, in {}",
        summary.episode,
        summary.cell,
        summary.steps,
        summary.path.display()
    );
    Ok(())
}
