//! Zenoh, the way every vtp service uses it.
//!
//! What lives here is what we measured of Zenoh's defaults, turned
//! into code once: sessions with multicast scouting off and a long
//! `wait_before_close` for blocking publishers; loopback endpoints for tests
//! and the embedded demo; and typed messages in and out through
//! [`vtp_proto::wire`], with every decode error counted by kind instead of
//! ending a task. Beside that, what every service does with its disk:
//! [`datadir::DataDirLock`], one process per data directory.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use vtp_proto::keys::{Keys, Namespace};
use vtp_proto::wire::{self, WireError, WireMessage};
use zenoh::bytes::ZBytes;
use zenoh::{Session, Wait};

pub use zenoh;

pub mod datadir;

/// How long a blocking publisher may wait for room in a send queue before
/// Zenoh closes the transport (dropping what was queued). Zenoh's default,
/// 5 s, is shorter than a trainer's disk stall; an edge that blocks is not
/// real-time (the spool is its buffer), so it can afford to wait.
pub const BLOCK_WAIT_BEFORE_CLOSE_US: i64 = 60_000_000;

/// What part a session plays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum BusMode {
    /// Routes for others: the production back-end, or the embedded demo.
    Router,
    /// Talks to peers and routers directly.
    Peer,
    /// Reaches everything through a router.
    Client,
}

impl BusMode {
    fn as_json(self) -> &'static str {
        match self {
            BusMode::Router => "\"router\"",
            BusMode::Peer => "\"peer\"",
            BusMode::Client => "\"client\"",
        }
    }
}

/// How to join the Zenoh network.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BusConfig {
    /// Router, peer or client.
    pub mode: BusMode,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Prefix of every key.
    pub namespace: Namespace,
    /// Find peers by UDP multicast (off in tests and on loopback: it
    /// would join unrelated sessions on the same network).
    pub multicast_scouting: bool,
}

impl BusConfig {
    /// A router listening on `endpoint`, as the embedded demo and tests use.
    pub fn router(endpoint: impl Into<String>) -> BusConfig {
        BusConfig {
            mode: BusMode::Router,
            listen: vec![endpoint.into()],
            connect: Vec::new(),
            namespace: Namespace::default(),
            multicast_scouting: false,
        }
    }

    /// A client of the router at `endpoint`.
    pub fn client(endpoint: impl Into<String>) -> BusConfig {
        BusConfig {
            mode: BusMode::Client,
            listen: Vec::new(),
            connect: vec![endpoint.into()],
            namespace: Namespace::default(),
            multicast_scouting: false,
        }
    }

    /// The same, under another namespace.
    pub fn with_namespace(mut self, namespace: Namespace) -> BusConfig {
        self.namespace = namespace;
        self
    }

    /// The keys of this configuration's namespace.
    pub fn keys(&self) -> Keys {
        Keys::new(self.namespace.clone())
    }

    fn zenoh_config(&self) -> Result<zenoh::Config, BusError> {
        let mut config = zenoh::Config::default();
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|error| BusError::Config(format!("{key} = {value}: {error}")))
        };
        set(&mut config, "mode", self.mode.as_json().into())?;
        set(
            &mut config,
            "listen/endpoints",
            serde_json_list(&self.listen),
        )?;
        set(
            &mut config,
            "connect/endpoints",
            serde_json_list(&self.connect),
        )?;
        // An edge starts before its router is up, or while the link is
        // down, and must record anyway: keep trying in the background.
        set(&mut config, "connect/exit_on_failure", "false".into())?;
        set(
            &mut config,
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
        )?;
        set(
            &mut config,
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            BLOCK_WAIT_BEFORE_CLOSE_US.to_string(),
        )?;
        Ok(config)
    }
}

fn serde_json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items
        .iter()
        .map(|item| format!("\"{}\"", item.replace('\\', "\\\\").replace('"', "\\\"")))
        .collect();
    format!("[{}]", quoted.join(","))
}

/// Why a session could not be had.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("Zenoh configuration: {0}")]
    Config(String),
    #[error(
        "cannot open a Zenoh session ({0}); check that the listen endpoint is free and the connect endpoint reachable"
    )]
    Open(String),
    #[error("no free loopback port: {0}")]
    NoPort(std::io::Error),
}

/// Opens a session.
pub async fn open(config: &BusConfig) -> Result<Session, BusError> {
    zenoh::open(config.zenoh_config()?)
        .await
        .map_err(|error| BusError::Open(error.to_string()))
}

/// A loopback TCP endpoint on a port that was free a moment ago: the OS
/// picks it, we release it and hand it to Zenoh. Zenoh cannot report the
/// port it bound for `:0` through its stable API, and the race (another
/// process taking the port in between) is harmless in tests and the demo:
/// the open then fails with a clear error.
pub fn free_loopback_endpoint() -> Result<String, BusError> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").map_err(BusError::NoPort)?;
    let port = listener.local_addr().map_err(BusError::NoPort)?.port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// A message as Zenoh bytes.
pub fn payload<M: WireMessage>(message: &M) -> ZBytes {
    ZBytes::from(wire::encode(message))
}

/// A message out of Zenoh bytes (copied only if Zenoh fragmented them).
pub fn decode<M: WireMessage>(bytes: &ZBytes) -> Result<M, WireError> {
    wire::decode(&bytes.to_bytes())
}

