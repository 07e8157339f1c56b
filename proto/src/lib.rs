//! Wire types and formats of vtp.
//!
//! This crate is the one place where bytes that leave a process are defined:
//! the model artifact (what the trainer produces, the registry stores and the
//! edge plays back), the episode records of a demonstration, the MXT packet
//! of the robot controller, the registry's signed deployment orders
//! ([`registry`]), a cell's deployment state ([`deployment`]), and every Zenoh message ([`wire`]) and key
//! expression ([`keys`]). It performs no I/O and has no async code, so every other
//! crate can depend on it and tests can pin its bytes ("golden bytes").
//!
//! Rules kept here:
//! - one strict encode/decode pair per format; decoding rejects unknown
//!   versions, trailing bytes and inconsistent dimensions;
//! - every encoded message starts with a magic tag and a format version;
//! - identifiers are validated newtypes ([`ids`]): once you hold a
//!   [`ids::CellId`], it is valid.

pub mod auth;
pub mod deployment;
pub mod episode;
#[cfg(any(test, feature = "test-support"))]
pub mod fixture;
pub mod ids;
pub mod jobs;
pub mod keys;
pub mod model;
pub mod mxt;
pub mod registry;
pub mod stream;
pub mod wire;

mod byte_string;
mod f32_bytes;

pub use model::{
    ArtifactError, BpmParams, Calibration, CalibrationCurve, ContentHash, ContentHasher, Envelope,
    Goal, GoalResidual, ImageSize, LightingMeasure, Model, Network, NoveltyReference, PcaBasis,
    Preprocessing, Probe, StopReason, Termination, TrainingMeta, format_of,
};
