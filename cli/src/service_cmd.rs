//! `vtp trainer`, `vtp edge`, `vtp demos`: the services and what they hold.

use anyhow::{Context, Result};
use std::path::PathBuf;
use tokio_util::sync::CancellationToken;
use vtp_bus::{BusConfig, BusMode};
use vtp_edge::deploy::{DeployAgent, DeployConfig};
use vtp_edge::spool::Spool;
use vtp_edge::uploader::{self, UploaderConfig};
use vtp_proto::ids::{CellId, TaskId};
use vtp_proto::keys::Namespace;
use vtp_trainer::scheduler::SchedulerConfig;
use vtp_trainer::service::{self, TrainerConfig};

/// Where a service's links are, in words.
pub fn links(bus: &BusConfig) -> String {
    match (bus.listen.is_empty(), bus.connect.is_empty()) {
        (false, true) => format!("listening on {}", bus.listen.join(", ")),
        (true, false) => format!("connected to {}", bus.connect.join(", ")),
        (false, false) => format!(
            "listening on {}, connected to {}",
            bus.listen.join(", "),
            bus.connect.join(", ")
        ),
        (true, true) => "with no links".into(),
    }
}

/// Where the fleet's router is by default for a process with an identity.
pub const DEFAULT_ROUTER_TLS: &str = "quic/localhost:7447";

