//! The cell's own copy of what it was told to run: a state file
//! ([`CellDeployment`]: active and last-known-good orders, replay guard)
//! and content-addressed model files beside it, and the [`ModelSlot`]
//! playback takes its model from.
//!
//! Every file is written whole or not at all (temporary file, fsync,
//! rename, fsync of the directory), so a killed process or a full disk
//! leaves the previous state readable. The state file is the commit point
//! of an activation: a model file is written before the state names it.

use super::DeployError;
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use vtp_proto::deployment::{CellDeployment, InstalledModel};
use vtp_proto::ids::CellId;
use vtp_proto::registry::{DeploymentOrder, ModelVersion, PUBLIC_KEY_LEN, RolloutId};
use vtp_proto::wire;
use vtp_proto::{ContentHash, Model};
use vtp_registry::trust::{self, verify_artifact_bytes, verify_installed_order};

/// Name of the state file inside the deployment directory.
pub const STATE_FILE: &str = "deployed";
/// Directory of the model files inside the deployment directory.
pub const MODELS_DIR: &str = "models";

/// A model this cell may play: signed for it, its bytes checked, decoded.
#[derive(Debug)]
pub struct DeployedModel {
    /// Which version it is.
    pub version: ModelVersion,
    /// blake3 of its artifact.
    pub hash: ContentHash,
    /// The rollout that put it here.
    pub rollout: RolloutId,
    /// When the cell switched to it (ms since the Unix epoch).
    pub activated_unix_ms: u64,
    /// The decoded artifact; shared, so renaming a version (the same bytes
    /// ordered again) copies nothing.
    pub model: Arc<Model>,
}

/// The deployment directory: state file plus model files.
pub struct InstalledModels {
    /// Where it lives.
    dir: PathBuf,
    /// This cell, which every kept order must name.
    cell: CellId,
    /// The pinned registry key every kept order must verify with.
    registry_key: [u8; PUBLIC_KEY_LEN],
    /// The state as last written.
    state: CellDeployment,
}

/// What [`InstalledModels::open`] found usable.
pub struct Opened {
    /// The directory.
    pub installed: InstalledModels,
    /// The model to play: the active one, or the previous one when the
    /// active one no longer verifies; `None` on a fresh cell.
    pub model: Option<DeployedModel>,
    /// Why an installed model was passed over (empty when none was).
    pub warnings: Vec<String>,
}

impl InstalledModels {
    /// Opens (creating if needed) `dir` and re-checks, offline, what it
    /// names: the order's signature and cell, the file's size and hash.
    /// A state file that does not decode is an error (with what to do);
    /// it is never overwritten.
    pub fn open(
        dir: &Path,
        cell: &CellId,
        registry_key: &[u8; PUBLIC_KEY_LEN],
    ) -> Result<Opened, DeployError> {
        let models = dir.join(MODELS_DIR);
        fs::create_dir_all(&models).map_err(|source| DeployError::io(&models, source))?;
        let state_path = dir.join(STATE_FILE);
        let state = match fs::read(&state_path) {
            Ok(bytes) => wire::decode::<CellDeployment>(&bytes).map_err(|source| {
                DeployError::DamagedState {
                    path: state_path.clone(),
                    source,
                }
            })?,
            Err(error) if error.kind() == std::io::ErrorKind::NotFound => CellDeployment::default(),
            Err(source) => return Err(DeployError::io(&state_path, source)),
        };
        let mut installed = InstalledModels {
            dir: dir.to_owned(),
            cell: cell.clone(),
            registry_key: *registry_key,
            state,
        };
        let mut warnings = Vec::new();
        let mut model = None;
        for (which, entry) in [
            ("active", installed.state.active.clone()),
            ("last-known-good", installed.state.previous.clone()),
        ] {
            let Some(entry) = entry else { continue };
            match installed.load(&entry) {
                Ok(loaded) => {
                    model = Some(loaded);
                    break;
                }
                Err(why) => warnings.push(format!("the {which} model is not usable: {why}")),
            }
        }
        // Playing the last-known-good because the active one is broken
        // makes it the active one.
        if let (Some(loaded), Some(active)) = (&model, &installed.state.active)
            && installed.order_of(active).map(|o| o.artifact_hash).ok() != Some(loaded.hash)
        {
            installed.state.active = installed.state.previous.take();
            installed.save()?;
        }
        Ok(Opened {
            installed,
            model,
            warnings,
        })
    }

