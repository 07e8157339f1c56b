//! The simulated cell: rigid-body pushing, rendered camera with lamps, scripted operator, MXT controller simulator (issue 3; not built yet).
//!
//! This crate is a placeholder in the workspace layout of ARCHITECTURE.md.
//! It exports nothing yet, so nothing can depend on behaviour that does not
//! exist.