/// How a service joins the Zenoh network.
#[derive(clap::Args, Clone, Debug)]
pub struct BusArgs {
    /// Endpoints to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; beyond
    /// loopback only quic/ or tls/ endpoints with --identity).
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Endpoints to connect to, e.g. tcp/10.0.0.5:7447 (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// Zenoh mode: router (the back-end), peer, or client (an edge).
    #[arg(long, value_enum)]
    mode: Option<Mode>,
    /// Prefix of every key; fleets sharing a network use different ones.
    #[arg(long, default_value = "vtp")]
    namespace: String,
    /// Find peers by UDP multicast on the local network.
    #[arg(long)]
    multicast_scouting: bool,
    /// Who this process is: a directory written by `vtp pki issue` (key,
    /// certificates, credential). With it every link is mutual TLS
    /// (`quic/HOST:PORT` endpoints) and requests are signed with its key;
    /// without it, only loopback `tcp/` endpoints are accepted.
    #[arg(long, value_name = "DIR", env = "VTP_IDENTITY")]
    pub identity: Option<PathBuf>,
    /// A site's own Zenoh configuration file (JSON5), read first; vtp's
    /// settings (mode, endpoints, TLS files, access control) apply over it.
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum Mode {
    Router,
    Peer,
    Client,
}

impl BusArgs {
    pub fn config(
        &self,
        default_mode: BusMode,
        default_listen: &[&str],
        default_connect: &[&str],
    ) -> Result<BusConfig> {
        let identity = self.load_identity()?;
        // With an identity and nothing else said, the process is a client
        // of the fleet's router (`vtp router`) on this machine, over TLS.
        // (An edge stays a peer: a client cannot open while its router is
        // down, and an edge must record anyway.)
        let (default_mode, default_listen, default_connect): (BusMode, &[&str], &[&str]) =
            if identity.is_some() && self.mode.is_none() && self.listen.is_empty() {
                let mode = match default_mode {
                    BusMode::Router => BusMode::Client,
                    other => other,
                };
                (mode, &[], &[DEFAULT_ROUTER_TLS])
            } else {
                (default_mode, default_listen, default_connect)
            };
        let or = |given: &Vec<String>, default: &[&str]| {
            if given.is_empty() {
                default.iter().map(|s| s.to_string()).collect()
            } else {
                given.clone()
            }
        };
        Ok(BusConfig {
            mode: match self.mode {
                None => default_mode,
                Some(Mode::Router) => BusMode::Router,
                Some(Mode::Peer) => BusMode::Peer,
                Some(Mode::Client) => BusMode::Client,
            },
            listen: or(&self.listen, default_listen),
            connect: or(&self.connect, default_connect),
            namespace: self.namespace.parse::<Namespace>().context("--namespace")?,
            multicast_scouting: self.multicast_scouting,
            tls: identity.map(|identity| identity.tls().into()),
            access_control: None,
            site_config: self.zenoh_config.clone(),
        })
    }

    /// The identity given with `--identity`, which a service of `role`
    /// must hold (the router's access control lets each role use only its
    /// own keys, so another role's bundle would fail later and obscurely).
    pub fn service_identity(
        &self,
        role: vtp_proto::auth::Role,
    ) -> Result<Option<vtp_auth::Identity>> {
        let identity = self.load_identity()?;
        if let Some(identity) = &identity
            && identity.role() != role
        {
            anyhow::bail!(
                "--identity {}: that is {}'s bundle, issued as {}; this service needs one issued with `vtp pki issue --role {role}`",
                self.identity
                    .as_deref()
                    .unwrap_or(std::path::Path::new(""))
                    .display(),
                identity.name(),
                identity.role(),
            );
        }
        Ok(identity)
    }

    /// The identity given with `--identity`, loaded and checked.
    pub fn load_identity(&self) -> Result<Option<vtp_auth::Identity>> {
        self.identity
            .as_deref()
            .map(vtp_auth::Identity::load)
            .transpose()
            .context("--identity")
    }
}

/// `vtp trainer`.
#[derive(clap::Args)]
pub struct TrainerArgs {
    /// Data directory: the database, demonstrations, models.
    #[arg(long, default_value = "vtp-data/trainer")]
    data: PathBuf,
    /// Jobs fitted at once.
    #[arg(long, default_value_t = 1)]
    max_jobs: usize,
    /// Retrain CELL:TASK automatically whenever a new demonstration of it
    /// completes (repeatable).
    #[arg(long, value_name = "CELL:TASK")]
    auto_train: Vec<String>,
    /// Register every model a job produces in the registry (same Zenoh
    /// network and namespace) as the next version of the model named after
    /// the job's task; retried until the registry answers.
    #[arg(long)]
    publish: bool,
    #[command(flatten)]
    bus: BusArgs,
}

/// `vtp edge`.
#[derive(clap::Args)]
pub struct EdgeArgs {
    /// This cell's ID.
    #[arg(long)]
    cell: String,
    /// The spool `vtp teach` records into.
    #[arg(long, default_value = "vtp-data/spool")]
    spool: PathBuf,
    /// The registry's public key (64 hex digits, as `vtp registry` prints
    /// it). Given, the edge also takes the registry's deployment orders:
    /// it runs only models signed with this key, for this cell. With
    /// --identity it can be left out: the cell then learns the key from
    /// the registry's credential, which the fleet authority signed (and
    /// keeps it for starts while the registry is out of reach).
    #[arg(long, value_name = "HEX")]
    registry_key: Option<String>,
    /// Where deployed models and the deployment state are kept.
    #[arg(long, default_value = "vtp-data/cell")]
    models: PathBuf,
    /// The camera's frame size, WIDTHxHEIGHT: models for another size fail
    /// their health check.
    #[arg(long, default_value = "640x480", value_parser = parse_image_size)]
    camera_size: vtp_proto::ImageSize,
    /// Component storage playback uses (the health check uses the same).
    #[arg(long, default_value = "int8")]
    precision: vtp_policy::ComponentPrecision,
    /// How long to keep fetching an order's model while the registry does
    /// not deliver it, seconds, before refusing the order saying why.
    // 600 s: vtp_edge::deploy::FETCH_PATIENCE (clap takes the default as text).
    #[arg(long, value_name = "SECONDS", default_value = "600", value_parser = parse_patience)]
    fetch_patience: std::time::Duration,
    #[command(flatten)]
    bus: BusArgs,
}

/// Seconds, more than 0 and finite (a day at most: an order's patience,
/// not a way to wait forever).
fn parse_patience(text: &str) -> Result<std::time::Duration, String> {
    match text.trim().parse::<f64>() {
        Ok(seconds) if seconds > 0.0 && seconds <= 86_400.0 => {
            Ok(std::time::Duration::from_secs_f64(seconds))
        }
        _ => Err(format!(
            "{text:?} is not a patience: give seconds, more than 0 and at most 86400"
        )),
    }
}

/// `WIDTHxHEIGHT` in pixels.
pub fn parse_image_size(text: &str) -> Result<vtp_proto::ImageSize, String> {
    let (width, height) = text
        .split_once('x')
        .ok_or_else(|| format!("{text:?}: expected WIDTHxHEIGHT, e.g. 640x480"))?;
    let number = |part: &str| {
        part.parse::<u32>()
            .ok()
            .filter(|&value| value > 0)
            .ok_or_else(|| format!("{text:?}: {part:?} is not a positive whole number"))
    };
    Ok(vtp_proto::ImageSize {
        width: number(width)?,
        height: number(height)?,
    })
}

pub fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

/// Logs on stderr, filtered by `VTP_LOG` (default: info, Zenoh's warnings).
/// Colours only on a terminal and without `NO_COLOR`: a log file or a
/// pipe gets plain text. Zenoh's "Scouting delay elapsed before start
/// conditions are met" warning, which every session that connects to a
/// router with scouting off prints at start, is left out (its module logs
/// nothing else a person can act on).
pub fn init_logging() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_env("VTP_LOG").unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(
            "info,zenoh=warn,zenoh::net::runtime::orchestrator=error",
        )
    });
    let colours = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(colours)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Cancels the token on Ctrl-C or SIGTERM.
