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

use crate::camera::CameraSource;
use crate::playback::PlaybackOutcome;
use crate::robot::RobotDriver;
use crate::spool::{EpisodeSummary, Spool};
use crate::teach::{TeachConfig, TeachError, teach};
use crate::teleop::Teleop;
use vtp_proto::episode::{EpisodeKind, Takeover};
use vtp_proto::ids::ModelVersion;
use vtp_proto::model::ContentHash;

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
    outcome.cause.is_safety_stop().then(|| Takeover {
        model: played.version.clone(),
        artifact: played.artifact,
        playback_started_unix_ms: played.started_unix_ms,
        policy_steps: outcome.steps,
        stop_kind: outcome.cause.name().to_owned(),
        stop_reason: outcome.cause.to_string(),
        policy_steps_recorded: 0,
    })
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
    let config = TeachConfig {
        kind: EpisodeKind::Correction(takeover),
        ..config.clone()
    };
    let taught = teach(&config, camera, teleop, robot, spool);
    if taught.is_err() {
        // Whatever ended it, the arm holds until a person decides again.
        robot.halt();
    }
    taught
}

#[cfg(test)]
mod tests;
