//! Talking to the registry over Zenoh: what the CLI's fleet commands, the
//! edge's deployment agent (artifact downloads) and the tests use.
//!
//! Every call is one `get` on the registry's queryable with an explicit
//! timeout; a [`RegistryResponse::Refused`] answer is an error carrying the
//! registry's reason. Artifacts travel in chunks of at most
//! [`MAX_ARTIFACT_CHUNK`], so a transfer shows progress and resumes where
//! it stopped.

use std::sync::Arc;
use std::time::Duration;
use vtp_auth::Identity;
use vtp_bus::AskError;
use vtp_proto::auth::IssuedCredential;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::keys::Keys;
use vtp_proto::registry::{
    AuditEntry, CellStatus, DeploymentRecord, DeploymentReport, FieldResults, Lineage,
    MAX_ARTIFACT_CHUNK, ModelSummary, ModelVersion, PUBLIC_KEY_LEN, PlaybackReport,
    RegistryRequest, RegistryResponse, RolloutId, RolloutStatus, RolloutStrategy,
    SignedArtifactHash, VersionInfo,
};
use vtp_proto::wire::WireError;
use vtp_proto::{ContentHash, ContentHasher};
use zenoh::Session;

/// How long one request may take (one chunk of an artifact included).
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

/// Why a request failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error(
        "no registry answered: {0}; is `vtp registry` running and reachable (--connect, --namespace)?"
    )]
    NoAnswer(vtp_bus::Silence),
    #[error("the registry refused: {0}")]
    Refused(String),
    #[error("the registry's answer does not decode: {0}")]
    Decode(#[from] WireError),
    #[error("unexpected answer from the registry: {0}")]
    Unexpected(String),
    #[error("Zenoh: {0}")]
    Zenoh(String),
    #[error("the request could not be signed (no randomness for its nonce): {0}")]
    Signing(String),
    #[error(
        "artifact {expected}: the bytes received hash to {found}; the partial copy was discarded"
    )]
    ArtifactMismatch {
        expected: ContentHash,
        found: ContentHash,
    },
    #[error("version {0} does not exist")]
    NoSuchVersion(ModelVersion),
    #[error("not trusted: {0}")]
    Untrusted(String),
}

fn unexpected(response: RegistryResponse) -> ClientError {
    ClientError::Unexpected(format!("{} instead of what was asked", response.kind()))
}

/// Most room a download takes at once for what the answer says is coming
/// (an answer could claim any size): four times a VGA model of 50
/// components with f32 components (format 4, 61 MB; 33 MB in format 5).
const MAX_RESERVE: u64 = 256 << 20;

/// The registry, reached through a session. Cheap to clone.
#[derive(Clone)]
pub struct RegistryClient {
    /// The session requests go out on.
    session: Session,
    /// Where the registry's queryable is.
    keys: Keys,
    /// Signs requests that change state; without it they go unsigned (a
    /// registry with a fleet authority refuses them).
    identity: Option<Arc<Identity>>,
}

/// Bytes asked for per artifact request when downloading: less than the
/// [`MAX_ARTIFACT_CHUNK`] a reply may carry. Sixteen cells fetching one
/// 33 MB model at once through the router, `vtp bench rollout --cells
/// 16`, six runs each: 1 MiB chunks 2.10-2.67 s to all healthy (median
/// 2.41), 4 MiB 2.48-3.07 s (median 2.65), 256 KiB 2.54-2.58 s. Smaller
/// replies interleave on the registry's one link to the router, so no
/// cell's next request waits behind another cell's 4 MiB.
pub const DOWNLOAD_CHUNK: u32 = 1 << 20;

impl RegistryClient {
    /// A client of the registry in `keys`' namespace.
    pub fn new(session: Session, keys: Keys) -> RegistryClient {
        RegistryClient {
            session,
            keys,
            identity: None,
        }
    }

    /// The same, signing what changes state as `identity`.
    pub fn with_identity(mut self, identity: Option<Arc<Identity>>) -> RegistryClient {
        self.identity = identity;
        self
    }

    /// One request, one answer; a `Refused` answer is an error.
    pub async fn request(
        &self,
        request: &RegistryRequest,
    ) -> Result<RegistryResponse, ClientError> {
        let key = self.keys.registry();
        let bytes = Identity::encode_for(
            self.identity.as_deref(),
            request,
            request.changes_state(),
            self.keys.namespace(),
        )
        .map_err(|error| ClientError::Signing(error.to_string()))?;
        match vtp_bus::ask_bytes(&self.session, &key, bytes, REQUEST_TIMEOUT).await {
            Ok(RegistryResponse::Refused(reason)) | Err(AskError::ErrorReply(reason)) => {
                Err(ClientError::Refused(reason))
            }
            Ok(response) => Ok(response),
            Err(AskError::NoAnswer(silence)) => Err(ClientError::NoAnswer(silence)),
            Err(AskError::Decode(error)) => Err(ClientError::Decode(error)),
            Err(AskError::Zenoh(error)) => Err(ClientError::Zenoh(error)),
        }
    }

