//! One holder's bundle: what `vtp pki issue` writes and a service or the
//! CLI loads with `--identity DIR`.
//!
//! ```text
//! DIR/key.pem         the holder's ed25519 key, PKCS#8 (mode 0600)
//! DIR/cert.pem        X.509 certificate of that key, CN = NAME.KEYHEX16
//! DIR/credential      the vtp credential of that key, signed by the authority
//! DIR/ca.pem          the authority's certificate (TLS trust root)
//! DIR/authority.pub   the authority's ed25519 public key, hex (pinned)
//! ```
//!
//! Loading checks that the pieces belong together (the key is the one the
//! credential and certificate name, the authority signed the credential)
//! and that the credential is valid now, so a mixed-up bundle fails at start
//! with a message, not at the first request with a refusal.

use crate::verify::{AuthError, verify_credential};
use crate::{RandomnessError, now_unix_ms, random_bytes};
use ed25519_dalek::pkcs8::DecodePrivateKey;
use ed25519_dalek::{Signer, SigningKey, VerifyingKey};
use std::fmt;
use std::path::{Path, PathBuf};
use vtp_proto::auth::{Credential, IssuedCredential, PUBLIC_KEY_LEN, Role, SignedEnvelope, Stamp};
use vtp_proto::keys::Namespace;
use vtp_proto::registry::Signature;
use vtp_proto::wire::{self, WireMessage};

/// File names inside a bundle.
pub const KEY_FILE: &str = "key.pem";
/// The holder's X.509 certificate.
pub const CERT_FILE: &str = "cert.pem";
/// The vtp credential.
pub const CREDENTIAL_FILE: &str = "credential";
/// The authority's certificate.
pub const CA_FILE: &str = "ca.pem";
/// The authority's public key.
pub const AUTHORITY_KEY_FILE: &str = "authority.pub";

/// Why a bundle does not load.
#[derive(Debug, thiserror::Error)]
pub enum IdentityError {
    #[error("{path}: {source} (an identity is a directory written by `vtp pki issue`)")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not an ed25519 private key in PKCS#8 PEM")]
    BadKey { path: PathBuf },
    #[error("{path}: not a fleet authority public key (64 hex digits)")]
    BadAuthorityKey { path: PathBuf },
    #[error("{path}: not a vtp credential: {detail}")]
    BadCredential { path: PathBuf, detail: String },
    #[error(
        "{dir}: the credential is for another key than {KEY_FILE}: the files are from different issues"
    )]
    Mismatch { dir: PathBuf },
    #[error("{dir}: {source}")]
    Invalid { dir: PathBuf, source: AuthError },
}

/// Paths of the TLS files of a bundle, for Zenoh's configuration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The trust root: the fleet authority's certificate.
    pub ca_certificate: PathBuf,
    /// This holder's certificate.
    pub certificate: PathBuf,
    /// This holder's private key.
    pub private_key: PathBuf,
}

/// A loaded bundle: who this process is, and the means to prove it.
pub struct Identity {
    /// The directory it was loaded from (for the TLS file paths).
    dir: PathBuf,
    /// The holder's key: signs requests, and is the TLS certificate's key.
    signing: SigningKey,
    /// The credential as the authority signed it (sent with every request).
    issued: IssuedCredential,
    /// The same, decoded.
    credential: Credential,
    /// The authority's public key, to check what others send.
    authority: [u8; PUBLIC_KEY_LEN],
}

impl fmt::Debug for Identity {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        // The secret stays out of logs.
        write!(
            formatter,
            "Identity({} as {})",
            self.credential.name, self.credential.role
        )
    }
}

fn read(path: &Path) -> Result<Vec<u8>, IdentityError> {
    std::fs::read(path).map_err(|source| IdentityError::Read {
        path: path.to_owned(),
        source,
    })
}

/// The authority key in an `authority.pub` file.
pub fn read_authority_key(path: &Path) -> Result<[u8; PUBLIC_KEY_LEN], IdentityError> {
    let text = read(path)?;
    std::str::from_utf8(&text)
        .ok()
        .and_then(crate::parse_key_hex)
        .ok_or_else(|| IdentityError::BadAuthorityKey {
            path: path.to_owned(),
        })
}

