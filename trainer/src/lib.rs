//! Fitting a view-based model: PCA, training-set construction, BPM.
//!
//! Everything here is synchronous and deterministic under a seed; the
//! trainer service (a later issue) reaches it through `spawn_blocking`.

pub mod bpm;
pub mod fit;
pub mod gram;
pub mod pca;
pub mod synthetic;
