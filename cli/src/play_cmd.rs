//! `vtp play`: play a model back (or replay an episode) on the cell.

use crate::model_cmd;
use crate::sim_cmd::numbers;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};
use vtp_edge::camera::CameraSource;
use vtp_edge::camera::opencv::OpenCvCamera;
use vtp_edge::playback::{PlaybackConfig, play, replay};
use vtp_edge::robot::{DriverConfig, RobotDriver};
use vtp_edge::simulated::SimulatedCell;
use vtp_edge::spool::EpisodeReader;
use vtp_edge::teleop::{Teleop, TeleopInput};
use vtp_policy::ComponentPrecision;

pub struct PlayArgs<'a> {
    pub place: &'a crate::cell_args::CellArgs,
    /// A model file, or NAME@VERSION in the registry.
    pub model: Option<&'a str>,
    /// How to reach the registry.
    pub bus: &'a crate::service_cmd::BusArgs,
    pub replay: Option<&'a Path>,
    pub goal: Option<&'a str>,
    pub seed: u64,
    pub precision: ComponentPrecision,
    pub max_seconds: f32,
    pub outcomes: &'a Path,
    pub json: bool,
}

/// Ctrl-C as the operator's stop button during playback.
struct CtrlCStop(std::sync::Arc<std::sync::atomic::AtomicBool>);

impl Teleop for CtrlCStop {
    fn name(&self) -> &str {
        "Ctrl-C"
    }
    fn poll(&mut self) -> Result<TeleopInput, vtp_edge::teleop::TeleopError> {
        Ok(TeleopInput {
            emergency_stop: self.0.load(std::sync::atomic::Ordering::SeqCst),
            ..TeleopInput::default()
        })
    }
}

pub fn run(args: &PlayArgs<'_>) -> Result<()> {
    let cell_id: vtp_proto::ids::CellId = args.place.cell.parse()?;
    let goal = args
        .goal
        .map(|goal| numbers::<2>(goal, "--goal"))
        .transpose()?;
    let model = args
        .model
        .map(|model| model_cmd::load_file_or_version(model, args.bus))
        .transpose()?;
    // Read (and refuse) the episode before anything moves.
    let episode = args
        .replay
        .map(|path| {
            EpisodeReader::open_complete(path)
                .with_context(|| format!("cannot replay episode {}", path.display()))
        })
        .transpose()?;
    let image = model
        .as_ref()
        .map_or(vtp_proto::ImageSize::VGA, |(m, ..)| m.image);
    // The simulated cell, or a camera and a controller.
    let (simulated, driver, mut camera): (
        Option<SimulatedCell>,
        RobotDriver,
        Box<dyn CameraSource>,
    ) = if args.place.sim {
        let (cell, driver) = args.place.simulated(args.seed)?;
        let camera = Box::new(cell.camera());
        (Some(cell), driver, camera)
    } else {
        let (Some(source), Some(controller)) = (
            args.place.camera.as_deref(),
            args.place.controller.as_deref(),
        ) else {
            bail!("give --sim, or both --camera SOURCE and --controller ADDR");
        };
        let camera = OpenCvCamera::open(source, image, args.place.resize)
            .with_context(|| format!("cannot open camera {source}"))?;
        let driver = RobotDriver::connect(controller, DriverConfig::default())
            .with_context(|| format!("cannot take control of the robot at {controller}"))?;
        (None, driver, Box::new(camera))
    };
    let pressed = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = std::sync::Arc::clone(&pressed);
    ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst))
        .context("cannot install the Ctrl-C handler")?;
    let mut stop_button = CtrlCStop(pressed);
    let base = if args.place.sim && !args.place.real_time {
        PlaybackConfig::lockstep()
    } else {
        PlaybackConfig::default()
    };
    let config = PlaybackConfig {
        precision: args.precision,
        max_steps: (args.max_seconds * 30.0).max(1.0) as u64,
        ..base
    };
    let outcome = match (&model, &episode) {
        (Some((model, hash, _)), None) => {
            eprintln!("playing model {hash}");
            play(
                &config,
                model,
                camera.as_mut(),
                &driver,
                Some(&mut stop_button),
            )?
        }
        (None, Some(episode)) => replay(&config, episode, camera.as_mut(), &driver)?,
        _ => bail!("give exactly one of --model FILE or --replay EPISODE"),
    };
    let stopped = driver.stop();
    let truth = simulated.as_ref().map(|cell| cell.ground_truth());
    let error_mm = truth
        .zip(goal)
        .map(|(truth, goal)| (truth.block.x_mm - goal[0]).hypot(truth.block.y_mm - goal[1]));
    let record = serde_json::json!({
        "cell": cell_id.as_str(),
        "model": args.model,
        "replay": args.replay.map(|p| p.display().to_string()),
        "camera": args.place.camera,
        "controller": args.place.controller,
        "outcome": outcome,
        "ground_truth": truth.map(|truth| serde_json::json!({
            "block_mm": [truth.block.x_mm, truth.block.y_mm],
            "block_deg": truth.block.theta_rad.to_degrees(),
            "hand_mm": truth.hand_mm,
            "goal_mm": goal,
            "positional_error_mm": error_mm,
        })),
        "driver_stopped_cleanly": stopped.is_ok(),
    });
    let directory: PathBuf = args.outcomes.join(cell_id.as_str());
    std::fs::create_dir_all(&directory)
        .with_context(|| format!("cannot create {}", directory.display()))?;
    let stamp = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    let path = directory.join(format!("playback-{stamp}.json"));
    vtp_files::write_atomically(
        &path,
        serde_json::to_string_pretty(&record)?.as_bytes(),
        vtp_files::Access::Shared,
    )?;
    if args.json {
        println!("{record}");
    } else {
        println!(
            "{} after {} steps ({:.2} s); dE_S {:.0}, dE_P {:.2} mm",
            outcome.cause,
            outcome.steps,
            outcome.seconds,
            outcome.final_score_error,
            outcome.final_position_error_mm
        );
        if let Some(truth) = truth {
            println!(
                "block at {:.2}, {:.2} mm ({:.1} deg){}",
                truth.block.x_mm,
                truth.block.y_mm,
                truth.block.theta_rad.to_degrees(),
                error_mm.map_or(String::new(), |e| format!(", {e:.2} mm from the goal"))
            );
        }
        println!(
            "loop compute per tick: median {:.3} ms, p99 {:.3} ms, max {:.3} ms; outcome kept in {}",
            outcome.compute_ms_median,
            outcome.compute_ms_p99,
            outcome.compute_ms_max,
            path.display()
        );
    }
    stopped.context("the robot stopped with an error")?;
    Ok(())
}
