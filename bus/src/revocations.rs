//! The revocation list a service keeps up to date, from two places:
//!
//! - the list file in its identity directory (where `vtp pki issue` put
//!   the list of its day, and where an operator may copy a newer one);
//! - the fleet's router, which serves the newest list the authority wrote
//!   beside the roster ([`vtp_proto::keys::Keys::revocations`]): a key
//!   revoked with `vtp pki revoke` reaches every service within
//!   [`POLL_INTERVAL`] of the router seeing it, with nothing copied by
//!   hand.
//!
//! Every list is taken only if the fleet authority signed it and it is
//! newer than the one held, so whoever answers on the key can at worst
//! waste a reply. A list learnt from the router is also written to the
//! identity directory, so a service restarted while the router is down
//! still refuses the keys it had learnt were withdrawn.

use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use vtp_auth::{Identity, RevocationFile, Revocations};
use vtp_proto::auth::{PUBLIC_KEY_LEN, RevocationList, SignedRevocationList};
use vtp_proto::keys::Keys;
use vtp_proto::wire;
use zenoh::Session;

/// How often the file is looked at and the router asked: a revoked key is
/// refused this soon after its list lands (a `stat`, and a query answered
/// with a few hundred bytes; the file is read and a list checked only
/// when they are newer).
pub const POLL_INTERVAL: Duration = Duration::from_secs(2);

/// How long one ask of the router may take: less than the interval, so
/// asks never pile up.
const ASK_TIMEOUT: Duration = Duration::from_secs(1);

/// The list file of `identity`'s directory.
fn list_path(identity: &Identity) -> PathBuf {
    identity.dir().join(vtp_auth::revocation::REVOCATIONS_FILE)
}

/// Where a service hears of newer lists besides its own file.
pub struct FleetSource {
    /// The service's session.
    pub session: Session,
    /// The fleet's keys (the router serves the list on `revocations()`).
    pub keys: Keys,
}

/// Reads the list file now (so a service starts with it) and returns the
/// task that goes on watching the file and, with `fleet`, asking the
/// router, until `shutdown`, for the service to spawn; `service` names
/// the service in its log lines. A list that is unsigned, forged or older
/// than the one held is logged (at most every
/// [`crate::ratelog::REFUSAL_LOG_INTERVAL`] from the router) and ignored,
/// and the one held stays.
pub fn watch(
    identity: &Identity,
    revocations: Revocations,
    service: &'static str,
    fleet: Option<FleetSource>,
    shutdown: CancellationToken,
) -> impl Future<Output = ()> + Send + 'static {
    let mut file = RevocationFile::new(list_path(identity), identity.authority_key());
    poll_file(&mut file, &revocations, service);
    let authority = identity.authority_key();
    async move {
        let mut refused = crate::ratelog::RateLimitedLog::<&'static str>::default();
        let mut ticks = tokio::time::interval(POLL_INTERVAL);
        ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = shutdown.cancelled() => return,
                _ = ticks.tick() => {}
            }
            if let Some(fleet) = &fleet {
                let asked = ask_router(fleet, &authority, &revocations).await;
                match asked {
                    Ok(Some(learnt)) => {
                        tracing::info!(
                            service,
                            list = learnt.sequence,
                            revoked = revocations.len(),
                            "revocation list taken from the fleet's router: requests signed with its keys are refused"
                        );
                        // Kept for a restart while the router is down; the
                        // file poll below then finds the list it holds.
                        let path = file.path().to_owned();
                        let written = tokio::task::spawn_blocking(move || {
                            vtp_files::write_atomically(
                                &path,
                                &learnt.signed,
                                vtp_files::Access::Shared,
                            )
                        })
                        .await;
                        if let Ok(Err(error)) = written {
                            tracing::warn!(service, %error, "the revocation list learnt is held but not kept on disk: a restart without the router forgets it");
                        }
                    }
                    Ok(None) => {}
                    Err(refusal) => {
                        if let Some(left_out) = refused.admit(refusal.kind(), Instant::now()) {
                            tracing::warn!(
                                service,
                                left_out,
                                "revocation list from the fleet not taken: {refusal}"
                            );
                        }
                    }
                }
            }
            let revocations = revocations.clone();
            // A small file, but still disk: off the runtime's threads.
            file = match tokio::task::spawn_blocking(move || {
                poll_file(&mut file, &revocations, service);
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

/// A list newer than the one held, checked and taken.
struct Learnt {
    /// Its number.
    sequence: u64,
    /// The signed list as it came, to keep.
    signed: Vec<u8>,
}

/// Why an answer on the revocation key was not taken.
#[derive(Debug, thiserror::Error)]
enum AnswerRefused {
    #[error("the answer is not a signed revocation list: {0}")]
    Malformed(wire::WireError),
    #[error("{0}")]
    NotTaken(vtp_auth::revocation::RevocationError),
}

impl AnswerRefused {
    fn kind(&self) -> &'static str {
        match self {
            AnswerRefused::Malformed(_) => "malformed",
            AnswerRefused::NotTaken(_) => "not taken",
        }
    }
}

/// Asks the router for its list and takes it if it is newer than the one
/// held. No answer (no vtp router on this fleet, the link down) is no
/// news: the file stays the source.
async fn ask_router(
    fleet: &FleetSource,
    authority: &[u8; PUBLIC_KEY_LEN],
    revocations: &Revocations,
) -> Result<Option<Learnt>, AnswerRefused> {
    let Ok(replies) = fleet
        .session
        .get(fleet.keys.revocations())
        .timeout(ASK_TIMEOUT)
        .await
    else {
        return Ok(None);
    };
    let mut learnt = None;
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        let bytes = sample.payload().to_bytes().into_owned();
        if let Some(taken) = take_answer(&bytes, authority, revocations)? {
            learnt = Some(taken);
        }
    }
    Ok(learnt)
}

