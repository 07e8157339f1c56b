//! What a service does with a request's bytes before it acts: the one
//! admission rule for the registry's and the trainer's queryables and the
//! registry's report subscriber.
//!
//! A [`Gate::fleet`] takes a signed envelope ([`crate::verify`]) or a plain
//! message; a plain message may only read ([`Gate::authorize`] refuses a
//! state change without a signer), and a signer may do what its role allows
//! ([`crate::policy`]). A [`Gate::open`] is for one machine without a fleet
//! authority (`vtp registry` with no `--identity`, loopback only): it takes
//! plain messages and, unable to check a signature, treats a signed one as
//! plain. The services log which gate they run.

use crate::now_unix_ms;
use crate::policy::{Action, Forbidden, authorize};
use crate::verify::{AuthError, Verifier};
use vtp_proto::auth::{Credential, SignedEnvelope, Stamp};
use vtp_proto::wire::{self, WireError, WireMessage};

/// A request's message and who signed it.
#[derive(Debug, Clone, PartialEq)]
pub struct Admitted<M> {
    /// The message.
    pub message: M,
    /// Its signer, as the fleet authority vouched (`None`: unsigned, or an
    /// open gate).
    pub signer: Option<Credential>,
}

/// Why a request is not carried out.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    #[error("the request does not decode: {0}")]
    Malformed(WireError),
    #[error("{0}")]
    Auth(#[from] AuthError),
    #[error(
        "to {action} the request must be signed: pass --identity DIR (a bundle from `vtp pki issue`)"
    )]
    Unsigned { action: String },
    #[error("{0}")]
    Forbidden(#[from] Forbidden),
}

impl Refusal {
    /// A short name of the kind, for counters and rate-limited logs.
    pub fn kind(&self) -> &'static str {
        match self {
            Refusal::Malformed(error) => error.kind(),
            Refusal::Auth(error) => error.kind(),
            Refusal::Unsigned { .. } => "unsigned",
            Refusal::Forbidden(_) => "forbidden",
        }
    }
}

/// A service's admission rule (see the module docs).
#[derive(Debug)]
pub struct Gate {
    /// `None`: open.
    verifier: Option<Verifier>,
}

impl Gate {
    /// Signed requests checked against the fleet.
    pub fn fleet(verifier: Verifier) -> Gate {
        Gate {
            verifier: Some(verifier),
        }
    }

    /// No fleet authority: names are taken as claimed (one machine only).
    pub fn open() -> Gate {
        Gate { verifier: None }
    }

    /// Whether this gate checks signatures.
    pub fn checks_signatures(&self) -> bool {
        self.verifier.is_some()
    }

    /// The message in `bytes` (plain `M` or a signed envelope of one).
    pub fn admit<M: WireMessage>(&mut self, bytes: &[u8]) -> Result<Admitted<M>, Refusal> {
        self.admit_at(bytes, now_unix_ms())
    }

    /// As [`Gate::admit`], at a given time.
    pub fn admit_at<M: WireMessage>(
        &mut self,
        bytes: &[u8],
        now_unix_ms: u64,
    ) -> Result<Admitted<M>, Refusal> {
        if !wire::has_tag::<SignedEnvelope>(bytes) {
            return Ok(Admitted {
                message: wire::decode(bytes).map_err(Refusal::Malformed)?,
                signer: None,
            });
        }
        match &mut self.verifier {
            Some(verifier) => {
                let verified = verifier.check(bytes, now_unix_ms)?;
                Ok(Admitted {
                    message: verified.decode()?,
                    signer: Some(verified.credential),
                })
            }
            None => {
                let envelope: SignedEnvelope = wire::decode(bytes).map_err(Refusal::Malformed)?;
                let stamp: Stamp = wire::decode(&envelope.stamped).map_err(Refusal::Malformed)?;
                Ok(Admitted {
                    message: wire::decode(&stamp.message).map_err(Refusal::Malformed)?,
                    signer: None,
                })
            }
        }
    }

    /// Whether `signer` may do `action` through this gate.
    pub fn authorize(
        &self,
        signer: Option<&Credential>,
        action: Action<'_>,
    ) -> Result<(), Refusal> {
        match (signer, self.checks_signatures()) {
            (Some(credential), true) => Ok(authorize(credential, action)?),
            (None, true) => Err(Refusal::Unsigned {
                action: action.to_string(),
            }),
            (_, false) => Ok(()),
        }
    }
}
