//! `vtp eval`: a model played back on fresh simulated cells from starts a
//! person chooses, scored against the simulator's ground truth.

use crate::model_cmd;
use crate::progress::Bars;
use crate::sim_cmd::{numbers, two_or_three};
use anyhow::{Context, Result};
use vtp_edge::evaluation::{Evaluation, EvaluationConfig, StartPose, TargetPose, evaluate_model};
use vtp_edge::scenario::{STOP_AFTER_CLOSEST_S, SUCCESS_ANGLE_DEG, SUCCESS_POSITION_MM};
use vtp_sim::lamps::Lamps;
use vtp_sim::world::BlockPose;

/// `vtp eval`.
#[derive(clap::Args)]
pub struct EvalArgs {
    /// The model to evaluate: a file (.vtpm), or NAME@VERSION fetched from
    /// the registry (--connect).
    #[arg(long, value_name = "FILE|NAME@VERSION")]
    model: String,
    /// Block starts "X,Y,THETA;X,Y,THETA;..." (mm, mm, degrees; robot base
    /// frame); "X,Y,THETA@HX,HY" also places the hand (else --hand-offset).
    #[arg(long, value_name = "X,Y,THETA;...", allow_hyphen_values = true)]
    starts: String,
    /// Lamps during playback: original, darker, or a list such as 1,3,5
    /// (repeat the flag to evaluate each start under several).
    #[arg(long, default_value = "original")]
    lamps: Vec<String>,
    /// Where the hand starts relative to the block's centre, DX,DY mm (the
    /// demonstrations' own placement: behind and beside the block).
    #[arg(long, default_value = "-65,-20", allow_hyphen_values = true)]
    hand_offset: String,
    /// The block's goal X,Y[,THETA] (mm, mm, degrees).
    #[arg(long, default_value_t = vtp_edge::scenario::goal_argument(true), allow_hyphen_values = true)]
    goal: String,
    /// Camera noise and cell variation seed.
    #[arg(long, default_value_t = 99)]
    seed: u64,
    /// Time limit per playback, seconds.
    #[arg(long, default_value_t = 60.0, value_parser = crate::cell_args::parse_time_limit)]
    max_seconds: f32,
    /// One JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// How to reach the registry, for --model NAME@VERSION.
    #[command(flatten)]
    bus: crate::service_cmd::BusArgs,
}

fn parse_starts(text: &str, hand_offset: [f32; 2]) -> Result<Vec<StartPose>> {
    text.split(';')
        .filter(|part| !part.trim().is_empty())
        .map(|part| {
            let (block, hand) = match part.split_once('@') {
                Some((block, hand)) => (block, Some(numbers::<2>(hand, "a start's hand")?)),
                None => (part, None),
            };
            let [x, y, theta] = numbers::<3>(block, "a start")?;
            let start = StartPose {
                block: BlockPose {
                    x_mm: x,
                    y_mm: y,
                    theta_rad: theta.to_radians(),
                },
                hand_mm: hand.unwrap_or([x + hand_offset[0], y + hand_offset[1]]),
            };
            vtp_sim::placement::check_start(start.block, start.hand_mm)
                .with_context(|| format!("--starts {part:?}"))?;
            Ok(start)
        })
        .collect()
}

