//! The cell agent: what runs beside the robot and moves it.
//!
//! - [`camera`]: camera sources behind one trait: OpenCV `VideoCapture`
//!   and the simulated camera (clocked by the simulated controller);
//! - `evaluation`: a model played on a fresh simulated cell and scored
//!   against ground truth; `scenario`: the pushing task it is scored on;
//!   `simulated`: a whole simulated cell (controller, camera, world);
//! - [`deploy`]: the deployment agent: signed orders from the registry,
//!   verified, fetched, health-checked and activated between playbacks;
//! - [`playback`]: the 30 Hz playback loop, its safety monitor, and the
//!   open-loop replay of conventional teaching/playback;
//! - [`recorder`]: the thread that keeps the teaching loop off the disk;
//! - [`robot`]: the RV-1A driver, MXT real-time external control over
//!   UDP on its own thread, with speed and acceleration limits;
//! - [`spool`]: the durable, append-only, checksummed episode spool;
//! - [`teach`]: the teaching loop (camera -> teleop -> robot, recorded);
//! - [`takeover`]: after a playback stops short, the operator drives on
//!   and the takeover is recorded as a correction;
//! - [`teleop`]: teleoperation devices behind one trait: the terminal
//!   keyboard, a gamepad and the simulator's scripted operator;
//! - [`uploader`]: streams the spool to the trainer over Zenoh and serves
//!   its back-fill queries.
//!
//! With the `sim` feature (the CLI and the tests turn it on) the crate also
//! holds the simulated cell's devices, `evaluation`, `scenario` and
//! `simulated`. Without it the agent beside a real robot links no physics
//! engine and no simulated device: the product's loops only ever see the
//! [`camera::CameraSource`], [`teleop::Teleop`] and [`robot::RobotDriver`]
//! interfaces, which the simulator implements like the real devices.

pub mod camera;
pub mod deploy;
pub mod doctor;
#[cfg(feature = "sim")]
pub mod evaluation;
pub mod playback;
pub mod recorder;
pub mod robot;
#[cfg(feature = "sim")]
pub mod scenario;
#[cfg(feature = "sim")]
pub mod simulated;
pub mod spool;
pub mod takeover;
pub mod teach;
pub mod teleop;
pub mod uploader;
