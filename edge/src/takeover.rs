//! After a playback stops short, the operator takes over from where the
//! arm and the part are now, and the takeover is recorded as a
//! correction: the demonstration of exactly the case the model failed on.
//!
//! The cell does not go back to square one. A playback that a safety rule
//! stopped (watchdog, novelty, the operator's stop button...) leaves the
//! driver halted with the arm held; [`take_over`] ends the halt on the
//! operator's decision and runs the ordinary teaching loop from there,
//! with the same teleop device as for teaching. The episode it records is
//! an [`EpisodeKind::Correction`] naming the playback it continues, and it
//! is spooled and streamed like any demonstration, so the spool's
//! guarantees (nothing recorded is lost, a crash keeps what came before)
//! hold for it unchanged.
//!
//! What is recorded: the takeover alone (every step the operator's,
//! `policy_steps_recorded` 0). HG-DAgger trains on the human's steps only
//! and Sirius gives the robot's last seconds before a takeover no weight;
//! the record format can carry the policy's own frames before the
//! takeover should a measurement show they help.
//!
//! The other correction is a retake ([`return_to_start`], then
//! [`teach_again`]): the hand goes back to where the playback started it,
//! the part is put back where the playback found it, and the operator
//! teaches that start again from its beginning, recorded as an
//! [`EpisodeKind::Retake`]. On the simulated cells' learning curve it
//! grew coverage far faster than takeovers, which are long (a person
//! backs off and goes round a part the policy left turned) and show views
//! no playback from a start sees.

use crate::camera::CameraSource;
use crate::playback::PlaybackOutcome;
use crate::robot::RobotDriver;
use crate::spool::{EpisodeSummary, Spool};
use crate::teach::{TeachConfig, TeachError, teach};
use crate::teleop::{Teleop, TeleopInput};
use vtp_proto::episode::{EpisodeKind, Takeover};
use vtp_proto::ids::ModelVersion;
use vtp_proto::model::ContentHash;
use vtp_proto::mxt::Pose;

/// The model a playback ran, as a correction names it.
#[derive(Clone, Debug, PartialEq)]
pub struct PlayedModel {
    /// Its registered version; `None` for a model played from a file.
    pub version: Option<ModelVersion>,
    /// Its artifact's hash.
    pub artifact: ContentHash,
    /// When the playback started, ms since the Unix epoch: with the cell,
    /// it names the playback.
    pub started_unix_ms: u64,
}

/// The takeover a finished playback offers: `None` when nothing needs
/// correcting (eq. 3 ended it, or a replay ran out).
pub fn offered(played: &PlayedModel, outcome: &PlaybackOutcome) -> Option<Takeover> {
    outcome.cause.is_safety_stop().then(|| {
        naming(
            played,
            outcome,
            outcome.cause.name().to_owned(),
            outcome.cause.to_string(),
        )
    })
}

/// The playback `played` ended as `outcome`, as a correction of it names
/// it, with why it is corrected (only the takeover is recorded).
fn naming(
    played: &PlayedModel,
    outcome: &PlaybackOutcome,
    stop_kind: String,
    stop_reason: String,
) -> Takeover {
    Takeover {
        model: played.version.clone(),
        artifact: played.artifact,
        playback_started_unix_ms: played.started_unix_ms,
        policy_steps: outcome.steps,
        stop_kind,
        stop_reason,
        policy_steps_recorded: 0,
    }
}

/// What [`Takeover::stop_kind`] names a playback by when eq. 3 ended it
/// and the operator, looking at the part, rejected it.
pub const REJECTED_KIND: &str = "rejected by the operator";

/// The correction a playback eq. 3 ended offers once the operator,
/// looking at the part, rejects it (`why`: what the operator saw): eq. 3
/// said done with the part not placed, which the cell cannot tell by
/// itself. `None` for a playback a safety rule stopped (see [`offered`]).
pub fn rejected(played: &PlayedModel, outcome: &PlaybackOutcome, why: &str) -> Option<Takeover> {
    (!outcome.cause.is_safety_stop()).then(|| {
        naming(
            played,
            outcome,
            REJECTED_KIND.to_owned(),
            format!("{}, rejected by the operator: {why}", outcome.cause),
        )
    })
}

