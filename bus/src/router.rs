//! The fleet's router as a service: mutual TLS on every link, and access
//! control built from the fleet authority's roster, kept up to date while
//! it runs.
//!
//! Zenoh 1.10 reads a router's access control once, when its session
//! opens, and checks no revocation list on its links. So the router
//! watches the roster (`roster.json`, which `vtp pki issue` and `vtp pki
//! revoke` rewrite) and, when the access control it gives changes, closes
//! its session and opens a new one on the same endpoints. Every link drops
//! for that moment and the members link again by themselves (clients retry
//! their router); a revoked name's certificate then matches no rule and is
//! refused everything (deny by default), and a newly issued one is let in.
//! What the members had in flight is theirs to send again: the edge's
//! spool and the registry's rollout survive a dropped link, and a request
//! sent while no link was up is sent again once it is.
//!
//! The router also serves the authority's newest signed revocation list
//! (`revocations.bin`, which `vtp pki revoke` writes beside the roster) on
//! the fleet's revocation key: the services and cells ask for it every
//! few seconds ([`crate::revocations`]), so a withdrawn key is refused
//! everywhere without a copy by hand. Its own session's queryable needs no
//! access-control rule (rules bind links); the members' rules let them
//! ask on that key.

use crate::{BusConfig, BusError};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;
use vtp_auth::authority::ROSTER_FILE;
use vtp_auth::revocation::REVOCATIONS_FILE;
use vtp_auth::{Identity, PkiError, RosterEntry};
use vtp_proto::keys::{Keys, Namespace};

/// How often the roster file is looked at (a `stat`; read only when it
/// changed): a revoked certificate is shut out this soon after the
/// authority writes the roster, the same bound as the services' lists.
pub const ROSTER_POLL_INTERVAL: Duration = crate::revocations::POLL_INTERVAL;

/// How long a reopened router waits between tries to bind its endpoints
/// again (the closed session's sockets may take a moment to go).
const REOPEN_RETRY: Duration = Duration::from_millis(200);

/// Why the router could not start.
#[derive(Debug, thiserror::Error)]
pub enum RouterError {
    #[error("the roster in {}: {source}", .dir.display())]
    Roster {
        dir: PathBuf,
        #[source]
        source: PkiError,
    },
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// What the router runs with.
#[derive(Debug)]
pub struct RouterConfig {
    /// The router's own bundle (issued with `--role router`).
    pub identity: Identity,
    /// The directory holding the roster the access control is built from:
    /// the authority's own directory, or where a copy of its
    /// `roster.json` is kept up to date.
    pub roster_dir: PathBuf,
    /// The endpoints to listen on (`quic/` or `tls/`).
    pub listen: Vec<String>,
    /// The fleet's namespace: the access control names only its keys.
    pub namespace: Namespace,
    /// A site's own Zenoh configuration, read first (`--zenoh-config`).
    pub site_config: Option<PathBuf>,
}

impl RouterConfig {
    /// The session configuration for `roster`.
    fn bus_config(&self, roster: &[RosterEntry]) -> BusConfig {
        let mut config = crate::secure::router_config(
            &self.identity,
            self.listen.first().cloned().unwrap_or_default(),
            &self.namespace,
            roster,
        );
        config.listen = self.listen.clone();
        config.site_config = self.site_config.clone();
        config
    }

    /// The access control `roster` gives, as the router is configured
    /// with it (compared to tell whether a new roster changes anything).
    fn access_control(&self, roster: &[RosterEntry]) -> String {
        vtp_auth::acl::access_control(&self.namespace, roster).to_string()
    }
}

/// What the router is running with now.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RouterState {
    /// How many times the access control was rebuilt since start (0: the
    /// roster read at start is the one in force).
    pub reloads: u64,
    /// How many enrolled members the access control in force names.
    pub members: usize,
}

/// A running router.
pub struct RouterService {
    /// Published by the watching task after every reload.
    state: watch::Receiver<RouterState>,
    /// The task holding the session: it closes it on shutdown.
    task: tokio::task::JoinHandle<()>,
}

