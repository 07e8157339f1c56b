//! Model registry and fleet manager: versions, lineage, signed deployments,
//! rollouts and rollbacks.
//!
//! - [`trust`]: the registry's key, signing, and the checks an edge runs on
//!   every order and artifact. Always built, and all an edge needs: the
//!   edge depends on this crate with `default-features = false`, which
//!   leaves out SQLite and tokio.
//! - [`Registry`] (feature `store`, on by default): the registry on its
//!   data directory (see [`store`]): models and versions with lineage
//!   ([`catalog`]), content-addressed artifacts ([`artifacts`]), cells,
//!   history and audit ([`fleet`]), rollouts and rollbacks ([`rollout`]).
//!
//! - [`client`] (feature `client`): [`client::RegistryClient`], the
//!   registry over Zenoh.
//! - [`service`] (feature `store`): the registry as a Zenoh service: its
//!   queryable, cell presence, edge reports and signed orders out; its
//!   uploads are staged on disk by [`uploads`].
//!
//! Who asked is an argument of every command and lands in the append-only
//! audit history, in the same transaction as the change.

pub mod trust;

#[cfg(feature = "client")]
pub mod client;
#[cfg(feature = "store")]
pub mod service;

#[cfg(feature = "store")]
pub mod artifacts;
#[cfg(feature = "store")]
pub mod catalog;
#[cfg(feature = "store")]
pub mod fleet;
#[cfg(feature = "store")]
pub mod playbacks;
#[cfg(feature = "store")]
pub mod rollout;
#[cfg(feature = "store")]
pub mod store;
#[cfg(feature = "store")]
pub mod uploads;

#[cfg(feature = "store")]
pub use artifacts::ArtifactChunk;
#[cfg(feature = "store")]
pub use rollout::{IssuedOrder, ReportEffect, ResumeSummary};
#[cfg(feature = "store")]
pub use store::{Registry, RegistryError};

#[cfg(all(test, feature = "store"))]
mod tests;