    /// Sends a cell's report (signed as this client's identity: the cell's)
    /// and returns what the registry did with it, in words, once it is
    /// recorded. No answer means not recorded: send it again.
    pub async fn report(&self, report: &DeploymentReport) -> Result<String, ClientError> {
        match self
            .request(&RegistryRequest::Report(report.clone()))
            .await?
        {
            RegistryResponse::ReportRecorded(effect) => Ok(effect),
            other => Err(unexpected(other)),
        }
    }

    /// Sends how a playback ended (signed as this client's identity: the
    /// cell's) and returns what the registry did with it, in words, once
    /// it is recorded. No answer means not recorded: send it again.
    pub async fn report_playback(&self, report: &PlaybackReport) -> Result<String, ClientError> {
        match self
            .request(&RegistryRequest::PlaybackReport(report.clone()))
            .await?
        {
            RegistryResponse::ReportRecorded(effect) => Ok(effect),
            other => Err(unexpected(other)),
        }
    }

    /// Every version's playbacks of `model`, per cell.
    pub async fn field_results(&self, model: &ModelName) -> Result<Vec<FieldResults>, ClientError> {
        match self
            .request(&RegistryRequest::FieldResults(model.clone()))
            .await?
        {
            RegistryResponse::FieldResults(results) => Ok(results),
            other => Err(unexpected(other)),
        }
    }

    /// The newest `limit` playbacks, of `cell` or of every cell, newest
    /// first.
    pub async fn playbacks(
        &self,
        cell: Option<&CellId>,
        limit: u32,
    ) -> Result<Vec<PlaybackReport>, ClientError> {
        let request = RegistryRequest::Playbacks {
            cell: cell.cloned(),
            limit,
        };
        match self.request(&request).await? {
            RegistryResponse::Playbacks(playbacks) => Ok(playbacks),
            other => Err(unexpected(other)),
        }
    }

    /// Every model, by name.
    pub async fn models(&self) -> Result<Vec<ModelSummary>, ClientError> {
        match self.request(&RegistryRequest::Models).await? {
            RegistryResponse::Models(models) => Ok(models),
            other => Err(unexpected(other)),
        }
    }

    /// Every version of `name`, oldest first.
    pub async fn versions(&self, name: &ModelName) -> Result<Vec<VersionInfo>, ClientError> {
        match self
            .request(&RegistryRequest::Versions(name.clone()))
            .await?
        {
            RegistryResponse::Versions(versions) => Ok(versions),
            other => Err(unexpected(other)),
        }
    }

    /// One version.
    pub async fn version(&self, model: &ModelVersion) -> Result<VersionInfo, ClientError> {
        self.versions(&model.name)
            .await?
            .into_iter()
            .find(|info| &info.model == model)
            .ok_or_else(|| ClientError::NoSuchVersion(model.clone()))
    }

    /// Every cell the registry has seen.
    pub async fn cells(&self) -> Result<Vec<CellStatus>, ClientError> {
        match self.request(&RegistryRequest::Cells).await? {
            RegistryResponse::Cells(cells) => Ok(cells),
            other => Err(unexpected(other)),
        }
    }

    /// Deployments, oldest first, of `cell` or every cell; with
    /// `at_unix_ms`, what ran at that moment (one record per cell at most).
    pub async fn history(
        &self,
        cell: Option<&CellId>,
        at_unix_ms: Option<u64>,
    ) -> Result<Vec<DeploymentRecord>, ClientError> {
        match self
            .request(&RegistryRequest::History {
                cell: cell.cloned(),
                at_unix_ms,
            })
            .await?
        {
            RegistryResponse::History(records) => Ok(records),
            other => Err(unexpected(other)),
        }
    }

    /// Audit entries after `after`, oldest first, at most `limit`.
    pub async fn audit(&self, after: u64, limit: u32) -> Result<Vec<AuditEntry>, ClientError> {
        match self
            .request(&RegistryRequest::Audit { after, limit })
            .await?
        {
            RegistryResponse::Audit(entries) => Ok(entries),
            other => Err(unexpected(other)),
        }
    }

    /// One rollout and its cells.
    pub async fn rollout(&self, id: RolloutId) -> Result<RolloutStatus, ClientError> {
        match self.request(&RegistryRequest::Rollout(id)).await? {
            RegistryResponse::Rollout(status) => Ok(*status),
            other => Err(unexpected(other)),
        }
    }