/// What the operator answered, asked whether a playback eq. 3 ended left
/// the part where it should be ([`ask_operator`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Yes: the playback stands as eq. 3 ended it.
    Placed,
    /// No: the playback is to be corrected ([`rejected`]).
    NotPlaced,
    /// The emergency stop was pressed instead: nothing more moves.
    EmergencyStop,
    /// No answer within the wait: the playback stands, unconfirmed.
    NoAnswer {
        /// Ticks waited.
        ticks: u64,
    },
}

/// How long [`ask_operator`] waits on a real cell: 2 min at 30 Hz (a
/// person walks round the cell to look at the part).
pub const VERDICT_WAIT_TICKS: u64 = 30 * 120;

/// Asks the operator, on `teleop`, whether the playback eq. 3 just ended
/// left the part where it should be: the accept or reject button (gamepad
/// West / North, keyboard Y or Enter / N), waiting up to `wait_ticks`
/// camera frames (they pace the wait; the arm holds still). Only a
/// reject asks for a correction; the cell cannot tell a part off its
/// goal by itself once eq. 3 said done.
pub fn ask_operator(
    camera: &mut dyn CameraSource,
    teleop: &mut dyn Teleop,
    wait_ticks: u64,
) -> Result<Verdict, TeachError> {
    let mut frame = vec![0u8; camera.image().pixels()];
    let verdict = wait_for(camera, teleop, &mut frame, wait_ticks, |input| {
        if input.emergency_stop {
            return Some(Verdict::EmergencyStop);
        }
        // Both at once is no answer a person meant: ask on.
        match (input.accept, input.reject) {
            (true, false) => Some(Verdict::Placed),
            (false, true) => Some(Verdict::NotPlaced),
            _ => None,
        }
    })?;
    Ok(verdict.unwrap_or(Verdict::NoAnswer { ticks: wait_ticks }))
}

/// Polls `teleop` once a camera frame (the frames pace the wait; nothing
/// is recorded) until `answer` makes something of an input, at most
/// `polls` times; `None` if it never did.
fn wait_for<T>(
    camera: &mut dyn CameraSource,
    teleop: &mut dyn Teleop,
    frame: &mut [u8],
    polls: u64,
    mut answer: impl FnMut(&TeleopInput) -> Option<T>,
) -> Result<Option<T>, TeachError> {
    for _ in 0..polls {
        camera.capture(frame)?;
        if let Some(answered) = answer(&teleop.poll()?) {
            return Ok(Some(answered));
        }
    }
    Ok(None)
}

/// The operator takes over the playback `takeover` describes: the halted
/// driver resumes holding where the arm is, and teaching from there with
/// `teleop` is recorded into `spool` as a correction (`config.kind` is
/// replaced). The operator starts and ends the episode as when teaching;
/// one who never starts leaves no episode ([`TeachError::NeverStarted`])
/// and the arm holding.
pub fn take_over(
    config: &TeachConfig,
    takeover: Takeover,
    camera: &mut dyn CameraSource,
    teleop: &mut dyn Teleop,
    robot: &RobotDriver,
    spool: &Spool,
) -> Result<EpisodeSummary, TeachError> {
    robot.resume()?;
    teach_correction(
        config,
        EpisodeKind::Correction(takeover),
        camera,
        teleop,
        robot,
        spool,
    )
}

/// Teaching recorded as `kind`; whatever ends it short, the arm holds
/// until a person decides again.
fn teach_correction(
    config: &TeachConfig,
    kind: EpisodeKind,
    camera: &mut dyn CameraSource,
    teleop: &mut dyn Teleop,
    robot: &RobotDriver,
    spool: &Spool,
) -> Result<EpisodeSummary, TeachError> {
    let config = TeachConfig {
        kind,
        ..config.clone()
    };
    let taught = teach(&config, camera, teleop, robot, spool);
    if taught.is_err() {
        robot.halt();
    }
    taught
}

