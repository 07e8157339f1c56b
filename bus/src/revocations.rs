//! The revocation list a service keeps up to date: the registry and the
//! trainer each watch the list file in their identity directory (where an
//! operator copies what `vtp pki revoke` wrote) and hand every newer list
//! the fleet authority signed to their request gate, without a restart.

use std::path::PathBuf;
use std::time::Duration;
use tokio_util::sync::CancellationToken;
use vtp_auth::{Identity, RevocationFile, Revocations};

/// How often the file is looked at: a revoked key is refused this soon
/// after its list lands (a `stat` each time; read only when it changed).
pub const POLL_INTERVAL: Duration = Duration::from_secs(2);

/// The list file of `identity`'s directory.
fn list_path(identity: &Identity) -> PathBuf {
    identity.dir().join(vtp_auth::revocation::REVOCATIONS_FILE)
}

/// Reads the list now (so a service starts with it) and returns the task
/// that goes on watching it until `shutdown`, for the service to spawn;
/// `service` names the service in its log lines. A list that is
/// unsigned, forged or older than the one held is logged and ignored, and
/// the one held stays.
pub fn watch(
    identity: &Identity,
    revocations: Revocations,
    service: &'static str,
    shutdown: CancellationToken,
) -> impl Future<Output = ()> + Send + 'static {
    let mut file = RevocationFile::new(list_path(identity), identity.authority_key());
    poll(&mut file, &revocations, service);
    async move {
        let mut ticks = tokio::time::interval(POLL_INTERVAL);
        ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = shutdown.cancelled() => return,
                _ = ticks.tick() => {}
            }
            let revocations = revocations.clone();
            // A small file, but still disk: off the runtime's threads.
            file = match tokio::task::spawn_blocking(move || {
                poll(&mut file, &revocations, service);
                file
            })
            .await
            {
                Ok(file) => file,
                Err(_) => return,
            };
        }
    }
}

fn poll(file: &mut RevocationFile, revocations: &Revocations, service: &'static str) {
    match file.poll(revocations) {
        Ok(Some(sequence)) => tracing::info!(
            service,
            list = sequence,
            revoked = revocations.len(),
            path = %file.path().display(),
            "revocation list taken: requests signed with its keys are refused"
        ),
        Ok(None) => {}
        Err(error) => {
            tracing::warn!(service, path = %file.path().display(), %error, "revocation list not taken")
        }
    }
}
