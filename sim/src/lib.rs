//! The simulated cell: the physical world the product acts on, and
//! nothing of the product itself.
//!
//! - [`world`]: table, wood block and pushing hand in rapier3d, with
//!   ground-truth poses (the paper's evaluation camera);
//! - [`camera`]: the oblique grey camera under [`lamps`];
//! - [`operator`]: the scripted operator on a virtual thumbstick, and
//!   [`teach`], which runs it in-process;
//!
//! The product reaches the simulated robot only through the MXT protocol
//! over UDP and the simulated camera only through a camera source, as it
//! would reach real hardware.

pub mod camera;
pub mod lamps;
pub mod operator;
pub mod teach;
pub mod world;
