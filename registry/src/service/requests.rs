//! The registry's request server: each query on the registry key admitted
//! through the gate (signature, role, replay), the signer named in what it
//! records, and answered; artifact chunks served beside it, bounded.

use super::*;

/// What the request server works with.
pub(super) struct Serving {
    /// The registry.
    pub(super) registry: Registry,
    /// Orders and version notices go out on it.
    pub(super) session: Session,
    /// Where orders and notices go.
    pub(super) keys: Keys,
    /// Counters.
    pub(super) stats: Arc<ServiceStats>,
    /// Uploads under way, staged on disk (shared with [`sweep_uploads`]).
    pub(super) uploads: Arc<Mutex<Uploads>>,
    /// Which refused upload chunks are logged (one line per kind per
    /// [`vtp_bus::REFUSAL_LOG_INTERVAL`]).
    pub(super) upload_refusals: RateLimitedLog<&'static str>,
    /// Who may ask what (signatures, roles, replays).
    pub(super) gate: Gate,
    /// The registry's credential, handed to whoever checks its signatures.
    pub(super) credential: Option<vtp_proto::auth::IssuedCredential>,
}

/// The state change a request asks for, if any (reads have none).
fn action_of(request: &RegistryRequest) -> Option<Action<'static>> {
    match request {
        RegistryRequest::StartRollout { .. } => Some(Action::StartRollout),
        RegistryRequest::RollbackCell { .. } | RegistryRequest::RollbackRollout { .. } => {
            Some(Action::Rollback)
        }
        RegistryRequest::UploadArtifact { .. } => Some(Action::UploadArtifact),
        RegistryRequest::Register { .. } => Some(Action::RegisterModel),
        _ => None,
    }
}

/// Puts the verified signer's name where the request claims one, so the
/// audit history names the key's holder, never what the sender wrote. The
/// trainer registers on behalf of the operator who submitted the job (it
/// checked that signature): both names are kept.
fn name_the_signer(request: &mut RegistryRequest, signer: &Credential) {
    match request {
        RegistryRequest::StartRollout { requested_by, .. }
        | RegistryRequest::RollbackCell { requested_by, .. }
        | RegistryRequest::RollbackRollout { requested_by, .. } => {
            *requested_by = signer.name.to_string();
        }
        RegistryRequest::Register { created_by, .. } => {
            *created_by = if signer.role == Role::Trainer && !created_by.is_empty() {
                format!("{created_by} via {}", signer.name)
            } else {
                signer.name.to_string()
            };
        }
        _ => {}
    }
}

pub(super) async fn serve_requests(
    mut serving: Serving,
    queryable: vtp_bus::serve::Requests,
    errors: Arc<DecodeErrors>,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    const WHAT: &str = "registry request";
    let chunk_readers = Arc::new(tokio::sync::Semaphore::new(MAX_CHUNK_TRANSFERS));
    let mut chunk_tasks = JoinSet::new();
    while let Some(Request { query, admitted }) =
        vtp_bus::serve::next_request::<RegistryRequest>(&queryable, &mut serving.gate, &shutdown)
            .await
    {
        let response = match admitted {
            // Artifact chunks are read-only and large: served by their own
            // tasks, so one slow cell's transfer does not hold up every
            // other cell's, nor the fleet manager's commands.
            Ok(Admitted {
                message:
                    RegistryRequest::Artifact {
                        hash,
                        offset,
                        max_bytes,
                    },
                ..
            }) => {
                let permit = chunk_readers
                    .clone()
                    .acquire_owned()
                    .await
                    .expect("the chunk semaphore is never closed");
                let registry = serving.registry.clone();
                chunk_tasks.spawn(async move {
                    let response = match registry.artifact_chunk(&hash, offset, max_bytes).await {
                        Ok(chunk) => RegistryResponse::ArtifactChunk {
                            hash,
                            offset: chunk.offset,
                            total: chunk.total,
                            bytes: chunk.bytes,
                        },
                        Err(error) => RegistryResponse::Refused(error.to_string()),
                    };
                    vtp_bus::serve::reply(&query, &response, WHAT).await;
                    drop(permit);
                });
                // Reap finished transfers so the set stays small.
                while chunk_tasks.try_join_next().is_some() {}
                continue;
            }
            Ok(admitted) => {
                let key = query.key_expr().as_str().to_owned();
                match serving.answer(admitted, &key, &errors).await {
                    Some(response) => response,
                    None => continue,
                }
            }
            Err(refusal) => {
                if !matches!(refusal, Refusal::Malformed(_)) {
                    serving
                        .stats
                        .requests_refused
                        .fetch_add(1, Ordering::Relaxed);
                }
                RegistryResponse::Refused(vtp_bus::serve::refusal_reply(
                    &errors,
                    WHAT,
                    query.key_expr().as_str(),
                    &refusal,
                ))
            }
        };
        // Replies travel with the query's congestion control; our client
        // asks for Block.
        vtp_bus::serve::reply(&query, &response, WHAT).await;
    }
    Ok(())
}

