//! Wire types and formats of vtp.
//!
//! This crate is the one place where bytes that leave a process are defined:
//! the model artifact (what the trainer produces, the registry stores and the
//! edge plays back) and, as later services arrive, every Zenoh message and
//! key expression. It performs no I/O and has no async code, so every other
//! crate can depend on it and tests can pin its bytes ("golden bytes").
//!
//! Rules kept here:
//! - one strict encode/decode pair per format; decoding rejects unknown
//!   versions, trailing bytes and inconsistent dimensions;
//! - every encoded message starts with a magic tag and a format version;
//! - identifiers are validated newtypes ([`ids`]): once you hold a
//!   [`ids::CellId`], it is valid.

pub mod episode;
pub mod ids;
pub mod model;
pub mod mxt;

mod f32_bytes;

pub use model::{
    ArtifactError, BpmParams, ContentHash, Envelope, Goal, ImageSize, LightingMeasure, Model,
    Network, NoveltyReference, PcaBasis, Preprocessing, StopReason, Termination, TrainingMeta,
};
