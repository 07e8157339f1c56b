//! The cell's deployment agent: takes the registry's signed orders, and
//! plays only what the registry signed for this cell.
//!
//! For each order on `NS/cell/CELL/orders`, in arrival order:
//! 1. verify it against the pinned registry key, this cell, and the replay
//!    guard (persisted at once, so a replay after a restart is refused);
//! 2. take the artifact from this cell's model files if they hold it, else
//!    fetch it from the registry in chunks (resuming a broken transfer),
//!    and check its size and hash against the order;
//! 3. health check: the artifact decodes, its image size is the camera's,
//!    and its probe frames reproduce the trainer's outputs at the precision
//!    playback uses ([`vtp_policy::probe`]);
//! 4. write the model file, then switch, only between playbacks: the state
//!    file names the new model active and the old one last-known-good;
//! 5. report `Activated`, `HealthCheckFailed` or `Refused` to the registry
//!    through the [`outbox`]: kept on disk and sent again until the
//!    registry acknowledges it, so a report made while the registry is
//!    down reaches it when it is back.
//!
//! An order for the version already active (the registry signs it again
//! after a restart, or a rollback to it) is answered `Activated` with no
//! download. A cell that starts with no link plays its active model after
//! re-checking it offline ([`installed`]).
//!
//! The subscriber is declared before the cell's liveliness token: the
//! registry sends what is due when it sees the token.

pub mod installed;
pub mod outbox;
pub mod registry_key;

use installed::{DeployedModel, InstalledModels, ModelSlot};
use outbox::{CellReport, Outbox};
pub use outbox::{MAX_PENDING_PLAYBACK_REPORTS, MAX_PENDING_REPORTS};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tokio::sync::{Notify, mpsc};
use tokio_util::sync::CancellationToken;
use vtp_bus::{DecodeErrors, decode};
use vtp_policy::ComponentPrecision;
use vtp_proto::ids::CellId;
use vtp_proto::keys::Keys;
use vtp_proto::registry::{
    DeploymentOrder, DeploymentOutcome, DeploymentReport, ModelVersion, PUBLIC_KEY_LEN,
    PlaybackReport, SignedOrder,
};
use vtp_proto::{ImageSize, Model, wire};
use vtp_registry::client::{ClientError, RegistryClient};
use vtp_registry::trust::{self, ReplayGuard, verify_order};
use zenoh::Session;

/// Orders waiting for the agent. Full = the order is dropped and counted
/// ([`DeployStats::orders_dropped`]): a registry sends a cell one order per
/// rollout step, so a full queue means a flood, and the registry signs
/// what is due again when the cell's token reappears.
pub const ORDER_QUEUE: usize = 16;
/// How long a cell keeps fetching an order's artifact while the registry
/// does not deliver it (a blip, a restart, a link down), each attempt
/// resuming after the bytes already held, by default
/// ([`DeployConfig::fetch_patience`]). The order stays valid that long
/// unless a newer one arrives (it supersedes it); then the cell reports
/// why it gave up.
pub const FETCH_PATIENCE: Duration = Duration::from_secs(600);
/// First pause between fetch attempts; it doubles up to
/// [`FETCH_RETRY_MAX_PAUSE`].
const FETCH_RETRY_PAUSE: Duration = Duration::from_millis(200);
/// Longest pause between fetch attempts (also how late a newer order is
/// noticed while the fetch waits).
const FETCH_RETRY_MAX_PAUSE: Duration = Duration::from_secs(5);

