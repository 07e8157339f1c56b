//! The teaching loop: camera frame -> teleop -> robot target, each step
//! recorded.
//!
//! Paced by the camera (30 Hz). Per tick: take the frame, read the teleop
//! device, turn its stick into Movement(t), record (frame, Movement(t),
//! hand feedback, capture time) through the recorder, and move the robot's
//! target by Movement(t). The loop never waits on the disk (the recorder
//! queues) or the network (the driver's own thread talks to the
//! controller).
//!
//! At the edge of the arm's reach the stick's push past it is held: the
//! hand slides along the edge if one axis of the push still fits, or stays
//! where it is, and the step records the movement the arm was given, so
//! the episode goes on and its labels match what the camera saw (a
//! teach pendant stops at the limit, it does not end the program).
//!
//! The loop moves the robot by exactly the Movement(t) it records: a
//! disturbance of the executed motion (DART) is the simulated world's
//! business, applied by the simulator's own teaching, never by the agent
//! that runs beside a real robot.

use crate::camera::{CameraError, CameraSource};
use crate::recorder::{Recorder, RecorderError};
use crate::robot::{DriverError, RV1A_REACH, RobotDriver};
use crate::spool::{EpisodeSummary, Spool, SpoolError};
use crate::teleop::{StickScaling, Teleop, TeleopError};
use std::time::{SystemTime, UNIX_EPOCH};
use vtp_proto::episode::{EpisodeKind, EpisodeStart, Step};
use vtp_proto::ids::{CellId, TaskId};

/// What to teach and how.
#[derive(Clone, Debug)]
pub struct TeachConfig {
    /// The cell recording: every episode it spools is named by it.
    pub cell: CellId,
    /// What is taught: the trainer keeps episodes, and fits models, per
    /// task.
    pub task: TaskId,
    /// Who teaches.
    pub operator: String,
    /// Stick to Movement(t).
    pub scaling: StickScaling,
    /// An episode longer than this is stopped (incomplete).
    pub max_steps: u64,
    /// Ticks to wait for the operator's start before giving up.
    pub max_wait_ticks: u64,
    /// A demonstration, or the takeover of a playback this teaching
    /// continues (see [`crate::takeover`]).
    pub kind: EpisodeKind,
    /// The cell is simulated in lockstep (its clock waits for this loop),
    /// so the recorder may wait for the disk instead of stopping the
    /// episode. Must be false on a real cell, whose loop never waits on
    /// the disk.
    pub lockstep: bool,
}

impl TeachConfig {
    /// The simulator's scripted operator teaching `task` on a lockstep
    /// simulated cell: its stick at full speed is `operator.full_speed_mm`
    /// (no deadzone), 3000 steps at most (100 s), and it must start within
    /// a second. Tests and the demo teach this way.
    #[cfg(feature = "sim")]
    pub fn scripted(
        cell: CellId,
        task: TaskId,
        operator: &vtp_sim::operator::OperatorConfig,
    ) -> TeachConfig {
        TeachConfig {
            cell,
            task,
            operator: "scripted operator".into(),
            scaling: StickScaling {
                full_speed_mm: operator.full_speed_mm,
                deadzone: 0.0,
            },
            max_steps: 3000,
            max_wait_ticks: 30,
            kind: EpisodeKind::Demonstration,
            lockstep: true,
        }
    }
}

