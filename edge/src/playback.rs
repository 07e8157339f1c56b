//! Playback: the 30 Hz loop that moves the robot from the camera, and its
//! safety monitor.
//!
//! Per tick: frame -> `Policy::step` (the model's preprocessing, factor
//! scores, MLP(FS(t), Movement(t-1)), eq. 3, novelty) -> clamp Movement(t)
//! to the taught envelope (largest taught step; taught hand workspace plus
//! a margin) -> the driver's target. The loop stops when eq. 3 holds, on a
//! safety stop, or at the time limit; on any stop other than eq. 3 the
//! driver is halted (no MOVE after the current controller cycle).
//!
//! Conventional teaching/playback (`replay`) sends a recorded episode's
//! movements open loop, for the paper's comparison.

use crate::camera::{CameraError, CameraSource};
use crate::robot::{DriverError, RobotDriver};
use crate::spool::{EpisodeReader, SpoolError};
use crate::teleop::{Teleop, TeleopError};
use serde::Serialize;
use std::time::{Duration, Instant};
use vtp_policy::{ComponentPrecision, Policy, PolicyError};
use vtp_proto::{Envelope, Model};

/// How playback runs and when it stops.
#[derive(Clone, Debug)]
pub struct PlaybackConfig {
    /// Component storage of the projection.
    pub precision: ComponentPrecision,
    /// Longest playback, in ticks (30 per second).
    pub max_steps: u64,
    /// Novelty above this stops (default: the model's own level).
    pub novelty_stop: Option<f32>,
    /// Hand feedback farther than this from the command stops, mm.
    pub max_divergence_mm: f32,
    /// No frame within this stops.
    pub frame_timeout: Duration,
    /// A tick's own computation longer than this stops.
    pub max_compute: Duration,
    /// Margin around the taught hand workspace, mm.
    pub workspace_margin_mm: f32,
    /// Allowed step as a multiple of the largest taught step.
    pub step_margin: f32,
}

impl Default for PlaybackConfig {
    fn default() -> Self {
        PlaybackConfig {
            precision: ComponentPrecision::Int8,
            max_steps: 30 * 60,
            novelty_stop: None,
            max_divergence_mm: 5.0,
            frame_timeout: Duration::from_millis(100),
            max_compute: Duration::from_millis(20),
            workspace_margin_mm: 20.0,
            step_margin: 1.2,
        }
    }
}

impl PlaybackConfig {
    /// The settings for a simulated cell in lockstep: its controller waits
    /// for the driver and its camera for the controller, so a slow tick or
    /// a late frame on a busy machine is not a robot's overrun or a dead
    /// camera. Those two limits are raised to 1 s (a hung loop still
    /// stops); every other rule is the real cell's.
    pub fn lockstep() -> PlaybackConfig {
        PlaybackConfig {
            max_compute: LOCKSTEP_LIMIT,
            frame_timeout: LOCKSTEP_LIMIT,
            ..PlaybackConfig::default()
        }
    }
}

/// Loop-overrun and frame-timeout limits in lockstep simulation.
const LOCKSTEP_LIMIT: Duration = Duration::from_secs(1);

/// Why playback stopped.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub enum StopCause {
    /// Eq. 3 held: the goal is reached.
    Terminated,
    /// The view is unlike anything taught (novelty above the level).
    Novelty { novelty: f32, limit: f32 },
    /// The hand does not follow the command (collision, slip).
    Divergence { divergence_mm: f32, limit_mm: f32 },
    /// No frame in time.
    FrameTimeout { waited_ms: f64, limit_ms: f64 },
    /// A tick's computation took too long.
    LoopOverrun { compute_ms: f64, limit_ms: f64 },
    /// The operator pressed stop or emergency stop.
    Operator,
    /// The time limit passed.
    TimeLimit { steps: u64 },
    /// A replayed episode ended.
    ReplayEnded,
}

impl StopCause {
    /// Whether the robot was halted for it (everything but reaching the
    /// goal or the end of a replay).
    pub fn is_safety_stop(&self) -> bool {
        !matches!(self, StopCause::Terminated | StopCause::ReplayEnded)
    }
}

/// What one tick saw, for the safety monitor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickObservation {
    /// Time spent waiting for the frame.
    pub frame_wait: Duration,
    /// Time spent computing this tick (after the frame arrived).
    pub compute: Duration,
    /// Novelty of the view.
    pub novelty: f32,
    /// Hand feedback minus command, mm.
    pub divergence_mm: f32,
    /// The operator's stop.
    pub operator_stop: bool,
    /// Ticks so far, this one included.
    pub steps: u64,
}

/// The safety rules, as a pure function of what a tick saw.
#[derive(Clone, Debug)]
pub struct SafetyMonitor {
    config: PlaybackConfig,
    novelty_limit: f32,
}

impl SafetyMonitor {
    /// Rules of `config`, novelty level from the config or the model.
    pub fn new(config: &PlaybackConfig, model_novelty_stop: f32) -> SafetyMonitor {
        SafetyMonitor {
            novelty_limit: config.novelty_stop.unwrap_or(model_novelty_stop),
            config: config.clone(),
        }
    }

