//! The registry as a Zenoh service: what `vtp registry` runs on the
//! back-end PC.
//!
//! - answers every [`RegistryRequest`] on its queryable (`NS/registry`);
//!   a request that does not decode is counted ([`DecodeErrors`]) and
//!   answered with a refusal;
//! - follows the cells' liveliness tokens (`NS/cell/*/alive`, with
//!   history): a cell that comes online is recorded and the orders due to
//!   it are sent; one that goes away is recorded offline;
//! - takes the edges' [`DeploymentReport`]s (as a signed
//!   [`RegistryRequest::Report`], answered once recorded, so an edge keeps
//!   re-sending until it hears back; or published on `NS/cell/*/report`,
//!   unacknowledged) and feeds them to the rollout state machine (a report
//!   recorded already is recorded once), then sends the orders that became
//!   due (the canary's success releases the others, a failure releases
//!   revert orders);
//! - sends signed orders on `NS/cell/CELL/orders` with
//!   `CongestionControl::Block`, after a rollout or rollback is started,
//!   after a report, and when a cell comes back;
//! - announces every registered version on `NS/registry/versions`
//!   ([`VersionRegistered`], `CongestionControl::Block`) before it answers
//!   the registration, whoever registered it (the trainer publishing a
//!   job's model, `vtp register`);
//! - stages uploaded artifacts on disk ([`crate::uploads`]), bounded per
//!   uploader and in count, idle ones deleted every
//!   [`UPLOAD_SWEEP_INTERVAL`];
//! - declares its own liveliness token (`NS/registry/alive`);
//! - holds its data directory's lock: a second registry on it is refused.
//!
//! Zenoh callbacks only decode and hand over to one task through bounded
//! queues ([`PRESENCE_QUEUE`], [`REPORT_QUEUE`]); the task does the
//! database work and the publishing.
//!
//! **For an edge:** declare the subscriber on `orders(cell)` *before* the
//! liveliness token: the registry sends what is due as soon as it sees the
//! token.

use crate::IssuedOrder;
use crate::store::{Registry, RegistryError};
use crate::uploads::{Progress, UploadError, Uploads};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use tokio::sync::{Notify, mpsc};
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;
use vtp_auth::{Action, Admitted, Gate, Refusal, Revocations, Verifier};
use vtp_bus::datadir::DataDirLock;
use vtp_bus::serve::Request;
use vtp_bus::{DecodeErrors, RateLimitedLog, payload};
use vtp_proto::auth::{Credential, Role};
use vtp_proto::ids::CellId;
use vtp_proto::keys::Keys;
use vtp_proto::registry::{
    DeploymentReport, RegistryRequest, RegistryResponse, VersionInfo, VersionRegistered,
};
use vtp_proto::{ContentHash, Model};
use zenoh::Session;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

/// Presence changes waiting for the fleet task. Full = the change is
/// dropped and a resynchronisation is flagged: the task then reads every
/// present token with a liveliness `get` and sets each cell's presence
/// from that, so no change is lost, only coalesced.
pub const PRESENCE_QUEUE: usize = 256;
/// Edge reports waiting for the fleet task. Full = the report is dropped
/// and counted ([`ServiceStats::reports_dropped`]); its order stays
/// `ordered`, and is signed and sent again when the cell comes back online
/// or the registry restarts, which makes the edge report again.
pub const REPORT_QUEUE: usize = 1024;
pub use crate::uploads::{
    MAX_UPLOAD_BYTES, MAX_UPLOAD_BYTES_PER_IDENTITY, MAX_UPLOADS, UPLOAD_IDLE_TIMEOUT,
    UPLOAD_STALLED_AFTER,
};
/// How often uploads idle for [`UPLOAD_IDLE_TIMEOUT`] are looked for and
/// deleted (each chunk also expires them first): an idle upload's file is
/// gone at most this long after its timeout.
pub const UPLOAD_SWEEP_INTERVAL: std::time::Duration = std::time::Duration::from_secs(10);
/// Who sends an upload, for [`MAX_UPLOAD_BYTES_PER_IDENTITY`], when the
/// registry runs without a fleet authority (one machine, open gate): every
/// uploader then shares this one quota. With an authority, the quota is
/// the signer's.
const UNAUTHENTICATED_UPLOADER: &str = "unauthenticated";
/// Most audit entries one answer carries (a larger `limit` is cut to it;
/// page with `after`).
pub const MAX_AUDIT_PAGE: u32 = 1000;
/// Artifact chunks read and sent at once. Full = the request loop waits
/// for one to finish before it takes the next query (Zenoh queues the
/// rest), which bounds the memory held in chunks to this many x 4 MiB.
pub const MAX_CHUNK_TRANSFERS: usize = 16;