impl RouterService {
    /// Reads the roster, opens the router's session (an unreadable roster
    /// or an endpoint that cannot be bound is an error now, not later) and
    /// keeps it up to date with the roster until `shutdown`.
    pub async fn start(
        config: RouterConfig,
        shutdown: CancellationToken,
    ) -> Result<RouterService, RouterError> {
        let mut roster_file = vtp_files::WatchedFile::new(config.roster_dir.join(ROSTER_FILE));
        roster_file.changed();
        let roster = read_roster(&config.roster_dir)?;
        let session = crate::open(&config.bus_config(&roster)).await?;
        let access_control = config.access_control(&roster);
        let served = ServedList::default();
        let mut list_file = vtp_files::WatchedFile::new(config.roster_dir.join(REVOCATIONS_FILE));
        served.refresh(&mut list_file, &config.identity.authority_key());
        let queryable = serve_list(&session, &config.namespace, &served).await?;
        let (publish, state) = watch::channel(RouterState {
            reloads: 0,
            members: roster.len(),
        });
        let task = tokio::spawn(watch_roster(
            config,
            Serving {
                session,
                queryable,
                served,
                list_file,
            },
            access_control,
            roster_file,
            publish,
            shutdown,
        ));
        Ok(RouterService { state, task })
    }

    /// What the router runs with now; changes after every reload.
    pub fn state(&self) -> watch::Receiver<RouterState> {
        self.state.clone()
    }

    /// Waits until the router has stopped and closed its session.
    pub async fn stopped(self) {
        let _ = self.task.await;
    }
}

/// Polls the roster until `shutdown`, reopening the session whenever the
/// access control it gives is not the one in force.
async fn watch_roster(
    config: RouterConfig,
    mut serving: Serving,
    mut access_control: String,
    mut roster_file: vtp_files::WatchedFile,
    publish: watch::Sender<RouterState>,
    shutdown: CancellationToken,
) {
    let mut ticks = tokio::time::interval(ROSTER_POLL_INTERVAL);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => break,
            _ = ticks.tick() => {}
        }
        // `stat`s and small reads: off the runtime's threads.
        let checked = {
            let dir = config.roster_dir.clone();
            let served = serving.served.clone();
            let mut list_file = serving.list_file;
            let authority = config.identity.authority_key();
            tokio::task::spawn_blocking(move || {
                served.refresh(&mut list_file, &authority);
                let roster = roster_file.changed().then(|| read_roster(&dir));
                (roster_file, list_file, roster)
            })
            .await
        };
        let Ok((file, list_file, roster)) = checked else {
            return;
        };
        roster_file = file;
        serving.list_file = list_file;
        let roster = match roster {
            None => continue,
            Some(Ok(roster)) => roster,
            Some(Err(error)) => {
                // Half-written, or damaged by hand: the rules in force stay.
                tracing::warn!(%error, "roster not read: the router keeps the access control it has");
                continue;
            }
        };
        let next = config.access_control(&roster);
        if next == access_control {
            continue;
        }
        drop(serving.queryable);
        let _ = serving.session.close().await;
        let Some(reopened) = reopen(&config, &roster, &shutdown).await else {
            return;
        };
        serving.session = reopened;
        serving.queryable = loop {
            match serve_list(&serving.session, &config.namespace, &serving.served).await {
                Ok(queryable) => break queryable,
                Err(error) => {
                    tracing::warn!(%error, "the router could not serve the revocation list yet");
                    tokio::select! {
                        _ = shutdown.cancelled() => return,
                        _ = tokio::time::sleep(REOPEN_RETRY) => {}
                    }
                }
            }
        };
        access_control = next;
        let reloads = publish.borrow().reloads + 1;
        tracing::info!(
            members = roster.len(),
            reloads,
            "router reopened with the new roster's access control: every member links again"
        );
        publish.send_replace(RouterState {
            reloads,
            members: roster.len(),
        });
    }
    drop(serving.queryable);
    let _ = serving.session.close().await;
}

/// What the router's watching task holds: its session and what it serves.
struct Serving {
    /// The router's session, reopened with every new access control.
    session: zenoh::Session,
    /// The revocation list's queryable on `session` (declared again with
    /// every new session).
    queryable: zenoh::query::Queryable<()>,
    /// The list it answers with.
    served: ServedList,
    /// The authority's list file beside the roster, as last read.
    list_file: vtp_files::WatchedFile,
}

/// The authority's newest signed revocation list, as the router serves it
/// (`None`: no key withdrawn yet). Shared with the queryable's callback.
#[derive(Clone, Default)]
struct ServedList(Arc<RwLock<Option<Vec<u8>>>>);

