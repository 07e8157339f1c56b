//! Every service the demo runs, started in one place ([`start_services`])
//! and stopped in one place ([`Services::stop`]): the back-end's Zenoh
//! router session with the trainer and the registry on it, and per cell a
//! client session with its spool, uploader and deployment agent, exactly
//! as separate machines would connect.

use super::fleet::{self, Fleet};
use anyhow::{Context, Result};
use serde::Serialize;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use tokio_util::sync::CancellationToken;
use vtp_bus::secure::SecureFleet;
use vtp_edge::deploy::{DeployAgent, DeployConfig};
use vtp_edge::spool::Spool;
use vtp_edge::uploader::{Uploader, UploaderConfig};
use vtp_policy::ComponentPrecision;
use vtp_proto::ImageSize;
use vtp_proto::auth::Role;
use vtp_proto::ids::{CellId, TaskId};
use vtp_proto::keys::Keys;
use vtp_registry::client::RegistryClient;
use vtp_registry::service::{RegistryConfig, RegistryService};
use vtp_trainer::client::TrainerClient;
use vtp_trainer::scheduler::SchedulerConfig;
use vtp_trainer::service::{Trainer, TrainerConfig};
use zenoh::Session;

/// The cells the demo simulates: teaching and the tables on the first,
/// the fleet story's retraining on the second.
const CELLS: [&str; 2] = ["cell-1", "cell-2"];

/// One simulated cell's side of the network.
pub struct CellServices {
    pub id: CellId,
    /// The cell's own Zenoh session (a client of the back-end's router).
    pub session: Session,
    /// Where the cell's teaching loop records; the uploader streams it.
    pub spool: Spool,
    uploader: Uploader,
}

/// The running services; [`Services::stop`] is the one way to end them.
pub struct Services {
    pub keys: Keys,
    router: Session,
    /// The throwaway fleet authority and every member's bundle.
    secure: SecureFleet,
    /// The operator's session (jobs and registrations).
    operator: Session,
    pub trainer: Trainer,
    pub cells: Vec<CellServices>,
    pub fleet: Fleet,
    shutdown: CancellationToken,
}

/// What the trainer does on its own, beside the jobs it is asked for.
#[derive(Clone, Debug, Default)]
pub struct TrainerSetup {
    /// The cells and tasks retrained whenever one of their episodes
    /// (demonstration or correction) is complete at the trainer.
    pub auto_train: Vec<(CellId, TaskId)>,
    /// Every model a job produces is registered as the next version of
    /// the model named after its task.
    pub publish: bool,
}

/// The trainer's ingest counters at the end of the run.
#[derive(Clone, Debug, Serialize)]
pub struct IngestCounts {
    pub records_committed: u64,
    pub records_backfilled: u64,
    pub duplicates_dropped: u64,
}