impl Identity {
    /// Loads and checks the bundle in `dir` (see the module docs).
    pub fn load(dir: &Path) -> Result<Identity, IdentityError> {
        let key_path = dir.join(KEY_FILE);
        let pem = read(&key_path)?;
        let signing = std::str::from_utf8(&pem)
            .ok()
            .and_then(|pem| SigningKey::from_pkcs8_pem(pem).ok())
            .ok_or_else(|| IdentityError::BadKey {
                path: key_path.clone(),
            })?;
        let authority = read_authority_key(&dir.join(AUTHORITY_KEY_FILE))?;
        let credential_path = dir.join(CREDENTIAL_FILE);
        let issued: IssuedCredential = wire::decode(&read(&credential_path)?).map_err(|error| {
            IdentityError::BadCredential {
                path: credential_path.clone(),
                detail: error.to_string(),
            }
        })?;
        let authority_key =
            VerifyingKey::from_bytes(&authority).map_err(|_| IdentityError::BadAuthorityKey {
                path: dir.join(AUTHORITY_KEY_FILE),
            })?;
        let credential = verify_credential(
            &authority_key,
            &issued.credential,
            &issued.authority_signature,
            now_unix_ms(),
        )
        .map_err(|source| IdentityError::Invalid {
            dir: dir.to_owned(),
            source,
        })?;
        if credential.public_key != signing.verifying_key().to_bytes() {
            return Err(IdentityError::Mismatch {
                dir: dir.to_owned(),
            });
        }
        for file in [CERT_FILE, CA_FILE] {
            // Present now, rather than a TLS error at the first connect.
            read(&dir.join(file))?;
        }
        Ok(Identity {
            dir: dir.to_owned(),
            signing,
            issued,
            credential,
            authority,
        })
    }

    /// The directory the bundle was loaded from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Who this is, as the authority vouched.
    pub fn credential(&self) -> &Credential {
        &self.credential
    }

    /// The credential as issued (to hand to someone who checks it).
    pub fn issued(&self) -> &IssuedCredential {
        &self.issued
    }

    /// The holder's name.
    pub fn name(&self) -> &str {
        self.credential.name.as_str()
    }

    /// The holder's role.
    pub fn role(&self) -> Role {
        self.credential.role
    }

    /// The fleet authority's public key, from the bundle.
    pub fn authority_key(&self) -> [u8; PUBLIC_KEY_LEN] {
        self.authority
    }

    /// The holder's public key.
    pub fn public_key(&self) -> [u8; PUBLIC_KEY_LEN] {
        self.signing.verifying_key().to_bytes()
    }

    /// The holder's 32-byte secret, for a service that also signs with it
    /// in its own format (the registry's orders).
    pub fn secret_bytes(&self) -> [u8; 32] {
        self.signing.to_bytes()
    }

    /// The bundle's TLS files.
    pub fn tls(&self) -> TlsFiles {
        TlsFiles {
            ca_certificate: self.dir.join(CA_FILE),
            certificate: self.dir.join(CERT_FILE),
            private_key: self.dir.join(KEY_FILE),
        }
    }

    /// `message` signed for `namespace`, now, with a fresh nonce, as the
    /// bytes to send.
    pub fn sign<M: WireMessage>(
        &self,
        message: &M,
        namespace: &Namespace,
    ) -> Result<Vec<u8>, RandomnessError> {
        self.sign_at(message, namespace, now_unix_ms())
    }

    /// The bytes to send for `message`: signed as this identity when
    /// `sign` (a state change, which a service with a fleet authority takes
    /// only signed), else plainly encoded; without an identity always plain.
    /// The one rule the registry's and trainer's clients and the edge's
    /// reports share.
    pub fn encode_for<M: WireMessage>(
        identity: Option<&Identity>,
        message: &M,
        sign: bool,
        namespace: &Namespace,
    ) -> Result<Vec<u8>, RandomnessError> {
        match identity {
            Some(identity) if sign => identity.sign(message, namespace),
            _ => Ok(wire::encode(message)),
        }
    }

    /// As [`Identity::sign`], at a given time (tests of the replay window).
    pub fn sign_at<M: WireMessage>(
        &self,
        message: &M,
        namespace: &Namespace,
        signed_unix_ms: u64,
    ) -> Result<Vec<u8>, RandomnessError> {
        let stamped = wire::encode(&Stamp {
            signed_unix_ms,
            nonce: random_bytes()?,
            namespace: namespace.as_str().to_owned(),
            message: wire::encode(message),
        });
        Ok(wire::encode(&SignedEnvelope {
            credential: self.issued.clone(),
            signature: Signature(self.signing.sign(&stamped).to_bytes()),
            stamped,
        }))
    }
}