pub fn shutdown_on_signal(runtime: &tokio::runtime::Runtime) -> CancellationToken {
    let token = CancellationToken::new();
    let cancel = token.clone();
    runtime.spawn(async move {
        let mut terminate =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                .expect("installing a SIGTERM handler");
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = terminate.recv() => {}
        }
        tracing::info!("stopping (signal)");
        cancel.cancel();
    });
    token
}

pub fn trainer(args: &TrainerArgs) -> Result<()> {
    init_logging();
    let identity = args.bus.service_identity(vtp_proto::auth::Role::Trainer)?;
    let bus = args
        .bus
        .config(BusMode::Router, &["tcp/127.0.0.1:7447"], &[])?;
    let auto_train = args
        .auto_train
        .iter()
        .map(|pair| -> Result<(CellId, TaskId)> {
            let (cell, task) = pair
                .split_once(':')
                .with_context(|| format!("--auto-train {pair:?}: write CELL:TASK"))?;
            Ok((cell.parse()?, task.parse()?))
        })
        .collect::<Result<Vec<_>>>()?;
    let runtime = runtime()?;
    let shutdown = shutdown_on_signal(&runtime);
    runtime.block_on(async {
        let session = vtp_bus::open(&bus).await?;
        eprintln!(
            "trainer: data {}, {}, namespace {}{} (Ctrl-C stops)",
            args.data.display(),
            links(&bus),
            bus.namespace,
            if args.publish {
                ", publishing models into the registry"
            } else {
                ""
            }
        );
        service::run(
            TrainerConfig {
                data: args.data.clone(),
                keys: bus.keys(),
                scheduler: SchedulerConfig {
                    max_concurrent_jobs: args.max_jobs,
                    ..SchedulerConfig::default()
                },
                auto_train,
                publish: args.publish,
                authority: identity.as_ref().map(|identity| identity.authority_key()),
                identity: identity.map(std::sync::Arc::new),
            },
            session.clone(),
            shutdown,
        )
        .await?;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(())
    })
}

