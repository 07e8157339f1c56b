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
use vtp_auth::{Action, Admitted, Gate, Refusal, Verifier};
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
    /// The admission rule this configuration asks for.
    fn gate(&self) -> Result<Gate, ServiceError> {
        Ok(match &self.authority {
            Some(key) => Gate::fleet(
                Verifier::new(key, self.keys.namespace())
                    .map_err(|error| ServiceError::Authority(error.to_string()))?,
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
        let request_gate = config.gate()?;
        let report_gate = std::sync::Mutex::new(config.gate()?);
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

/// What the request server works with.
struct Serving {
    /// The registry.
    registry: Registry,
    /// Orders and version notices go out on it.
    session: Session,
    /// Where orders and notices go.
    keys: Keys,
    /// Counters.
    stats: Arc<ServiceStats>,
    /// Uploads under way, staged on disk (shared with [`sweep_uploads`]).
    uploads: Arc<Mutex<Uploads>>,
    /// Which refused upload chunks are logged (one line per kind per
    /// [`vtp_bus::REFUSAL_LOG_INTERVAL`]).
    upload_refusals: RateLimitedLog<&'static str>,
    /// Who may ask what (signatures, roles, replays).
    gate: Gate,
    /// The registry's credential, handed to whoever checks its signatures.
    credential: Option<vtp_proto::auth::IssuedCredential>,
}

/// The state change a request asks for, if any (reads have none).
fn action_of(request: &RegistryRequest) -> Option<Action<'static>> {
    match request {
        RegistryRequest::StartRollout { .. } => Some(Action::StartRollout),
        RegistryRequest::RollbackCell { .. } | RegistryRequest::RollbackRollout { .. } => {
            Some(Action::Rollback)
        }
        RegistryRequest::UploadArtifact { .. } => Some(Action::UploadArtifact),
        RegistryRequest::Register { .. } => Some(Action::RegisterModel),
        _ => None,
    }
}

/// Puts the verified signer's name where the request claims one, so the
/// audit history names the key's holder, never what the sender wrote. The
/// trainer registers on behalf of the operator who submitted the job (it
/// checked that signature): both names are kept.
fn name_the_signer(request: &mut RegistryRequest, signer: &Credential) {
    match request {
        RegistryRequest::StartRollout { requested_by, .. }
        | RegistryRequest::RollbackCell { requested_by, .. }
        | RegistryRequest::RollbackRollout { requested_by, .. } => {
            *requested_by = signer.name.to_string();
        }
        RegistryRequest::Register { created_by, .. } => {
            *created_by = if signer.role == Role::Trainer && !created_by.is_empty() {
                format!("{created_by} via {}", signer.name)
            } else {
                signer.name.to_string()
            };
        }
        _ => {}
    }
}

async fn serve_requests(
    mut serving: Serving,
    queryable: vtp_bus::serve::Requests,
    errors: Arc<DecodeErrors>,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    const WHAT: &str = "registry request";
    let chunk_readers = Arc::new(tokio::sync::Semaphore::new(MAX_CHUNK_TRANSFERS));
    let mut chunk_tasks = JoinSet::new();
    while let Some(Request { query, admitted }) =
        vtp_bus::serve::next_request::<RegistryRequest>(&queryable, &mut serving.gate, &shutdown)
            .await
    {
        let response = match admitted {
            // Artifact chunks are read-only and large: served by their own
            // tasks, so one slow cell's transfer does not hold up every
            // other cell's, nor the fleet manager's commands.
            Ok(Admitted {
                message:
                    RegistryRequest::Artifact {
                        hash,
                        offset,
                        max_bytes,
                    },
                ..
            }) => {
                let permit = chunk_readers
                    .clone()
                    .acquire_owned()
                    .await
                    .expect("the chunk semaphore is never closed");
                let registry = serving.registry.clone();
                chunk_tasks.spawn(async move {
                    let response = match registry.artifact_chunk(&hash, offset, max_bytes).await {
                        Ok(chunk) => RegistryResponse::ArtifactChunk {
                            hash,
                            offset: chunk.offset,
                            total: chunk.total,
                            bytes: chunk.bytes,
                        },
                        Err(error) => RegistryResponse::Refused(error.to_string()),
                    };
                    vtp_bus::serve::reply(&query, &response, WHAT).await;
                    drop(permit);
                });
                // Reap finished transfers so the set stays small.
                while chunk_tasks.try_join_next().is_some() {}
                continue;
            }
            Ok(admitted) => {
                let key = query.key_expr().as_str().to_owned();
                match serving.answer(admitted, &key, &errors).await {
                    Some(response) => response,
                    None => continue,
                }
            }
            Err(refusal) => {
                if !matches!(refusal, Refusal::Malformed(_)) {
                    serving
                        .stats
                        .requests_refused
                        .fetch_add(1, Ordering::Relaxed);
                }
                RegistryResponse::Refused(vtp_bus::serve::refusal_reply(
                    &errors,
                    WHAT,
                    query.key_expr().as_str(),
                    &refusal,
                ))
            }
        };
        // Replies travel with the query's congestion control; our client
        // asks for Block.
        vtp_bus::serve::reply(&query, &response, WHAT).await;
    }
    Ok(())
}

impl Serving {
    /// The answer to an admitted request; `None` for a report the registry
    /// could not record (the query goes unanswered, so the cell keeps the
    /// report and sends it again: a refusal would make it give up).
    async fn answer(
        &mut self,
        admitted: Admitted<RegistryRequest>,
        key: &str,
        errors: &DecodeErrors,
    ) -> Option<RegistryResponse> {
        let Admitted {
            message: mut request,
            signer,
        } = admitted;
        let reporting_cell = match &request {
            RegistryRequest::Report(report) => Some(&report.cell),
            RegistryRequest::PlaybackReport(report) => Some(&report.cell),
            _ => None,
        };
        if let Some(cell) = reporting_cell
            && let Err(refusal) = self
                .gate
                .authorize(signer.as_ref(), Action::ReportDeployment(cell))
        {
            self.stats.reports_refused.fetch_add(1, Ordering::Relaxed);
            errors.record_refusal("deployment report", key, &refusal);
            return Some(RegistryResponse::Refused(refusal.to_string()));
        }
        if let Some(action) = action_of(&request)
            && let Err(refusal) = self.gate.authorize(signer.as_ref(), action)
        {
            self.stats.requests_refused.fetch_add(1, Ordering::Relaxed);
            errors.record_refusal("registry request", key, &refusal);
            return Some(RegistryResponse::Refused(refusal.to_string()));
        }
        if let Some(signer) = &signer {
            name_the_signer(&mut request, signer);
        }
        let uploader = signer
            .as_ref()
            .map_or(UNAUTHENTICATED_UPLOADER, |signer| signer.name.as_str())
            .to_owned();
        let report = matches!(
            request,
            RegistryRequest::Report(_) | RegistryRequest::PlaybackReport(_)
        );
        match self.try_answer(request, &uploader).await {
            Ok(response) => Some(response),
            Err(error) if report => {
                tracing::warn!(%error, "recording a report: left unanswered, the cell sends it again");
                None
            }
            Err(error) => Some(RegistryResponse::Refused(error.to_string())),
        }
    }

    /// The orders of a just-started rollout, sent before the answer.
    async fn started(
        &self,
        rollout: vtp_proto::registry::RolloutId,
    ) -> Result<RegistryResponse, RegistryError> {
        let orders = self.registry.next_orders(rollout).await?;
        publish_orders(&self.session, &self.keys, &self.stats, &orders).await;
        Ok(RegistryResponse::Started(rollout))
    }

    async fn try_answer(
        &mut self,
        request: RegistryRequest,
        uploader: &str,
    ) -> Result<RegistryResponse, RegistryError> {
        let registry = &self.registry;
        Ok(match request {
            RegistryRequest::Models => RegistryResponse::Models(registry.models().await?),
            RegistryRequest::Versions(name) => {
                RegistryResponse::Versions(registry.versions(&name).await?)
            }
            RegistryRequest::Cells => RegistryResponse::Cells(registry.cells().await?),
            RegistryRequest::History { cell, at_unix_ms } => {
                RegistryResponse::History(registry.history(cell.as_ref(), at_unix_ms).await?)
            }
            RegistryRequest::Audit { after, limit } => RegistryResponse::Audit(
                registry
                    .audit_entries(after, limit.min(MAX_AUDIT_PAGE))
                    .await?,
            ),
            RegistryRequest::Rollout(id) => {
                RegistryResponse::Rollout(Box::new(registry.rollout(id).await?))
            }
            RegistryRequest::Rollouts { active_only } => {
                RegistryResponse::Rollouts(registry.rollouts(active_only).await?)
            }
            RegistryRequest::StartRollout {
                target,
                cells,
                strategy,
                requested_by,
            } => {
                let rollout = registry
                    .start_rollout(&target, &cells, &strategy, &requested_by)
                    .await?;
                self.started(rollout).await?
            }
            RegistryRequest::RollbackCell {
                cell,
                to,
                requested_by,
            } => {
                let rollout = registry
                    .rollback_cell(&cell, to.as_ref(), &requested_by)
                    .await?;
                self.started(rollout).await?
            }
            RegistryRequest::RollbackRollout {
                rollout,
                requested_by,
            } => {
                let rollout = registry.rollback_rollout(rollout, &requested_by).await?;
                self.started(rollout).await?
            }
            RegistryRequest::Report(report) => {
                let effect = reports::report_received(
                    registry,
                    &self.session,
                    &self.keys,
                    &self.stats,
                    &report,
                )
                .await?;
                RegistryResponse::ReportRecorded(effect.to_string())
            }
            RegistryRequest::PlaybackReport(report) => {
                let (recorded, moved) = registry.record_playback(&report).await?;
                let mut effect = recorded.to_string();
                if let Some(rollout) = moved {
                    // The canary's field results released the other cells
                    // or rolled it back: sign what became due.
                    let orders = registry.next_orders(rollout).await?;
                    publish_orders(&self.session, &self.keys, &self.stats, &orders)
                        .await;
                    effect = format!("{effect}; it moved {rollout}");
                }
                RegistryResponse::ReportRecorded(effect)
            }
            RegistryRequest::FieldResults(name) => {
                RegistryResponse::FieldResults(registry.field_results(&name).await?)
            }
            RegistryRequest::Playbacks { cell, limit } => {
                RegistryResponse::Playbacks(registry.playbacks(cell.as_ref(), limit).await?)
            }
            RegistryRequest::PublicKey => RegistryResponse::PublicKey(registry.public_key()),
            RegistryRequest::Artifact {
                hash,
                offset,
                max_bytes,
            } => {
                let chunk = registry.artifact_chunk(&hash, offset, max_bytes).await?;
                RegistryResponse::ArtifactChunk {
                    hash,
                    offset: chunk.offset,
                    total: chunk.total,
                    bytes: chunk.bytes,
                }
            }
            RegistryRequest::UploadArtifact {
                hash,
                total,
                offset,
                bytes,
            } => self.upload(uploader, hash, total, offset, bytes).await?,
            RegistryRequest::Register {
                name,
                task,
                artifact,
                lineage,
                created_by,
            } => {
                let bytes = registry.read_artifact(&artifact).await?;
                let version = registry
                    .register_version(&name, &task, &bytes, &lineage, &created_by)
                    .await?;
                tracing::info!(%version, by = %created_by, "version registered");
                let info = registry.version(&version).await?;
                self.announce(&info).await;
                RegistryResponse::Registered(Box::new(info))
            }
            RegistryRequest::ArtifactSignature(hash) => {
                RegistryResponse::ArtifactSignature(registry.signed_artifact_hash(&hash).await?)
            }
            RegistryRequest::Credential => match &self.credential {
                Some(credential) => RegistryResponse::Credential(credential.clone()),
                None => RegistryResponse::Refused(
                    "this registry runs without a fleet identity (--identity): its signatures can be checked only against the key it prints".into(),
                ),
            },
        })
    }

    /// Tells whoever listens on `NS/registry/versions` that `info` exists.
    /// A notice that does not go out is only logged: the version is in the
    /// database, and a subscriber catches up with `Versions`.
    async fn announce(&self, info: &VersionInfo) {
        match self
            .session
            .put(
                self.keys.registry_versions(),
                payload(&VersionRegistered::from(info)),
            )
            .congestion_control(CongestionControl::Block)
            .await
        {
            Ok(()) => {
                self.stats
                    .versions_announced
                    .fetch_add(1, Ordering::Relaxed);
            }
            Err(error) => tracing::warn!(version = %info.model, %error, "announcing a version"),
        }
    }

    /// One chunk of `identity`'s upload (see
    /// [`RegistryRequest::UploadArtifact`]). The chunk is appended to the
    /// upload's staging file; the only artifact-sized memory is at
    /// completion (see below).
    async fn upload(
        &mut self,
        identity: &str,
        hash: ContentHash,
        total: u64,
        offset: u64,
        bytes: Vec<u8>,
    ) -> Result<RegistryResponse, RegistryError> {
        let held = |received: u64| Ok(RegistryResponse::Uploaded { hash, received });
        // Stored already: nothing to receive (a total past the limit is
        // refused below, stored or not, as before).
        if total <= MAX_UPLOAD_BYTES && self.registry.signed_artifact_hash(&hash).await.is_ok() {
            lock_uploads(&self.uploads).forget(identity, &hash);
            return held(total);
        }
        let uploads = self.uploads.clone();
        let uploader = identity.to_owned();
        // Appending (and, at the end, syncing) blocks.
        let progress = tokio::task::spawn_blocking(move || {
            lock_uploads(&uploads).chunk(&uploader, hash, total, offset, &bytes, Instant::now())
        })
        .await
        .map_err(|error| RegistryError::Io {
            path: crate::uploads::UPLOADS_DIR.into(),
            source: std::io::Error::other(error),
        })?;
        let staged = match progress {
            Ok(Progress::Held(received)) => return held(received),
            Ok(Progress::Complete(staged)) => staged,
            Err(error) => {
                if let Some(left_out) = self.upload_refusals.admit(error.kind(), Instant::now()) {
                    tracing::warn!(
                        artifact = %hash,
                        uploader = identity,
                        %error,
                        left_out,
                        "upload chunk refused"
                    );
                }
                return Ok(RegistryResponse::Refused(error.to_string()));
            }
        };
        // Decoding needs the whole artifact in memory: reading the staged
        // file once here is the peak of an upload, one artifact (at most
        // MAX_UPLOAD_BYTES) plus the model decoded from it, freed before
        // the file is moved into the store. Completions happen one at a
        // time (this loop answers one request after another).
        let path = staged.path().to_owned();
        let decoded = tokio::task::spawn_blocking(move || {
            std::fs::read(&path)
                .map_err(crate::store::io_error(&path))
                .map(|bytes| Model::decode(&bytes).map(drop))
        })
        .await
        .map_err(|error| RegistryError::Io {
            path: crate::uploads::UPLOADS_DIR.into(),
            source: std::io::Error::other(error),
        })??;
        // Not a model: refused, and the staged file goes with `staged`.
        decoded.map_err(RegistryError::NotAModel)?;
        self.registry.put_staged_artifact(staged).await?;
        held(total)
    }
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
