//! The view-based policy of the paper, as pure synchronous math shared by
//! the trainer (fitting) and the edge (30 Hz playback).
//!
//! - [`lighting`]: gray-level normalization (eq. 5) and diversification
//!   (eq. 6) as 256-entry look-up tables;
//! - [`projection`]: factor scores of a frame (f32 or int8 components);
//! - [`mlp`]: forward pass of the 3-layer network (eq. 1);
//! - [`termination`]: eq. 2-3;
//! - [`novelty`]: how unlike the training views a view is;
//! - [`residual`]: what of a view the components do not explain (eq. 3's
//!   check at the goal);
//! - [`Policy`]: all of the above for one playback step;
//! - [`probe`]: the health check a cell runs before it activates a model;
//! - [`pair`]: work in two halves on two cores, with a helper thread kept
//!   awake between halves;
//! - [`cores`]: whether split work runs faster on two cores or one here.
//!
//! Nothing here does I/O or depends on time; the same inputs give the same
//! outputs on the same CPU. A [`Policy`] keeps one helper thread for the
//! second half of its steps ([`pair`]), which waits for work but
//! never changes a result. The accelerated kernels have portable
//! twins ([`cpu`]).

pub mod calibration;
pub mod cores;
pub mod cpu;
pub mod lighting;
pub mod mlp;
pub mod novelty;
pub mod pair;
mod policy;
pub mod probe;
pub mod projection;
pub mod residual;
pub mod termination;

pub use policy::{Policy, PolicyError, Step};
pub use projection::{ComponentPrecision, Projector};
