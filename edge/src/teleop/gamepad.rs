//! A gamepad as the teleop device (gilrs: evdev on Linux, any SDL-mapped
//! pad).
//!
//! Controls: the left stick moves the hand (forward = x, left = y), with a
//! deadzone against stick drift; South (A / cross) starts and ends an
//! episode, Start does the same; East (B / circle) or Select is the
//! emergency stop. Asked whether a playback left the part where it should
//! be, West (X / square) answers yes and North (Y / triangle) no. A pad
//! unplugged mid-episode is an error, which the teaching loop treats like
//! an operator stop.
//!
//! gilrs is polled on its own thread (its handle is not `Send` on every
//! platform); events reach the teaching loop through a queue of
//! [`GAMEPAD_EVENT_QUEUE`]. The loop drains it every tick, so it only
//! fills if the loop stalls; then the oldest stick motion is what is lost
//! (a newer position supersedes it), never a button: the thread waits for
//! room for a button event.

use super::{Teleop, TeleopError, TeleopInput};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::Duration;

/// Pad events queued between the gilrs thread and the teaching loop.
pub const GAMEPAD_EVENT_QUEUE: usize = 256;
/// Stick deflections below this count as centred (typical drift is 0.05).
pub const STICK_DEADZONE: f32 = 0.12;
/// How long the gilrs thread blocks waiting for an event before it
/// checks whether it should stop.
const EVENT_WAIT: Duration = Duration::from_millis(50);

/// What a pad did, independent of gilrs (so the mapping is testable).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PadEvent {
    /// Left stick, horizontal: -1 left .. 1 right.
    LeftStickX(f32),
    /// Left stick, vertical: -1 back .. 1 forward.
    LeftStickY(f32),
    /// The episode button (South or Start).
    EpisodeButton,
    /// The emergency-stop button (East or Select).
    EmergencyButton,
    /// The part is where it should be (West).
    AcceptButton,
    /// The part is not where it should be (North).
    RejectButton,
    /// The pad is gone.
    Disconnected,
}

/// Pad events over time -> teleop ticks.
#[derive(Clone, Debug, Default)]
pub struct GamepadState {
    /// Left stick as last reported, (x right, y forward).
    raw: [f32; 2],
    /// An episode is being recorded (the episode button toggles it).
    recording: bool,
    /// Button presses since the last tick.
    pending: TeleopInput,
    /// The pad was unplugged.
    disconnected: bool,
}

impl GamepadState {
    /// Applies one event.
    pub fn apply(&mut self, event: PadEvent) {
        match event {
            PadEvent::LeftStickX(value) => self.raw[0] = value,
            PadEvent::LeftStickY(value) => self.raw[1] = value,
            PadEvent::EpisodeButton => {
                if self.recording {
                    self.pending.stop_episode = true;
                } else {
                    self.pending.start_episode = true;
                }
                self.recording = !self.recording;
            }
            PadEvent::EmergencyButton => self.pending.emergency_stop = true,
            PadEvent::AcceptButton => self.pending.accept = true,
            PadEvent::RejectButton => self.pending.reject = true,
            PadEvent::Disconnected => self.disconnected = true,
        }
    }

    /// This tick's input; button presses are reported once.
    pub fn tick(&mut self) -> Result<TeleopInput, TeleopError> {
        if self.disconnected {
            return Err(TeleopError::Disconnected {
                device: "gamepad".into(),
                reason: "it was unplugged or lost its link".into(),
            });
        }
        let centred = |value: f32| {
            if value.abs() < STICK_DEADZONE {
                0.0
            } else {
                value.clamp(-1.0, 1.0)
            }
        };
        let mut input = std::mem::take(&mut self.pending);
        // Robot frame: x forward (stick up), y left (stick left).
        input.stick = [centred(self.raw[1]), -centred(self.raw[0])];
        Ok(input)
    }
}

