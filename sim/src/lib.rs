//! The simulated cell: the physical world the product acts on, and
//! nothing of the product itself.
//!
//! - [`world`]: table, wood block and pushing hand in rapier3d, with
//!   ground-truth poses (the paper's evaluation camera);
//! - [`camera`]: the oblique grey camera under [`lamps`];
//! - [`controller`]: the CR1 controller in real-time external control,
//!   an MXT server on UDP that moves the simulated hand;
//! - [`operator`]: the scripted operator on a virtual thumbstick, and
//!   [`teach`], which runs it in-process;
//! - [`disturbance`]: seeded disturbances of the executed motion while
//!   teaching, so that demonstrations show recovery;
//! - [`cell`]: world + camera + pacing, following the controller;
//! - [`scenario`]: the paper's goal for the block.
//!
//! The product reaches the simulated robot only through the MXT protocol
//! over UDP and the simulated camera only through a camera source, as it
//! would reach real hardware.

pub mod camera;
pub mod cell;
pub mod controller;
pub mod disturbance;
pub mod lamps;
pub mod operator;
pub mod placement;
pub mod scenario;
pub mod teach;
pub mod world;
