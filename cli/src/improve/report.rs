//! What a `vtp improve` run recorded, as `--json` prints it, and the
//! tables it prints otherwise.

use crate::demo::fleet::FleetSummary;
use serde::Serialize;
use vtp_edge::evaluation::StartPose;

/// The whole run, as `--json` prints it.
#[derive(Clone, Debug, Serialize)]
pub struct ImprovementRun {
    pub seed: u64,
    /// How stopped playbacks were corrected: `takeover` or `retake`.
    pub corrected_by: &'static str,
    pub canary: String,
    pub held_out_starts: Vec<StartPose>,
    /// One point per version scored: the first model, then each version a
    /// correction produced.
    pub curve: Vec<CurvePoint>,
    pub rounds: Vec<RoundRecord>,
    /// Every rollout the fleet manager started, with how it ended.
    pub rollouts: Vec<RolloutRecord>,
    /// The registry's account: history, audit, field results, what runs.
    pub fleet: FleetSummary,
    pub seconds: f64,
}

/// A version and how it did from the held-out starts.
#[derive(Clone, Debug, Serialize)]
pub struct CurvePoint {
    /// The round whose correction produced it (0: the first model).
    pub round: u32,
    pub version: String,
    /// Episodes it was fitted on: demonstrations, then corrections.
    pub demonstrations: usize,
    pub corrections: usize,
    /// Captured frames fitted.
    pub frames: u64,
    /// Held-out starts eq. 3 ended with the block within 2 mm and 3 deg.
    pub placed: usize,
    pub held_out: usize,
    /// Eq. 3 said done with the block not placed.
    pub false_successes: usize,
    /// The trainer's PCA and BPM, s.
    pub fit_seconds: f64,
    /// From the end of the correction to the version running on the
    /// canary: streaming, queue, fit, publication and rollout, s.
    pub correction_to_active_seconds: Option<f64>,
    /// ... and where that time went.
    pub latency: Option<RetrainLatency>,
}

/// Where the time from the end of a correction to the version running on
/// the canary went, s (one machine, one clock).
#[derive(Clone, Debug, Serialize)]
pub struct RetrainLatency {
    /// The correction streamed to the trainer, stored complete, and the
    /// automatic job queued (the trainer queues it on completion).
    pub stream_s: f64,
    /// Waiting in the trainer's queue.
    pub queue_s: f64,
    /// The job: reading the episodes, PCA, BPM, writing the model.
    pub fit_s: f64,
    /// From the job's end to the version registered (upload, signature).
    pub publish_s: f64,
    /// From the registration to the canary running it: the fleet
    /// manager's rollout, the cell's download, check and health check.
    pub rollout_s: f64,
}

/// One round: its start, the playback, and the takeover.
#[derive(Clone, Debug, Serialize)]
pub struct RoundRecord {
    pub round: u32,
    pub start: StartPose,
    /// The version cell-1 played.
    pub played: String,
    /// How the playback ended: its kind, in words.
    pub ended: String,
    /// ... and the whole reason.
    pub reason: String,
    /// Eq. 3 ended it with the block placed.
    pub placed: bool,
    /// Where the playback left the block (x, y mm, theta degrees): where
    /// a takeover starts.
    pub block_at_stop: [f32; 3],
    /// The correction the operator recorded, when it took over and ended
    /// the episode.
    pub correction: Option<CorrectionRecord>,
    /// Why the takeover was given up (kept incomplete, never trained).
    pub abandoned: Option<String>,
    /// The version fitted on the correction.
    pub retrained: Option<String>,
}

/// A correction, as the round recorded it.
#[derive(Clone, Debug, Serialize)]
pub struct CorrectionRecord {
    /// `correction` (a takeover) or `retake`, as the episode records it.
    pub kind: String,
    pub episode: u64,
    pub steps: u64,
    /// Where the operator left the block, mm and degrees from the goal.
    pub positional_error_mm: f32,
    pub orientational_error_deg: f32,
}

/// A rollout the fleet manager started, and how it ended.
#[derive(Clone, Debug, Serialize)]
pub struct RolloutRecord {
    pub rollout: u64,
    pub version: String,
    /// Its state at the end of the run (active: the canary has not had
    /// its successes yet).
    pub state: String,
    /// Why it ended so, when the registry says.
    pub reason: Option<String>,
    /// The newer version this run stopped it for, while its canary had
    /// not yet had its successes.
    pub superseded_by: Option<String>,
}

