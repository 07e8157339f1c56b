//! The fleet's certificate authority: `vtp pki init`, `vtp pki issue`.
//!
//! One ed25519 key signs two things for every holder, over the holder's
//! one key: a vtp [`Credential`] (name, role, validity), which services
//! check on signed requests, and an X.509 certificate (common name = the
//! name and the key's first 16 hex digits, see [`certificate_name`]), which
//! Zenoh's TLS links check. The authority directory:
//!
//! ```text
//! DIR/authority.key.pem  the authority's key (mode 0600; keep it offline)
//! DIR/ca.pem             its self-signed certificate, every link's trust root
//! DIR/authority.pub      its public key, hex: what services pin
//! DIR/roster.json        every credential issued: the router's ACL source
//! DIR/revocations.bin    the keys withdrawn (`vtp pki revoke`), signed
//! ```
//!
//! Revoking a name takes it off the roster (so `vtp pki acl` leaves it
//! out) and adds its key to the signed list; re-issuing a name with
//! `--replace` does the same to its old key.

use vtp_files::{Access, WriteError, write_atomically};

/// Private keys: the owner's only.
const SECRET_MODE: Access = Access::Private;
/// Certificates, credentials, public keys, the roster.
const PUBLIC_MODE: Access = Access::Shared;
use crate::identity::{AUTHORITY_KEY_FILE, CA_FILE, CERT_FILE, CREDENTIAL_FILE, KEY_FILE};
use crate::revocation::{REVOCATIONS_FILE, read_list};
use crate::{RandomnessError, hex, now_unix_ms, random_bytes};
use ed25519_dalek::pkcs8::spki::der::pem::LineEnding;
use ed25519_dalek::pkcs8::{DecodePrivateKey, EncodePrivateKey};
use ed25519_dalek::{Signer, SigningKey};
use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose, PKCS_ED25519,
};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use vtp_proto::auth::{
    Credential, IssuedCredential, PUBLIC_KEY_LEN, PrincipalName, RevocationList, RevokedKey, Role,
    SignedRevocationList,
};
use vtp_proto::registry::Signature;
use vtp_proto::wire;

/// The authority's key file.
pub const AUTHORITY_SECRET_FILE: &str = "authority.key.pem";
/// The list of issued credentials.
pub const ROSTER_FILE: &str = "roster.json";

/// How long an issued credential is valid by default: a year, then it is
/// re-issued (a lost key is revoked sooner with `vtp pki revoke`).
pub const DEFAULT_VALIDITY_DAYS: u32 = 365;

/// The authority's own certificate's life.
const AUTHORITY_VALIDITY_DAYS: u32 = 10 * 365;

const DAY_MS: u64 = 86_400_000;

/// Why a PKI operation failed.
#[derive(Debug, thiserror::Error)]
pub enum PkiError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "{0} already holds a fleet authority: use it (`vtp pki issue --pki {0}`) or choose another directory"
    )]
    Exists(PathBuf),
    #[error("{path}: not a fleet authority's key (it is written by `vtp pki init`)")]
    BadAuthorityKey { path: PathBuf },
    #[error("{path}: the roster does not read: {detail}")]
    BadRoster { path: PathBuf, detail: String },
    #[error(
        "{name} is already issued (as {role}): pass --replace to issue it a new key (the old one is revoked)"
    )]
    AlreadyIssued { name: String, role: Role },
    #[error("{name} is not on the roster (`vtp pki list` shows who is): nothing to revoke")]
    NotIssued { name: String },
    #[error("{path}: {source}")]
    Revocations {
        path: PathBuf,
        source: crate::revocation::RevocationError,
    },
    #[error("{0} already holds an identity: choose an empty directory")]
    BundleExists(PathBuf),
    #[error("certificate: {0}")]
    Certificate(String),
    #[error(transparent)]
    Randomness(#[from] RandomnessError),
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> PkiError + '_ {
    move |source| PkiError::Io {
        path: path.to_owned(),
        source,
    }
}

fn written(error: WriteError) -> PkiError {
    PkiError::Io {
        path: error.path,
        source: error.source,
    }
}

fn certificate_error(error: rcgen::Error) -> PkiError {
    PkiError::Certificate(error.to_string())
}