/// Ticks the hand may take to get back to where a playback started it
/// (30 s: the arm's speed limit covers its whole reach in a few).
pub const RETURN_LIMIT_TICKS: u64 = 30 * 30;
/// How near the read-back pose must come to the playback's start, mm.
pub const RETURNED_WITHIN_MM: f32 = 0.5;

/// Ends the halt of a stopped playback and sends the hand back to
/// `start_mm`, where the playback started it, at the driver's speed and
/// acceleration limits, camera frames flowing meanwhile (a simulated
/// cell's world moves with them; nothing is recorded). With
/// `wait_for_start`, it first waits that many ticks for the operator's
/// start (on a real cell the arm moves only when a person says so); an
/// emergency stop on `teleop` at any time halts the arm. Returns the
/// ticks the return took; the part is then put back by a person (on the
/// simulated cell, [`crate::simulated::SimulatedCell::put_block`]) before
/// [`teach_again`].
pub fn return_to_start(
    start_mm: [f32; 3],
    camera: &mut dyn CameraSource,
    teleop: &mut dyn Teleop,
    robot: &RobotDriver,
    wait_for_start: Option<u64>,
) -> Result<u64, TeachError> {
    let image = camera.image();
    let mut frame = vec![0u8; image.pixels()];
    if let Some(max_wait_ticks) = wait_for_start {
        // The start may come on the poll after `max_wait_ticks` of waiting.
        let polls = max_wait_ticks + 1;
        let started = wait_for(camera, teleop, &mut frame, polls, |input| {
            if input.emergency_stop {
                Some(false)
            } else {
                input.start_episode.then_some(true)
            }
        })?;
        match started {
            Some(true) => {}
            Some(false) => return Err(TeachError::EmergencyStop { steps: 0 }),
            None => return Err(TeachError::NeverStarted { ticks: polls }),
        }
    }
    robot.resume()?;
    let returned = (|| {
        robot.set_target(start_mm)?;
        for tick in 1..=RETURN_LIMIT_TICKS {
            camera.capture(&mut frame)?;
            if teleop.poll()?.emergency_stop {
                return Err(TeachError::EmergencyStop { steps: 0 });
            }
            if let Some(fault) = robot.fault() {
                return Err(fault.into());
            }
            let status = robot.status();
            if distance_mm(status.feedback, start_mm) <= RETURNED_WITHIN_MM
                && status.speed_mm_s == 0.0
            {
                return Ok(tick);
            }
        }
        Err(TeachError::NotReturned {
            ticks: RETURN_LIMIT_TICKS,
            distance_mm: distance_mm(robot.status().feedback, start_mm),
        })
    })();
    if returned.is_err() {
        robot.set_target(robot.status().commanded_mm).ok();
        robot.halt();
    }
    returned
}

fn distance_mm(pose: Pose, target_mm: [f32; 3]) -> f32 {
    let [x, y, z] = target_mm;
    ((pose.x - x).powi(2) + (pose.y - y).powi(2) + (pose.z - z).powi(2)).sqrt()
}

/// The operator teaches the failed start again from its beginning (the
/// hand back at the playback's start, the part put back): ordinary
/// teaching with `teleop`, recorded into `spool` as a retake of the
/// playback `takeover` describes (`config.kind` is replaced). The
/// operator starts and ends the episode as when teaching.
pub fn teach_again(
    config: &TeachConfig,
    takeover: Takeover,
    camera: &mut dyn CameraSource,
    teleop: &mut dyn Teleop,
    robot: &RobotDriver,
    spool: &Spool,
) -> Result<EpisodeSummary, TeachError> {
    teach_correction(
        config,
        EpisodeKind::Retake(takeover),
        camera,
        teleop,
        robot,
        spool,
    )
}

#[cfg(test)]
mod tests;