/// What happened when a query got no answer: Zenoh ends a query at once
/// when nothing on the network serves its key, long before its timeout,
/// so "within 30 s" would be a wrong story after 0.1 s.
#[derive(Clone, Debug, PartialEq)]
pub struct Silence {
    /// The key asked.
    pub key: String,
    /// How long the query took to end.
    pub waited: std::time::Duration,
    /// How long it was allowed.
    pub timeout: std::time::Duration,
    /// Whether the session was linked to any router or peer when the
    /// query ended (no link: the address is wrong, refused, or the link is
    /// still being set up).
    pub linked: bool,
}

impl Silence {
    /// Whether the query ran into its timeout (rather than ending because
    /// nothing serves its key).
    pub fn timed_out(&self) -> bool {
        self.waited >= self.timeout
    }
}

impl std::fmt::Display for Silence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let waited = self.waited.as_secs_f32();
        if self.timed_out() {
            write!(
                f,
                "{} did not answer: timed out after {waited:.1} s",
                self.key
            )
        } else if !self.linked {
            write!(
                f,
                "this process is connected to no Zenoh router or peer, so nothing could answer on {} (the address may be wrong, refused, or not up yet; gave up after {waited:.1} s)",
                self.key
            )
        } else {
            write!(
                f,
                "nothing on the network this process reaches serves {} (no route; gave up after {waited:.1} s)",
                self.key
            )
        }
    }
}

/// Why [`ask`] got no answer it could read.
#[derive(Debug, thiserror::Error)]
pub enum AskError {
    #[error("{0}")]
    NoAnswer(Silence),
    #[error("the queryable replied with an error: {0}")]
    ErrorReply(String),
    #[error("the answer does not decode: {0}")]
    Decode(#[from] WireError),
    #[error("Zenoh: {0}")]
    Zenoh(String),
}

/// One request to a queryable that a single service serves, and its first
/// reply, decoded. The query asks for `CongestionControl::Block`: replies
/// travel with the query's congestion control, and an answer may be a
/// multi-megabyte chunk that must not be dropped.
pub async fn ask<Request: WireMessage, Response: WireMessage>(
    session: &Session,
    key: &str,
    request: &Request,
    timeout: std::time::Duration,
) -> Result<Response, AskError> {
    let asked = std::time::Instant::now();
    let replies = session
        .get(key)
        .payload(payload(request))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .timeout(timeout)
        .await
        .map_err(|error| AskError::Zenoh(error.to_string()))?;
    let Ok(reply) = replies.recv_async().await else {
        let waited = asked.elapsed();
        let info = session.info();
        let linked =
            info.routers_zid().await.next().is_some() || info.peers_zid().await.next().is_some();
        return Err(AskError::NoAnswer(Silence {
            key: key.to_owned(),
            waited,
            timeout,
            linked,
        }));
    };
    match reply.result() {
        Ok(sample) => Ok(decode(sample.payload())?),
        Err(error) => Err(AskError::ErrorReply(
            String::from_utf8_lossy(&error.payload().to_bytes()).into_owned(),
        )),
    }
}

/// Counts of messages that did not decode, by key and kind of error: a
/// service logs and counts them and carries on.
#[derive(Debug, Default)]
pub struct DecodeErrors {
    /// Total, for a quick check.
    total: AtomicU64,
    /// (what was being decoded, error kind) -> count.
    by_kind: Mutex<BTreeMap<(&'static str, &'static str), u64>>,
}

impl DecodeErrors {
    /// Counts and logs one error while decoding `what` from `key`.
    pub fn record(&self, what: &'static str, key: &str, error: &WireError) {
        self.total.fetch_add(1, Ordering::Relaxed);
        *self
            .by_kind
            .lock()
            .expect("counter lock is never poisoned")
            .entry((what, error.kind()))
            .or_default() += 1;
        tracing::warn!(%key, what, %error, "message refused");
    }

    /// Errors so far.
    pub fn total(&self) -> u64 {
        self.total.load(Ordering::Relaxed)
    }

    /// Errors so far of one kind (see [`WireError::kind`]).
    pub fn of_kind(&self, kind: &str) -> u64 {
        self.by_kind
            .lock()
            .expect("counter lock is never poisoned")
            .iter()
            .filter(|((_, k), _)| *k == kind)
            .map(|(_, count)| count)
            .sum()
    }
}

/// Closes a session from synchronous code (drop paths, tests).
pub fn close_blocking(session: &Session) {
    if let Err(error) = session.close().wait() {
        tracing::warn!(%error, "closing the Zenoh session");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_quoted_json() {
        assert_eq!(
            serde_json_list(&["tcp/127.0.0.1:7447".into(), "a\"b".into()]),
            r#"["tcp/127.0.0.1:7447","a\"b"]"#
        );
        assert_eq!(serde_json_list(&[]), "[]");
    }

    #[test]
    fn the_zenoh_configuration_takes_our_settings() {
        let config = BusConfig::router("tcp/127.0.0.1:0").zenoh_config().unwrap();
        let wait = config
            .get_json("transport/link/tx/queue/congestion_control/block/wait_before_close")
            .unwrap();
        assert_eq!(wait, BLOCK_WAIT_BEFORE_CLOSE_US.to_string());
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
    }
}
