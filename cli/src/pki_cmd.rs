//! `vtp pki` (the fleet's authority and enrolment) and `vtp router` (the
//! hub every machine connects to, with mutual TLS and access control).

use anyhow::{Context, Result};
use std::path::PathBuf;
use vtp_auth::authority::{DEFAULT_VALIDITY_DAYS, read_roster};
use vtp_auth::{Authority, hex};
use vtp_proto::auth::{PrincipalName, Role};
use vtp_proto::keys::Namespace;

/// `vtp pki`.
#[derive(clap::Subcommand)]
pub enum PkiCommand {
    /// Create the fleet's certificate authority in a new directory: its
    /// key (keep it on one trusted machine, mode 0600), its certificate
    /// (every TLS link's trust root) and an empty roster. Prints the
    /// authority's public key, which every service pins.
    Init {
        /// Where the authority lives.
        #[arg(long, default_value = "vtp-pki")]
        pki: PathBuf,
    },
    /// Enrol a person or machine: a new key, its vtp credential (name,
    /// role, validity) and its X.509 certificate, written to --out as a
    /// bundle for `--identity`. Copy the bundle to that machine only.
    ///
    /// Roles: operator (teach, train, register), fleet-manager (rollout,
    /// rollback), cell (stream and report for itself: --name is the cell
    /// ID), trainer, registry, router (--host: the names clients dial it
    /// by), viewer (read only).
    Issue {
        /// The authority's directory.
        #[arg(long, default_value = "vtp-pki")]
        pki: PathBuf,
        /// What the holder may do.
        #[arg(long)]
        role: Role,
        /// Who: a cell's ID, a person's login, a service's name.
        #[arg(long)]
        name: String,
        /// Host names and addresses the holder is reached at (a router's;
        /// repeatable). Default for a router: localhost and 127.0.0.1.
        #[arg(long, value_name = "HOST")]
        host: Vec<String>,
        /// Days the credential is valid.
        #[arg(long, default_value_t = DEFAULT_VALIDITY_DAYS)]
        days: u32,
        /// Issue a name again: a new key, and the old one revoked (copy the
        /// new revocations.bin to the services; a running `vtp router`
        /// picks up the roster by itself).
        #[arg(long)]
        replace: bool,
        /// Where the bundle goes (default: PKI/NAME).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Withdraw a holder's key before it expires (a stolen cell, a person
    /// who left): it comes off the roster and onto the authority's signed
    /// revocation list, PKI/revocations.bin. Copy that file into every
    /// registry's and trainer's identity directory: they re-read it within
    /// seconds and refuse the key's requests and reports from then on.
    /// A running `vtp router` reads the roster again within seconds and
    /// shuts the name's certificate out (zenohd with `vtp pki acl`: write
    /// its access control again and restart it).
    Revoke {
        /// The authority's directory.
        #[arg(long, default_value = "vtp-pki")]
        pki: PathBuf,
        /// Whose key.
        #[arg(long)]
        name: String,
    },
    /// Print the roster: every credential issued.
    List {
        /// The authority's directory.
        #[arg(long, default_value = "vtp-pki")]
        pki: PathBuf,
    },
    /// Print the router's Zenoh access control (JSON) for the roster:
    /// deny by default, each holder allowed only its role's keys. For a
    /// site that runs zenohd itself; `vtp router` builds the same.
    Acl {
        /// The authority's directory.
        #[arg(long, default_value = "vtp-pki")]
        pki: PathBuf,
        /// The fleet's namespace.
        #[arg(long, default_value = "vtp")]
        namespace: String,
    },
}

pub fn run(command: &PkiCommand) -> Result<()> {
    match command {
        PkiCommand::Init { pki } => {
            let authority = Authority::init(pki)?;
            println!("{}", hex(&authority.public_key()));
            eprintln!(
                "fleet authority created in {}; its public key is above. Next: `vtp pki issue --pki {} --role router --name router --host HOSTNAME`, then one bundle per service, cell and person",
                pki.display(),
                pki.display()
            );
        }
        PkiCommand::Issue {
            pki,
            role,
            name,
            host,
            days,
            replace,
            out,
        } => {
            let name: PrincipalName = name.parse().context("--name")?;
            if *days == 0 {
                anyhow::bail!("--days 0: a credential must be valid for at least a day");
            }
            let hosts = if host.is_empty() && *role == Role::Router {
                vec!["localhost".to_string(), "127.0.0.1".to_string()]
            } else {
                host.clone()
            };
            let authority = Authority::open(pki)?;
            let out = out.clone().unwrap_or_else(|| pki.join(name.as_str()));
            let replacing = *replace && authority.roster()?.iter().any(|entry| entry.name == name);
            let entry = authority.issue(&name, *role, &hosts, *days, *replace, &out)?;
            println!("{}", out.display());
            eprintln!(
                "issued {} as {} (key {}), valid {days} days; bundle in {} (key.pem is secret: copy the directory to that machine only and pass --identity {}){}",
                entry.name,
                entry.role,
                &entry.public_key[..16],
                out.display(),
                out.display(),
                if *role == Role::Router {
                    String::new()
                } else {
                    format!(
                        "; a `vtp router` reading {} lets it in within {} s (a router elsewhere: copy roster.json to its --pki directory)",
                        pki.display(),
                        vtp_bus::router::ROSTER_POLL_INTERVAL.as_secs()
                    )
                }
            );
            if replacing {
                eprintln!(
                    "{}'s previous key is revoked: a `vtp router` reading {} serves the new list, and every registry, trainer and cell linked to it refuses the old key within {} s (no router of vtp's: copy {} into their --identity directories)",
                    entry.name,
                    pki.display(),
                    vtp_bus::router::ROSTER_POLL_INTERVAL.as_secs()
                        + vtp_bus::revocations::POLL_INTERVAL.as_secs(),
                    pki.join(vtp_auth::revocation::REVOCATIONS_FILE).display()
                );
            }
        }
        PkiCommand::Revoke { pki, name } => {
            let name: PrincipalName = name.parse().context("--name")?;
            let authority = Authority::open(pki)?;
            let revoked = authority.revoke(&name)?;
            let list = pki.join(vtp_auth::revocation::REVOCATIONS_FILE);
            println!("{}", list.display());
            eprintln!(
                "revoked {}'s key {}; off the roster, so a `vtp router` reading {} shuts its certificate out within {} s, and serves the new list {}: every registry, trainer and cell linked to it refuses the key within {} s more (a router elsewhere: copy roster.json and the list to its --pki directory; no router of vtp's: copy the list into every registry's, trainer's and cell's --identity directory)",
                revoked.name,
                &hex(&revoked.public_key)[..16],
                pki.display(),
                vtp_bus::router::ROSTER_POLL_INTERVAL.as_secs(),
                list.display(),
                vtp_bus::revocations::POLL_INTERVAL.as_secs(),
            );
        }
        PkiCommand::List { pki } => {
            let roster = read_roster(pki)?;
            println!("{:<24} {:<14} {:<18} valid for", "name", "role", "key");
            let now = vtp_auth::now_unix_ms();
            for entry in roster {
                let left = entry.not_after_unix_ms.saturating_sub(now) / 86_400_000;
                println!(
                    "{:<24} {:<14} {:<18} {}",
                    entry.name.as_str(),
                    entry.role.name(),
                    &entry.public_key[..16],
                    if entry.not_after_unix_ms <= now {
                        "expired".to_string()
                    } else {
                        format!("{left} more days")
                    }
                );
            }
            // The list needs only the authority's public key to check, so
            // a copy of the directory without its secret shows it too.
            let authority_key = vtp_auth::identity::read_authority_key(
                &pki.join(vtp_auth::identity::AUTHORITY_KEY_FILE),
            )?;
            let list = pki.join(vtp_auth::revocation::REVOCATIONS_FILE);
            if let Some(list) = vtp_auth::revocation::read_list(&list, &authority_key)
                .with_context(|| list.display().to_string())?
            {
                println!();
                println!("revoked keys (revocation list {}):", list.sequence);
                println!(
                    "{:<24} {:<14} {:<18} revoked (local time)",
                    "name", "", "key"
                );
                for revoked in list.revoked {
                    println!(
                        "{:<24} {:<14} {:<18} {}",
                        revoked.name.as_str(),
                        "",
                        &hex(&revoked.public_key)[..16],
                        crate::registry_cmd::local_time(revoked.revoked_unix_ms)
                    );
                }
            }
        }
        PkiCommand::Acl { pki, namespace } => {
            let namespace: Namespace = namespace.parse().context("--namespace")?;
            let roster = read_roster(pki)?;
            let acl = vtp_auth::acl::access_control(&namespace, &roster);
            println!("{}", serde_json::to_string_pretty(&acl)?);
        }
    }
    Ok(())
}

/// `vtp router`.
#[derive(clap::Args)]
pub struct RouterArgs {
    /// The router's bundle (`vtp pki issue --role router --host ...`).
    #[arg(long, value_name = "DIR", env = "VTP_IDENTITY")]
    identity: PathBuf,
    /// The authority's roster to build access control from: the
    /// authority's directory, or a copy of its roster.json's directory.
    #[arg(long, default_value = "vtp-pki")]
    pki: PathBuf,
    /// Endpoints to listen on (quic/ or tls/), e.g. quic/0.0.0.0:7447.
    #[arg(long, value_name = "ENDPOINT", default_value = "quic/127.0.0.1:7447")]
    listen: Vec<String>,
    /// The fleet's namespace.
    #[arg(long, default_value = "vtp")]
    namespace: String,
    /// A site's own Zenoh configuration file (JSON5), read first.
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
}

pub fn router(args: &RouterArgs) -> Result<()> {
    crate::service_cmd::init_logging();
    let identity = vtp_auth::Identity::load(&args.identity).context("--identity")?;
    if identity.role() != Role::Router {
        anyhow::bail!(
            "--identity is {}'s bundle, issued as {}: the router needs one issued with --role router",
            identity.name(),
            identity.role()
        );
    }
    let namespace: Namespace = args.namespace.parse().context("--namespace")?;
    let config = vtp_bus::router::RouterConfig {
        identity,
        roster_dir: args.pki.clone(),
        listen: args.listen.clone(),
        namespace: namespace.clone(),
        site_config: args.zenoh_config.clone(),
    };
    let name = config.identity.name().to_owned();
    let listen = config.listen.join(", ");
    let runtime = crate::service_cmd::runtime()?;
    let shutdown = crate::service_cmd::shutdown_on_signal(&runtime);
    runtime.block_on(async {
        let router = vtp_bus::router::RouterService::start(config, shutdown.clone())
            .await
            .context("--pki")?;
        let members = router.state().borrow().members;
        tracing::info!(
            listen = %listen,
            members,
            "router up: mutual TLS, access control from the roster (re-read when it changes)"
        );
        eprintln!(
            "router {name}: listening on {listen} for {members} enrolled members of namespace {namespace}; the roster is re-read within {} s of a change (Ctrl-C stops)",
            vtp_bus::router::ROSTER_POLL_INTERVAL.as_secs()
        );
        shutdown.cancelled().await;
        router.stopped().await;
        Ok(())
    })
}
