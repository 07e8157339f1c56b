//! The keyboard in a terminal as a teleop device.
//!
//! Keys: arrows or W/A/S/D move the hand (x forward = up/W, y left =
//! left/A), Shift for half speed; Space starts and ends an episode; Esc or
//! Q is the emergency stop. Asked whether a playback left the part where
//! it should be, Y or Enter answers yes and N no. A terminal reports key
//! presses, and repeats them while a key is held, but usually not
//! releases: the stick holds a direction for [`HOLD`] after its last press
//! or repeat, then springs back to centre, as a thumbstick let go does.

use super::{Teleop, TeleopError, TeleopInput};
use crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use std::time::{Duration, Instant};

/// How long a press keeps the stick deflected (covers the terminal's
/// key-repeat interval).
pub const HOLD: Duration = Duration::from_millis(150);

/// What a key does.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum KeyAction {
    /// Deflect the stick this way.
    Stick([f32; 2]),
    /// Start or end the episode.
    StartStop,
    /// Emergency stop.
    EmergencyStop,
    /// Yes, the part is where it should be.
    Accept,
    /// No, the part is not where it should be.
    Reject,
    /// Nothing.
    None,
}

/// The key map.
pub fn action(key: &KeyEvent) -> KeyAction {
    if key.kind == KeyEventKind::Release {
        return KeyAction::None;
    }
    let scale = if key.modifiers.contains(KeyModifiers::SHIFT) {
        0.5
    } else {
        1.0
    };
    let stick = |x: f32, y: f32| KeyAction::Stick([x * scale, y * scale]);
    match key.code {
        KeyCode::Up => stick(1.0, 0.0),
        KeyCode::Down => stick(-1.0, 0.0),
        KeyCode::Left => stick(0.0, 1.0),
        KeyCode::Right => stick(0.0, -1.0),
        KeyCode::Char(c) => match c.to_ascii_lowercase() {
            'w' => stick(1.0, 0.0),
            's' => stick(-1.0, 0.0),
            'a' => stick(0.0, 1.0),
            'd' => stick(0.0, -1.0),
            'q' => KeyAction::EmergencyStop,
            ' ' => KeyAction::StartStop,
            'y' => KeyAction::Accept,
            'n' => KeyAction::Reject,
            _ => KeyAction::None,
        },
        KeyCode::Enter => KeyAction::Accept,
        KeyCode::Esc => KeyAction::EmergencyStop,
        _ => KeyAction::None,
    }
}

/// Turns key actions over time into ticks of teleop input.
#[derive(Clone, Debug, Default)]
pub struct KeyboardState {
    stick: [f32; 2],
    last_press: Option<Instant>,
    recording: bool,
    pending: TeleopInput,
}

impl KeyboardState {
    /// Applies one key action that happened at `at`.
    pub fn press(&mut self, action: KeyAction, at: Instant) {
        match action {
            KeyAction::Stick(stick) => {
                self.stick = stick;
                self.last_press = Some(at);
            }
            KeyAction::StartStop => {
                if self.recording {
                    self.pending.stop_episode = true;
                } else {
                    self.pending.start_episode = true;
                }
                self.recording = !self.recording;
            }
            KeyAction::EmergencyStop => self.pending.emergency_stop = true,
            KeyAction::Accept => self.pending.accept = true,
            KeyAction::Reject => self.pending.reject = true,
            KeyAction::None => {}
        }
    }

    /// The input of the tick at `now` (buttons are reported once).
    pub fn tick(&mut self, now: Instant) -> TeleopInput {
        let held = self
            .last_press
            .is_some_and(|at| now.duration_since(at) <= HOLD);
        let mut input = std::mem::take(&mut self.pending);
        input.stick = if held { self.stick } else { [0.0, 0.0] };
        input
    }
}

/// The terminal's keyboard; raw mode while it lives.
pub struct KeyboardTeleop {
    state: KeyboardState,
}

