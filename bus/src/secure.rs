//! A fleet's secure Zenoh setup in one place: the router with mutual TLS
//! and access control, and each holder's client configuration.
//!
//! [`SecureFleet::create`] makes a throwaway one (its own authority, a
//! bundle per name, a free loopback port): what `vtp demo`, the benchmarks
//! and the tests run on, so every run goes through the same certificates,
//! access control and signed requests as a real fleet.

use crate::{BusConfig, BusError, TlsConfig};
use std::path::{Path, PathBuf};
use vtp_auth::identity::Identity;
use vtp_auth::{Authority, IdentityError, PkiError};
use vtp_proto::auth::{PUBLIC_KEY_LEN, Role};
use vtp_proto::keys::Namespace;

/// The name the router is issued under.
pub const ROUTER_NAME: &str = "router";

/// The transport of the fleet's links: QUIC, with the same certificates
/// and mutual authentication as TLS. Not TLS over TCP: Zenoh 1.10.2's TLS
/// link reads and writes one rustls connection from two tasks at once, and
/// under two-way load a write meets the connection mid-read ("handshake not
/// complete") and the link closes (measured: 2 of 4 rollouts of a 16 MB
/// model to 2 cells lost their links). QUIC's streams are separate.
pub const SECURE_TRANSPORT: &str = "quic";

/// A UDP port on loopback that was free a moment ago (QUIC is UDP).
fn free_udp_port() -> Result<u16, BusError> {
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").map_err(BusError::NoPort)?;
    Ok(socket.local_addr().map_err(BusError::NoPort)?.port())
}

impl From<vtp_auth::TlsFiles> for TlsConfig {
    fn from(files: vtp_auth::TlsFiles) -> TlsConfig {
        TlsConfig {
            ca_certificate: files.ca_certificate,
            certificate: files.certificate,
            private_key: files.private_key,
        }
    }
}

/// A client of `endpoint` as `identity`, over mutual TLS.
pub fn client_config(identity: &Identity, endpoint: impl Into<String>) -> BusConfig {
    BusConfig::client(endpoint).with_tls(identity.tls().into())
}

/// A router listening on `endpoint` as `identity`, enforcing the access
/// control generated from `roster` for `namespace`.
pub fn router_config(
    identity: &Identity,
    endpoint: impl Into<String>,
    namespace: &Namespace,
    roster: &[vtp_auth::RosterEntry],
) -> BusConfig {
    let access_control = vtp_auth::acl::access_control(namespace, roster).to_string();
    BusConfig::router(endpoint)
        .with_namespace(namespace.clone())
        .with_tls(identity.tls().into())
        .with_access_control(access_control)
}

/// How often [`SecureFleet::open_linked`] looks whether the link is up.
const LINK_POLL: std::time::Duration = std::time::Duration::from_millis(10);