/// One issued credential, as the roster keeps it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RosterEntry {
    /// The holder.
    pub name: PrincipalName,
    /// Its role.
    pub role: Role,
    /// Its public key, hex.
    pub public_key: String,
    /// Valid until, ms since the Unix epoch.
    pub not_after_unix_ms: u64,
    /// The common name of its certificate, which the router's access
    /// control matches: the name and the first 16 hex digits of the key
    /// ([`certificate_name`]), so that a name issued again is a new
    /// subject and its old certificate matches no rule. Absent in rosters
    /// written before it (whose certificates carry the bare name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub certificate_name: Option<String>,
}

impl RosterEntry {
    /// The common name the router's access control matches for this holder.
    pub fn common_name(&self) -> &str {
        self.certificate_name
            .as_deref()
            .unwrap_or(self.name.as_str())
    }
}

/// The common name of a certificate issued to `name` for `public_key`: a
/// stolen certificate of a re-issued name then matches no access-control
/// rule (Zenoh 1.10 checks no revocation list on its TLS links).
pub fn certificate_name(name: &PrincipalName, public_key: &[u8; PUBLIC_KEY_LEN]) -> String {
    format!("{name}.{}", &hex(public_key)[..16])
}

/// An open authority directory.
pub struct Authority {
    /// Where its files are.
    dir: PathBuf,
    /// Its key.
    signing: SigningKey,
}

impl std::fmt::Debug for Authority {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(formatter, "Authority({})", self.dir.display())
    }
}

/// The authority certificate's parameters: the same every time they are
/// built, so issuing later needs only the key, not a parsed certificate.
fn authority_params() -> Result<CertificateParams, PkiError> {
    let mut params = CertificateParams::new(Vec::<String>::new()).map_err(certificate_error)?;
    let mut name = DistinguishedName::new();
    name.push(DnType::CommonName, "vtp fleet authority");
    name.push(DnType::OrganizationName, "vtp");
    params.distinguished_name = name;
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    Ok(params)
}

fn key_pair(signing: &SigningKey) -> Result<KeyPair, PkiError> {
    let pem = signing
        .to_pkcs8_pem(LineEnding::LF)
        .map_err(|error| PkiError::Certificate(error.to_string()))?;
    KeyPair::from_pkcs8_pem_and_sign_algo(&pem, &PKCS_ED25519).map_err(certificate_error)
}

fn validity(params: &mut CertificateParams, from_unix_ms: u64, days: u32) {
    let seconds = |ms: u64| (ms / 1000) as i64;
    if let (Ok(start), Ok(end)) = (
        time::OffsetDateTime::from_unix_timestamp(seconds(from_unix_ms)),
        time::OffsetDateTime::from_unix_timestamp(seconds(from_unix_ms + u64::from(days) * DAY_MS)),
    ) {
        params.not_before = start;
        params.not_after = end;
    }
}

impl Authority {
    /// Creates a new authority in `dir` (created if missing; refused if it
    /// already holds one).
    pub fn init(dir: &Path) -> Result<Authority, PkiError> {
        if dir.join(AUTHORITY_SECRET_FILE).exists() {
            return Err(PkiError::Exists(dir.to_owned()));
        }
        std::fs::create_dir_all(dir).map_err(io_error(dir))?;
        let signing = SigningKey::from_bytes(&random_bytes()?);
        let mut params = authority_params()?;
        validity(&mut params, now_unix_ms(), AUTHORITY_VALIDITY_DAYS);
        let certificate = params
            .self_signed(&key_pair(&signing)?)
            .map_err(certificate_error)?;
        let key_pem = signing
            .to_pkcs8_pem(LineEnding::LF)
            .map_err(|error| PkiError::Certificate(error.to_string()))?;
        let write = |name: &str, bytes: &[u8], mode| {
            let path = dir.join(name);
            write_atomically(&path, bytes, mode).map_err(written)
        };
        write(CA_FILE, certificate.pem().as_bytes(), PUBLIC_MODE)?;
        write(
            AUTHORITY_KEY_FILE,
            hex(&signing.verifying_key().to_bytes()).as_bytes(),
            PUBLIC_MODE,
        )?;
        write(ROSTER_FILE, b"[]\n", PUBLIC_MODE)?;
        // The secret last: its presence is what "initialised" means.
        write(AUTHORITY_SECRET_FILE, key_pem.as_bytes(), SECRET_MODE)?;
        Ok(Authority {
            dir: dir.to_owned(),
            signing,
        })
    }