/// How to run a cell's deployment agent.
#[derive(Clone, Debug)]
pub struct DeployConfig {
    /// This cell: orders for another cell are refused.
    pub cell: CellId,
    /// Key expressions of the deployment's namespace.
    pub keys: Keys,
    /// The deployment directory (state file and model files).
    pub dir: PathBuf,
    /// The registry's public key, pinned when the cell was set up (`vtp
    /// registry` prints it): nothing signed by another key runs.
    pub registry_key: [u8; PUBLIC_KEY_LEN],
    /// The camera's frame size: a model for another size fails its health
    /// check instead of failing at the first frame.
    pub image: ImageSize,
    /// The precision playback projects with; the health check uses it.
    pub precision: ComponentPrecision,
    /// The cell's identity: every report is signed with it (a registry
    /// with a fleet authority takes a cell's reports only from that cell's
    /// key). `None`: reports go unsigned (a registry without an authority).
    pub identity: Option<std::sync::Arc<vtp_auth::Identity>>,
    /// How long an order's artifact is fetched while the registry does not
    /// deliver it ([`FETCH_PATIENCE`] unless a cell's setup says otherwise).
    pub fetch_patience: Duration,
}

/// What the agent has done, for status output and tests.
#[derive(Debug, Default)]
pub struct DeployStats {
    /// Orders that decoded.
    pub orders_received: AtomicU64,
    /// Orders refused (signature, cell, replay, hash, fetch).
    pub orders_refused: AtomicU64,
    /// Orders dropped because [`ORDER_QUEUE`] was full.
    pub orders_dropped: AtomicU64,
    /// Artifacts fetched from the registry (not from the cell's files).
    pub downloads: AtomicU64,
    /// Fetch attempts that failed and were tried again: how often the
    /// registry did not deliver.
    pub fetch_retries: AtomicU64,
    /// Models that failed their health check.
    pub health_checks_failed: AtomicU64,
    /// Switches to another model.
    pub activations: AtomicU64,
    /// Reports the registry acknowledged.
    pub reports_sent: AtomicU64,
    /// Reports made (kept in the outbox until acknowledged).
    pub reports_made: AtomicU64,
    /// Sends of a report that were not acknowledged (no registry, no
    /// answer): sent again after a pause.
    pub report_retries: AtomicU64,
    /// Reports the registry refused (not sent again).
    pub reports_refused: AtomicU64,
    /// Reports dropped from a full outbox ([`MAX_PENDING_REPORTS`]).
    pub reports_dropped: AtomicU64,
}

/// Why the agent cannot run.
#[derive(Debug, thiserror::Error)]
pub enum DeployError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "the deployment state file {} is damaged ({source}); nothing was changed. Move it away to start this cell with no model (the registry's next rollout installs one)",
        path.display()
    )]
    DamagedState {
        path: PathBuf,
        source: wire::WireError,
    },
}

impl DeployError {
    fn io(path: &Path, source: std::io::Error) -> DeployError {
        DeployError::Io {
            path: path.to_owned(),
            source,
        }
    }
}

fn zenoh_error(error: impl std::fmt::Display) -> DeployError {
    DeployError::Zenoh(error.to_string())
}

fn lock(installed: &Mutex<InstalledModels>) -> MutexGuard<'_, InstalledModels> {
    // Only the worker locks it; a panic there leaves the last saved state.
    installed
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn now_unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |elapsed| elapsed.as_millis() as u64)
}

/// A running deployment agent.
pub struct DeployAgent {
    /// What playback takes its model from.
    slot: Arc<ModelSlot>,
    /// Counters.
    stats: Arc<DeployStats>,
    /// Orders that did not decode.
    order_errors: Arc<DecodeErrors>,
    /// Why installed models were passed over at start.
    warnings: Vec<String>,
    /// The order-handling task.
    task: tokio::task::JoinHandle<Result<(), DeployError>>,
    /// The task sending the outbox.
    sender: tokio::task::JoinHandle<Result<(), DeployError>>,
    /// Reports not yet acknowledged.
    outbox: Arc<Mutex<Outbox>>,
    /// Raised when a report is added to the outbox.
    wake: Arc<Notify>,
    /// This cell (the playback reports' cell).
    cell: CellId,
    /// Keeps the order subscription alive.
    _orders: zenoh::pubsub::Subscriber<()>,
    /// Keeps the cell online for the registry.
    _alive: zenoh::liveliness::LivelinessToken,
}

