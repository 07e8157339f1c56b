//! Helpers shared by the workspace integration tests in `tests/tests/`.

use std::path::PathBuf;
use std::process::Command;
use vtp_edge::spool::Spool;
use vtp_proto::ImageSize;
use vtp_proto::episode::{EpisodeStart, Step};
use vtp_proto::ids::CellId;

/// The Python peers' directory: `$VTP_PEER_DIR`, else `../shared/bench`
/// beside the repository (the development machine's layout; the peers are
/// not part of the repository), if it holds the peers.
pub fn peer_dir() -> Option<PathBuf> {
    let directory = std::env::var_os("VTP_PEER_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/bench"));
    directory.join("pca_peer.py").exists().then_some(directory)
}

/// Whether `python3` can import these modules.
pub fn python_has(modules: &str) -> bool {
    Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|output| output.status.success())
}

/// The frame size of [`record_demonstration`].
pub const IMAGE: ImageSize = ImageSize {
    width: 32,
    height: 24,
};

/// Records into `spool` a complete demonstration of task `push` that the
/// fit can learn from: a bright blob moving across a textured background
/// as the hand moves, one pixel per step.
pub fn record_demonstration(spool: &Spool, cell: &CellId, episode: u64, steps: u64) {
    record_demonstration_of(spool, cell, "push", episode, steps);
}

/// [`record_demonstration`] of another task.
pub fn record_demonstration_of(spool: &Spool, cell: &CellId, task: &str, episode: u64, steps: u64) {
    record_episode_of_kind(
        spool,
        cell,
        task,
        episode,
        steps,
        vtp_proto::episode::EpisodeKind::Demonstration,
    );
}

/// [`record_demonstration_of`] recorded as `kind` (a correction, say).
pub fn record_episode_of_kind(
    spool: &Spool,
    cell: &CellId,
    task: &str,
    episode: u64,
    steps: u64,
    kind: vtp_proto::episode::EpisodeKind,
) {
    let mut writer = spool
        .begin(EpisodeStart {
            cell: cell.clone(),
            task: task.parse().unwrap(),
            episode,
            image: IMAGE,
            operator: "test".into(),
            started_unix_ms: 0,
            kind,
        })
        .unwrap();
    let mut noise = 0x2545_f491_4f6c_dd1d_u64 ^ episode;
    for sequence in 0..steps {
        let x = (sequence as usize + episode as usize * 3) % IMAGE.width as usize;
        let frame = (0..IMAGE.pixels())
            .map(|i| {
                noise ^= noise << 13;
                noise ^= noise >> 7;
                noise ^= noise << 17;
                let (row, col) = (i / IMAGE.width as usize, i % IMAGE.width as usize);
                let blob = if col.abs_diff(x) <= 2 && row.abs_diff(12) <= 3 {
                    150
                } else {
                    0
                };
                (40 + (row * 3 + col) % 50 + blob + (noise % 5) as usize) as u8
            })
            .collect();
        writer
            .append(&Step {
                sequence,
                capture_ns: sequence * 33_333_333,
                frame,
                movement_mm: [1.0, 0.1 * episode as f32],
                hand_mm: [200.0 + sequence as f32, 0.0, 0.0],
            })
            .unwrap();
    }
    writer.finish().unwrap();
}

/// A throwaway secure fleet for a test: its own authority and bundles in a
/// temporary directory, the router (mutual TLS, access control from the
/// roster) open, and sessions opened as any member. What every service
/// test runs on, so the suite goes through the same certificates, access
/// control and signed requests as a real fleet.
pub struct TestFleet {
    /// The authority and the bundles (kept until the test ends).
    _dir: tempfile::TempDir,
    /// The fleet's setup.
    pub fleet: vtp_bus::secure::SecureFleet,
    /// The router's session (kept open), unless the test runs the router
    /// itself ([`TestFleet::without_router`]).
    pub router: Option<zenoh::Session>,
}

impl TestFleet {
    /// A fleet in `namespace` with these members, its router open.
    pub async fn start(namespace: &str, members: &[(&str, vtp_proto::auth::Role)]) -> TestFleet {
        let mut fleet = TestFleet::without_router(namespace, members);
        fleet.router = Some(vtp_bus::open(&fleet.fleet.router().unwrap()).await.unwrap());
        fleet
    }

    /// The same with no router open: the test opens (and closes) it, e.g.
    /// as the session a service runs on, with `self.fleet.router()`.
    pub fn without_router(namespace: &str, members: &[(&str, vtp_proto::auth::Role)]) -> TestFleet {
        let dir = tempfile::tempdir().unwrap();
        let fleet =
            vtp_bus::secure::SecureFleet::create(dir.path(), namespace.parse().unwrap(), members)
                .unwrap();
        TestFleet {
            _dir: dir,
            fleet,
            router: None,
        }
    }

    /// A session as `name`, linked to the router.
    pub async fn open_as(&self, name: &str) -> zenoh::Session {
        self.fleet
            .open_linked(name, STEP_TIMEOUT)
            .await
            .unwrap_or_else(|error| panic!("{error}"))
    }

    /// `name`'s identity, shared.
    pub fn identity(&self, name: &str) -> std::sync::Arc<vtp_auth::Identity> {
        std::sync::Arc::new(self.fleet.identity(name).unwrap())
    }

    /// The authority's public key, what services pin.
    pub fn authority(&self) -> Option<[u8; 32]> {
        Some(self.fleet.authority_key())
    }

    /// The namespace's keys.
    pub fn keys(&self) -> vtp_proto::keys::Keys {
        self.fleet.keys()
    }
}

/// How long one step of a fleet test may take before the test fails.
pub const STEP_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(60);

/// The lineage of a hand-registered test model of `cell`'s task `push`.
pub fn test_lineage(cell: &CellId) -> vtp_proto::registry::Lineage {
    vtp_proto::registry::Lineage {
        cell: cell.clone(),
        task: "push".parse().unwrap(),
        episodes: vec![0],
        job: None,
        parameters: None,
        metrics: None,
        trainer_version: "test".into(),
        corrections: Vec::new(),
    }
}

/// How often the tests ask another service's state again.
pub const POLL: std::time::Duration = std::time::Duration::from_millis(10);

/// Waits until `done` says so (another service's state: there is no
/// event to await from outside it), failing the test after
/// [`STEP_TIMEOUT`] with `what`.
pub async fn until(what: &str, done: impl AsyncFnMut() -> bool) {
    vtp_bus::wait::until(STEP_TIMEOUT, POLL, done)
        .await
        .unwrap_or_else(|timed_out| panic!("waiting for {what}: {timed_out}"));
}

/// [`until`] for a value: what `check` gives once it gives one.
pub async fn until_some<T>(what: &str, check: impl AsyncFnMut() -> Option<T>) -> T {
    vtp_bus::wait::until_some(STEP_TIMEOUT, POLL, check)
        .await
        .unwrap_or_else(|timed_out| panic!("waiting for {what}: {timed_out}"))
}