    /// The first rule this tick breaks, if any.
    pub fn check(&self, tick: &TickObservation) -> Option<StopCause> {
        let config = &self.config;
        if tick.operator_stop {
            return Some(StopCause::Operator);
        }
        if tick.frame_wait > config.frame_timeout {
            return Some(StopCause::FrameTimeout {
                waited_ms: tick.frame_wait.as_secs_f64() * 1e3,
                limit_ms: config.frame_timeout.as_secs_f64() * 1e3,
            });
        }
        if tick.novelty > self.novelty_limit {
            return Some(StopCause::Novelty {
                novelty: tick.novelty,
                limit: self.novelty_limit,
            });
        }
        if tick.divergence_mm > config.max_divergence_mm {
            return Some(StopCause::Divergence {
                divergence_mm: tick.divergence_mm,
                limit_mm: config.max_divergence_mm,
            });
        }
        if tick.compute > config.max_compute {
            return Some(StopCause::LoopOverrun {
                compute_ms: tick.compute.as_secs_f64() * 1e3,
                limit_ms: config.max_compute.as_secs_f64() * 1e3,
            });
        }
        if tick.steps >= config.max_steps {
            return Some(StopCause::TimeLimit { steps: tick.steps });
        }
        None
    }
}

/// What a playback did (kept on disk as JSON).
#[derive(Clone, Debug, Serialize)]
pub struct PlaybackOutcome {
    /// Why it stopped.
    pub cause: StopCause,
    /// Ticks run.
    pub steps: u64,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// dE_S at the last tick (gray levels); NaN for a replay.
    pub final_score_error: f32,
    /// dE_P at the last tick (mm); NaN for a replay.
    pub final_position_error_mm: f32,
    /// Hand feedback per tick (x, y mm).
    pub hand_path_mm: Vec<[f32; 2]>,
    /// Per-tick computation time, ms: median.
    pub compute_ms_median: f64,
    /// Per-tick computation time, ms: 99th percentile.
    pub compute_ms_p99: f64,
    /// Per-tick computation time, ms: largest.
    pub compute_ms_max: f64,
    /// Ticks per [`COMPUTE_HISTOGRAM_BIN_MS`]-wide bin of computation
    /// time, from 0 ms; the last bin also counts every longer tick.
    pub compute_ms_histogram: Vec<u32>,
}

/// Width of a bin of [`PlaybackOutcome::compute_ms_histogram`], ms.
pub const COMPUTE_HISTOGRAM_BIN_MS: f64 = 0.05;
/// Bins of the histogram: 0 to 5 ms, then everything longer.
pub const COMPUTE_HISTOGRAM_BINS: usize = 101;

fn histogram(sorted_ms: &[f64]) -> Vec<u32> {
    let mut bins = vec![0u32; COMPUTE_HISTOGRAM_BINS];
    for &ms in sorted_ms {
        let bin = ((ms / COMPUTE_HISTOGRAM_BIN_MS) as usize).min(COMPUTE_HISTOGRAM_BINS - 1);
        bins[bin] += 1;
    }
    bins
}