    /// Rollouts, newest first; only those holding cells if `active_only`.
    pub async fn rollouts(&self, active_only: bool) -> Result<Vec<RolloutStatus>, ClientError> {
        match self
            .request(&RegistryRequest::Rollouts { active_only })
            .await?
        {
            RegistryResponse::Rollouts(rollouts) => Ok(rollouts),
            other => Err(unexpected(other)),
        }
    }

    fn started(response: RegistryResponse) -> Result<RolloutId, ClientError> {
        match response {
            RegistryResponse::Started(id) => Ok(id),
            other => Err(unexpected(other)),
        }
    }

    /// Starts a rollout of `target` to `cells`; the registry sends the
    /// first orders before it answers.
    pub async fn start_rollout(
        &self,
        target: &ModelVersion,
        cells: &[CellId],
        strategy: &RolloutStrategy,
        requested_by: &str,
    ) -> Result<RolloutId, ClientError> {
        Self::started(
            self.request(&RegistryRequest::StartRollout {
                target: target.clone(),
                cells: cells.to_vec(),
                strategy: strategy.clone(),
                requested_by: requested_by.into(),
            })
            .await?,
        )
    }

    /// Puts `cell` back on `to`, or on the version before its current one.
    pub async fn rollback_cell(
        &self,
        cell: &CellId,
        to: Option<&ModelVersion>,
        requested_by: &str,
    ) -> Result<RolloutId, ClientError> {
        Self::started(
            self.request(&RegistryRequest::RollbackCell {
                cell: cell.clone(),
                to: to.cloned(),
                requested_by: requested_by.into(),
            })
            .await?,
        )
    }

    /// Puts every cell of the succeeded rollout `rollout` back on what it
    /// ran before.
    pub async fn rollback_rollout(
        &self,
        rollout: RolloutId,
        requested_by: &str,
    ) -> Result<RolloutId, ClientError> {
        Self::started(
            self.request(&RegistryRequest::RollbackRollout {
                rollout,
                requested_by: requested_by.into(),
            })
            .await?,
        )
    }

    /// The registry's fleet credential, checked against the fleet
    /// authority `authority` (pinned in the caller's own bundle): the key
    /// a registry signs with, vouched for as a registry's. Whoever answers
    /// without the registry's credential is not the registry.
    pub async fn verified_registry_key(
        &self,
        authority: &[u8; PUBLIC_KEY_LEN],
        revocations: &vtp_auth::Revocations,
    ) -> Result<[u8; PUBLIC_KEY_LEN], ClientError> {
        Ok(self
            .verified_registry_credential(authority, revocations)
            .await?
            .1)
    }

    /// [`Self::verified_registry_key`] with the credential it was read
    /// from, which a cell keeps so that it can check the registry's orders
    /// again after a restart while the registry is out of reach.
    pub async fn verified_registry_credential(
        &self,
        authority: &[u8; PUBLIC_KEY_LEN],
        revocations: &vtp_auth::Revocations,
    ) -> Result<(IssuedCredential, [u8; PUBLIC_KEY_LEN]), ClientError> {
        let issued = match self.request(&RegistryRequest::Credential).await? {
            RegistryResponse::Credential(issued) => issued,
            other => return Err(unexpected(other)),
        };
        let key =
            registry_key_from_credential(authority, &issued, vtp_auth::now_unix_ms(), revocations)
                .map_err(ClientError::Untrusted)?;
        Ok((issued, key))
    }

    /// The registry's ed25519 public key. Pin it at an edge's installation
    /// after comparing it out of band (what `vtp registry` prints): a key
    /// learnt over the network proves nothing by itself.
    pub async fn public_key(&self) -> Result<[u8; PUBLIC_KEY_LEN], ClientError> {
        match self.request(&RegistryRequest::PublicKey).await? {
            RegistryResponse::PublicKey(key) => Ok(key),
            other => Err(unexpected(other)),
        }
    }

    /// The registry's signature over an artifact's hash and size.
    pub async fn artifact_signature(
        &self,
        hash: &ContentHash,
    ) -> Result<SignedArtifactHash, ClientError> {
        match self
            .request(&RegistryRequest::ArtifactSignature(*hash))
            .await?
        {
            RegistryResponse::ArtifactSignature(signed) => Ok(signed),
            other => Err(unexpected(other)),
        }
    }