/// Why teaching ended without a complete episode.
#[derive(Debug, thiserror::Error)]
pub enum TeachError {
    #[error("camera: {0}")]
    Camera(#[from] CameraError),
    #[error("robot: {0}")]
    Robot(#[from] DriverError),
    #[error("teleop: {0}")]
    Teleop(#[from] TeleopError),
    #[error(transparent)]
    Spool(#[from] SpoolError),
    #[error(transparent)]
    Recorder(#[from] RecorderError),
    #[error(
        "emergency stop by the operator after {steps} steps; the robot holds; the episode is kept as incomplete"
    )]
    EmergencyStop { steps: u64 },
    #[error("the episode reached {steps} steps without an end; stopped and kept as incomplete")]
    TooLong { steps: u64 },
    #[error("the operator did not start an episode within {ticks} ticks")]
    NeverStarted { ticks: u64 },
    #[error(
        "the hand did not get back to where the playback started within {ticks} ticks ({distance_mm:.1} mm away); the robot holds"
    )]
    NotReturned { ticks: u64, distance_mm: f32 },
}

/// Teaches one episode into the spool.
pub fn teach(
    config: &TeachConfig,
    camera: &mut dyn CameraSource,
    teleop: &mut dyn Teleop,
    robot: &RobotDriver,
    spool: &Spool,
) -> Result<EpisodeSummary, TeachError> {
    let image = camera.image();
    let mut frame = vec![0u8; image.pixels()];
    let mut target = robot.status().commanded_mm;
    let mut recording: Option<(Recorder, u64, u64)> = None; // recorder, steps, start ns
    let mut waited = 0u64;
    // Said once per episode, not at every held tick.
    let mut at_reach_limit = false;
    loop {
        let info = camera.capture(&mut frame)?;
        let input = teleop.poll()?;
        if input.emergency_stop {
            robot.set_target(robot.status().commanded_mm).ok();
            let steps = match recording {
                Some((recorder, ..)) => recorder.abort()?,
                None => 0,
            };
            return Err(TeachError::EmergencyStop { steps });
        }
        if recording.is_none() {
            if !input.start_episode {
                waited += 1;
                if waited > config.max_wait_ticks {
                    return Err(TeachError::NeverStarted { ticks: waited });
                }
                continue;
            }
            let episode = spool.next_episode(&config.cell)?;
            let writer = spool.begin(EpisodeStart {
                cell: config.cell.clone(),
                task: config.task.clone(),
                episode,
                image,
                operator: config.operator.clone(),
                started_unix_ms: SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .map_or(0, |elapsed| elapsed.as_millis() as u64),
                kind: config.kind.clone(),
            })?;
            let recorder = if config.lockstep {
                Recorder::start_lockstep(writer)
            } else {
                Recorder::start(writer)
            };
            recording = Some((recorder, 0, info.capture_ns));
        }
        let (recorder, steps, start_ns) = recording.as_mut().expect("recording");
        let ticked = record_tick(
            config,
            robot,
            &frame,
            info.capture_ns,
            &input.stick,
            &mut target,
            recorder,
            steps,
            *start_ns,
            &mut at_reach_limit,
        );
        if let Err(error) = ticked {
            // What was recorded is written out before the error returns
            // (the episode stays incomplete), so whoever handles the error
            // finds the spool settled.
            let (recorder, ..) = recording.take().expect("recording");
            let _ = recorder.abort();
            return Err(error);
        }
        if input.stop_episode {
            let (recorder, ..) = recording.take().expect("recording");
            return Ok(recorder.finish()?);
        }
        if *steps >= config.max_steps {
            let (recorder, steps, _) = recording.take().expect("recording");
            recorder.abort()?;
            return Err(TeachError::TooLong { steps });
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn record_tick(
    config: &TeachConfig,
    robot: &RobotDriver,
    frame: &[u8],
    capture_ns: u64,
    stick: &[f32; 2],
    target: &mut [f32; 3],
    recorder: &mut Recorder,
    steps: &mut u64,
    start_ns: u64,
    at_reach_limit: &mut bool,
) -> Result<(), TeachError> {
    let wanted = config.scaling.movement(*stick);
    let movement = within_reach(*target, wanted);
    if movement != wanted && !*at_reach_limit {
        *at_reach_limit = true;
        tracing::warn!(
            cell = %config.cell,
            step = *steps,
            "the hand is at the edge of the arm's reach: the push past it is held (recorded as the movement the arm got); steer back inside to go on"
        );
    }
    let feedback = robot.status().feedback;
    recorder.record(Step {
        sequence: *steps,
        capture_ns: capture_ns.saturating_sub(start_ns),
        frame: frame.to_vec(),
        movement_mm: movement,
        hand_mm: [feedback.x, feedback.y, feedback.z],
    })?;
    *steps += 1;
    target[0] += movement[0];
    target[1] += movement[1];
    robot.set_target(*target)?;
    Ok(())
}

/// How far inside the arm's reach a held hand is kept, mm: the controller
/// checks the points its motion passes through, not only the targets, and
/// a turn along the edge can cut a corner of a step's length.
pub const REACH_MARGIN_MM: f32 = 2.0;

/// The part of `wanted` (x, y mm) the target may take from `target`: all
/// of it, else the one axis that keeps it (sliding along the edge), else
/// none. A move is kept when it ends [`REACH_MARGIN_MM`] inside the reach,
/// or at least no deeper into that margin than the target already is
/// (back out of it, or along it). A movement that is not a number is
/// passed on, for the driver to refuse.
fn within_reach(target: [f32; 3], wanted: [f32; 2]) -> [f32; 2] {
    if !wanted.iter().all(|v| v.is_finite()) {
        return wanted;
    }
    let into_margin = |x: f32, y: f32| {
        let radius = x.hypot(y);
        (RV1A_REACH.min_radius_mm + REACH_MARGIN_MM - radius)
            .max(radius - (RV1A_REACH.max_radius_mm - REACH_MARGIN_MM))
            .max(0.0)
    };
    let now = into_margin(target[0], target[1]);
    let fits = |movement: [f32; 2]| {
        let (x, y) = (target[0] + movement[0], target[1] + movement[1]);
        RV1A_REACH.contains([x, y, target[2]]) && into_margin(x, y) <= now
    };
    [wanted, [wanted[0], 0.0], [0.0, wanted[1]]]
        .into_iter()
        .find(|&movement| fits(movement))
        .unwrap_or([0.0, 0.0])
}