impl Serving {
    /// The answer to an admitted request; `None` for a report the registry
    /// could not record (the query goes unanswered, so the cell keeps the
    /// report and sends it again: a refusal would make it give up).
    async fn answer(
        &mut self,
        admitted: Admitted<RegistryRequest>,
        key: &str,
        errors: &DecodeErrors,
    ) -> Option<RegistryResponse> {
        let Admitted {
            message: mut request,
            signer,
        } = admitted;
        let reporting_cell = match &request {
            RegistryRequest::Report(report) => Some(&report.cell),
            RegistryRequest::PlaybackReport(report) => Some(&report.cell),
            _ => None,
        };
        if let Some(cell) = reporting_cell
            && let Err(refusal) = self
                .gate
                .authorize(signer.as_ref(), Action::ReportDeployment(cell))
        {
            self.stats.reports_refused.fetch_add(1, Ordering::Relaxed);
            errors.record_refusal("deployment report", key, &refusal);
            return Some(RegistryResponse::Refused(refusal.to_string()));
        }
        if let Some(action) = action_of(&request)
            && let Err(refusal) = self.gate.authorize(signer.as_ref(), action)
        {
            self.stats.requests_refused.fetch_add(1, Ordering::Relaxed);
            errors.record_refusal("registry request", key, &refusal);
            return Some(RegistryResponse::Refused(refusal.to_string()));
        }
        if let Some(signer) = &signer {
            name_the_signer(&mut request, signer);
        }
        let uploader = signer
            .as_ref()
            .map_or(UNAUTHENTICATED_UPLOADER, |signer| signer.name.as_str())
            .to_owned();
        let report = matches!(
            request,
            RegistryRequest::Report(_) | RegistryRequest::PlaybackReport(_)
        );
        match self.try_answer(request, &uploader).await {
            Ok(response) => Some(response),
            Err(error) if report => {
                tracing::warn!(%error, "recording a report: left unanswered, the cell sends it again");
                None
            }
            Err(error) => Some(RegistryResponse::Refused(error.to_string())),
        }
    }

    /// The orders of a just-started rollout, sent before the answer.
    async fn started(
        &self,
        rollout: vtp_proto::registry::RolloutId,
    ) -> Result<RegistryResponse, RegistryError> {
        let orders = self.registry.next_orders(rollout).await?;
        publish_orders(&self.session, &self.keys, &self.stats, &orders).await;
        Ok(RegistryResponse::Started(rollout))
    }

    async fn try_answer(
        &mut self,
        request: RegistryRequest,
        uploader: &str,
    ) -> Result<RegistryResponse, RegistryError> {
        let registry = &self.registry;
        Ok(match request {
            RegistryRequest::Models => RegistryResponse::Models(registry.models().await?),
            RegistryRequest::Versions(name) => {
                RegistryResponse::Versions(registry.versions(&name).await?)
            }
            RegistryRequest::Cells => RegistryResponse::Cells(registry.cells().await?),
            RegistryRequest::History { cell, at_unix_ms } => {
                RegistryResponse::History(registry.history(cell.as_ref(), at_unix_ms).await?)
            }
            RegistryRequest::Audit { after, limit } => RegistryResponse::Audit(
                registry
                    .audit_entries(after, limit.min(MAX_AUDIT_PAGE))
                    .await?,
            ),
            RegistryRequest::Rollout(id) => {
                RegistryResponse::Rollout(Box::new(registry.rollout(id).await?))
            }
            RegistryRequest::Rollouts { active_only } => {
                RegistryResponse::Rollouts(registry.rollouts(active_only).await?)
            }
            RegistryRequest::StartRollout {
                target,
                cells,
                strategy,
                requested_by,
            } => {
                let rollout = registry
                    .start_rollout(&target, &cells, &strategy, &requested_by)
                    .await?;
                self.started(rollout).await?
            }
            RegistryRequest::RollbackCell {
                cell,
                to,
                requested_by,
            } => {
                let rollout = registry
                    .rollback_cell(&cell, to.as_ref(), &requested_by)
                    .await?;
                self.started(rollout).await?
            }
            RegistryRequest::RollbackRollout {
                rollout,
                requested_by,
            } => {
                let rollout = registry.rollback_rollout(rollout, &requested_by).await?;
                self.started(rollout).await?
            }
            RegistryRequest::Report(report) => {
                let effect = reports::report_received(
                    registry,
                    &self.session,
                    &self.keys,
                    &self.stats,
                    &report,
                )
                .await?;
                RegistryResponse::ReportRecorded(effect.to_string())
            }
            RegistryRequest::PlaybackReport(report) => {
                let (recorded, moved) = registry.record_playback(&report).await?;
                let mut effect = recorded.to_string();
                if let Some(rollout) = moved {
                    // The canary's field results released the other cells
                    // or rolled it back: sign what became due.
                    let orders = registry.next_orders(rollout).await?;
                    publish_orders(&self.session, &self.keys, &self.stats, &orders)
                        .await;
                    effect = format!("{effect}; it moved {rollout}");
                }
                RegistryResponse::ReportRecorded(effect)
            }
            RegistryRequest::FieldResults(name) => {
                RegistryResponse::FieldResults(registry.field_results(&name).await?)
            }
            RegistryRequest::Playbacks { cell, limit } => {
                RegistryResponse::Playbacks(registry.playbacks(cell.as_ref(), limit).await?)
            }
            RegistryRequest::PublicKey => RegistryResponse::PublicKey(registry.public_key()),
            RegistryRequest::Artifact {
                hash,
                offset,
                max_bytes,
            } => {
                let chunk = registry.artifact_chunk(&hash, offset, max_bytes).await?;
                RegistryResponse::ArtifactChunk {
                    hash,
                    offset: chunk.offset,
                    total: chunk.total,
                    bytes: chunk.bytes,
                }
            }
            RegistryRequest::UploadArtifact {
                hash,
                total,
                offset,
                bytes,
            } => self.upload(uploader, hash, total, offset, bytes).await?,
            RegistryRequest::Register {
                name,
                task,
                artifact,
                lineage,
                created_by,
            } => {
                let bytes = registry.read_artifact(&artifact).await?;
                let version = registry
                    .register_version(&name, &task, &bytes, &lineage, &created_by)
                    .await?;
                tracing::info!(%version, by = %created_by, "version registered");
                let info = registry.version(&version).await?;
                self.announce(&info).await;
                RegistryResponse::Registered(Box::new(info))
            }
            RegistryRequest::ArtifactSignature(hash) => {
                RegistryResponse::ArtifactSignature(registry.signed_artifact_hash(&hash).await?)
            }
            RegistryRequest::Credential => match &self.credential {
                Some(credential) => RegistryResponse::Credential(credential.clone()),
                None => RegistryResponse::Refused(
                    "this registry runs without a fleet identity (--identity): its signatures can be checked only against the key it prints".into(),
                ),
            },
        })
    }

