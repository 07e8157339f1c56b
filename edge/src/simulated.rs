//! A simulated cell assembled for the edge agent: the controller simulator
//! on a loopback UDP port, the world and its camera. The agent reaches it
//! exactly as it reaches real hardware: the robot through
//! [`RobotDriver`](crate::robot::RobotDriver) over UDP, the camera through
//! [`SimCamera`]; the scripted operator through the [`Teleop`] trait.

use crate::camera::SimCamera;
use crate::robot::{DriverConfig, DriverError, RobotDriver};
use crate::teleop::ScriptedTeleop;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, PoisonError};
use vtp_sim::camera::CameraConfig;
use vtp_sim::cell::{GroundTruth, Pacing, SimCell};
use vtp_sim::controller::{ControllerConfig, ControllerSim};
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_sim::world::{BlockPose, Variation, WorldConfig};

/// Communication timeout of the simulated cell's controller (the RV-1A
/// default the simulator models otherwise: 200 ms).
pub const SIMULATED_LINK_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// How the driver of a simulated cell is paced.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DriverClock {
    /// The next packet as soon as the reply is in: the cell runs faster
    /// than real time, consistently (its clock is the packet count).
    Lockstep,
    /// One packet per controller cycle of wall-clock time, as a real
    /// controller needs.
    RealTime,
}

/// How to set the simulated cell up.
#[derive(Clone, Debug)]
pub struct SimulatedCellConfig {
    /// Initial block pose.
    pub block: BlockPose,
    /// Initial hand position, mm (the controller's home).
    pub hand_mm: [f32; 2],
    /// Lamps on.
    pub lamps: Lamps,
    /// Camera (noise seed etc.).
    pub camera: CameraConfig,
    /// Run-to-run variation of friction and block placement (`None`: the
    /// nominal world, exactly).
    pub variation: Option<u64>,
}

/// Why a simulated cell could not be started or driven.
#[derive(Debug, thiserror::Error)]
pub enum SimulatedCellError {
    #[error("cannot start the simulated controller: {0}")]
    Controller(#[from] std::io::Error),
    #[error("cannot take control of the simulated robot: {0}")]
    Driver(#[from] DriverError),
}

impl SimulatedCellConfig {
    /// The nominal cell (the original lamps, no run-to-run variation) with
    /// the block and hand where a start puts them, its camera's noise
    /// seeded by `seed`: what teaching and the lockstep evaluations use.
    pub fn nominal(block: BlockPose, hand_mm: [f32; 2], seed: u64) -> SimulatedCellConfig {
        SimulatedCellConfig {
            block,
            hand_mm,
            lamps: Lamps::original(),
            camera: CameraConfig {
                seed,
                ..CameraConfig::default()
            },
            variation: None,
        }
    }
}

/// The running simulated cell.
pub struct SimulatedCell {
    controller: Arc<ControllerSim>,
    cell: Arc<Mutex<SimCell>>,
}

impl SimulatedCell {
    /// Starts the controller simulator on 127.0.0.1 (a free port) and the
    /// world.
    pub fn start(config: &SimulatedCellConfig) -> std::io::Result<SimulatedCell> {
        let mut controller_config = ControllerConfig::default();
        controller_config.home.x = config.hand_mm[0];
        controller_config.home.y = config.hand_mm[1];
        // The cell runs as fast as the driver talks (its clock is the
        // controller's cycles), so a wall-clock pause of a starved process
        // on a loaded machine is not a dead link; a driver that really
        // stopped talking still trips the alarm.
        controller_config.timeout = SIMULATED_LINK_TIMEOUT;
        let controller = Arc::new(ControllerSim::spawn("127.0.0.1:0", controller_config)?);
        let (world, block) = match config.variation {
            Some(seed) => {
                let variation = Variation::of(seed);
                (
                    variation.apply(&WorldConfig::default()),
                    variation.place(config.block),
                )
            }
            None => (WorldConfig::default(), config.block),
        };
        let cell = SimCell::new(
            &world,
            config.camera.clone(),
            config.lamps,
            block,
            config.hand_mm,
            // The controller's cycles are the clock; see SimCamera.
            Pacing::AsFastAsPossible,
        );
        Ok(SimulatedCell {
            controller,
            cell: Arc::new(Mutex::new(cell)),
        })
    }

    /// Starts the cell and connects the product's driver to its
    /// controller over UDP, as an agent on a real cell does: in lockstep
    /// (`real_time: false`, the cell as fast as the driver talks, which
    /// the evaluation, the demo and the tests use) or at the controller's
    /// wall-clock cycle.
    pub fn start_with_driver(
        config: &SimulatedCellConfig,
        clock: DriverClock,
    ) -> Result<(SimulatedCell, RobotDriver), SimulatedCellError> {
        let cell = SimulatedCell::start(config)?;
        let defaults = DriverConfig::default();
        let driver_config = match clock {
            DriverClock::RealTime => DriverConfig {
                real_time: true,
                ..defaults
            },
            // Nothing runs against the wall clock in lockstep, so a
            // machine that holds the cell's threads off (a build beside a
            // benchmark on two cores) is not a dead link: the driver is as
            // patient as the lockstep camera. One `vtp bench coverage` run
            // lost its cell this way (5 late replies in a row) and failed
            // whole.
            DriverClock::Lockstep => DriverConfig {
                real_time: false,
                max_lost_replies: lockstep_lost_replies(defaults.reply_timeout),
                ..defaults
            },
        };
        let driver = RobotDriver::connect(cell.controller_address(), driver_config)?;
        Ok((cell, driver))
    }

    /// Where the simulated controller listens.
    pub fn controller_address(&self) -> SocketAddr {
        self.controller.local_addr()
    }

    /// The controller simulator (for its status).
    pub fn controller(&self) -> &ControllerSim {
        &self.controller
    }

    /// The cell's camera.
    pub fn camera(&self) -> SimCamera {
        SimCamera::new(Arc::clone(&self.cell), Arc::clone(&self.controller))
    }

    /// The scripted operator, looking at this cell.
    pub fn scripted_operator(
        &self,
        config: OperatorConfig,
        goal_mm: [f32; 2],
    ) -> ScriptedTeleop<impl FnMut() -> (BlockPose, [f32; 2]) + Send + use<>> {
        let cell = Arc::clone(&self.cell);
        ScriptedTeleop::new(config, goal_mm, move || {
            let truth = cell
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .ground_truth();
            (truth.block, truth.hand_mm)
        })
    }

    /// The simulator's stand-in for a person's hands: puts the block down
    /// at `block`, at rest (the part put back for a retake).
    pub fn put_block(&self, block: BlockPose) {
        self.cell
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .put_block(block);
    }

    /// The evaluation camera: true block and hand poses now.
    pub fn ground_truth(&self) -> GroundTruth {
        self.cell
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .ground_truth()
    }
}

/// Lost replies in a row a lockstep driver takes before it stops: as many
/// reply timeouts as fit in [`crate::camera::LOCKSTEP_FRAME_TIMEOUT`].
fn lockstep_lost_replies(reply_timeout: std::time::Duration) -> u32 {
    let timeouts =
        crate::camera::LOCKSTEP_FRAME_TIMEOUT.as_millis() / reply_timeout.as_millis().max(1);
    timeouts.clamp(1, u128::from(u32::MAX)) as u32
}