/// How the registry service runs.
#[derive(Clone, Debug)]
pub struct RegistryConfig {
    /// Data directory: database, signing key, artifacts.
    pub data: PathBuf,
    /// Keys of the fleet's namespace.
    pub keys: Keys,
    /// The fleet authority's public key: every state change (rollout,
    /// rollback, upload, register) must then be signed by a holder whose
    /// role allows it, and every cell report by that cell. `None`: no
    /// authority (one machine, loopback only): names are taken as claimed.
    pub authority: Option<[u8; vtp_proto::auth::PUBLIC_KEY_LEN]>,
    /// The registry's fleet identity: it signs orders and artifacts with
    /// this key (edges and the CLI check them against its credential, which
    /// it hands out). `None`: the data directory's own key.
    pub identity: Option<Arc<vtp_auth::Identity>>,
}

impl RegistryConfig {
    /// The admission rule this configuration asks for, refusing the keys
    /// `revocations` holds.
    fn gate(&self, revocations: &Revocations) -> Result<Gate, ServiceError> {
        Ok(match &self.authority {
            Some(key) => Gate::fleet(
                Verifier::new(key, self.keys.namespace())
                    .map_err(|error| ServiceError::Authority(error.to_string()))?
                    .with_revocations(revocations.clone()),
            ),
            None => Gate::open(),
        })
    }
}