pub fn edge(args: &EdgeArgs) -> Result<()> {
    init_logging();
    let cell: CellId = args.cell.parse().context("--cell")?;
    let identity = args.bus.service_identity(vtp_proto::auth::Role::Cell)?;
    if let Some(identity) = &identity
        && identity.name() != cell.as_str()
    {
        anyhow::bail!(
            "--identity is {}'s, not {cell}'s: a cell streams and reports only as itself",
            identity.name()
        );
    }
    let identity = identity.map(std::sync::Arc::new);
    // Peer, not client: a client cannot open without its router, and an
    // edge must start (and record) while the link is down.
    let bus = args
        .bus
        .config(BusMode::Peer, &[], &["tcp/127.0.0.1:7447"])?;
    // Every argument is checked before anything is created on disk.
    let registry_key = args
        .registry_key
        .as_deref()
        .map(vtp_registry::trust::parse_public_key)
        .transpose()
        .context("--registry-key")?;
    let spool = Spool::open(&args.spool)?;
    let runtime = runtime()?;
    let shutdown = shutdown_on_signal(&runtime);
    runtime.block_on(async {
        let session = vtp_bus::open(&bus).await?;
        eprintln!(
            "edge {cell}: streaming {} to the trainer via {} (Ctrl-C stops)",
            args.spool.display(),
            bus.connect.join(", ")
        );
        // The deployment agent starts beside the uploader, not before it:
        // a cell that has yet to learn the registry's key records and
        // streams meanwhile.
        // The cell's revocation list: its bundle's, then every newer one
        // the fleet's router serves. A registry key on it is not trusted
        // even while the cell runs.
        let revocations = identity.as_ref().map(|identity| {
            vtp_auth::Revocations::of_bundle(identity.dir(), &identity.authority_key())
                .unwrap_or_else(|error| {
                    tracing::warn!(
                        "the cell's revocation list is not taken ({error}); going on without it"
                    );
                    vtp_auth::Revocations::default()
                })
        });
        let watching_revocations = async {
            match (&identity, &revocations) {
                (Some(identity), Some(revocations)) => {
                    vtp_bus::revocations::watch(
                        identity,
                        revocations.clone(),
                        "edge",
                        Some(vtp_bus::revocations::FleetSource {
                            session: session.clone(),
                            keys: bus.keys(),
                        }),
                        shutdown.clone(),
                    )
                    .await
                }
                _ => shutdown.cancelled().await,
            }
        };
        let deployment = async {
            loop {
                let trust = match (&registry_key, &identity, &revocations) {
                    (Some(key), _, _) => Some((*key, "pinned by --registry-key".to_string(), true)),
                    (None, Some(identity), Some(revocations)) => {
                        match vtp_edge::deploy::registry_key::learn(
                            &session,
                            &bus.keys(),
                            identity,
                            &args.models,
                            revocations,
                            &shutdown,
                        )
                        .await?
                        {
                            Some((key, source)) => Some((key, source.to_string(), false)),
                            None => return Ok(()),
                        }
                    }
                    _ => None,
                };
                let Some((registry_key, source, pinned)) = trust else {
                    return Ok(());
                };
                let agent_shutdown = shutdown.child_token();
                let agent = DeployAgent::start(
                    DeployConfig {
                        cell: cell.clone(),
                        keys: bus.keys(),
                        dir: args.models.clone(),
                        registry_key,
                        image: args.camera_size,
                        precision: args.precision,
                        identity: identity.clone(),
                        fetch_patience: args.fetch_patience,
                    },
                    session.clone(),
                    agent_shutdown.clone(),
                )
                .await?;
                for warning in agent.warnings() {
                    eprintln!("warning: {warning}");
                }
                let key = vtp_auth::hex(&registry_key);
                match agent.slot().current() {
                    Some(model) => eprintln!(
                        "edge {cell}: plays {} (activated {}), takes deployment orders signed by registry key {}... ({source})",
                        model.version,
                        model.activated_unix_ms,
                        &key[..16]
                    ),
                    None => eprintln!(
                        "edge {cell}: no model deployed yet, takes deployment orders signed by registry key {}... ({source})",
                        &key[..16]
                    ),
                }
                let revoked = async {
                    match &revocations {
                        Some(revocations) => {
                            vtp_edge::deploy::registry_key::revoked(revocations, &registry_key)
                                .await
                        }
                        None => std::future::pending().await,
                    }
                };
                let stopped = agent.stopped();
                tokio::pin!(stopped);
                let withdrawn = tokio::select! {
                    stopped = &mut stopped => {
                        stopped?;
                        return anyhow::Ok(());
                    }
                    withdrawn = revoked => withdrawn,
                };
                agent_shutdown.cancel();
                stopped.await?;
                if pinned {
                    tracing::error!(
                        %cell,
                        "the registry key pinned by --registry-key was revoked (held by {}): this cell takes no deployment orders until it is restarted with the registry's new key; recording goes on",
                        withdrawn.name
                    );
                    shutdown.cancelled().await;
                    return Ok(());
                }
                tracing::warn!(
                    %cell,
                    "the registry's key was revoked (held by {}): this cell takes no orders signed with it, and models it ordered are not played until the registry orders them with its new key; asking the registry for its new credential",
                    withdrawn.name
                );
            }
        };
        let uploading = async {
            uploader::run(
                UploaderConfig {
                    cell: cell.clone(),
                    spool,
                    keys: bus.keys(),
                },
                session.clone(),
                shutdown.clone(),
            )
            .await?;
            anyhow::Ok(())
        };
        // The person watching the cell hears when its link goes and comes
        // back: recording never waits for it.
        let watching = async {
            let spool = Spool::open(&args.spool).ok();
            vtp_bus::link::watch_link(&session, &shutdown, |change| match change {
                vtp_bus::link::LinkChange::Lost => tracing::warn!(
                    %cell,
                    "link to the fleet lost: teaching records on into the spool; streaming and deployment go on when it is back"
                ),
                vtp_bus::link::LinkChange::Regained { down } => {
                    let waiting = spool
                        .as_ref()
                        .and_then(|spool| spool.unconfirmed(&cell).ok())
                        .map_or("?".into(), |episodes| episodes.len().to_string());
                    tracing::info!(
                        %cell,
                        down_s = format!("{:.1}", down.as_secs_f64()),
                        unconfirmed_episodes = %waiting,
                        "link to the fleet back"
                    );
                }
            })
            .await;
        };
        // The watch ends at shutdown; the work may end before it (an
        // error), and then the watch is dropped.
        let work = async {
            let (deployed, uploaded, ()) = tokio::join!(deployment, uploading, watching_revocations);
            (deployed, uploaded)
        };
        tokio::pin!(work);
        let (deployed, uploaded) = tokio::select! {
            both = &mut work => both,
            () = watching => work.await,
        };
        deployed?;
        uploaded?;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        eprintln!("edge {cell}: stopped; the spool keeps everything recorded");
        Ok(())
    })
}
