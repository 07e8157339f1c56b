//! How a cell enrolled in a fleet learns the key the registry signs with,
//! so that nobody has to paste 64 hex digits on every cell's command line.
//!
//! The cell's bundle pins the fleet authority's key. The registry holds a
//! credential the authority issued to it (role registry, its signing key,
//! validity). The cell asks the registry for that credential, checks the
//! authority's signature and the role, and keeps the credential in its
//! deployment directory ([`REGISTRY_CREDENTIAL_FILE`]). A cell that starts
//! while the registry is out of reach checks the kept credential again,
//! offline, and plays and takes orders on it; a cell that has never seen
//! the registry waits for it (recording goes on meanwhile).
//!
//! Whoever answers on the registry's key without such a credential is not
//! believed: the answer is refused and logged, and the cell asks again.

use super::DeployError;
use super::installed::write_atomically;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;
use tokio_util::sync::CancellationToken;
use vtp_auth::Identity;
use vtp_proto::auth::IssuedCredential;
use vtp_proto::keys::Keys;
use vtp_proto::registry::PUBLIC_KEY_LEN;
use vtp_proto::wire;
use vtp_registry::client::{ClientError, RegistryClient, registry_key_from_credential};
use zenoh::Session;

/// The registry's credential as the cell last verified it, inside the
/// deployment directory.
pub const REGISTRY_CREDENTIAL_FILE: &str = "registry.credential";
/// First pause between asks while the registry does not answer; it
/// doubles up to [`MAX_ASK_PAUSE`].
const FIRST_ASK_PAUSE: Duration = Duration::from_millis(250);
/// Longest pause between asks: how late a cell that has never seen the
/// registry notices it came up.
const MAX_ASK_PAUSE: Duration = Duration::from_secs(5);

/// Where a learnt key came from, for the cell's start-up line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeySource {
    /// The registry answered just now with a valid credential.
    Registry,
    /// The registry was out of reach; the kept credential still verifies.
    Kept,
}

impl std::fmt::Display for KeySource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            KeySource::Registry => "from the registry's credential",
            KeySource::Kept => "from the registry's credential kept on this cell",
        })
    }
}

/// The registry's signing key for a cell holding `identity`, learnt as the
/// module says; a key on the list `revocations` holds is neither learnt
/// nor kept. `None`: `shutdown` came first.
pub async fn learn(
    session: &Session,
    keys: &Keys,
    identity: &Arc<Identity>,
    dir: &Path,
    revocations: &vtp_auth::Revocations,
    shutdown: &CancellationToken,
) -> Result<Option<([u8; PUBLIC_KEY_LEN], KeySource)>, DeployError> {
    let authority = identity.authority_key();
    let path = dir.join(REGISTRY_CREDENTIAL_FILE);
    let kept = read_kept(&path, &authority, revocations);
    let client = RegistryClient::new(session.clone(), keys.clone());
    let mut pause = FIRST_ASK_PAUSE;
    let mut said_waiting = false;
    loop {
        match client
            .verified_registry_credential(&authority, revocations)
            .await
        {
            Ok((issued, key)) => {
                if kept != Some(key) {
                    std::fs::create_dir_all(dir).map_err(|source| DeployError::Io {
                        path: dir.to_owned(),
                        source,
                    })?;
                    write_atomically(&path, &wire::encode(&issued))?;
                }
                return Ok(Some((key, KeySource::Registry)));
            }
            Err(error) => {
                if let Some(key) = kept {
                    tracing::info!(
                        "the registry did not give its credential ({error}); using the one kept on this cell"
                    );
                    return Ok(Some((key, KeySource::Kept)));
                }
                match &error {
                    ClientError::Untrusted(why) => {
                        tracing::warn!("refused an answer on the registry's key: {why}")
                    }
                    _ if !said_waiting => {
                        tracing::info!(
                            "waiting for the registry to learn its key ({error}); recording goes on"
                        );
                        said_waiting = true;
                    }
                    _ => {}
                }
            }
        }
        tokio::select! {
            _ = shutdown.cancelled() => return Ok(None),
            _ = tokio::time::sleep(pause) => {}
        }
        pause = (pause * 2).min(MAX_ASK_PAUSE);
    }
}

/// The withdrawal of `key`, once the list `revocations` holds names it
/// (looked at every [`vtp_bus::revocations::POLL_INTERVAL`], as often as
/// the list itself is renewed): a running cell stops trusting a registry
/// key the authority withdrew, as one starting would.
pub async fn revoked(
    revocations: &vtp_auth::Revocations,
    key: &[u8; PUBLIC_KEY_LEN],
) -> vtp_proto::auth::RevokedKey {
    let mut ticks = tokio::time::interval(vtp_bus::revocations::POLL_INTERVAL);
    loop {
        ticks.tick().await;
        if let Some(withdrawn) = revocations.lookup(key) {
            return withdrawn;
        }
    }
}

/// The key in the kept credential, if the file is there, decodes and
/// still verifies (signed by `authority`, valid now, a registry's). A file
/// that does not is logged and passed over: the registry is asked again.
fn read_kept(
    path: &Path,
    authority: &[u8; PUBLIC_KEY_LEN],
    revocations: &vtp_auth::Revocations,
) -> Option<[u8; PUBLIC_KEY_LEN]> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return None,
        Err(error) => {
            tracing::warn!("{}: {error}; asking the registry again", path.display());
            return None;
        }
    };
    let verified = wire::decode::<IssuedCredential>(&bytes)
        .map_err(|error| error.to_string())
        .and_then(|issued| {
            registry_key_from_credential(authority, &issued, vtp_auth::now_unix_ms(), revocations)
        });
    match verified {
        Ok(key) => Some(key),
        Err(why) => {
            tracing::warn!("{}: {why}; asking the registry again", path.display());
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vtp_proto::auth::{RevocationList, RevokedKey};

    fn withdrawn(key: [u8; PUBLIC_KEY_LEN], name: &str) -> RevokedKey {
        RevokedKey {
            public_key: key,
            name: name.parse().unwrap(),
            revoked_unix_ms: 1,
        }
    }

    #[tokio::test]
    async fn a_trusted_registry_key_is_given_up_once_a_newer_list_names_it() {
        let revocations = vtp_auth::Revocations::default();
        let registry_key = [7u8; PUBLIC_KEY_LEN];
        let cell_key = withdrawn([9u8; PUBLIC_KEY_LEN], "cell-9");
        revocations
            .take(RevocationList {
                sequence: 1,
                issued_unix_ms: 1,
                revoked: vec![cell_key.clone()],
            })
            .unwrap();
        let watch = tokio::spawn({
            let revocations = revocations.clone();
            async move { revoked(&revocations, &registry_key).await }
        });
        // Another key on the list is no reason to give this one up: the
        // watch has looked (its first look is at once) and goes on.
        tokio::task::yield_now().await;
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(!watch.is_finished(), "gave up a key the list does not name");

        revocations
            .take(RevocationList {
                sequence: 2,
                issued_unix_ms: 2,
                revoked: vec![cell_key, withdrawn(registry_key, "registry")],
            })
            .unwrap();
        let given_up = tokio::time::timeout(vtp_bus::revocations::POLL_INTERVAL * 3, watch)
            .await
            .expect("the withdrawal is seen within a poll interval")
            .unwrap();
        assert_eq!(given_up.name.to_string(), "registry");
        assert_eq!(given_up.public_key, registry_key);
    }
}