impl DeployAgent {
    /// Opens the deployment directory (the model last activated is ready to
    /// play at once, link or not), subscribes to this cell's orders, then
    /// declares the cell's liveliness token.
    pub async fn start(
        config: DeployConfig,
        session: Session,
        shutdown: CancellationToken,
    ) -> Result<DeployAgent, DeployError> {
        let (directory, cell, key) = (config.dir.clone(), config.cell.clone(), config.registry_key);
        let (mut opened, (outbox, outbox_warnings)) = tokio::task::spawn_blocking(move || {
            Ok::<_, DeployError>((
                InstalledModels::open(&directory, &cell, &key)?,
                Outbox::open(&directory)?,
            ))
        })
        .await
        .expect("opening the deployment directory does not panic")?;
        opened.warnings.extend(outbox_warnings);
        if !outbox.is_empty() {
            tracing::info!(cell = %config.cell, reports = outbox.len(), "reports of an earlier run not yet acknowledged: sending them");
        }
        let outbox = Arc::new(Mutex::new(outbox));
        let wake = Arc::new(Notify::new());
        for warning in &opened.warnings {
            tracing::warn!(cell = %config.cell, "{warning}");
        }
        let slot = ModelSlot::new(opened.model);
        let stats = Arc::new(DeployStats::default());
        let order_errors = Arc::new(DecodeErrors::default());
        let (order_tx, order_rx) = mpsc::channel::<SignedOrder>(ORDER_QUEUE);
        let orders = session
            .declare_subscriber(config.keys.orders(&config.cell))
            .callback({
                let stats = stats.clone();
                let errors = order_errors.clone();
                move |sample| match decode::<SignedOrder>(sample.payload()) {
                    Ok(order) => {
                        stats.orders_received.fetch_add(1, Ordering::Relaxed);
                        if order_tx.try_send(order).is_err() {
                            stats.orders_dropped.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!("deployment order queue full: order dropped");
                        }
                    }
                    Err(error) => {
                        errors.record("deployment order", sample.key_expr().as_str(), &error)
                    }
                }
            })
            .await
            .map_err(zenoh_error)?;
        let guard = ReplayGuard::from_state(
            trust::DEFAULT_REPLAY_WINDOW_MS,
            opened.installed.state().replay_guard.clone(),
        );
        let client = RegistryClient::new(session.clone(), config.keys.clone())
            .with_identity(config.identity.clone());
        let sender = tokio::spawn(outbox::send_reports(
            outbox.clone(),
            client.clone(),
            wake.clone(),
            stats.clone(),
            shutdown.clone(),
        ));
        let worker_wake = wake.clone();
        let worker = Worker {
            client,
            outbox: outbox.clone(),
            wake,
            installed: Arc::new(Mutex::new(opened.installed)),
            guard,
            slot: slot.clone(),
            stats: stats.clone(),
            config: config.clone(),
        };
        let task = tokio::spawn(worker.run(order_rx, shutdown));
        let alive = session
            .liveliness()
            .declare_token(config.keys.cell_alive(&config.cell))
            .await
            .map_err(zenoh_error)?;
        Ok(DeployAgent {
            slot,
            stats,
            order_errors,
            warnings: opened.warnings,
            task,
            sender,
            outbox,
            wake: worker_wake,
            cell: config.cell.clone(),
            _orders: orders,
            _alive: alive,
        })
    }

    /// The model slot playback takes its model from.
    pub fn slot(&self) -> &Arc<ModelSlot> {
        &self.slot
    }

    /// Counters.
    pub fn stats(&self) -> &Arc<DeployStats> {
        &self.stats
    }

    /// Orders that did not decode, by kind.
    pub fn order_errors(&self) -> &DecodeErrors {
        &self.order_errors
    }

    /// Why installed models were passed over at start.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// Reports made and not yet acknowledged by the registry (waits for a
    /// report being written to disk, milliseconds).
    pub fn pending_reports(&self) -> usize {
        outbox::lock(&self.outbox).len()
    }