/// Why a throwaway fleet could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SecureFleetError {
    #[error(transparent)]
    Pki(#[from] PkiError),
    #[error(transparent)]
    Identity(#[from] IdentityError),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("{name} did not link to the router within {} s", .waited.as_secs())]
    NotLinked {
        name: String,
        waited: std::time::Duration,
    },
}

/// A throwaway fleet: an authority and bundles under one directory.
#[derive(Debug)]
pub struct SecureFleet {
    /// Where the authority and the bundles are (`DIR/pki`, `DIR/NAME`).
    dir: PathBuf,
    /// The authority's public key, what services pin.
    authority_key: [u8; PUBLIC_KEY_LEN],
    /// The namespace the access control is written for.
    namespace: Namespace,
    /// The router's endpoint, on loopback (`quic/localhost:PORT`: the
    /// router's certificate names `localhost`).
    endpoint: String,
}

impl SecureFleet {
    /// An authority in `dir/pki`, the router and every `(name, role)` of
    /// `members` issued (bundles in `dir/NAME`), on a free loopback port.
    pub fn create(
        dir: &Path,
        namespace: Namespace,
        members: &[(&str, Role)],
    ) -> Result<SecureFleet, SecureFleetError> {
        let authority = Authority::init(&dir.join("pki"))?;
        let hosts = ["localhost".to_string(), "127.0.0.1".to_string()];
        let router = ROUTER_NAME.parse().expect("a valid name");
        authority.issue(
            &router,
            Role::Router,
            &hosts,
            30,
            false,
            &dir.join(ROUTER_NAME),
        )?;
        for (name, role) in members {
            let name = name.parse().map_err(|error: vtp_proto::ids::IdError| {
                SecureFleetError::Bus(BusError::Config(error.to_string()))
            })?;
            authority.issue(&name, *role, &[], 30, false, &dir.join(name.as_str()))?;
        }
        let port = free_udp_port()?;
        Ok(SecureFleet {
            dir: dir.to_owned(),
            authority_key: authority.public_key(),
            namespace,
            endpoint: format!("{SECURE_TRANSPORT}/localhost:{port}"),
        })
    }

    /// The authority's directory (for `vtp pki` commands in tests).
    pub fn pki_dir(&self) -> PathBuf {
        self.dir.join("pki")
    }

    /// The directory of `name`'s bundle (`--identity`).
    pub fn identity_dir(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// `name`'s bundle, loaded.
    pub fn identity(&self, name: &str) -> Result<Identity, IdentityError> {
        Identity::load(&self.identity_dir(name))
    }

    /// The authority's public key.
    pub fn authority_key(&self) -> [u8; PUBLIC_KEY_LEN] {
        self.authority_key
    }

    /// The namespace.
    pub fn namespace(&self) -> &Namespace {
        &self.namespace
    }

    /// The router's endpoint.
    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    /// The router's configuration: TLS, access control from the roster.
    pub fn router(&self) -> Result<BusConfig, SecureFleetError> {
        let roster = vtp_auth::authority::read_roster(&self.pki_dir())?;
        let identity = self.identity(ROUTER_NAME)?;
        let listen = self.endpoint.replace("localhost", "127.0.0.1");
        Ok(router_config(&identity, listen, &self.namespace, &roster))
    }

    /// The router as a service: the same configuration, and its access
    /// control rebuilt whenever the authority's roster changes (`vtp pki
    /// revoke` or `issue` while the fleet runs).
    pub fn router_service_config(&self) -> Result<crate::router::RouterConfig, SecureFleetError> {
        Ok(crate::router::RouterConfig {
            identity: self.identity(ROUTER_NAME)?,
            roster_dir: self.pki_dir(),
            listen: vec![self.endpoint.replace("localhost", "127.0.0.1")],
            namespace: self.namespace.clone(),
            site_config: None,
        })
    }

    /// A session as `name`, a client of the router.
    pub async fn open_as(&self, name: &str) -> Result<zenoh::Session, SecureFleetError> {
        Ok(crate::open(&self.client(name)?).await?)
    }

    /// A session as `name`, once it is linked to the router (a client's
    /// session opens before its link is up; a query sent before that
    /// finds no one), waiting at most `limit`.
    pub async fn open_linked(
        &self,
        name: &str,
        limit: std::time::Duration,
    ) -> Result<zenoh::Session, SecureFleetError> {
        let session = self.open_as(name).await?;
        crate::wait::until(limit, LINK_POLL, async || {
            session.info().routers_zid().await.next().is_some()
        })
        .await
        .map_err(|timed_out| SecureFleetError::NotLinked {
            name: name.to_owned(),
            waited: timed_out.waited,
        })?;
        Ok(session)
    }

    /// The keys of the fleet's namespace.
    pub fn keys(&self) -> vtp_proto::keys::Keys {
        vtp_proto::keys::Keys::new(self.namespace.clone())
    }

    /// `name`'s client configuration.
    pub fn client(&self, name: &str) -> Result<BusConfig, SecureFleetError> {
        Ok(client_config(&self.identity(name)?, self.endpoint.clone())
            .with_namespace(self.namespace.clone()))
    }
}