pub(super) fn print_run(run: &ImprovementRun) {
    println!(
        "Corrections ({}s) on {} (the canary), from starts with the hand at home and the block \
         placed at random (x 255-275 mm, y -20-50 mm, +-10 deg); seed {}",
        run.corrected_by, run.canary, run.seed
    );
    println!();
    println!("Rounds");
    println!(
        "  {:>5}  {:<22}  {:<8}  {:<28}  {:<34}  retrained",
        "round", "block start (mm, deg)", "played", "ended", "corrected"
    );
    for round in &run.rounds {
        let block = round.start.block;
        let taken_over = match (&round.correction, &round.abandoned) {
            (Some(c), _) => format!(
                "{} {}: {} steps, ended {:.1} mm",
                c.kind, c.episode, c.steps, c.positional_error_mm
            ),
            (None, Some(_)) => "given up by the operator".into(),
            (None, None) if round.placed => "-".into(),
            (None, None) => "not offered".into(),
        };
        println!(
            "  {:>5}  {:<22}  {:<8}  {:<28}  {:<34}  {}",
            round.round,
            format!(
                "{:.1}, {:.1}, {:+.1}",
                block.x_mm,
                block.y_mm,
                block.theta_rad.to_degrees()
            ),
            round.played,
            round.ended,
            taken_over,
            round.retrained.as_deref().unwrap_or("-")
        );
    }
    println!();
    println!("Learning curve (held-out starts, never trained on)");
    println!(
        "  {:>5}  {:<8}  {:>14}  {:>14}  {:>6}  {:>15}  {:>6}  {:>6}  {:>20}",
        "round",
        "version",
        "demonstrations",
        "corrections",
        "frames",
        "placed",
        "false",
        "fit s",
        "correction to active"
    );
    for point in &run.curve {
        println!(
            "  {:>5}  {:<8}  {:>14}  {:>14}  {:>6}  {:>15}  {:>6}  {:>6.1}  {:>20}",
            point.round,
            point.version,
            point.demonstrations,
            point.corrections,
            point.frames,
            format!(
                "{} of {} ({:.0} %)",
                point.placed,
                point.held_out,
                100.0 * point.placed as f64 / point.held_out.max(1) as f64
            ),
            point.false_successes,
            point.fit_seconds,
            point
                .correction_to_active_seconds
                .map_or("-".into(), |s| format!("{s:.1} s"))
        );
    }
    let latencies: Vec<(&CurvePoint, &RetrainLatency)> = run
        .curve
        .iter()
        .filter_map(|point| point.latency.as_ref().map(|latency| (point, latency)))
        .collect();
    if !latencies.is_empty() {
        println!();
        println!("From the end of a correction to the new version on the canary, s");
        println!(
            "  {:<8}  {:>7}  {:>6}  {:>6}  {:>8}  {:>8}  {:>6}",
            "version", "stream", "queue", "fit", "publish", "rollout", "all"
        );
        for (point, latency) in latencies {
            println!(
                "  {:<8}  {:>7.2}  {:>6.2}  {:>6.2}  {:>8.2}  {:>8.2}  {:>6.2}",
                point.version,
                latency.stream_s,
                latency.queue_s,
                latency.fit_s,
                latency.publish_s,
                latency.rollout_s,
                point.correction_to_active_seconds.unwrap_or_default()
            );
        }
    }
    println!();
    println!("Rollouts (canary {} first)", run.canary);
    for rollout in &run.rollouts {
        if let Some(newer) = &rollout.superseded_by {
            println!(
                "  rollout {}: {} superseded by {newer} (stopped before its canary had its \
                 successes, its cells put back)",
                rollout.rollout, rollout.version
            );
            continue;
        }
        match &rollout.reason {
            Some(reason) => println!(
                "  rollout {}: {} {} ({reason})",
                rollout.rollout, rollout.version, rollout.state
            ),
            None => println!(
                "  rollout {}: {} {}",
                rollout.rollout, rollout.version, rollout.state
            ),
        }
    }
    for (cell, running) in &run.fleet.cells {
        println!(
            "  {cell} runs {}",
            running.as_deref().unwrap_or("nothing yet")
        );
    }
    println!();
    println!("Field results the cells reported");
    for row in &run.fleet.field {
        println!(
            "  {} on {}: {} of {} reached the goal, {} corrected",
            row.version, row.cell, row.reached_goal, row.playbacks, row.corrected
        );
    }
    println!();
    println!("{:.0} s in all", run.seconds);
}