    /// Fetches artifact `hash` into `into`, continuing after the bytes it
    /// already holds (keep `into` after an error and call again to resume);
    /// `on_chunk(done, total)` after each chunk. At the end the whole is
    /// checked against `hash`: on a mismatch `into` is cleared and the
    /// error says so. The caller still checks the bytes against its signed
    /// order (`trust::verify_artifact_bytes`).
    pub async fn download_artifact(
        &self,
        hash: &ContentHash,
        into: &mut Vec<u8>,
        mut on_chunk: impl FnMut(u64, u64),
    ) -> Result<(), ClientError> {
        // Hashed as it arrives (while the next chunk is on its way), not
        // read again at the end.
        let mut hasher = ContentHasher::default();
        hasher.update(into);
        loop {
            let response = self
                .request(&RegistryRequest::Artifact {
                    hash: *hash,
                    offset: into.len() as u64,
                    max_bytes: DOWNLOAD_CHUNK,
                })
                .await?;
            let RegistryResponse::ArtifactChunk {
                offset,
                total,
                bytes,
                ..
            } = response
            else {
                return Err(unexpected(response));
            };
            if offset != into.len() as u64 || (bytes.is_empty() && offset < total) {
                return Err(ClientError::Unexpected(format!(
                    "artifact chunk at {offset} of {total} with {} bytes, {} held",
                    bytes.len(),
                    into.len()
                )));
            }
            hasher.update(&bytes);
            // The whole artifact's room at once, not doubling by chunks
            // (each doubling copied what was held and faulted in new pages).
            into.reserve(total.saturating_sub(into.len() as u64).min(MAX_RESERVE) as usize);
            into.extend_from_slice(&bytes);
            on_chunk(into.len() as u64, total);
            if into.len() as u64 >= total {
                break;
            }
        }
        let found = hasher.finish();
        if found != *hash {
            into.clear();
            return Err(ClientError::ArtifactMismatch {
                expected: *hash,
                found,
            });
        }
        Ok(())
    }

    /// Sends `artifact` to the registry in chunks, from where the registry
    /// says it is (nothing, if it holds the bytes already); returns its
    /// hash once stored.
    pub async fn upload_artifact(
        &self,
        artifact: &[u8],
        mut on_chunk: impl FnMut(u64, u64),
    ) -> Result<ContentHash, ClientError> {
        let hash = ContentHash::of(artifact);
        let total = artifact.len() as u64;
        let mut offset = 0u64;
        loop {
            let end = (offset + u64::from(MAX_ARTIFACT_CHUNK)).min(total);
            let response = self
                .request(&RegistryRequest::UploadArtifact {
                    hash,
                    total,
                    offset,
                    bytes: artifact[offset as usize..end as usize].to_vec(),
                })
                .await?;
            let RegistryResponse::Uploaded { received, .. } = response else {
                return Err(unexpected(response));
            };
            if received > total {
                return Err(ClientError::Unexpected(format!(
                    "the registry holds {received} bytes of a {total}-byte artifact"
                )));
            }
            on_chunk(received, total);
            if received == total {
                return Ok(hash);
            }
            offset = received;
        }
    }

    /// Uploads `artifact` and registers it as the next version of `name`.
    pub async fn register(
        &self,
        name: &ModelName,
        task: &TaskId,
        artifact: &[u8],
        lineage: &Lineage,
        created_by: &str,
        on_chunk: impl FnMut(u64, u64),
    ) -> Result<VersionInfo, ClientError> {
        let hash = self.upload_artifact(artifact, on_chunk).await?;
        match self
            .request(&RegistryRequest::Register {
                name: name.clone(),
                task: task.clone(),
                artifact: hash,
                lineage: Box::new(lineage.clone()),
                created_by: created_by.into(),
            })
            .await?
        {
            RegistryResponse::Registered(info) => Ok(*info),
            other => Err(unexpected(other)),
        }
    }
}

/// The key a registry signs with, read from its credential `issued` if the
/// fleet authority `authority` signed it, it is valid at `now_unix_ms`, it
/// is a registry's and it is not on the list `revocations` holds;
/// otherwise why not, in words.
pub fn registry_key_from_credential(
    authority: &[u8; PUBLIC_KEY_LEN],
    issued: &IssuedCredential,
    now_unix_ms: u64,
    revocations: &vtp_auth::Revocations,
) -> Result<[u8; PUBLIC_KEY_LEN], String> {
    let authority = ed25519_dalek::VerifyingKey::from_bytes(authority)
        .map_err(|_| "the pinned fleet authority key is not a valid key".to_string())?;
    let credential = vtp_auth::verify::verify_credential(
        &authority,
        &issued.credential,
        &issued.authority_signature,
        now_unix_ms,
    )
    .map_err(|error| format!("the registry's credential: {error}"))?;
    if credential.role != vtp_proto::auth::Role::Registry {
        return Err(format!(
            "what answered on the registry's key holds {}'s credential, a {}: not a registry",
            credential.name, credential.role
        ));
    }
    if revocations.lookup(&credential.public_key).is_some() {
        return Err(format!(
            "the registry's credential ({}) is for a key the fleet authority revoked: whatever answers with it is not the fleet's registry",
            credential.name
        ));
    }
    Ok(credential.public_key)
}
