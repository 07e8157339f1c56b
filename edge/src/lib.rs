//! The cell agent: RV-1A driver, cameras, teleop, durable recorder, 30 Hz playback loop (issue 4; not built yet).
//!
//! This crate is a placeholder in the workspace layout of ARCHITECTURE.md.
//! It exports nothing yet, so nothing can depend on behaviour that does not
//! exist.
