//! The cell agent (issue 4, under construction): what runs beside the
//! robot and moves it.
//!
//! - [`recorder`]: the thread that keeps the teaching loop off the disk;
//! - [`robot`]: the RV-1A driver, MXT real-time external control over
//!   UDP on its own thread, with speed and acceleration limits;
//! - [`spool`]: the durable, append-only, checksummed episode spool;
//! - [`teleop`]: teleoperation devices behind one trait; today the
//!   simulator's scripted operator, next the gamepad and the keyboard.
//!
//! Still to come: camera sources, `vtp teach`, fitting at the cell and the
//! 30 Hz playback loop with its safety monitor.

pub mod recorder;
pub mod robot;
pub mod spool;
pub mod teleop;