/// Takes the list in `bytes` if it is newer than the one held: its number
/// is read before its signature is checked, so a repeat of the list held
/// costs no signature check.
fn take_answer(
    bytes: &[u8],
    authority: &[u8; PUBLIC_KEY_LEN],
    revocations: &Revocations,
) -> Result<Option<Learnt>, AnswerRefused> {
    let signed: SignedRevocationList = wire::decode(bytes).map_err(AnswerRefused::Malformed)?;
    let claimed: RevocationList = wire::decode(&signed.list).map_err(AnswerRefused::Malformed)?;
    if claimed.sequence <= revocations.sequence() {
        return Ok(None);
    }
    let list =
        vtp_auth::revocation::verify_list(authority, &signed).map_err(AnswerRefused::NotTaken)?;
    let sequence = list.sequence;
    let changed = revocations.take(list).map_err(AnswerRefused::NotTaken)?;
    Ok(changed.then(|| Learnt {
        sequence,
        signed: bytes.to_vec(),
    }))
}

fn poll_file(file: &mut RevocationFile, revocations: &Revocations, service: &'static str) {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn garbage_and_repeats_are_not_taken() {
        let revocations = Revocations::default();
        let authority = [7u8; PUBLIC_KEY_LEN];
        assert!(matches!(
            take_answer(b"not a list", &authority, &revocations),
            Err(AnswerRefused::Malformed(_))
        ));
        // A list claiming number 0 is no newer than none: not even checked.
        let empty = SignedRevocationList {
            list: wire::encode(&RevocationList {
                sequence: 0,
                issued_unix_ms: 0,
                revoked: Vec::new(),
            }),
            authority_signature: vtp_proto::registry::Signature([0; 64]),
        };
        assert!(
            take_answer(&wire::encode(&empty), &authority, &revocations)
                .unwrap()
                .is_none()
        );
        // A newer one unsigned by the authority is refused.
        let forged = SignedRevocationList {
            list: wire::encode(&RevocationList {
                sequence: 3,
                issued_unix_ms: 0,
                revoked: Vec::new(),
            }),
            authority_signature: vtp_proto::registry::Signature([0; 64]),
        };
        assert!(matches!(
            take_answer(&wire::encode(&forged), &authority, &revocations),
            Err(AnswerRefused::NotTaken(_))
        ));
        assert_eq!(revocations.sequence(), 0);
    }
}
