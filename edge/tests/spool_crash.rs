//! `kill -9` in the middle of an episode: every step the writer reported
//! as appended is readable afterwards, and the episode is incomplete.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use vtp_edge::spool::Spool;

#[test]
fn a_killed_recorder_loses_nothing_it_appended() {
    let directory = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_vtp-spool-writer"))
        .arg(directory.path())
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
}