    /// Opens the authority in `dir`.
    pub fn open(dir: &Path) -> Result<Authority, PkiError> {
        let path = dir.join(AUTHORITY_SECRET_FILE);
        let pem = std::fs::read_to_string(&path).map_err(io_error(&path))?;
        let signing = SigningKey::from_pkcs8_pem(&pem)
            .map_err(|_| PkiError::BadAuthorityKey { path: path.clone() })?;
        Ok(Authority {
            dir: dir.to_owned(),
            signing,
        })
    }

    /// The authority's public key, what services pin.
    pub fn public_key(&self) -> [u8; PUBLIC_KEY_LEN] {
        self.signing.verifying_key().to_bytes()
    }

    /// Every credential issued, oldest first.
    pub fn roster(&self) -> Result<Vec<RosterEntry>, PkiError> {
        read_roster(&self.dir)
    }

    /// Signs a credential for `public_key` (the vtp half of issuing).
    pub fn sign_credential(
        &self,
        name: &PrincipalName,
        role: Role,
        public_key: [u8; PUBLIC_KEY_LEN],
        not_before_unix_ms: u64,
        validity_days: u32,
    ) -> IssuedCredential {
        let credential = wire::encode(&Credential {
            name: name.clone(),
            role,
            public_key,
            not_before_unix_ms,
            not_after_unix_ms: not_before_unix_ms + u64::from(validity_days) * DAY_MS,
        });
        IssuedCredential {
            authority_signature: Signature(self.signing.sign(&credential).to_bytes()),
            credential,
        }
    }

    /// Issues `name` a new key as `role` and writes its bundle to `out`
    /// (see [`crate::identity`]); `hosts` are the names and addresses the
    /// holder listens on (a router's), put in its certificate for clients
    /// that check them. The roster records it.
    pub fn issue(
        &self,
        name: &PrincipalName,
        role: Role,
        hosts: &[String],
        validity_days: u32,
        replace: bool,
        out: &Path,
    ) -> Result<RosterEntry, PkiError> {
        let mut roster = self.roster()?;
        let replaced = roster.iter().find(|entry| &entry.name == name).cloned();
        if let Some(existing) = &replaced
            && !replace
        {
            return Err(PkiError::AlreadyIssued {
                name: name.to_string(),
                role: existing.role,
            });
        }
        if out.join(KEY_FILE).exists() {
            return Err(PkiError::BundleExists(out.to_owned()));
        }
        std::fs::create_dir_all(out).map_err(io_error(out))?;
        // A minute of slack before now: a verifier whose clock is a little
        // behind still accepts a credential issued this moment.
        let not_before = now_unix_ms().saturating_sub(60_000);
        let holder = SigningKey::from_bytes(&random_bytes()?);
        let issued = self.sign_credential(
            name,
            role,
            holder.verifying_key().to_bytes(),
            not_before,
            validity_days,
        );
        let mut params = CertificateParams::new(hosts.to_vec()).map_err(certificate_error)?;
        let mut subject = DistinguishedName::new();
        let common_name = certificate_name(name, &holder.verifying_key().to_bytes());
        subject.push(DnType::CommonName, common_name.as_str());
        subject.push(DnType::OrganizationalUnitName, role.name());
        params.distinguished_name = subject;
        params.is_ca = IsCa::ExplicitNoCa;
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        // Every holder both dials and (a router) answers TLS links.
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        validity(&mut params, not_before, validity_days);
        let authority_key = key_pair(&self.signing)?;
        let issuer = Issuer::new(authority_params()?, authority_key);
        let certificate = params
            .signed_by(&key_pair(&holder)?, &issuer)
            .map_err(certificate_error)?;
        let ca_path = self.dir.join(CA_FILE);
        let ca = std::fs::read(&ca_path).map_err(io_error(&ca_path))?;
        let key_pem = holder
            .to_pkcs8_pem(LineEnding::LF)
            .map_err(|error| PkiError::Certificate(error.to_string()))?;
        let write = |file: &str, bytes: &[u8], mode| {
            let path = out.join(file);
            write_atomically(&path, bytes, mode).map_err(written)
        };
        write(KEY_FILE, key_pem.as_bytes(), SECRET_MODE)?;
        write(CERT_FILE, certificate.pem().as_bytes(), PUBLIC_MODE)?;
        write(CREDENTIAL_FILE, &wire::encode(&issued), PUBLIC_MODE)?;
        write(CA_FILE, &ca, PUBLIC_MODE)?;
        write(
            AUTHORITY_KEY_FILE,
            hex(&self.public_key()).as_bytes(),
            PUBLIC_MODE,
        )?;
        let entry = RosterEntry {
            name: name.clone(),
            role,
            public_key: hex(&holder.verifying_key().to_bytes()),
            not_after_unix_ms: not_before + u64::from(validity_days) * DAY_MS,
            certificate_name: Some(common_name),
        };
        // The old key is withdrawn before the roster names the new one: a
        // crash between the two leaves the name with no valid key, never
        // with two.
        if let Some(old) = &replaced {
            self.withdraw(old)?;
        }
        // The bundle carries the list as the authority wrote it.
        let list_path = self.dir.join(REVOCATIONS_FILE);
        match std::fs::read(&list_path) {
            Ok(list) => write(REVOCATIONS_FILE, &list, PUBLIC_MODE)?,
            Err(error) if error.kind() == std::io::ErrorKind::NotFound => {}
            Err(error) => return Err(io_error(&list_path)(error)),
        }
        roster.retain(|existing| &existing.name != name);
        roster.push(entry.clone());
        self.write_roster(&roster)?;
        Ok(entry)
    }

