//! `kill -9` in the middle of an episode: every step the writer reported
//! as appended is readable afterwards, and the episode is incomplete. A
//! correction (an operator's takeover) has the same guarantees.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use vtp_edge::spool::Spool;
use vtp_proto::episode::EpisodeKind;

/// Runs the writer with `extra` arguments, kills it after 60 steps, and
/// checks what the spool kept; returns the spool for more checks.
fn killed_after_60_steps(extra: &[&str]) -> (tempfile::TempDir, Spool) {
    let directory = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_vtp-spool-writer"))
        .arg(directory.path())
        .args(extra)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut appended = 0u64;
    while appended < 60 {
        appended = lines
            .next()
            .expect("writer output")
            .unwrap()
            .parse()
            .unwrap();
    }
    child.kill().unwrap(); // SIGKILL: no destructors, no flushing
    child.wait().unwrap();

    let spool = Spool::open(directory.path()).unwrap();
    let episodes = spool.episodes().unwrap();
    assert_eq!(episodes.len(), 1);
    let episode = &episodes[0];
    assert!(!episode.complete, "a killed episode must not look complete");
    assert!(
        episode.steps >= appended,
        "{} readable, {appended} appended",
        episode.steps
    );
    let reader = spool.scan(&episode.cell, episode.episode).unwrap();
    for sequence in [0, appended / 2, appended - 1] {
        let step = reader.step(sequence).unwrap();
        assert_eq!(step.sequence, sequence);
        assert_eq!(step.frame.len(), 640 * 480);
        assert_eq!(step.frame[1], (31 ^ sequence) as u8);
    }
    // The spool takes the next episode after the broken one.
    assert_eq!(spool.next_episode(&episode.cell).unwrap(), 1);
    (directory, spool)
}

#[test]
fn a_killed_recorder_loses_nothing_it_appended() {
    let (_directory, spool) = killed_after_60_steps(&[]);
    let reader = spool.scan(&"cell-1".parse().unwrap(), 0).unwrap();
    assert_eq!(reader.start.kind, EpisodeKind::Demonstration);
}

#[test]
fn a_takeover_killed_mid_correction_loses_nothing_and_stays_a_correction() {
    let (_directory, spool) = killed_after_60_steps(&["--correction"]);
    let reader = spool.scan(&"cell-1".parse().unwrap(), 0).unwrap();
    let EpisodeKind::Correction(takeover) = &reader.start.kind else {
        panic!("read back as a {}", reader.start.kind.name());
    };
    assert_eq!(takeover.model, Some("push@1".parse().unwrap()));
    assert_eq!(takeover.policy_steps, 42);
}
