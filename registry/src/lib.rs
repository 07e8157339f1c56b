//! Model registry and fleet manager: versions, lineage, signed deployments, rollouts and rollbacks (issue 6; not built yet).
//!
//! This crate is a placeholder in the workspace layout of ARCHITECTURE.md.
//! It exports nothing yet, so nothing can depend on behaviour that does not
//! exist.