/// Why the registry service stopped or did not start.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Registry(#[from] RegistryError),
    #[error("registry data directory: {0}")]
    DataDir(#[from] vtp_bus::datadir::DataDirError),
    #[error(transparent)]
    Uploads(#[from] UploadError),
    #[error("Zenoh: {0}")]
    Zenoh(String),
    #[error("--authority: {0}")]
    Authority(String),
}

mod reports;
mod requests;

use requests::{Serving, serve_requests};

fn zenoh_error(error: impl std::fmt::Display) -> ServiceError {
    ServiceError::Zenoh(error.to_string())
}

/// Counters of the service, for logs, the demo and tests.
#[derive(Debug, Default)]
pub struct ServiceStats {
    /// Signed orders published to cells.
    pub orders_published: AtomicU64,
    /// Reports recorded by the rollout state machine (applied, recorded
    /// only or ignored).
    pub reports_recorded: AtomicU64,
    /// Reports dropped because [`REPORT_QUEUE`] was full.
    pub reports_dropped: AtomicU64,
    /// Reports refused because the cell in the report is not the cell of
    /// the key it came on.
    pub reports_misaddressed: AtomicU64,
    /// Reports refused by the gate: unsigned, not signed by that cell, a
    /// replayed nonce, another fleet's credential.
    pub reports_refused: AtomicU64,
    /// Requests refused by the gate (unsigned state changes, bad or
    /// replayed signatures, a role that may not).
    pub requests_refused: AtomicU64,
    /// Times [`PRESENCE_QUEUE`] overflowed and presence was read afresh.
    pub presence_resyncs: AtomicU64,
    /// New versions announced on `NS/registry/versions`.
    pub versions_announced: AtomicU64,
}

/// A started registry service.
pub struct RegistryService {
    /// Held until the database is closed (an `Option` only so `stopped`
    /// can keep it past dropping the rest): resuming after a restart signs
    /// unanswered orders again, which is right only for one process.
    lock: Option<DataDirLock>,
    /// The registry it serves, for in-process callers (the demo).
    registry: Registry,
    /// The request server and the fleet task.
    tasks: JoinSet<Result<(), ServiceError>>,
    /// Requests that did not decode.
    request_errors: Arc<DecodeErrors>,
    /// Reports that did not decode.
    report_errors: Arc<DecodeErrors>,
    /// Counters.
    stats: Arc<ServiceStats>,
    /// Kept alive while serving: the edges' reports.
    _reports: zenoh::pubsub::Subscriber<()>,
    /// Kept alive while serving: the cells' presence.
    _presence: zenoh::pubsub::Subscriber<()>,
    /// Kept alive while serving: our presence.
    _alive: zenoh::liveliness::LivelinessToken,
}

/// What the Zenoh callbacks hand to the fleet task.
struct FleetInputs {
    /// Cells that appeared (true) or went away (false).
    presence: mpsc::Receiver<(CellId, bool)>,
    /// Raised when a presence change was dropped.
    resync: Arc<Notify>,
    /// Edge reports.
    reports: mpsc::Receiver<DeploymentReport>,
}

impl RegistryService {
    /// Opens the registry, resumes what it was doing and starts serving.
    pub async fn start(
        config: &RegistryConfig,
        session: Session,
        shutdown: CancellationToken,
    ) -> Result<RegistryService, ServiceError> {
        let lock = DataDirLock::acquire(&config.data, "vtp registry")?;
        // Both gates refuse the same withdrawn keys, kept up to date from
        // the identity directory's list while the service runs.
        let revocations = Revocations::default();
        let watching = match (&config.authority, &config.identity) {
            (Some(_), Some(identity)) => Some(vtp_bus::revocations::watch(
                identity,
                revocations.clone(),
                "registry",
                Some(vtp_bus::revocations::FleetSource {
                    session: session.clone(),
                    keys: config.keys.clone(),
                }),
                shutdown.clone(),
            )),
            _ => None,
        };
        let request_gate = config.gate(&revocations)?;
        let report_gate = std::sync::Mutex::new(config.gate(&revocations)?);
        if request_gate.checks_signatures() {
            tracing::info!("signed requests required (fleet authority pinned)");
        } else {
            tracing::warn!(
                "no fleet authority (--authority): requests are taken with the names they claim; use only on one machine"
            );
        }
        let registry = Registry::open_signing_with(
            &config.data,
            config
                .identity
                .as_ref()
                .map(|identity| identity.secret_bytes()),
        )
        .await?;
        let resumed = registry.resume_after_restart().await?;
        tracing::info!(
            continuing = resumed.continuing.len(),
            orders_to_reissue = resumed.orders_to_reissue,
            "registry resumed"
        );
        let keys = config.keys.clone();
        let stats = Arc::new(ServiceStats::default());
        let request_errors = Arc::new(DecodeErrors::default());
        let report_errors = Arc::new(DecodeErrors::default());
        let mut tasks = JoinSet::new();
        if let Some(watching) = watching {
            tasks.spawn(async move {
                watching.await;
                Ok(())
            });
        }
        let (uploads, leftovers) = Uploads::open(&config.data)?;
        if leftovers.files > 0 {
            tracing::info!(
                files = leftovers.files,
                bytes = leftovers.bytes,
                "partial uploads of a previous run deleted"
            );
        }
        let uploads = Arc::new(Mutex::new(uploads));
        tasks.spawn(sweep_uploads(uploads.clone(), shutdown.clone()));

        let queryable = session
            .declare_queryable(keys.registry())
            .await
            .map_err(zenoh_error)?;
        tasks.spawn(serve_requests(
            Serving {
                registry: registry.clone(),
                session: session.clone(),
                keys: keys.clone(),
                stats: stats.clone(),
                uploads,
                upload_refusals: RateLimitedLog::default(),
                gate: request_gate,
                credential: config
                    .identity
                    .as_ref()
                    .map(|identity| identity.issued().clone()),
            },
            queryable,
            request_errors.clone(),
            shutdown.clone(),
        ));

        let (presence_tx, presence_rx) = mpsc::channel(PRESENCE_QUEUE);
        let (report_tx, report_rx) = mpsc::channel(REPORT_QUEUE);
        let resync = Arc::new(Notify::new());
        tasks.spawn(fleet_events(
            registry.clone(),
            session.clone(),
            keys.clone(),
            stats.clone(),
            FleetInputs {
                presence: presence_rx,
                resync: resync.clone(),
                reports: report_rx,
            },
            shutdown.clone(),
        ));

        let reports = session
            .declare_subscriber(keys.all_reports())
            .callback({
                let keys = keys.clone();
                let errors = report_errors.clone();
                let stats = stats.clone();
                move |sample| {
                    let key = sample.key_expr().as_str();
                    let bytes = sample.payload().to_bytes();
                    let mut gate = report_gate.lock().unwrap_or_else(|poison| poison.into_inner());
                    let report = match gate.admit::<DeploymentReport>(&bytes) {
                        Ok(admitted) => {
                            if let Err(refusal) = gate.authorize(
                                admitted.signer.as_ref(),
                                Action::ReportDeployment(&admitted.message.cell),
                            ) {
                                stats.reports_refused.fetch_add(1, Ordering::Relaxed);
                                return errors.record_refusal("deployment report", key, &refusal);
                            }
                            admitted.message
                        }
                        Err(Refusal::Malformed(error)) => {
                            return errors.record("deployment report", key, &error);
                        }
                        Err(refusal) => {
                            stats.reports_refused.fetch_add(1, Ordering::Relaxed);
                            return errors.record_refusal("deployment report", key, &refusal);
                        }
                    };
                    drop(gate);
                    if keys.cell_of(key).as_ref() != Some(&report.cell) {
                        stats.reports_misaddressed.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(%key, cell = %report.cell, "report on another cell's key refused");
                        return;
                    }
                    if report_tx.try_send(report).is_err() {
                        stats.reports_dropped.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(%key, "report queue full: report dropped");
                    }
                }
            })
            .await
            .map_err(zenoh_error)?;

        let presence = session
            .liveliness()
            .declare_subscriber(keys.all_cells_alive())
            .history(true)
            .callback({
                let keys = keys.clone();
                let resync = resync.clone();
                move |sample| {
                    let Some(cell) = keys.cell_of(sample.key_expr().as_str()) else {
                        return;
                    };
                    let online = sample.kind() == SampleKind::Put;
                    if presence_tx.try_send((cell, online)).is_err() {
                        resync.notify_one();
                    }
                }
            })
            .await
            .map_err(zenoh_error)?;

        let alive = session
            .liveliness()
            .declare_token(keys.registry_alive())
            .await
            .map_err(zenoh_error)?;
        tracing::info!(data = %config.data.display(), "registry started");
        Ok(RegistryService {
            lock: Some(lock),
            registry,
            tasks,
            request_errors,
            report_errors,
            stats,
            _reports: reports,
            _presence: presence,
            _alive: alive,
        })
    }

    /// The registry served.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    /// Registry requests that did not decode.
    pub fn request_errors(&self) -> &DecodeErrors {
        &self.request_errors
    }

    /// Deployment reports that did not decode.
    pub fn report_errors(&self) -> &DecodeErrors {
        &self.report_errors
    }

    /// Counters.
    pub fn stats(&self) -> &ServiceStats {
        &self.stats
    }

    /// Waits for the tasks (stopped by the shutdown token), undeclares the
    /// subscriptions and the token, and closes the database.
    pub async fn stopped(mut self) -> Result<(), ServiceError> {
        let mut result = Ok(());
        while let Some(outcome) = self.tasks.join_next().await {
            if let Ok(Err(error)) = outcome {
                tracing::error!(%error, "registry task");
                if result.is_ok() {
                    result = Err(error);
                }
            }
        }
        let registry = self.registry.clone();
        let lock = self.lock.take();
        drop(self);
        registry.close().await;
        drop(lock);
        tracing::info!("registry stopped");
        result
    }
}

/// Runs the registry service until `shutdown` is cancelled.
pub async fn run(
    config: RegistryConfig,
    session: Session,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    let service = RegistryService::start(&config, session, shutdown.clone()).await?;
    shutdown.cancelled().await;
    service.stopped().await
}

/// Publishes signed orders, each to its cell, never dropped by Zenoh.
async fn publish_orders(
    session: &Session,
    keys: &Keys,
    stats: &ServiceStats,
    orders: &[IssuedOrder],
) {
    for issued in orders {
        match session
            .put(keys.orders(&issued.cell), payload(&issued.signed))
            .congestion_control(CongestionControl::Block)
            .await
        {
            Ok(()) => {
                stats.orders_published.fetch_add(1, Ordering::Relaxed);
                tracing::info!(cell = %issued.cell, model = %issued.order.model, rollout = issued.order.rollout.0, "order sent");
            }
            // The order stays `ordered`: it is signed and sent again when
            // the cell comes back or the registry restarts.
            Err(error) => tracing::warn!(cell = %issued.cell, %error, "sending an order"),
        }
    }
}

/// Deletes idle uploads every [`UPLOAD_SWEEP_INTERVAL`], so a flood that
/// stops sending frees its disk without waiting for another chunk.
async fn sweep_uploads(
    uploads: Arc<Mutex<Uploads>>,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    let mut ticks = tokio::time::interval(UPLOAD_SWEEP_INTERVAL);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => return Ok(()),
            _ = ticks.tick() => {}
        }
        let uploads = uploads.clone();
        // Removing files blocks.
        let expired =
            tokio::task::spawn_blocking(move || lock_uploads(&uploads).expire(Instant::now()))
                .await
                .unwrap_or_default();
        for upload in expired {
            tracing::info!(
                artifact = %upload.hash,
                received = upload.received,
                total = upload.total,
                idle_s = UPLOAD_IDLE_TIMEOUT.as_secs(),
                "idle upload deleted"
            );
        }
    }
}

