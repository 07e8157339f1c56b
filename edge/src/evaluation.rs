//! Evaluation on the simulated cell: play a model (or replay an episode)
//! on a fresh simulated cell from a chosen start and measure where the
//! block ends, against the simulator's ground truth.
//!
//! This is how `vtp eval` and the demo's tables check a model on cases a
//! person chooses. The product's path is unchanged (MXT over UDP, camera
//! frames); ground truth is read only after the playback, to score it.

use crate::playback::{PlaybackConfig, PlaybackError, PlaybackOutcome, StopCause, play, replay};
use crate::robot::{DriverConfig, DriverError, RobotDriver};
use crate::simulated::{SimulatedCell, SimulatedCellConfig};
use crate::spool::EpisodeReader;
use serde::Serialize;
use vtp_proto::Model;
use vtp_sim::camera::CameraConfig;
use vtp_sim::lamps::Lamps;
use vtp_sim::world::BlockPose;

/// Where a playback starts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Start {
    /// The block's pose, robot base frame (x, y mm; theta radians;
    /// serialised as x, y mm and theta degrees).
    #[serde(serialize_with = "pose_as_mm_deg")]
    pub block: BlockPose,
    /// The hand's position, mm.
    pub hand_mm: [f32; 2],
}

fn pose_as_mm_deg<S: serde::Serializer>(pose: &BlockPose, s: S) -> Result<S::Ok, S::Error> {
    [pose.x_mm, pose.y_mm, pose.theta_rad.to_degrees()].serialize(s)
}

/// The target pose of the block.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Goal {
    /// Where the block should end, mm.
    pub position_mm: [f32; 2],
    /// Its orientation there, radians.
    pub theta_rad: f32,
}

/// How to evaluate.
#[derive(Clone, Debug)]
pub struct EvaluationConfig {
    /// The block's target.
    pub goal: Goal,
    /// Lamps during playback.
    pub lamps: Lamps,
    /// Camera noise seed, and the seed of the cell's run-to-run variation.
    pub seed: u64,
    /// Vary the cell with `seed` (friction, exact placement) as a new run
    /// of a real cell would; `false` plays the nominal world.
    pub vary: bool,
    /// The playback loop's settings.
    pub playback: PlaybackConfig,
}

impl EvaluationConfig {
    /// Settings for lockstep simulation ([`PlaybackConfig::lockstep`]).
    pub fn lockstep(goal: Goal, lamps: Lamps, seed: u64) -> EvaluationConfig {
        EvaluationConfig {
            goal,
            lamps,
            seed,
            vary: true,
            playback: PlaybackConfig::lockstep(),
        }
    }
}

/// What happened from one start.
#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    /// The start.
    pub start: Start,
    /// Eq. 3 ended it (the goal reached in the model's judgement).
    pub terminated: bool,
    /// Why it stopped.
    pub cause: StopCause,
    /// Block centre to the goal at the end, mm.
    pub positional_error_mm: f32,
    /// Block orientation against the goal's, degrees (absolute; the block
    /// is the same under a half turn).
    pub orientational_error_deg: f32,
    /// Where the block ended (x, y mm, theta degrees).
    pub block_end: [f32; 3],
    /// Ticks run.
    pub steps: u64,
    /// Wall-clock seconds (the simulator runs faster than real time).
    pub seconds: f64,
    /// The loop's record (hand path, timing).
    pub outcome: PlaybackOutcome,
}

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvaluationError {
    #[error("the simulated cell: {0}")]
    Cell(String),
    #[error(transparent)]
    Driver(#[from] DriverError),
    #[error(transparent)]
    Playback(#[from] PlaybackError),
}

fn fresh_cell(
    start: &Start,
    config: &EvaluationConfig,
) -> Result<(SimulatedCell, RobotDriver), EvaluationError> {
    let cell = SimulatedCell::start(&SimulatedCellConfig {
        block: start.block,
        hand_mm: start.hand_mm,
        lamps: config.lamps,
        camera: CameraConfig {
            seed: config.seed,
            ..CameraConfig::default()
        },
        variation: config.vary.then_some(config.seed),
    })
    .map_err(|error| EvaluationError::Cell(error.to_string()))?;
    let driver = RobotDriver::connect(
        cell.controller_address(),
        DriverConfig {
            real_time: false,
            ..DriverConfig::default()
        },
    )?;
    Ok((cell, driver))
}

fn score(start: Start, cell: &SimulatedCell, goal: &Goal, outcome: PlaybackOutcome) -> Evaluation {
    let block = cell.ground_truth().block;
    let turn = (block.theta_rad - goal.theta_rad).to_degrees();
    let turn = (turn + 90.0).rem_euclid(180.0) - 90.0;
    Evaluation {
        start,
        terminated: outcome.cause == StopCause::Terminated,
        cause: outcome.cause.clone(),
        positional_error_mm: (block.x_mm - goal.position_mm[0])
            .hypot(block.y_mm - goal.position_mm[1]),
        orientational_error_deg: turn.abs(),
        block_end: [block.x_mm, block.y_mm, block.theta_rad.to_degrees()],
        steps: outcome.steps,
        seconds: outcome.seconds,
        outcome,
    }
}

/// Plays `model` from `start` on a fresh simulated cell.
pub fn evaluate_model(
    model: &Model,
    start: Start,
    config: &EvaluationConfig,
) -> Result<Evaluation, EvaluationError> {
    let (cell, driver) = fresh_cell(&start, config)?;
    let outcome = play(&config.playback, model, &mut cell.camera(), &driver, None);
    let stopped = driver.stop();
    let outcome = outcome?;
    // After a safety stop the driver reports the halt; that is the outcome.
    if !outcome.cause.is_safety_stop() {
        stopped?;
    }
    Ok(score(start, &cell, &config.goal, outcome))
}

/// Replays a recorded episode's movements open loop (conventional
/// teaching/playback) from `start` on a fresh simulated cell.
pub fn evaluate_replay(
    episode: &EpisodeReader,
    start: Start,
    config: &EvaluationConfig,
) -> Result<Evaluation, EvaluationError> {
    let (cell, driver) = fresh_cell(&start, config)?;
    let outcome = replay(&config.playback, episode, &mut cell.camera(), &driver);
    let stopped = driver.stop();
    let outcome = outcome?;
    if !outcome.cause.is_safety_stop() {
        stopped?;
    }
    Ok(score(start, &cell, &config.goal, outcome))
}
