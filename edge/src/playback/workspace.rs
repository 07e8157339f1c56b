//! The taught workspace: where playback may send the hand, and the step
//! clamp. Pure, so the rules are tested on constructed data.

use super::{PlaybackConfig, StopCause};
use serde::Serialize;
use vtp_proto::Envelope;

/// How far beyond the demonstrations' hand range (per axis) playback may
/// command the hand, mm. Beyond the range the network extrapolates: no
/// view there was taught, and nobody checked the cell for obstacles there.
/// 20 mm is what the scenario's spreads need: the Fig. 8 grid and the
/// trust spread start the hand up to 15 mm outside the two
/// demonstrations' range (`scenario::demonstration_hand` at y = -25 and
/// 55, x = 190), and a playback's path to the part stays within a few mm
/// of the taught ones.
pub const TAUGHT_WORKSPACE_MARGIN_MM: f32 = 20.0;

/// Where playback may command the hand: the demonstrations' hand x, y
/// range ([`Envelope`]) widened by a margin on every side. (The envelope
/// keeps no z: playback moves in x and y only.)
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TaughtWorkspace {
    /// Smallest allowed x, y, mm.
    pub low_mm: [f32; 2],
    /// Largest allowed x, y, mm.
    pub high_mm: [f32; 2],
    /// The margin the range was widened by, mm.
    pub margin_mm: f32,
}

impl TaughtWorkspace {
    /// The model's taught range widened by `margin_mm`.
    pub fn of(envelope: &Envelope, margin_mm: f32) -> TaughtWorkspace {
        TaughtWorkspace {
            low_mm: envelope.hand_min_mm.map(|low| low - margin_mm),
            high_mm: envelope.hand_max_mm.map(|high| high + margin_mm),
            margin_mm,
        }
    }

    /// Whether `point_mm` (x, y) lies inside; a non-finite point never does
    /// (a NaN movement stops rather than passing a comparison).
    pub fn contains(&self, point_mm: [f32; 2]) -> bool {
        (0..2)
            .all(|axis| point_mm[axis] >= self.low_mm[axis] && point_mm[axis] <= self.high_mm[axis])
    }
}

impl std::fmt::Display for TaughtWorkspace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "x {:.1} to {:.1} mm, y {:.1} to {:.1} mm: the demonstrations' hand range and a {:.0} mm margin",
            self.low_mm[0], self.high_mm[0], self.low_mm[1], self.high_mm[1], self.margin_mm
        )
    }
}

/// Clamps the length of the network's `movement` to `step_margin` x the
/// largest taught step: Movement(t - 1) of the next step.
pub fn clamp_step(config: &PlaybackConfig, envelope: &Envelope, movement: [f32; 2]) -> [f32; 2] {
    let max_step = envelope.max_step_mm * config.step_margin;
    let length = movement[0].hypot(movement[1]);
    if length > max_step {
        [
            movement[0] * max_step / length,
            movement[1] * max_step / length,
        ]
    } else {
        movement
    }
}

/// Moves `target` (x, y first) by `movement` if the result lies in the
/// taught `workspace`; otherwise leaves it and says why playback must
/// stop. (Clamping to the edge instead would go on pushing along it, where
/// nothing was taught.)
pub fn advance_target(
    workspace: &TaughtWorkspace,
    target: &mut [f32],
    movement: [f32; 2],
) -> Result<(), StopCause> {
    let wanted = [target[0] + movement[0], target[1] + movement[1]];
    if !workspace.contains(wanted) {
        return Err(StopCause::OutsideTaughtWorkspace {
            target_mm: wanted,
            workspace: *workspace,
        });
    }
    target[..2].copy_from_slice(&wanted);
    Ok(())
}