    /// Keeps how a playback of the deployed `model` ended until the
    /// registry has it: written to the outbox and sent like every report
    /// (exactly once in the registry's field results, across link drops
    /// and restarts of either side). Returns once the report's file is
    /// written (on a blocking thread); call it after the playback, never
    /// from inside its loop.
    pub async fn report_playback(&self, model: &DeployedModel, playback: PlaybackSummary<'_>) {
        let report = playback_report(&self.cell, &model.version, playback);
        keep_report(
            &self.outbox,
            &self.stats,
            &self.wake,
            CellReport::Playback(report),
        )
        .await;
    }

    /// Waits for the agent to stop (after `shutdown` was cancelled); the
    /// liveliness token goes with it. Unacknowledged reports stay on disk
    /// for the next start.
    pub async fn stopped(self) -> Result<(), DeployError> {
        let DeployAgent { task, sender, .. } = self;
        let worked = task.await.expect("the deployment agent does not panic");
        let sent = sender.await.expect("the report sender does not panic");
        worked.and(sent)
    }
}

/// Runs a cell's deployment agent until `shutdown`.
pub async fn run(
    config: DeployConfig,
    session: Session,
    shutdown: CancellationToken,
) -> Result<(), DeployError> {
    DeployAgent::start(config, session, shutdown)
        .await?
        .stopped()
        .await
}

/// The order-handling task's state.
struct Worker {
    /// Fetches artifacts.
    client: RegistryClient,
    /// Reports until the registry has them.
    outbox: Arc<Mutex<Outbox>>,
    /// Raised when a report is added to the outbox.
    wake: Arc<Notify>,
    /// The deployment directory; only this task uses it, the mutex lets
    /// blocking work on it run off the async threads.
    installed: Arc<Mutex<InstalledModels>>,
    /// Accepted orders, persisted in the state file.
    guard: ReplayGuard,
    /// What playback uses.
    slot: Arc<ModelSlot>,
    /// Counters.
    stats: Arc<DeployStats>,
    /// The agent's configuration.
    config: DeployConfig,
}

/// Why an order was not carried out, as reported.
enum Declined {
    Refused(String),
    HealthCheckFailed(String),
    /// The agent is stopping: nothing is reported (the registry signs
    /// unanswered orders again when the cell comes back).
    Stopping,
}

/// What a fetch may wait for: the agent's stop, and a newer order.
struct Patience<'a> {
    /// The agent's stop.
    shutdown: &'a CancellationToken,
    /// Orders waiting: one there supersedes the order being fetched.
    orders: &'a mpsc::Receiver<SignedOrder>,
}

impl Worker {
    async fn run(
        mut self,
        mut orders: mpsc::Receiver<SignedOrder>,
        shutdown: CancellationToken,
    ) -> Result<(), DeployError> {
        loop {
            let signed = tokio::select! {
                _ = shutdown.cancelled() => return Ok(()),
                signed = orders.recv() => match signed {
                    Some(signed) => signed,
                    None => return Ok(()),
                },
            };
            let patience = Patience {
                shutdown: &shutdown,
                orders: &orders,
            };
            self.handle(signed, &patience).await?;
        }
    }

    /// Carries out one order and reports; errors only when the cell's own
    /// state cannot be written (the agent stops: it cannot keep promises).
    async fn handle(
        &mut self,
        signed: SignedOrder,
        patience: &Patience<'_>,
    ) -> Result<(), DeployError> {
        let order = match verify_order(
            &self.config.registry_key,
            &signed,
            &self.config.cell,
            &mut self.guard,
        ) {
            Ok(order) => order,
            Err(refusal) => {
                self.stats.orders_refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(cell = %self.config.cell, kind = refusal.kind(), "order refused: {refusal}");
                // Reported under what the order claims, if it says anything
                // at all: the registry matches the report against the
                // orders it issued, and ignores (audits) the rest.
                if let Ok(claimed) = wire::decode::<DeploymentOrder>(&signed.order) {
                    self.report(&claimed, DeploymentOutcome::Refused(refusal.to_string()))
                        .await;
                }
                return Ok(());
            }
        };
        let guard_state = self.guard.clone();
        self.blocking(move |installed| installed.set_replay_guard(&guard_state))
            .await?;
        let outcome = match self.install(&order, &signed, patience).await? {
            Ok(()) => DeploymentOutcome::Activated,
            Err(Declined::Stopping) => return Ok(()),
            Err(Declined::Refused(why)) => {
                self.stats.orders_refused.fetch_add(1, Ordering::Relaxed);
                DeploymentOutcome::Refused(why)
            }
            Err(Declined::HealthCheckFailed(why)) => {
                self.stats
                    .health_checks_failed
                    .fetch_add(1, Ordering::Relaxed);
                DeploymentOutcome::HealthCheckFailed(why)
            }
        };
        tracing::info!(cell = %self.config.cell, model = %order.model, outcome = ?outcome, "deployment order");
        self.report(&order, outcome).await;
        Ok(())
    }