    /// The persisted state.
    pub fn state(&self) -> &CellDeployment {
        &self.state
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn order_of(&self, entry: &InstalledModel) -> Result<DeploymentOrder, String> {
        verify_installed_order(&self.registry_key, &entry.order, &self.cell)
            .map_err(|refusal| refusal.to_string())
    }

    /// Loads an installed model after checking its order and bytes again.
    fn load(&self, entry: &InstalledModel) -> Result<DeployedModel, String> {
        let order = self.order_of(entry)?;
        let bytes = self
            .cached_bytes(&order)
            .ok_or_else(|| format!("its file {} is missing or damaged", order.artifact_hash))?;
        let model = Model::decode(&bytes).map_err(|error| error.to_string())?;
        Ok(DeployedModel {
            version: order.model,
            hash: order.artifact_hash,
            rollout: order.rollout,
            activated_unix_ms: entry.activated_unix_ms,
            model: Arc::new(model),
        })
    }

    /// Where the model file of `hash` lives.
    pub fn model_path(&self, hash: &ContentHash) -> PathBuf {
        self.dir.join(MODELS_DIR).join(format!("{hash}.vtpm"))
    }

    /// The artifact `order` names, if a file of it is here and its size
    /// and hash are the signed ones.
    pub fn cached_bytes(&self, order: &DeploymentOrder) -> Option<Vec<u8>> {
        let bytes = fs::read(self.model_path(&order.artifact_hash)).ok()?;
        verify_artifact_bytes(order, &bytes).ok()?;
        Some(bytes)
    }

    /// Writes a verified artifact's file (whole or not at all).
    pub fn store_model(&self, hash: &ContentHash, bytes: &[u8]) -> Result<(), DeployError> {
        write_atomically(&self.model_path(hash), bytes)
    }

    /// Remembers the replay guard's state.
    pub fn set_replay_guard(&mut self, guard: &trust::ReplayGuard) -> Result<(), DeployError> {
        self.state.replay_guard = guard.state().clone();
        self.save()
    }

    /// Makes `order` the active model, the active one last-known-good (or
    /// only renames the active entry when the bytes are the same), and
    /// writes the state: the commit point of an activation.
    pub fn activate(
        &mut self,
        order: &vtp_proto::registry::SignedOrder,
        hash: &ContentHash,
        at_unix_ms: u64,
    ) -> Result<(), DeployError> {
        let entry = InstalledModel {
            order: order.clone(),
            activated_unix_ms: at_unix_ms,
        };
        let same_bytes = self
            .state
            .active
            .as_ref()
            .and_then(|active| self.order_of(active).ok())
            .is_some_and(|active| active.artifact_hash == *hash);
        if !same_bytes {
            self.state.previous = self.state.active.take();
        }
        self.state.active = Some(entry);
        self.save()
    }

    /// Removes model files neither the active nor the last-known-good
    /// entry names. Failing to remove one is not an error (it is retried
    /// at the next activation).
    pub fn prune(&self) {
        let keep: Vec<PathBuf> = [&self.state.active, &self.state.previous]
            .into_iter()
            .flatten()
            .filter_map(|entry| self.order_of(entry).ok())
            .map(|order| self.model_path(&order.artifact_hash))
            .collect();
        let Ok(files) = fs::read_dir(self.dir.join(MODELS_DIR)) else {
            return;
        };
        for file in files.flatten() {
            let path = file.path();
            if !keep.contains(&path) {
                let _ = fs::remove_file(&path);
            }
        }
    }

    fn save(&self) -> Result<(), DeployError> {
        write_atomically(&self.dir.join(STATE_FILE), &wire::encode(&self.state))
    }
}

/// Temporary file, fsync, rename, fsync of the directory.
pub(super) fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), DeployError> {
    let temporary = path.with_extension("partial");
    let write = || -> std::io::Result<()> {
        let mut file = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(&temporary)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        fs::rename(&temporary, path)?;
        if let Some(parent) = path.parent() {
            File::open(parent)?.sync_all()?;
        }
        Ok(())
    };
    write().map_err(|source| {
        let _ = fs::remove_file(&temporary);
        DeployError::io(path, source)
    })
}

