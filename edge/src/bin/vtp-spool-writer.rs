//! Writes synthetic VGA teaching steps into a spool as fast as it can (or
//! at `--rate` Hz) until killed or `--steps` are written; prints the number
//! of steps appended after each one. A tool for the crash test (kill it
//! mid-episode, then read the spool) and for measuring spool throughput.
//!
//!     vtp-spool-writer SPOOL_DIR [--steps N] [--rate HZ] [--correction]
//!
//! `--correction` records the episode as a takeover of a playback (the
//! crash test of a correction).

use std::time::{Duration, Instant};
use vtp_edge::spool::Spool;
use vtp_proto::ImageSize;
use vtp_proto::episode::{EpisodeKind, EpisodeStart, Step, Takeover};

/// The frame of step `sequence`: a deterministic pattern a reader can check.
fn frame(sequence: u64, pixels: usize) -> Vec<u8> {
    (0..pixels)
        .map(|i| ((i as u64).wrapping_mul(31) ^ sequence) as u8)
        .collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut arguments = std::env::args().skip(1);
    let root = arguments
        .next()
        .ok_or("usage: vtp-spool-writer SPOOL_DIR [--steps N] [--rate HZ] [--correction]")?;
    let (mut steps, mut rate) = (u64::MAX, 0f64);
    let mut kind = EpisodeKind::Demonstration;
    while let Some(flag) = arguments.next() {
        if flag == "--correction" {
            kind = EpisodeKind::Correction(Takeover {
                model: Some("push@1".parse()?),
                artifact: vtp_proto::model::ContentHash([1; 32]),
                playback_started_unix_ms: 1,
                policy_steps: 42,
                stop_kind: "operator stop".into(),
                stop_reason: "the operator pressed stop".into(),
                policy_steps_recorded: 0,
            });
            continue;
        }
        let value = arguments.next().ok_or("flag without value")?;
        match flag.as_str() {
            "--steps" => steps = value.parse()?,
            "--rate" => rate = value.parse()?,
            other => return Err(format!("unknown flag {other}").into()),
        }
    }
    let spool = Spool::open(&root)?;
    let cell = "cell-1".parse()?;
    let episode = spool.next_episode(&cell)?;
    let image = ImageSize::VGA;
    let mut writer = spool.begin(EpisodeStart {
        cell,
        task: "push".parse()?,
        episode,
        image,
        operator: "spool-writer".into(),
        started_unix_ms: 0,
        kind,
    })?;
    let started = Instant::now();
    for sequence in 0..steps {
        writer.append(&Step {
            sequence,
            capture_ns: started.elapsed().as_nanos() as u64,
            frame: frame(sequence, image.pixels()),
            movement_mm: [1.0, 0.0],
            hand_mm: [sequence as f32, 0.0, 24.0],
        })?;
        println!("{}", sequence + 1);
        if rate > 0.0 {
            let due = started + Duration::from_secs_f64((sequence + 1) as f64 / rate);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
    }
    writer.finish()?;
    Ok(())
}
