//! Decides at build time whether the comparison with the numpy peer
//! (`tests/peer_pca.rs`) can run here, so that a comparison that cannot
//! run shows as `ignored` in cargo's test summary instead of passing
//! without comparing anything.
//!
//! It can run where `pca_peer.py` is in `VTP_PEER_DIR` (default: the
//! workspace's `../shared/bench`) and python3 imports numpy; then the cfg
//! `vtp_peer` is set. `VTP_REQUIRE_PEER=1` sets it regardless, so the
//! test runs and fails saying what is missing. The check reruns when
//! either variable changes; after installing numpy, `cargo clean -p
//! vtp-tests` (or touching this file) makes it look again.

use std::path::PathBuf;
use std::process::Command;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(vtp_peer)");
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-env-changed=VTP_PEER_DIR");
    println!("cargo::rerun-if-env-changed=VTP_REQUIRE_PEER");
    let required = std::env::var_os("VTP_REQUIRE_PEER").is_some_and(|v| v == "1");
    let directory = std::env::var_os("VTP_PEER_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets it"))
                .join("../../shared/bench")
        });
    let numpy = || {
        Command::new("python3")
            .args(["-c", "import numpy"])
            .output()
            .is_ok_and(|output| output.status.success())
    };
    if required || (directory.join("pca_peer.py").exists() && numpy()) {
        println!("cargo::rustc-cfg=vtp_peer");
    }
}