/// The model playback uses, switched only between playbacks.
#[derive(Default)]
pub struct ModelSlot {
    /// Current model and who is using it.
    state: Mutex<SlotState>,
    /// Signalled when a playback ends or a switch completes.
    changed: Condvar,
}

#[derive(Default)]
struct SlotState {
    /// What the next playback gets.
    current: Option<Arc<DeployedModel>>,
    /// Playbacks running now.
    playing: u32,
    /// A switch waits for the running playbacks: new ones wait for it, so
    /// back-to-back playbacks cannot hold an activation off forever.
    switching: bool,
}

/// One playback's hold on its model: the slot does not switch while any
/// lease lives.
pub struct PlaybackLease {
    /// The slot to release.
    slot: Arc<ModelSlot>,
    /// The model this playback runs, for its whole duration.
    pub model: Arc<DeployedModel>,
}

impl Drop for PlaybackLease {
    fn drop(&mut self) {
        let mut state = self.slot.lock();
        state.playing -= 1;
        self.slot.changed.notify_all();
    }
}

impl ModelSlot {
    /// A slot holding `model`.
    pub fn new(model: Option<DeployedModel>) -> Arc<ModelSlot> {
        Arc::new(ModelSlot {
            state: Mutex::new(SlotState {
                current: model.map(Arc::new),
                ..SlotState::default()
            }),
            changed: Condvar::new(),
        })
    }

    fn lock(&self) -> MutexGuard<'_, SlotState> {
        // A panic while holding this lock leaves plain data behind.
        self.state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// What the next playback would get.
    pub fn current(&self) -> Option<Arc<DeployedModel>> {
        self.lock().current.clone()
    }

    /// Takes the current model for one playback (waiting out a switch in
    /// progress, which takes milliseconds); `None` when nothing is
    /// deployed.
    pub fn begin_playback(self: &Arc<Self>) -> Option<PlaybackLease> {
        let mut state = self.lock();
        while state.switching {
            state = self
                .changed
                .wait(state)
                .unwrap_or_else(|poisoned| poisoned.into_inner());
        }
        let model = state.current.clone()?;
        state.playing += 1;
        Some(PlaybackLease {
            slot: self.clone(),
            model,
        })
    }

    /// Whether a switch is waiting for running playbacks to end.
    pub fn is_switch_waiting(&self) -> bool {
        let state = self.lock();
        state.switching && state.playing > 0
    }

    /// Whether a playback holds the slot now.
    pub fn is_playing(&self) -> bool {
        self.lock().playing > 0
    }

    /// Waits until no playback runs, then runs `commit` (which persists the
    /// switch) and, if it succeeded, makes `next` current. Blocking.
    pub fn switch(
        &self,
        next: DeployedModel,
        commit: impl FnOnce() -> Result<(), DeployError>,
    ) -> Result<(), DeployError> {
        let mut state = self.lock();
        state.switching = true;
        while state.playing > 0 {
            state = self
                .changed
                .wait(state)
                .unwrap_or_else(|poisoned| poisoned.into_inner());
        }
        let committed = commit();
        if committed.is_ok() {
            state.current = Some(Arc::new(next));
        }
        state.switching = false;
        self.changed.notify_all();
        committed
    }
}