/// Why playback could not run (as opposed to a stop it decided).
#[derive(Debug, thiserror::Error)]
pub enum PlaybackError {
    #[error("the model cannot be played: {0}")]
    Model(#[from] PolicyError),
    #[error("the model is for {model} frames, the camera gives {camera}")]
    ImageSize {
        model: vtp_proto::ImageSize,
        camera: vtp_proto::ImageSize,
    },
    #[error("camera: {0}")]
    Camera(#[from] CameraError),
    #[error("robot: {0}")]
    Robot(#[from] DriverError),
    #[error("teleop: {0}")]
    Teleop(#[from] TeleopError),
    #[error(transparent)]
    Spool(#[from] SpoolError),
}

fn percentile(sorted: &[f64], fraction: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let index = ((sorted.len() as f64 * fraction).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[index]
}

struct Timing(Vec<f64>);

impl Timing {
    fn outcome(
        mut self,
        cause: StopCause,
        started: Instant,
        errors: (f32, f32),
        hand_path_mm: Vec<[f32; 2]>,
    ) -> PlaybackOutcome {
        self.0.sort_by(f64::total_cmp);
        PlaybackOutcome {
            cause,
            steps: hand_path_mm.len() as u64,
            seconds: started.elapsed().as_secs_f64(),
            final_score_error: errors.0,
            final_position_error_mm: errors.1,
            compute_ms_median: percentile(&self.0, 0.5),
            compute_ms_p99: percentile(&self.0, 0.99),
            compute_ms_max: self.0.last().copied().unwrap_or(0.0),
            compute_ms_histogram: histogram(&self.0),
            hand_path_mm,
        }
    }
}

/// Plays `model` back until eq. 3, a safety stop or the time limit.
pub fn play(
    config: &PlaybackConfig,
    model: &Model,
    camera: &mut dyn CameraSource,
    robot: &RobotDriver,
    mut teleop: Option<&mut dyn Teleop>,
) -> Result<PlaybackOutcome, PlaybackError> {
    if camera.image() != model.image {
        return Err(PlaybackError::ImageSize {
            model: model.image,
            camera: camera.image(),
        });
    }
    let mut policy = Policy::new(model, config.precision)?;
    let monitor = SafetyMonitor::new(config, model.novelty.stop_threshold);
    let mut frame = vec![0u8; model.image.pixels()];
    let mut target = robot.status().commanded_mm;
    let mut previous = [0f32; 2];
    let mut path = Vec::new();
    let mut timing = Timing(Vec::new());
    let started = Instant::now();
    loop {
        let waiting = Instant::now();
        // No frame, no decision: hold the arm before reporting why.
        camera.capture(&mut frame).inspect_err(|_| robot.halt())?;
        let computing = Instant::now();
        let frame_wait = computing - waiting;
        let status = robot.status();
        let hand = [status.feedback.x, status.feedback.y];
        path.push(hand);
        let step = policy
            .step(&frame, previous, hand)
            .inspect_err(|_| robot.halt())?;
        let errors = (
            step.termination.score_error,
            step.termination.position_error_mm,
        );
        if step.termination.terminated {
            return Ok(timing.outcome(StopCause::Terminated, started, errors, path));
        }
        let operator_stop = match teleop.as_deref_mut() {
            Some(device) => {
                let input = device.poll()?;
                input.emergency_stop || input.stop_episode
            }
            None => false,
        };
        let divergence_mm = (status.feedback.x - status.commanded_mm[0])
            .hypot(status.feedback.y - status.commanded_mm[1]);
        let compute = computing.elapsed();
        timing.0.push(compute.as_secs_f64() * 1e3);
        let tick = TickObservation {
            frame_wait,
            compute,
            novelty: step.novelty,
            divergence_mm,
            operator_stop,
            steps: path.len() as u64,
        };
        if let Some(cause) = monitor.check(&tick) {
            robot.halt();
            return Ok(timing.outcome(cause, started, errors, path));
        }
        let movement = clamp_to_envelope(config, &model.envelope, &mut target, step.movement);
        robot.set_target(target)?;
        previous = movement;
    }
}

/// Clamps the network's `movement` to the taught envelope (its length to
/// `step_margin` x the largest taught step, then the target to the taught
/// hand workspace plus `workspace_margin_mm`), moves `target` (x, y first)
/// by it and returns the movement made: Movement(t - 1) of the next step.
pub fn clamp_to_envelope(
    config: &PlaybackConfig,
    envelope: &Envelope,
    target: &mut [f32],
    movement: [f32; 2],
) -> [f32; 2] {
    let max_step = envelope.max_step_mm * config.step_margin;
    let margin = config.workspace_margin_mm;
    let mut movement = movement;
    let length = movement[0].hypot(movement[1]);
    if length > max_step {
        movement = [
            movement[0] * max_step / length,
            movement[1] * max_step / length,
        ];
    }
    for axis in 0..2 {
        let low = envelope.hand_min_mm[axis] - margin;
        let high = envelope.hand_max_mm[axis] + margin;
        let wanted = (target[axis] + movement[axis]).clamp(low, high);
        movement[axis] = wanted - target[axis];
        target[axis] = wanted;
    }
    movement
}

/// Conventional teaching/playback: the episode's movements, open loop,
/// one per frame.
pub fn replay(
    config: &PlaybackConfig,
    episode: &EpisodeReader,
    camera: &mut dyn CameraSource,
    robot: &RobotDriver,
) -> Result<PlaybackOutcome, PlaybackError> {
    let mut frame = vec![0u8; camera.image().pixels()];
    let mut target = robot.status().commanded_mm;
    let mut path = Vec::new();
    let mut timing = Timing(Vec::new());
    // Open loop: no view to judge, so no novelty level.
    let monitor = SafetyMonitor::new(config, f32::INFINITY);
    let started = Instant::now();
    for sequence in 0..episode.steps() {
        let waiting = Instant::now();
        camera.capture(&mut frame).inspect_err(|_| robot.halt())?;
        let computing = Instant::now();
        let status = robot.status();
        path.push([status.feedback.x, status.feedback.y]);
        let movement = episode.step(sequence)?.movement_mm;
        target[0] += movement[0];
        target[1] += movement[1];
        robot.set_target(target)?;
        let compute = computing.elapsed();
        timing.0.push(compute.as_secs_f64() * 1e3);
        let divergence_mm = (status.feedback.x - status.commanded_mm[0])
            .hypot(status.feedback.y - status.commanded_mm[1]);
        let tick = TickObservation {
            frame_wait: computing - waiting,
            compute,
            novelty: 0.0,
            divergence_mm,
            operator_stop: false,
            steps: path.len() as u64,
        };
        if let Some(cause) = monitor.check(&tick) {
            robot.halt();
            return Ok(timing.outcome(cause, started, (f32::NAN, f32::NAN), path));
        }
    }
    Ok(timing.outcome(StopCause::ReplayEnded, started, (f32::NAN, f32::NAN), path))
}

#[cfg(test)]
mod tests;
