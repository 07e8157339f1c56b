//! The trainer service: what `vtp trainer` runs on the back-end PC, shared
//! by every cell of a fleet.
//!
//! It stores the demonstrations cells stream to it ([`crate::ingest`]) and
//! declares its presence with a liveliness token, so edges and operators
//! can see whether it is up.

use crate::ingest::{Ingest, IngestError, IngestStats};
use crate::store::{Store, StoreError};
use std::path::PathBuf;
use std::sync::Arc;
use tokio_util::sync::CancellationToken;
use vtp_proto::keys::Keys;
use zenoh::Session;

/// How the trainer runs.
#[derive(Clone, Debug)]
pub struct TrainerConfig {
    /// Data directory: database, demonstrations, models.
    pub data: PathBuf,
    /// Keys of the fleet's namespace.
    pub keys: Keys,
}

/// Why the trainer stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Ingest(#[from] IngestError),
    #[error("Zenoh: {0}")]
    Zenoh(String),
}

/// A started trainer, for callers that want its counters (the demo, tests).
pub struct Trainer {
    ingest: Ingest,
    store: Store,
    _alive: zenoh::liveliness::LivelinessToken,
}

impl Trainer {
    /// Opens the store and starts serving.
    pub async fn start(
        config: &TrainerConfig,
        session: Session,
        shutdown: CancellationToken,
    ) -> Result<Trainer, ServiceError> {
        let store = Store::open(&config.data).await?;
        let ingest = Ingest::start(
            store.clone(),
            session.clone(),
            config.keys.clone(),
            shutdown,
        )
        .await?;
        let alive = session
            .liveliness()
            .declare_token(config.keys.trainer_alive())
            .await
            .map_err(|e| ServiceError::Zenoh(e.to_string()))?;
        tracing::info!(data = %config.data.display(), "trainer started");
        Ok(Trainer {
            ingest,
            store,
            _alive: alive,
        })
    }

    /// Ingest counters.
    pub fn ingest_stats(&self) -> &Arc<IngestStats> {
        self.ingest.stats()
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Waits for the workers (stopped by the shutdown token) and closes
    /// the store.
    pub async fn stopped(self) {
        self.ingest.stopped().await;
        self.store.close().await;
        tracing::info!("trainer stopped");
    }
}

/// Runs the trainer until `shutdown` is cancelled.
pub async fn run(
    config: TrainerConfig,
    session: Session,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    let trainer = Trainer::start(&config, session, shutdown.clone()).await?;
    shutdown.cancelled().await;
    trainer.stopped().await;
    Ok(())
}