impl ServedList {
    /// Reads the list file again if it changed; serves it from now on if
    /// the authority signed it. A bad file is logged, and the list served
    /// stays (the services would refuse it anyway).
    fn refresh(&self, file: &mut vtp_files::WatchedFile, authority: &[u8; 32]) {
        if !file.changed() {
            return;
        }
        match vtp_auth::revocation::read_signed_list(file.path(), authority) {
            Ok(Some((bytes, list))) => {
                tracing::info!(
                    list = list.sequence,
                    revoked = list.revoked.len(),
                    "router serves the authority's revocation list"
                );
                *self.0.write().unwrap_or_else(|poison| poison.into_inner()) = Some(bytes);
            }
            Ok(None) => {}
            Err(error) => {
                tracing::warn!(path = %file.path().display(), %error, "revocation list not served: the router serves the one it had")
            }
        }
    }

    fn current(&self) -> Option<Vec<u8>> {
        self.0
            .read()
            .unwrap_or_else(|poison| poison.into_inner())
            .clone()
    }
}

/// Declares the revocation list's queryable on `session`: every query
/// gets the list served now, or no reply before any key is withdrawn.
async fn serve_list(
    session: &zenoh::Session,
    namespace: &Namespace,
    served: &ServedList,
) -> Result<zenoh::query::Queryable<()>, BusError> {
    use zenoh::Wait;
    let key = Keys::new(namespace.clone()).revocations();
    let served = served.clone();
    let reply_key = key.clone();
    session
        .declare_queryable(key)
        .callback(move |query| {
            if let Some(bytes) = served.current() {
                // A few hundred bytes to a link: the callback may wait.
                if let Err(error) = query.reply(&reply_key, bytes).wait() {
                    tracing::debug!(%error, "revocation list reply not sent");
                }
            }
        })
        .await
        .map_err(|error| BusError::Declare(error.to_string()))
}

/// A session with `roster`'s access control, tried until it binds or the
/// router is shut down (`None`). Until then nothing is routed: a router
/// cannot keep the old rules while the new ones wait for its port.
async fn reopen(
    config: &RouterConfig,
    roster: &[RosterEntry],
    shutdown: &CancellationToken,
) -> Option<zenoh::Session> {
    let bus = config.bus_config(roster);
    let mut attempt = 0u32;
    loop {
        match crate::open(&bus).await {
            Ok(session) => return Some(session),
            Err(error) => {
                attempt += 1;
                tracing::warn!(attempt, %error, "the router could not reopen yet: nothing is routed until it does");
                tokio::select! {
                    _ = shutdown.cancelled() => return None,
                    _ = tokio::time::sleep(REOPEN_RETRY) => {}
                }
            }
        }
    }
}

fn read_roster(dir: &Path) -> Result<Vec<RosterEntry>, RouterError> {
    vtp_auth::authority::read_roster(dir).map_err(|source| RouterError::Roster {
        dir: dir.to_owned(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use vtp_auth::Authority;
    use vtp_proto::auth::Role;

    #[test]
    fn the_router_serves_only_the_authoritys_list_and_keeps_it_through_a_bad_file() {
        let dir = tempfile::tempdir().unwrap();
        let authority = Authority::init(dir.path()).unwrap();
        let key = authority.public_key();
        let list_path = dir.path().join(REVOCATIONS_FILE);
        let mut file = vtp_files::WatchedFile::new(list_path.clone());
        let served = ServedList::default();

        // No key withdrawn yet: nothing to serve.
        served.refresh(&mut file, &key);
        assert_eq!(served.current(), None);

        // A withdrawal: the file as the authority wrote it is served.
        let name = "cell-3".parse().unwrap();
        let bundle = dir.path().join("cell-3");
        authority
            .issue(&name, Role::Cell, &[], 30, false, &bundle)
            .unwrap();
        authority.revoke(&name).unwrap();
        served.refresh(&mut file, &key);
        let written = std::fs::read(&list_path).unwrap();
        assert_eq!(served.current(), Some(written.clone()));

        // A corrupt file, then one from another authority: neither is
        // served, and the authority's list stays.
        std::fs::write(&list_path, b"not a list, and longer than the list").unwrap();
        served.refresh(&mut file, &key);
        assert_eq!(served.current(), Some(written.clone()));
        let other = tempfile::tempdir().unwrap();
        let stranger = Authority::init(other.path()).unwrap();
        stranger
            .issue(
                &name,
                Role::Cell,
                &[],
                30,
                false,
                &other.path().join("cell-3"),
            )
            .unwrap();
        stranger.revoke(&name).unwrap();
        std::fs::copy(other.path().join(REVOCATIONS_FILE), &list_path).unwrap();
        served.refresh(&mut file, &key);
        assert_eq!(served.current(), Some(written));
    }
}
