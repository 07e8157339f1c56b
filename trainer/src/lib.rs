//! The trainer: fitting a view-based model (PCA, training-set construction,
//! BPM) and the service that many cells share (demonstration store, job
//! queue, Zenoh ingest, publication into the registry).
//!
//! The fitting modules (`bpm`, `fit`, `gram`, `pca`, `synthetic`) are
//! synchronous and deterministic under a seed; the async service modules
//! reach them through `spawn_blocking`.

pub mod bpm;
pub mod client;
pub mod fit;
pub mod gram;
pub mod gram_cache;
pub mod ingest;
pub mod listing;
pub mod pca;
pub mod publish;
pub mod queue;
pub mod runner;
pub mod scheduler;
pub mod service;
pub mod steps_cache;
pub mod store;
pub mod synthetic;
pub mod synthetic_model;

/// `mutex`'s guard, poisoned or not. A poisoned lock only means a thread
/// panicked while holding it; what the trainer keeps under a lock (caches,
/// the group commit's waiting list) is changed in whole steps, so it is
/// still whole, and a cache only ever costs time.
pub(crate) fn lock_ignoring_poison<T>(mutex: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}
