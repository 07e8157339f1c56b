//! The fleet page (`vtp dashboard`): a live, read-only web page of the
//! fleet, cells (online, active version, last playback, success per
//! version), rollouts with each cell's state, the training queue with
//! progress, recent demonstrations per cell and the history.
//!
//! It is a fleet member like the CLI, with its own identity (a viewer: it
//! may ask and listen, never change anything). It hears what a viewer may
//! hear (new versions, job progress, presence) and asks the registry and
//! the trainer how things stand when something happened, and every
//! [`ACTIVE_POLL`] while a rollout or job is under way ([`IDLE_POLL`]
//! otherwise), since cells' reports go to the registry alone. Each new
//! view goes to every open page as a server-sent event.
//!
//! The page has no build step: one HTML file, one script, one style sheet,
//! compiled in. The server answers GET only.

mod gather;
mod http;
pub mod view;

use crate::view::{FleetView, RegistryAnswers, SourceState, TrainerAnswers};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{Notify, watch};
use tokio_util::sync::CancellationToken;
use vtp_auth::Identity;
use vtp_bus::decode;
use vtp_proto::jobs::{JobId, JobProgress};
use vtp_proto::keys::Keys;
use vtp_registry::client::RegistryClient;
use vtp_trainer::client::TrainerClient;
use zenoh::Session;

pub use http::MAX_EVENT_STREAMS;

/// How often the fleet is asked while a rollout or a job is under way: a
/// cell's state reaches the page within this.
pub const ACTIVE_POLL: Duration = Duration::from_secs(1);
/// How often it is asked when nothing is under way (events still bring a
/// new view at once).
pub const IDLE_POLL: Duration = Duration::from_secs(5);
/// Fewest time between two gatherings: job progress arrives many times a
/// second, and each would otherwise ask both services again.
pub const MIN_GATHER_INTERVAL: Duration = Duration::from_millis(250);

/// What the page serves.
pub struct DashboardConfig {
    /// Where the page is served, already bound (port 0 in tests: the
    /// caller reads the port from it).
    pub listener: tokio::net::TcpListener,
    /// The fleet's namespace.
    pub keys: Keys,
    /// Its own identity, for a fleet with an authority (read-only
    /// requests are not signed, but the router admits it by it).
    pub identity: Option<Arc<Identity>>,
}

/// Why the page stopped.
#[derive(Debug, thiserror::Error)]
pub enum DashboardError {
    #[error("cannot serve the page: {0}")]
    Serve(std::io::Error),
    #[error("Zenoh: {0}")]
    Zenoh(String),
}

/// Serves the page until `shutdown`; open event streams end with it.
pub async fn run(
    config: DashboardConfig,
    session: Session,
    shutdown: CancellationToken,
) -> Result<(), DashboardError> {
    let address: SocketAddr = config
        .listener
        .local_addr()
        .map_err(DashboardError::Serve)?;
    let (published, fleet) = watch::channel(Arc::new(view_json(&FleetView::default())));
    let wake = Arc::new(Notify::new());
    let live_progress: Arc<Mutex<BTreeMap<JobId, JobProgress>>> = Arc::default();
    let _listeners = listen(&session, &config.keys, &wake, &live_progress).await?;
    let gatherer = tokio::spawn(gather_loop(
        Clients {
            registry: RegistryClient::new(session.clone(), config.keys.clone())
                .with_identity(config.identity.clone()),
            trainer: TrainerClient::new(session.clone(), config.keys.clone())
                .with_identity(config.identity),
        },
        wake,
        live_progress,
        published,
        shutdown.clone(),
    ));
    tracing::info!(%address, "fleet page at http://{address}/");
    let served = http::serve(config.listener, fleet, shutdown.clone()).await;
    shutdown.cancel();
    let _ = gatherer.await;
    served.map_err(DashboardError::Serve)
}

struct Clients {
    registry: RegistryClient,
    trainer: TrainerClient,
}