pub fn run(args: &EvalArgs) -> Result<()> {
    // Every argument is checked before the model is loaded or fetched.
    let hand_offset = numbers::<2>(&args.hand_offset, "--hand-offset")?;
    let starts = parse_starts(&args.starts, hand_offset)?;
    anyhow::ensure!(!starts.is_empty(), "--starts names no start");
    let (position_mm, theta) = two_or_three(&args.goal, "--goal")?;
    let goal = TargetPose {
        position_mm,
        theta_rad: theta.unwrap_or(0.0).to_radians(),
    };
    let lamp_sets: Vec<(String, Lamps)> = args
        .lamps
        .iter()
        .map(|text| {
            Ok((
                text.clone(),
                text.parse::<Lamps>()
                    .with_context(|| format!("--lamps {text}"))?,
            ))
        })
        .collect::<Result<_>>()?;
    let (model, hash, _) = model_cmd::load_file_or_version(&args.model, &args.bus)?;
    let total = starts.len() * lamp_sets.len();
    let bar = Bars::new(args.json).bar("evaluating", total as u64);
    let mut rows: Vec<(String, Evaluation)> = Vec::new();
    for (lamps_name, lamps) in &lamp_sets {
        for start in &starts {
            let mut config = EvaluationConfig::lockstep(goal, *lamps, args.seed);
            config.playback.max_steps = (args.max_seconds * 30.0).max(1.0) as u64;
            let evaluation = evaluate_model(&model, *start, &config)?;
            bar.inc(1);
            bar.set_message(format!(
                "{} of {total} starts, the last {:.2} mm from the goal",
                rows.len() + 1,
                evaluation.positional_error_mm
            ));
            rows.push((lamps_name.clone(), evaluation));
        }
    }
    bar.finish_with_message(format!("{total} playbacks"));
    let terminated = rows.iter().filter(|(_, e)| e.terminated).count();
    let false_successes = rows.iter().filter(|(_, e)| e.false_success()).count();
    // Failing playbacks not stopped within 3 s of their closest view.
    let stopped_late = rows
        .iter()
        .filter(|(_, e)| !e.terminated && !e.stopped_promptly())
        .count();
    if args.json {
        let results: Vec<_> = rows
            .iter()
            .map(|(lamps, e)| {
                serde_json::json!({
                    "lamps": lamps,
                    "start": e.start,
                    "terminated": e.terminated,
                    "cause": e.cause,
                    "cause_text": e.cause.to_string(),
                    "false_success": e.false_success(),
                    "closest_score_error": e.outcome.closest_score_error,
                    "closest_step": e.outcome.closest_step,
                    "refused_goal_views": e.outcome.refused_goal_views,
                    "seconds_after_closest": e.after_closest_s(),
                    "positional_error_mm": e.positional_error_mm,
                    "orientational_error_deg": e.orientational_error_deg,
                    "block_end": e.block_end,
                    "steps": e.steps,
                    "seconds": e.seconds,
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::json!({
                "model": args.model,
                "model_hash": hash.to_string(),
                "goal_mm": goal.position_mm,
                "results": results,
                "terminated": terminated,
                "false_successes": false_successes,
                "stopped_late": stopped_late,
                "playbacks": rows.len(),
            })
        );
        return Ok(());
    }
    println!(
        "model {hash}, goal {:.1}, {:.1} mm",
        goal.position_mm[0], goal.position_mm[1]
    );
    println!(
        "{:<24} {:<9} {:<11} {:>9} {:>9} {:>6} {:>7}",
        "start X,Y,THETA", "lamps", "terminated", "error mm", "err deg", "steps", "time s"
    );
    for (lamps, e) in &rows {
        let start = format!(
            "{:.1},{:.1},{:.1}",
            e.start.block.x_mm,
            e.start.block.y_mm,
            e.start.block.theta_rad.to_degrees()
        );
        let stopped = if e.false_success() {
            "FALSE".to_owned()
        } else if e.terminated {
            "yes".to_owned()
        } else {
            format!("no: {}", e.cause.name())
        };
        println!(
            "{:<24} {:<9} {:<11} {:>9.2} {:>9.1} {:>6} {:>7.2}",
            start,
            lamps,
            stopped,
            e.positional_error_mm,
            e.orientational_error_deg,
            e.steps,
            e.seconds
        );
    }
    println!("{terminated} of {} playbacks ended on eq. 3", rows.len());
    println!(
        "false successes (eq. 3 ended more than {SUCCESS_POSITION_MM} mm or {SUCCESS_ANGLE_DEG} deg off): {false_successes}"
    );
    println!(
        "failing playbacks not stopped within {STOP_AFTER_CLOSEST_S} s of their closest view: {stopped_late}"
    );
    for (lamps, e) in rows.iter().filter(|(_, e)| !e.terminated) {
        println!(
            "  {:.1},{:.1},{:.1} {lamps}: {}",
            e.start.block.x_mm,
            e.start.block.y_mm,
            e.start.block.theta_rad.to_degrees(),
            e.cause
        );
        if e.outcome.refused_goal_views.ticks > 0 {
            println!("    eq. 3: {}", e.outcome.refused_goal_views);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_parse_with_and_without_a_hand() {
        let starts = parse_starts("265,-10,0; 265,40,15@200,50;", [-65.0, -20.0]).unwrap();
        assert_eq!(starts.len(), 2);
        assert_eq!(starts[0].hand_mm, [200.0, -30.0]);
        assert_eq!(starts[1].hand_mm, [200.0, 50.0]);
        assert!((starts[1].block.theta_rad - 15f32.to_radians()).abs() < 1e-6);
        assert!(parse_starts("265,-10", [0.0, 0.0]).is_err());
        assert!(parse_starts("1,2,3@4", [0.0, 0.0]).is_err());
    }
}