/// The uploads, whatever a panicking holder left: every change to them is
/// complete or undone before anything that can panic.
fn lock_uploads(uploads: &Mutex<Uploads>) -> std::sync::MutexGuard<'_, Uploads> {
    uploads
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Presence and reports, in the order they arrive, and the orders they make
/// due. A database error is logged and the input skipped: the order it
/// concerned stays due and is sent again after a reconnect or a restart.
async fn fleet_events(
    registry: Registry,
    session: Session,
    keys: Keys,
    stats: Arc<ServiceStats>,
    mut inputs: FleetInputs,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    loop {
        tokio::select! {
            biased;
            _ = shutdown.cancelled() => return Ok(()),
            _ = inputs.resync.notified() => {
                stats.presence_resyncs.fetch_add(1, Ordering::Relaxed);
                // Changes queued before the overflow are older than what
                // the `get` reads: drop them.
                while inputs.presence.try_recv().is_ok() {}
                if let Err(error) = resync_presence(&registry, &session, &keys, &stats).await {
                    tracing::warn!(%error, "reading cell presence afresh");
                }
            }
            change = inputs.presence.recv() => {
                let Some((cell, online)) = change else { return Ok(()) };
                if let Err(error) = cell_seen(&registry, &session, &keys, &stats, &cell, online).await {
                    tracing::warn!(%cell, %error, "recording cell presence");
                }
            }
            report = inputs.reports.recv() => {
                let Some(report) = report else { return Ok(()) };
                if let Err(error) = reports::report_received(&registry, &session, &keys, &stats, &report).await {
                    tracing::warn!(cell = %report.cell, %error, "recording a report");
                }
            }
        }
    }
}

async fn cell_seen(
    registry: &Registry,
    session: &Session,
    keys: &Keys,
    stats: &ServiceStats,
    cell: &CellId,
    online: bool,
) -> Result<(), RegistryError> {
    let came_online = registry.upsert_cell_seen(cell, online).await?;
    tracing::info!(%cell, online, "cell presence");
    if came_online {
        let orders = registry.pending_orders().await?;
        publish_orders(session, keys, stats, &orders).await;
    }
    Ok(())
}

/// Sets every cell's presence from the tokens present now.
async fn resync_presence(
    registry: &Registry,
    session: &Session,
    keys: &Keys,
    stats: &ServiceStats,
) -> Result<(), ServiceError> {
    let present = vtp_bus::presence::cells_present(session, keys)
        .await
        .map_err(zenoh_error)?;
    let known = registry.cells().await?;
    for status in &known {
        let online = present.contains(&status.cell);
        if online != status.online {
            cell_seen(registry, session, keys, stats, &status.cell, online).await?;
        }
    }
    for cell in &present {
        if !known.iter().any(|status| &status.cell == cell) {
            cell_seen(registry, session, keys, stats, cell, true).await?;
        }
    }
    Ok(())
}
