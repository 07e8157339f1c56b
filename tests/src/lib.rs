//! Helpers shared by the workspace integration tests in `tests/tests/`.

use std::path::PathBuf;
use std::process::Command;

/// The Python peers' directory: `$VTP_PEER_DIR`, else `../shared/bench`
/// beside the repository, if it holds the peers.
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
