//! Teleoperation: how an operator's hand on a stick becomes Movement(t).
//!
//! Every device (gamepad, keyboard, the simulator's scripted operator)
//! answers [`Teleop::poll`] once per 1/30 s tick with a stick deflection
//! and buttons; [`StickScaling`] turns the deflection into the hand
//! displacement of eq. 4, the same way for every device, so a
//! demonstration taught with one device means the same as with another.

pub mod gamepad;
pub mod keyboard;
#[cfg(feature = "sim")]
mod scripted;

#[cfg(feature = "sim")]
pub use scripted::ScriptedTeleop;

/// One tick of a teleop device.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TeleopInput {
    /// Stick deflection, each axis in [-1, 1] (x forward, y left).
    pub stick: [f32; 2],
    /// The operator starts an episode (demonstration) now.
    pub start_episode: bool,
    /// The operator ends the episode now (it is complete).
    pub stop_episode: bool,
    /// Emergency stop: halt the robot at once.
    pub emergency_stop: bool,
    /// Asked whether a playback left the part where it should be: yes.
    pub accept: bool,
    /// Asked whether a playback left the part where it should be: no, it
    /// is to be corrected.
    pub reject: bool,
}

/// Why a device cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum TeleopError {
    #[error("teleop device {device} is gone: {reason}")]
    Disconnected { device: String, reason: String },
}

/// A teleoperation device, polled once per tick.
pub trait Teleop: Send {
    /// A short name for logs and errors ("gamepad", "keyboard", ...).
    fn name(&self) -> &str;
    /// The device's state for this tick.
    fn poll(&mut self) -> Result<TeleopInput, TeleopError>;
}

/// A device nobody touches: no deflection, no buttons. The simulator's
/// operator standing clear while the hand goes back for a retake.
pub struct HandsOff;

impl Teleop for HandsOff {
    fn name(&self) -> &str {
        "nobody"
    }
    fn poll(&mut self) -> Result<TeleopInput, TeleopError> {
        Ok(TeleopInput::default())
    }
}

/// Stick deflection to hand displacement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StickScaling {
    /// Displacement per tick at full deflection, mm (1.5 mm = 45 mm/s).
    pub full_speed_mm: f32,
    /// Deflections smaller than this count as zero (stick drift).
    pub deadzone: f32,
}

impl Default for StickScaling {
    fn default() -> Self {
        StickScaling {
            full_speed_mm: 1.5,
            deadzone: 0.0,
        }
    }
}

impl StickScaling {
    /// Movement(t) in mm for this deflection.
    pub fn movement(&self, stick: [f32; 2]) -> [f32; 2] {
        stick.map(|axis| {
            let axis = axis.clamp(-1.0, 1.0);
            if axis.abs() < self.deadzone {
                0.0
            } else {
                axis * self.full_speed_mm
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaling_clamps_and_applies_the_deadzone() {
        let scaling = StickScaling {
            full_speed_mm: 2.0,
            deadzone: 0.1,
        };
        assert_eq!(scaling.movement([0.5, -0.05]), [1.0, 0.0]);
        assert_eq!(scaling.movement([3.0, -1.5]), [2.0, -2.0]);
    }
}
