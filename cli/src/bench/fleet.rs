//! The Zenoh setup a fleet benchmark runs on: by default the secure one
//! (a throwaway authority, the router with mutual TLS and access control,
//! each member on its own certificate, state changes signed), or with
//! `--plain` the loopback TCP of a single machine, to measure what security
//! costs.

use anyhow::Result;
use std::path::Path;
use std::sync::Arc;
use vtp_auth::Identity;
use vtp_bus::secure::SecureFleet;
use vtp_bus::{BusConfig, free_loopback_endpoint};
use vtp_proto::auth::Role;
use vtp_proto::keys::{Keys, Namespace};
use zenoh::Session;

/// How long a member's session may take to link to the router.
const LINK_LIMIT: std::time::Duration = std::time::Duration::from_secs(30);

/// A running router and how members join it.
pub struct BenchFleet {
    /// The secure setup, or `None` for plain loopback TCP.
    secure: Option<SecureFleet>,
    /// The plain endpoint (unused when secure).
    endpoint: String,
    /// The fleet's namespace.
    namespace: Namespace,
    /// The router, kept open.
    router: Session,
}

impl BenchFleet {
    /// A router in `namespace` with `members` enrolled (their bundles in
    /// `dir`), or a plain one.
    pub async fn start(
        dir: &Path,
        namespace: &str,
        members: &[(&str, Role)],
        plain: bool,
    ) -> Result<BenchFleet> {
        let namespace: Namespace = namespace.parse()?;
        let endpoint = free_loopback_endpoint()?;
        let (secure, router) = if plain {
            let router =
                vtp_bus::open(&BusConfig::router(&endpoint).with_namespace(namespace.clone()))
                    .await?;
            (None, router)
        } else {
            let fleet = SecureFleet::create(dir, namespace.clone(), members)?;
            let router = vtp_bus::open(&fleet.router()?).await?;
            (Some(fleet), router)
        };
        Ok(BenchFleet {
            secure,
            endpoint,
            namespace,
            router,
        })
    }

    /// The router's own session, for a service that hosts the router in
    /// its process (the ingest benchmark's trainer: see there why).
    pub fn router_session(&self) -> Session {
        self.router.clone()
    }

    /// The fleet's keys.
    pub fn keys(&self) -> Keys {
        Keys::new(self.namespace.clone())
    }

    /// A session as `name`, linked to the router before it is timed.
    pub async fn open_as(&self, name: &str) -> Result<Session> {
        Ok(match &self.secure {
            Some(fleet) => fleet.open_linked(name, LINK_LIMIT).await?,
            None => {
                vtp_bus::open(
                    &BusConfig::client(&self.endpoint).with_namespace(self.namespace.clone()),
                )
                .await?
            }
        })
    }

    /// `name`'s identity (none on the plain setup).
    pub fn identity(&self, name: &str) -> Result<Option<Arc<Identity>>> {
        Ok(match &self.secure {
            Some(fleet) => Some(Arc::new(fleet.identity(name)?)),
            None => None,
        })
    }

    /// The authority services pin (none on the plain setup).
    pub fn authority(&self) -> Option<[u8; 32]> {
        self.secure.as_ref().map(SecureFleet::authority_key)
    }

    /// "TLS + access control" or "plain TCP", for the report.
    pub fn transport(&self) -> &'static str {
        if self.secure.is_some() {
            "QUIC with mutual TLS, access control, signed requests"
        } else {
            "plain TCP on loopback"
        }
    }
}
