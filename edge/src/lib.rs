//! The cell agent (issue 4, under construction): what runs beside the
//! robot and moves it.
//!
//! - [`teleop`]: teleoperation devices behind one trait; today the
//!   simulator's scripted operator, next the gamepad and the keyboard.
//!
//! Still to come: the RV-1A driver (MXT over UDP), camera sources, the
//! durable recorder, fitting at the cell and the 30 Hz playback loop.

pub mod teleop;
