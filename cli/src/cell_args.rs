//! Where teaching or playback happens: the simulated cell, or a real cell
//! given by its camera and its controller.

use crate::sim_cmd::numbers;
use anyhow::{Context, Result};
use vtp_edge::robot::RobotDriver;
use vtp_edge::simulated::{DriverClock, SimulatedCell, SimulatedCellConfig};
use vtp_sim::camera::CameraConfig;
use vtp_sim::world::BlockPose;

/// Longest time limit a playback takes, seconds: a day (a longer one is a
/// typo, not a task).
const MAX_TIME_LIMIT_S: f32 = 86_400.0;

/// `--max-seconds`: a positive, finite number of seconds up to a day
/// (NaN or a negative limit would end the playback at once, silently).
pub fn parse_time_limit(text: &str) -> Result<f32, String> {
    match text.trim().parse::<f32>() {
        Ok(seconds) if seconds > 0.0 && seconds <= MAX_TIME_LIMIT_S => Ok(seconds),
        _ => Err(format!(
            "{text:?} is not a time limit: give seconds, more than 0 and at most {MAX_TIME_LIMIT_S}"
        )),
    }
}

/// The cell options shared by `vtp teach` and `vtp play`.
#[derive(clap::Args, Debug)]
pub struct CellArgs {
    /// This cell's ID.
    #[arg(long, default_value = "cell-1")]
    pub cell: String,
    /// Use the simulated cell.
    #[arg(long, conflicts_with_all = ["camera", "controller"])]
    pub sim: bool,
    /// Camera: a device number, a video file, an image-sequence pattern
    /// (frames/f_%04d.png) or a GStreamer pipeline (with `!`).
    #[arg(long, value_name = "SOURCE")]
    pub camera: Option<String>,
    /// The robot's controller, e.g. 192.168.0.20:10000.
    #[arg(long, value_name = "ADDR")]
    pub controller: Option<String>,
    /// Scale camera frames of another size to the model's (640 x 480).
    #[arg(long)]
    pub resize: bool,
    /// Simulated block start X,Y,THETA (mm, mm, degrees).
    #[arg(long, default_value = "265,-10,0", allow_hyphen_values = true)]
    pub block: String,
    /// Simulated hand start X,Y (mm).
    #[arg(long, default_value = "200,-30", allow_hyphen_values = true)]
    pub hand: String,
    /// Lamps of the simulated cell: original, darker or a list like 1,3,5.
    #[arg(long, default_value = "original")]
    pub lamps: String,
    /// Run the simulated cell at 30 Hz wall-clock time instead of as fast
    /// as possible.
    #[arg(long)]
    pub real_time: bool,
}

impl CellArgs {
    /// The simulated cell these options describe (camera noise and cell
    /// variation from `seed`), with the robot driver connected to its
    /// controller over UDP.
    pub fn simulated(&self, seed: u64) -> Result<(SimulatedCell, RobotDriver)> {
        let [x, y, theta] = numbers::<3>(&self.block, "--block")?;
        let hand = numbers::<2>(&self.hand, "--hand")?;
        let block = BlockPose {
            x_mm: x,
            y_mm: y,
            theta_rad: theta.to_radians(),
        };
        vtp_sim::placement::check_start(block, hand).context("--block and --hand")?;
        Ok(SimulatedCell::start_with_driver(
            &SimulatedCellConfig {
                block,
                hand_mm: hand,
                lamps: self.lamps.parse()?,
                camera: CameraConfig {
                    seed,
                    ..CameraConfig::default()
                },
                variation: Some(seed),
            },
            if self.real_time {
                DriverClock::RealTime
            } else {
                DriverClock::Lockstep
            },
        )?)
    }
}

/// A `--cell` filter: none, or a valid cell ID.
pub fn cell_filter(text: Option<&str>) -> anyhow::Result<Option<vtp_proto::ids::CellId>> {
    use anyhow::Context;
    text.map(str::parse)
        .transpose()
        .with_context(|| format!("--cell {:?}", text.unwrap_or_default()))
}