fn pad_event(event: gilrs::EventType) -> Option<PadEvent> {
    use gilrs::EventType;
    match event {
        EventType::AxisChanged(axis, value, _) => axis_event(axis, value),
        EventType::ButtonPressed(button, _) => button_event(button),
        EventType::Disconnected => Some(PadEvent::Disconnected),
        _ => None,
    }
}

fn axis_event(axis: gilrs::Axis, value: f32) -> Option<PadEvent> {
    match axis {
        gilrs::Axis::LeftStickX => Some(PadEvent::LeftStickX(value)),
        gilrs::Axis::LeftStickY => Some(PadEvent::LeftStickY(value)),
        _ => None,
    }
}

fn button_event(button: gilrs::Button) -> Option<PadEvent> {
    use gilrs::Button;
    match button {
        Button::South | Button::Start => Some(PadEvent::EpisodeButton),
        Button::East | Button::Select => Some(PadEvent::EmergencyButton),
        Button::West => Some(PadEvent::AcceptButton),
        Button::North => Some(PadEvent::RejectButton),
        _ => None,
    }
}

/// The first connected gamepad.
pub struct GamepadTeleop {
    name: String,
    events: Receiver<PadEvent>,
    state: GamepadState,
    /// Dropping the sender side of `stop` ends the thread.
    stop: Option<SyncSender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl GamepadTeleop {
    /// Opens the first connected gamepad, or says what to do.
    pub fn open() -> Result<GamepadTeleop, TeleopError> {
        let unavailable = |reason: String| TeleopError::Disconnected {
            device: "gamepad".into(),
            reason,
        };
        let (ready_tx, ready_rx) = sync_channel::<Result<(String, gilrs::GamepadId), String>>(1);
        let (events_tx, events) = sync_channel::<PadEvent>(GAMEPAD_EVENT_QUEUE);
        let (stop, stop_rx) = sync_channel::<()>(1);
        let thread = std::thread::Builder::new()
            .name("gamepad".into())
            .spawn(move || {
                let mut gilrs = match gilrs::Gilrs::new() {
                    Ok(gilrs) => gilrs,
                    Err(error) => {
                        let _ = ready_tx.send(Err(format!("gamepad input unavailable: {error}")));
                        return;
                    }
                };
                let Some((id, pad)) = gilrs.gamepads().next() else {
                    let _ = ready_tx.send(Err(
                        "no gamepad is connected: plug one in, or teach with the keyboard".into(),
                    ));
                    return;
                };
                let _ = ready_tx.send(Ok((pad.name().to_owned(), id)));
                while matches!(stop_rx.try_recv(), Err(TryRecvError::Empty)) {
                    let Some(event) = gilrs.next_event_blocking(Some(EVENT_WAIT)) else {
                        continue;
                    };
                    if event.id != id {
                        continue;
                    }
                    let Some(event) = pad_event(event.event) else {
                        continue;
                    };
                    let is_stick =
                        matches!(event, PadEvent::LeftStickX(_) | PadEvent::LeftStickY(_));
                    match events_tx.try_send(event) {
                        Ok(()) => {}
                        Err(TrySendError::Full(event)) if !is_stick => {
                            if events_tx.send(event).is_err() {
                                return;
                            }
                        }
                        Err(TrySendError::Full(_)) => {}
                        Err(TrySendError::Disconnected(_)) => return,
                    }
                }
            })
            .map_err(|error| unavailable(error.to_string()))?;
        let (name, _) = ready_rx
            .recv()
            .map_err(|_| unavailable("the gamepad thread ended".into()))?
            .map_err(unavailable)?;
        Ok(GamepadTeleop {
            name,
            events,
            state: GamepadState::default(),
            stop: Some(stop),
            thread: Some(thread),
        })
    }

    /// The pad's name as the system reports it.
    pub fn pad_name(&self) -> &str {
        &self.name
    }
}

impl Teleop for GamepadTeleop {
    fn name(&self) -> &str {
        "gamepad"
    }