impl KeyboardTeleop {
    /// Puts the terminal in raw mode (restored on drop).
    pub fn open() -> Result<KeyboardTeleop, TeleopError> {
        crossterm::terminal::enable_raw_mode().map_err(|error| TeleopError::Disconnected {
            device: "keyboard".into(),
            reason: format!("cannot read keys from this terminal: {error}"),
        })?;
        Ok(KeyboardTeleop {
            state: KeyboardState::default(),
        })
    }
}

impl Drop for KeyboardTeleop {
    fn drop(&mut self) {
        let _ = crossterm::terminal::disable_raw_mode();
    }
}

impl Teleop for KeyboardTeleop {
    fn name(&self) -> &str {
        "keyboard"
    }

    fn poll(&mut self) -> Result<TeleopInput, TeleopError> {
        let gone = |error: std::io::Error| TeleopError::Disconnected {
            device: "keyboard".into(),
            reason: error.to_string(),
        };
        while event::poll(Duration::ZERO).map_err(gone)? {
            if let Event::Key(key) = event::read().map_err(gone)? {
                // Ctrl-C in raw mode arrives as a key: it is a stop too.
                let interrupt =
                    key.code == KeyCode::Char('c') && key.modifiers.contains(KeyModifiers::CONTROL);
                let action = if interrupt {
                    KeyAction::EmergencyStop
                } else {
                    action(&key)
                };
                self.state.press(action, Instant::now());
            }
        }
        Ok(self.state.tick(Instant::now()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(code: KeyCode, modifiers: KeyModifiers) -> KeyEvent {
        KeyEvent::new(code, modifiers)
    }

    #[test]
    fn keys_map_to_the_robot_frame() {
        let (none, shift) = (KeyModifiers::NONE, KeyModifiers::SHIFT);
        let mappings = [
            (KeyCode::Up, none, KeyAction::Stick([1.0, 0.0])),
            (KeyCode::Char('a'), none, KeyAction::Stick([0.0, 1.0])),
            (KeyCode::Right, shift, KeyAction::Stick([0.0, -0.5])),
            (KeyCode::Esc, none, KeyAction::EmergencyStop),
            (KeyCode::Char(' '), none, KeyAction::StartStop),
            (KeyCode::Char('x'), none, KeyAction::None),
            (KeyCode::Char('N'), shift, KeyAction::Reject),
            (KeyCode::Char('y'), none, KeyAction::Accept),
            (KeyCode::Enter, none, KeyAction::Accept),
        ];
        for (code, modifiers, expected) in mappings {
            assert_eq!(
                action(&key(code, modifiers)),
                expected,
                "{code:?} with {modifiers:?}"
            );
        }
    }

    #[test]
    fn a_press_holds_the_stick_briefly_and_buttons_fire_once() {
        let start = Instant::now();
        let mut state = KeyboardState::default();
        state.press(KeyAction::StartStop, start);
        state.press(KeyAction::Stick([1.0, 0.0]), start);
        let first = state.tick(start + Duration::from_millis(30));
        assert!(first.start_episode && !first.stop_episode);
        assert_eq!(first.stick, [1.0, 0.0]);
        let later = state.tick(start + Duration::from_millis(100));
        assert!(!later.start_episode, "a button is reported once");
        assert_eq!(later.stick, [1.0, 0.0]);
        // Let go: after HOLD without a repeat the stick is centred.
        assert_eq!(
            state.tick(start + HOLD + Duration::from_millis(10)).stick,
            [0.0, 0.0]
        );
        state.press(KeyAction::StartStop, start + Duration::from_secs(1));
        assert!(state.tick(start + Duration::from_secs(1)).stop_episode);
        state.press(KeyAction::EmergencyStop, start + Duration::from_secs(2));
        assert!(state.tick(start + Duration::from_secs(2)).emergency_stop);
        state.press(KeyAction::Reject, start + Duration::from_secs(3));
        let rejected = state.tick(start + Duration::from_secs(3));
        assert!(rejected.reject && !rejected.accept);
        assert!(!state.tick(start + Duration::from_secs(4)).reject, "once");
    }
}