    /// Fetches, checks and activates `order`'s model.
    async fn install(
        &mut self,
        order: &DeploymentOrder,
        signed: &SignedOrder,
        patience: &Patience<'_>,
    ) -> Result<Result<(), Declined>, DeployError> {
        let current = self.slot.current();
        if let Some(current) = current.filter(|current| current.hash == order.artifact_hash) {
            // Already running these bytes: only the version's name and the
            // rollout change.
            let next = DeployedModel {
                version: order.model.clone(),
                hash: order.artifact_hash,
                rollout: order.rollout,
                activated_unix_ms: now_unix_ms(),
                model: current.model.clone(),
            };
            self.switch(next, signed).await?;
            return Ok(Ok(()));
        }
        let fetch_started = Instant::now();
        let (bytes, downloaded) = match self.artifact(order, patience).await {
            Ok(found) => found,
            Err(declined) => return Ok(Err(declined)),
        };
        let fetch_seconds = fetch_started.elapsed().as_secs_f64();
        // The health check (CPU) and writing the model file (disk) run at
        // once; the file is removed again if the check fails.
        let bytes = Arc::new(bytes);
        let hash = order.artifact_hash;
        let store = {
            let bytes = bytes.clone();
            self.blocking(move |installed| match downloaded {
                true => installed.store_model(&hash, &bytes),
                false => Ok(()),
            })
        };
        let (image, precision) = (self.config.image, self.config.precision);
        let check = tokio::task::spawn_blocking(move || {
            let started = Instant::now();
            (health_check(&bytes, image, precision), started.elapsed())
        });
        let store = async {
            let started = Instant::now();
            (store.await, started.elapsed())
        };
        let (checked, (stored, store_time)) = tokio::join!(check, store);
        let (checked, check_time) = checked.expect("the health check does not panic");
        // What an activation cost, for whoever tunes a cell or a fleet.
        tracing::info!(
            cell = %self.config.cell,
            model = %order.model,
            fetch_s = format!("{fetch_seconds:.3}"),
            downloaded,
            check_s = format!("{:.3}", check_time.as_secs_f64()),
            store_s = format!("{:.3}", store_time.as_secs_f64()),
            "model fetched and checked"
        );
        let model = match checked {
            Ok(model) => model,
            Err(why) => {
                if downloaded {
                    let _ = std::fs::remove_file(lock(&self.installed).model_path(&hash));
                }
                return Ok(Err(Declined::HealthCheckFailed(why)));
            }
        };
        // A full disk refuses this version and keeps the running one.
        if let Err(error) = stored {
            return Ok(Err(Declined::Refused(format!(
                "the cell could not store the model: {error}"
            ))));
        }
        let next = DeployedModel {
            version: order.model.clone(),
            hash: order.artifact_hash,
            rollout: order.rollout,
            activated_unix_ms: now_unix_ms(),
            model: Arc::new(model),
        };
        self.switch(next, signed).await?;
        self.stats.activations.fetch_add(1, Ordering::Relaxed);
        self.blocking(|installed| {
            installed.prune();
            Ok(())
        })
        .await?;
        Ok(Ok(()))
    }