/// Starts everything on loopback under `data`, on the secure setup a real
/// fleet runs: a throwaway fleet authority (`data/pki`) that issues every
/// member a bundle, the router (QUIC with mutual TLS, access control from
/// the roster) on an ephemeral port, and as its clients, each on its own
/// certificate, the trainer, the registry, the operator, the fleet manager
/// and for each cell a session, its spool and uploader and its deployment
/// agent (which pins the registry's key, and signs its reports); the
/// trainer retrains and publishes on its own as `setup` says. Returns
/// once every cell is online at the registry.
pub async fn start_services(data: &Path, setup: &TrainerSetup) -> Result<Services> {
    let mut members = vec![
        ("trainer", Role::Trainer),
        ("registry", Role::Registry),
        (fleet::OPERATOR, Role::Operator),
        (fleet::FLEET_MANAGER, Role::FleetManager),
    ];
    members.extend(CELLS.iter().map(|cell| (*cell, Role::Cell)));
    let secure = SecureFleet::create(&data.join("pki"), "vtp-demo".parse()?, &members)
        .context("creating the demo's fleet authority")?;
    let keys = Keys::new(secure.namespace().clone());
    let router = vtp_bus::open(&secure.router()?).await?;
    let open_as = async |name: &str| -> Result<Session> { Ok(secure.open_as(name).await?) };
    let identity = |name: &str| -> Result<Option<Arc<vtp_auth::Identity>>> {
        Ok(Some(Arc::new(secure.identity(name)?)))
    };
    let shutdown = CancellationToken::new();
    let trainer = Trainer::start(
        &TrainerConfig {
            data: data.join("trainer"),
            keys: keys.clone(),
            scheduler: SchedulerConfig::default(),
            auto_train: setup.auto_train.clone(),
            publish: setup.publish,
            authority: Some(secure.authority_key()),
            identity: identity("trainer")?,
        },
        open_as("trainer").await?,
        shutdown.clone(),
    )
    .await?;
    let mut cells = Vec::new();
    for name in CELLS {
        let id: CellId = name.parse()?;
        let session = open_as(name).await?;
        let spool = Spool::open(data.join(format!("spool-{id}")))?;
        let uploader = Uploader::start(
            UploaderConfig {
                cell: id.clone(),
                spool: spool.clone(),
                keys: keys.clone(),
            },
            session.clone(),
        )?;
        cells.push(CellServices {
            id,
            session,
            spool,
            uploader,
        });
    }
    let registry = RegistryService::start(
        &RegistryConfig {
            data: data.join("registry"),
            keys: keys.clone(),
            authority: Some(secure.authority_key()),
            identity: identity("registry")?,
        },
        open_as("registry").await?,
        shutdown.clone(),
    )
    .await
    .context("starting the registry")?;
    let operator = open_as(fleet::OPERATOR).await?;
    let registrar = RegistryClient::new(operator.clone(), keys.clone())
        .with_identity(identity(fleet::OPERATOR)?);
    let client = RegistryClient::new(open_as(fleet::FLEET_MANAGER).await?, keys.clone())
        .with_identity(identity(fleet::FLEET_MANAGER)?);
    // Each cell pins the key at set-up, as an integrator would with the
    // key `vtp registry` prints.
    let pinned = registry.registry().public_key();
    let mut agents = Vec::new();
    for cell in &cells {
        let agent = DeployAgent::start(
            DeployConfig {
                cell: cell.id.clone(),
                keys: keys.clone(),
                dir: data.join(format!("deployed-{}", cell.id)),
                registry_key: pinned,
                image: ImageSize::VGA,
                precision: ComponentPrecision::Int8,
                identity: identity(cell.id.as_str())?,
                fetch_patience: vtp_edge::deploy::FETCH_PATIENCE,
            },
            cell.session.clone(),
            shutdown.clone(),
        )
        .await
        .with_context(|| format!("starting {}'s deployment agent", cell.id))?;
        agents.push((cell.id.clone(), agent));
    }
    let fleet = Fleet::online(registry, registrar, client, agents).await?;
    Ok(Services {
        keys,
        router,
        secure,
        operator,
        trainer,
        cells,
        fleet,
        shutdown,
    })
}

impl Services {
    /// The operator's client of the trainer's jobs queryable, signing
    /// its submissions (an operator's `vtp train --identity`).
    pub fn trainer_client(&self) -> Result<TrainerClient> {
        let identity = Arc::new(self.secure.identity(fleet::OPERATOR)?);
        Ok(TrainerClient::new(self.operator.clone(), self.keys.clone())
            .with_identity(Some(identity)))
    }

    /// Stops everything, the fleet's history read first.
    pub async fn stop(self) -> Result<(IngestCounts, fleet::FleetSummary)> {
        let stats = self.trainer.ingest_stats();
        let ingest = IngestCounts {
            records_committed: stats.records_committed.load(Ordering::Relaxed),
            records_backfilled: stats.backfilled.load(Ordering::Relaxed),
            duplicates_dropped: stats.duplicates.load(Ordering::Relaxed),
        };
        let fleet = self.fleet.finish(&self.shutdown).await?;
        let mut sessions = Vec::new();
        for cell in self.cells {
            let uploader = cell.uploader;
            tokio::task::spawn_blocking(move || uploader.stop()).await??;
            sessions.push(cell.session);
        }
        self.trainer.stopped().await?;
        for session in sessions {
            let _ = session.close().await;
        }
        let _ = self.operator.close().await;
        let _ = self.router.close().await;
        Ok((ingest, fleet))
    }
}
