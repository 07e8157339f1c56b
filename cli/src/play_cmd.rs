//! `vtp play`: play a model back (or replay an episode) on the cell.

use crate::model_cmd;
use crate::sim_cmd::{numbers, simulated_cell_and_driver};
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};
use vtp_edge::playback::{PlaybackConfig, play, replay};
use vtp_edge::spool::EpisodeReader;
use vtp_policy::ComponentPrecision;

pub struct PlayArgs<'a> {
    pub cell: &'a str,
    pub model: Option<&'a Path>,
    pub replay: Option<&'a Path>,
    pub sim: bool,
    pub block: &'a str,
    pub hand: &'a str,
    pub goal: Option<&'a str>,
    pub lamps: &'a str,
    pub seed: u64,
    pub real_time: bool,
    pub precision: ComponentPrecision,
    pub max_seconds: f32,
    pub outcomes: &'a Path,
    pub json: bool,
}

pub fn run(args: &PlayArgs<'_>) -> Result<()> {
    if !args.sim {
        bail!(
            "this build plays back on the simulated cell only (--sim): the OpenCV camera is not built yet"
        );
    }
    let cell_id: vtp_proto::ids::CellId = args.cell.parse()?;
    let goal = args
        .goal
        .map(|goal| numbers::<2>(goal, "--goal"))
        .transpose()?;
    let (cell, driver) =
        simulated_cell_and_driver(args.block, args.hand, args.lamps, args.seed, args.real_time)?;
    let config = PlaybackConfig {
        precision: args.precision,
        max_steps: (args.max_seconds * 30.0).max(1.0) as u64,
        ..PlaybackConfig::default()
    };
    let mut camera = cell.camera();
    let outcome = match (args.model, args.replay) {
        (Some(model), None) => {
            let (model, hash, _) = model_cmd::load(model)?;
            eprintln!("playing model {hash}");
            play(&config, &model, &mut camera, &driver, None)?
        }
        (None, Some(episode)) => {
            let episode = EpisodeReader::open(episode)
                .with_context(|| format!("cannot read episode {}", episode.display()))?;
            replay(&config, &episode, &mut camera, &driver)?
        }
        _ => bail!("give exactly one of --model FILE or --replay EPISODE"),
    };
    let stopped = driver.stop();
    let truth = cell.ground_truth();
    let error_mm = goal.map(|goal| (truth.block.x_mm - goal[0]).hypot(truth.block.y_mm - goal[1]));
    let record = serde_json::json!({
        "cell": cell_id.as_str(),
        "model": args.model.map(|p| p.display().to_string()),
        "replay": args.replay.map(|p| p.display().to_string()),
        "outcome": outcome,
        "ground_truth": {
            "block_mm": [truth.block.x_mm, truth.block.y_mm],
            "block_deg": truth.block.theta_rad.to_degrees(),
            "hand_mm": truth.hand_mm,
            "goal_mm": goal,
            "positional_error_mm": error_mm,
        },
        "driver_stopped_cleanly": stopped.is_ok(),
    });
    let directory: PathBuf = args.outcomes.join(cell_id.as_str());
    std::fs::create_dir_all(&directory)
        .with_context(|| format!("cannot create {}", directory.display()))?;
    let stamp = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    let path = directory.join(format!("playback-{stamp}.json"));
    crate::atomic::write(&path, serde_json::to_string_pretty(&record)?.as_bytes())?;
    if args.json {
        println!("{record}");
    } else {
        println!(
            "{:?} after {} steps ({:.2} s); dE_S {:.0}, dE_P {:.2} mm",
            outcome.cause,
            outcome.steps,
            outcome.seconds,
            outcome.final_score_error,
            outcome.final_position_error_mm
        );
        println!(
            "block at {:.2}, {:.2} mm ({:.1} deg){}",
            truth.block.x_mm,
            truth.block.y_mm,
            truth.block.theta_rad.to_degrees(),
            error_mm.map_or(String::new(), |e| format!(", {e:.2} mm from the goal"))
        );
        println!(
            "loop compute per tick: median {:.3} ms, p99 {:.3} ms, max {:.3} ms; outcome kept in {}",
            outcome.compute_ms_median,
            outcome.compute_ms_p99,
            outcome.compute_ms_max,
            path.display()
        );
    }
    stopped.context("the robot stopped with an error")?;
    Ok(())
}