    fn poll(&mut self) -> Result<TeleopInput, TeleopError> {
        loop {
            match self.events.try_recv() {
                Ok(event) => self.state.apply(event),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => self.state.apply(PadEvent::Disconnected),
            }
            if self.state.disconnected {
                break;
            }
        }
        self.state.tick()
    }
}

impl Drop for GamepadTeleop {
    fn drop(&mut self) {
        drop(self.stop.take());
        // Unblock a thread waiting for room to send a button.
        while self.events.try_recv().is_ok() {}
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_left_stick_drives_x_forward_and_y_left_with_a_deadzone() {
        let mut pad = GamepadState::default();
        pad.apply(PadEvent::LeftStickY(0.8));
        pad.apply(PadEvent::LeftStickX(-0.5));
        assert_eq!(pad.tick().unwrap().stick, [0.8, 0.5]);
        pad.apply(PadEvent::LeftStickY(0.05));
        pad.apply(PadEvent::LeftStickX(1.4));
        assert_eq!(pad.tick().unwrap().stick, [0.0, -1.0]);
    }

    #[test]
    fn buttons_start_and_end_episodes_and_stop_once_per_press() {
        let mut pad = GamepadState::default();
        pad.apply(PadEvent::EpisodeButton);
        let first = pad.tick().unwrap();
        assert!(first.start_episode && !first.stop_episode);
        assert_eq!(pad.tick().unwrap(), TeleopInput::default());
        pad.apply(PadEvent::EpisodeButton);
        pad.apply(PadEvent::EmergencyButton);
        let second = pad.tick().unwrap();
        assert!(second.stop_episode && second.emergency_stop && !second.start_episode);
        // The answers to "is the part placed?" leave the episode toggle be.
        pad.apply(PadEvent::RejectButton);
        let rejected = pad.tick().unwrap();
        assert!(rejected.reject && !rejected.accept && !rejected.start_episode);
        pad.apply(PadEvent::AcceptButton);
        let accepted = pad.tick().unwrap();
        assert!(accepted.accept && !accepted.reject);
        pad.apply(PadEvent::EpisodeButton);
        assert!(pad.tick().unwrap().start_episode);
    }

    #[test]
    fn an_unplugged_pad_is_an_error_every_tick() {
        let mut pad = GamepadState::default();
        pad.apply(PadEvent::LeftStickY(1.0));
        pad.apply(PadEvent::Disconnected);
        for _ in 0..2 {
            let error = pad.tick().unwrap_err();
            assert!(error.to_string().contains("unplugged"), "{error}");
        }
    }

    #[test]
    fn gilrs_axes_and_buttons_map_to_pad_events() {
        use gilrs::{Axis, Button};
        assert_eq!(
            axis_event(Axis::LeftStickX, 0.3),
            Some(PadEvent::LeftStickX(0.3))
        );
        assert_eq!(axis_event(Axis::RightStickX, 0.3), None);
        assert_eq!(button_event(Button::South), Some(PadEvent::EpisodeButton));
        assert_eq!(button_event(Button::Start), Some(PadEvent::EpisodeButton));
        assert_eq!(button_event(Button::East), Some(PadEvent::EmergencyButton));
        assert_eq!(
            button_event(Button::Select),
            Some(PadEvent::EmergencyButton)
        );
        assert_eq!(button_event(Button::West), Some(PadEvent::AcceptButton));
        assert_eq!(button_event(Button::North), Some(PadEvent::RejectButton));
        assert_eq!(button_event(Button::LeftTrigger), None);
        assert_eq!(
            pad_event(gilrs::EventType::Disconnected),
            Some(PadEvent::Disconnected)
        );
    }

    #[test]
    fn without_a_pad_opening_says_what_to_do() {
        // This machine has no gamepad (CI neither); if one is plugged in,
        // opening it must succeed instead.
        match GamepadTeleop::open() {
            Ok(pad) => assert!(!pad.pad_name().is_empty()),
            Err(error) => {
                let text = error.to_string();
                assert!(
                    text.contains("no gamepad is connected") || text.contains("unavailable"),
                    "{text}"
                );
            }
        }
    }
}