    /// Tells whoever listens on `NS/registry/versions` that `info` exists.
    /// A notice that does not go out is only logged: the version is in the
    /// database, and a subscriber catches up with `Versions`.
    async fn announce(&self, info: &VersionInfo) {
        match self
            .session
            .put(
                self.keys.registry_versions(),
                payload(&VersionRegistered::from(info)),
            )
            .congestion_control(CongestionControl::Block)
            .await
        {
            Ok(()) => {
                self.stats
                    .versions_announced
                    .fetch_add(1, Ordering::Relaxed);
            }
            Err(error) => tracing::warn!(version = %info.model, %error, "announcing a version"),
        }
    }

    /// One chunk of `identity`'s upload (see
    /// [`RegistryRequest::UploadArtifact`]). The chunk is appended to the
    /// upload's staging file; the only artifact-sized memory is at
    /// completion (see below).
    async fn upload(
        &mut self,
        identity: &str,
        hash: ContentHash,
        total: u64,
        offset: u64,
        bytes: Vec<u8>,
    ) -> Result<RegistryResponse, RegistryError> {
        let held = |received: u64| Ok(RegistryResponse::Uploaded { hash, received });
        // Stored already: nothing to receive (a total past the limit is
        // refused below, stored or not, as before).
        if total <= MAX_UPLOAD_BYTES && self.registry.signed_artifact_hash(&hash).await.is_ok() {
            lock_uploads(&self.uploads).forget(identity, &hash);
            return held(total);
        }
        let uploads = self.uploads.clone();
        let uploader = identity.to_owned();
        // Appending (and, at the end, syncing) blocks.
        let progress = tokio::task::spawn_blocking(move || {
            lock_uploads(&uploads).chunk(&uploader, hash, total, offset, &bytes, Instant::now())
        })
        .await
        .map_err(|error| RegistryError::Io {
            path: crate::uploads::UPLOADS_DIR.into(),
            source: std::io::Error::other(error),
        })?;
        let staged = match progress {
            Ok(Progress::Held(received)) => return held(received),
            Ok(Progress::Complete(staged)) => staged,
            Err(error) => {
                if let Some(left_out) = self.upload_refusals.admit(error.kind(), Instant::now()) {
                    tracing::warn!(
                        artifact = %hash,
                        uploader = identity,
                        %error,
                        left_out,
                        "upload chunk refused"
                    );
                }
                return Ok(RegistryResponse::Refused(error.to_string()));
            }
        };
        // Decoding needs the whole artifact in memory: reading the staged
        // file once here is the peak of an upload, one artifact (at most
        // MAX_UPLOAD_BYTES) plus the model decoded from it, freed before
        // the file is moved into the store. Completions happen one at a
        // time (this loop answers one request after another).
        let path = staged.path().to_owned();
        let decoded = tokio::task::spawn_blocking(move || {
            std::fs::read(&path)
                .map_err(crate::store::io_error(&path))
                .map(|bytes| Model::decode(&bytes).map(drop))
        })
        .await
        .map_err(|error| RegistryError::Io {
            path: crate::uploads::UPLOADS_DIR.into(),
            source: std::io::Error::other(error),
        })??;
        // Not a model: refused, and the staged file goes with `staged`.
        decoded.map_err(RegistryError::NotAModel)?;
        self.registry.put_staged_artifact(staged).await?;
        held(total)
    }
}