    /// Makes `next` current once no playback runs, with the state file
    /// written first.
    async fn switch(
        &mut self,
        next: DeployedModel,
        signed: &SignedOrder,
    ) -> Result<(), DeployError> {
        let slot = self.slot.clone();
        let (hash, at, signed) = (next.hash, next.activated_unix_ms, signed.clone());
        // It may wait for a playback to end: orders are handled one at a
        // time anyway.
        self.blocking(move |installed| slot.switch(next, || installed.activate(&signed, &hash, at)))
            .await
    }

    /// Runs `work` on the deployment directory on a blocking thread.
    async fn blocking<T: Send + 'static>(
        &self,
        work: impl FnOnce(&mut InstalledModels) -> Result<T, DeployError> + Send + 'static,
    ) -> Result<T, DeployError> {
        let installed = self.installed.clone();
        tokio::task::spawn_blocking(move || work(&mut lock(&installed)))
            .await
            .expect("work on the deployment directory does not panic")
    }

    /// The artifact's bytes, from the cell's files or the registry, checked
    /// against the order; `true` when fetched. A registry that does not
    /// deliver is tried again with a doubling pause for as long as the
    /// order is valid ([`FETCH_PATIENCE`], no newer order waiting).
    async fn artifact(
        &mut self,
        order: &DeploymentOrder,
        patience: &Patience<'_>,
    ) -> Result<(Vec<u8>, bool), Declined> {
        let wanted = order.clone();
        let cached = self
            .blocking(move |installed| Ok(installed.cached_bytes(&wanted)))
            .await
            .ok()
            .flatten();
        if let Some(bytes) = cached {
            return Ok((bytes, false));
        }
        let mut bytes = Vec::with_capacity(order.artifact_bytes.min(1 << 30) as usize);
        let started = Instant::now();
        let mut pause = FETCH_RETRY_PAUSE;
        let mut attempt = 0u64;
        loop {
            attempt += 1;
            let error = match self
                .client
                .download_artifact(&order.artifact_hash, &mut bytes, |_, _| {})
                .await
            {
                Ok(()) => {
                    self.stats.downloads.fetch_add(1, Ordering::Relaxed);
                    // The client checked the blake3 of the whole against the
                    // order's hash; the size is the rest of what was signed.
                    if bytes.len() as u64 != order.artifact_bytes {
                        return Err(Declined::Refused(format!(
                            "artifact refused: {} bytes, the order says {}",
                            bytes.len(),
                            order.artifact_bytes
                        )));
                    }
                    return Ok((bytes, true));
                }
                Err(error @ ClientError::ArtifactMismatch { .. }) => {
                    // Tampered or damaged on the way: fetching again would
                    // get the same bytes from whoever altered them.
                    return Err(Declined::Refused(format!("artifact refused: {error}")));
                }
                // The registry answered that it cannot: asking again gets
                // the same answer.
                Err(error @ (ClientError::Refused(_) | ClientError::NoSuchVersion(_))) => {
                    return Err(Declined::Refused(format!(
                        "fetching the artifact was refused: {error}"
                    )));
                }
                Err(error) => error,
            };
            tracing::warn!(cell = %self.config.cell, attempt, %error, "fetching the artifact");
            let tried = || {
                format!(
                    "{attempt} attempts over {:.1} s, {} of {} bytes held; the last: {error}",
                    started.elapsed().as_secs_f32(),
                    bytes.len(),
                    order.artifact_bytes
                )
            };
            if !patience.orders.is_empty() {
                return Err(Declined::Refused(format!(
                    "a newer order arrived while fetching the artifact failed ({})",
                    tried()
                )));
            }
            let patience_limit = self.config.fetch_patience;
            if started.elapsed() + pause > patience_limit {
                return Err(Declined::Refused(format!(
                    "fetching the artifact failed for {:.1} s, as long as this cell tries ({})",
                    patience_limit.as_secs_f32(),
                    tried()
                )));
            }
            self.stats.fetch_retries.fetch_add(1, Ordering::Relaxed);
            tokio::select! {
                _ = patience.shutdown.cancelled() => return Err(Declined::Stopping),
                _ = tokio::time::sleep(pause) => {}
            }
            pause = (pause * 2).min(FETCH_RETRY_MAX_PAUSE);
        }
    }

    /// Puts a report in the outbox, which sends it until the registry
    /// acknowledges it.
    async fn report(&self, order: &DeploymentOrder, outcome: DeploymentOutcome) {
        let report = DeploymentReport {
            cell: self.config.cell.clone(),
            rollout: order.rollout,
            model: order.model.clone(),
            order_nonce: order.nonce,
            outcome,
            at_unix_ms: now_unix_ms(),
        };
        keep_report(
            &self.outbox,
            &self.stats,
            &self.wake,
            CellReport::Deployment(report),
        )
        .await;
    }
}