/// The subscriptions, held while the page runs: new versions and presence
/// wake the gatherer; job progress is also kept, as it is newer than the
/// trainer's list.
async fn listen(
    session: &Session,
    keys: &Keys,
    wake: &Arc<Notify>,
    live_progress: &Arc<Mutex<BTreeMap<JobId, JobProgress>>>,
) -> Result<Vec<Box<dyn std::any::Any + Send>>, DashboardError> {
    let zenoh = |error: zenoh::Error| DashboardError::Zenoh(error.to_string());
    let mut held: Vec<Box<dyn std::any::Any + Send>> = Vec::new();
    let versions = session
        .declare_subscriber(keys.registry_versions())
        .callback({
            let wake = wake.clone();
            move |_| wake.notify_one()
        })
        .await
        .map_err(zenoh)?;
    held.push(Box::new(versions));
    let progress = session
        .declare_subscriber(keys.all_job_progress())
        .callback({
            let wake = wake.clone();
            let live_progress = live_progress.clone();
            move |sample| {
                // A message that does not decode is left out: the next
                // gathering asks the trainer anyway.
                if let Ok(progress) = decode::<JobProgress>(sample.payload()) {
                    let mut live = live_progress.lock().unwrap_or_else(|e| e.into_inner());
                    live.insert(progress.job, progress);
                    drop(live);
                    wake.notify_one();
                }
            }
        })
        .await
        .map_err(zenoh)?;
    held.push(Box::new(progress));
    for presence in [
        keys.all_cells_alive(),
        keys.registry_alive(),
        keys.trainer_alive(),
    ] {
        let subscriber = session
            .liveliness()
            .declare_subscriber(presence)
            .callback({
                let wake = wake.clone();
                move |_| wake.notify_one()
            })
            .await
            .map_err(zenoh)?;
        held.push(Box::new(subscriber));
    }
    Ok(held)
}

/// Gathers a view when woken or when the poll interval has passed, and
/// publishes it when it changed. The watch channel holds one view: a page
/// that reads slowly skips to the newest.
async fn gather_loop(
    clients: Clients,
    wake: Arc<Notify>,
    live_progress: Arc<Mutex<BTreeMap<JobId, JobProgress>>>,
    published: watch::Sender<Arc<String>>,
    shutdown: CancellationToken,
) {
    let mut registry = RegistryAnswers::default();
    let mut trainer = TrainerAnswers::default();
    let mut states = (SourceState::default(), SourceState::default());
    loop {
        let (from_registry, from_trainer) = tokio::join!(
            gather::registry(&clients.registry),
            gather::trainer(&clients.trainer)
        );
        let now = vtp_auth::now_unix_ms();
        gather::settle(&mut registry, &mut states.0, from_registry, now);
        gather::settle(&mut trainer, &mut states.1, from_trainer, now);
        let live = {
            let mut live = live_progress.lock().unwrap_or_else(|e| e.into_inner());
            // What the trainer lists as finished needs no live progress.
            live.retain(|job, _| {
                trainer
                    .jobs
                    .iter()
                    .any(|j| j.id == *job && !j.state.is_finished())
            });
            live.clone()
        };
        let view = view::assemble(&registry, &trainer, &live, states.clone(), now);
        let under_way = view.rollouts.iter().any(|r| r.state.holds_cells())
            || view.jobs.iter().any(|j| !j.status.state.is_finished());
        let poll = if under_way { ACTIVE_POLL } else { IDLE_POLL };
        let json = view_json(&view);
        published.send_if_modified(|current| {
            // The gathering time alone is no news.
            let changed = without_time(current) != without_time(&json);
            if changed {
                *current = Arc::new(json);
            }
            changed
        });
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = tokio::time::sleep(MIN_GATHER_INTERVAL) => {}
        }
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = wake.notified() => {}
            _ = tokio::time::sleep(poll.saturating_sub(MIN_GATHER_INTERVAL)) => {}
        }
    }
}

fn view_json(view: &FleetView) -> String {
    serde_json::to_string(view).expect("the view serializes")
}

/// The view's JSON without its leading gathering time (`taken_unix_ms`
/// is serialized first).
fn without_time(json: &str) -> &str {
    json.find(",\"registry\"").map_or(json, |at| &json[at..])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_views_that_differ_only_in_time_are_the_same_news() {
        let mut a = FleetView::default();
        let mut b = FleetView::default();
        a.taken_unix_ms = 1;
        b.taken_unix_ms = 2;
        assert_eq!(without_time(&view_json(&a)), without_time(&view_json(&b)));
        b.registry.answered = true;
        assert_ne!(without_time(&view_json(&a)), without_time(&view_json(&b)));
        assert!(view_json(&a).starts_with("{\"taken_unix_ms\":1,\"registry\""));
    }
}