    /// Withdraws `name`'s key: it comes off the roster and onto the signed
    /// revocation list (see the module docs).
    pub fn revoke(&self, name: &PrincipalName) -> Result<RevokedKey, PkiError> {
        let mut roster = self.roster()?;
        let entry = roster
            .iter()
            .find(|entry| &entry.name == name)
            .cloned()
            .ok_or_else(|| PkiError::NotIssued {
                name: name.to_string(),
            })?;
        let revoked = self.withdraw(&entry)?;
        roster.retain(|existing| &existing.name != name);
        self.write_roster(&roster)?;
        Ok(revoked)
    }

    /// The list of withdrawn keys, as checked against this authority's key
    /// (`None`: nothing withdrawn yet).
    pub fn revocations(&self) -> Result<Option<RevocationList>, PkiError> {
        let path = self.dir.join(REVOCATIONS_FILE);
        read_list(&path, &self.public_key())
            .map_err(|source| PkiError::Revocations { path, source })
    }

    pub(crate) fn sign_list(&self, list: &RevocationList) -> SignedRevocationList {
        let bytes = wire::encode(list);
        SignedRevocationList {
            authority_signature: Signature(self.signing.sign(&bytes).to_bytes()),
            list: bytes,
        }
    }

    /// Adds `entry`'s key to the signed list, with the next number.
    fn withdraw(&self, entry: &RosterEntry) -> Result<RevokedKey, PkiError> {
        let public_key =
            crate::parse_key_hex(&entry.public_key).ok_or_else(|| PkiError::BadRoster {
                path: self.dir.join(ROSTER_FILE),
                detail: format!("{}'s public key is not 64 hex digits", entry.name),
            })?;
        let mut list = self.revocations()?.unwrap_or(RevocationList {
            sequence: 0,
            issued_unix_ms: 0,
            revoked: Vec::new(),
        });
        let now = now_unix_ms();
        let revoked = RevokedKey {
            public_key,
            name: entry.name.clone(),
            revoked_unix_ms: now,
        };
        list.revoked.push(revoked.clone());
        list.sequence += 1;
        list.issued_unix_ms = now;
        write_atomically(
            &self.dir.join(REVOCATIONS_FILE),
            &wire::encode(&self.sign_list(&list)),
            PUBLIC_MODE,
        )
        .map_err(written)?;
        Ok(revoked)
    }

    fn write_roster(&self, roster: &[RosterEntry]) -> Result<(), PkiError> {
        let path = self.dir.join(ROSTER_FILE);
        let text = serde_json::to_string_pretty(roster).expect("a roster serialises");
        write_atomically(&path, format!("{text}\n").as_bytes(), PUBLIC_MODE).map_err(written)
    }
}

/// The roster of the authority in `dir` (readable without its key: the
/// router's host needs the roster, not the secret).
pub fn read_roster(dir: &Path) -> Result<Vec<RosterEntry>, PkiError> {
    let path = dir.join(ROSTER_FILE);
    let text = std::fs::read_to_string(&path).map_err(io_error(&path))?;
    serde_json::from_str(&text).map_err(|error| PkiError::BadRoster {
        path,
        detail: error.to_string(),
    })
}

#[cfg(test)]
mod tests;