/// How one playback of a deployed model went, for
/// [`DeployAgent::report_playback`].
#[derive(Clone, Copy, Debug)]
pub struct PlaybackSummary<'a> {
    /// When it started, ms since the Unix epoch (names the playback).
    pub started_unix_ms: u64,
    /// The loop's outcome.
    pub outcome: &'a crate::playback::PlaybackOutcome,
    /// Where the part really ended from its goal, mm: on a simulated cell
    /// only.
    pub true_error_mm: Option<f32>,
    /// The operator corrected it (a takeover or a retake was recorded):
    /// then it did not reach the goal by itself, even if eq. 3 ended it
    /// (the operator rejected the part's place).
    pub corrected: bool,
}

/// The report a cell makes of one playback of `version`: what the agent
/// keeps in its outbox, and what `vtp play` sends for a registered version.
pub fn playback_report(
    cell: &CellId,
    version: &ModelVersion,
    playback: PlaybackSummary<'_>,
) -> PlaybackReport {
    PlaybackReport {
        cell: cell.clone(),
        model: version.clone(),
        started_unix_ms: playback.started_unix_ms,
        steps: playback.outcome.steps,
        duration_ms: (playback.outcome.seconds * 1000.0).round() as u64,
        reached_goal: playback.outcome.cause == crate::playback::StopCause::Terminated
            && !playback.corrected,
        stop_kind: playback.outcome.cause.name().to_owned(),
        stop_reason: playback.outcome.cause.to_string(),
        true_error_mm: playback.true_error_mm,
        corrected: playback.corrected,
    }
}

/// Puts `report` in the outbox (its file written on a blocking thread)
/// and wakes its sender.
async fn keep_report(
    outbox: &Arc<Mutex<Outbox>>,
    stats: &Arc<DeployStats>,
    wake: &Notify,
    report: CellReport,
) {
    let outbox = outbox.clone();
    let (dropped, written) =
        tokio::task::spawn_blocking(move || outbox::lock(&outbox).push(report))
            .await
            .expect("keeping a report does not panic");
    stats.reports_made.fetch_add(1, Ordering::Relaxed);
    if let Err(error) = written {
        tracing::warn!(%error, "keeping a report on disk: it is sent, but does not survive a restart");
    }
    if let Some(dropped) = dropped {
        stats.reports_dropped.fetch_add(1, Ordering::Relaxed);
        tracing::warn!(report = %dropped, "outbox full: the oldest report of its kind was dropped");
    }
    wake.notify_one();
}

/// Decodes an artifact and checks it can drive this cell: its image size
/// is the camera's and its probes reproduce the trainer's outputs.
pub fn health_check(
    bytes: &[u8],
    camera: ImageSize,
    precision: ComponentPrecision,
) -> Result<Model, String> {
    let model =
        Model::decode(bytes).map_err(|error| format!("the artifact does not decode: {error}"))?;
    if model.image != camera {
        return Err(format!(
            "the model is for {} frames, this cell's camera gives {camera}",
            model.image
        ));
    }
    vtp_policy::probe::check(&model, precision).map_err(|failure| failure.to_string())?;
    Ok(model)
}

#[cfg(test)]
mod tests;
