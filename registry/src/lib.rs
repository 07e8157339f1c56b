//! Model registry and fleet manager: versions, lineage, signed deployments,
//! rollouts and rollbacks.
//!
//! - [`trust`]: the registry's key, signing, and the checks an edge runs on
//!   every order and artifact (always built; all an edge needs, with
//!   `default-features = false`);
//! - the SQLite registry (feature `store`, on by default): [`Registry`].

pub mod trust;
