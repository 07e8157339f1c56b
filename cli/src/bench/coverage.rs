//! `vtp bench coverage`: how success from held-out starts grows with the
//! episodes a model is fitted on, two ways, beside conventional replay.
//!
//! Task: the hand at home, the block placed at random (seeded; x 255-275
//! mm, y -20-50 mm, turned up to 10 deg: `scenario::home_starts`), goal
//! (335, 15, 0). Both arms start from the same two demonstrations taught
//! with the hand at home. Each round takes the next training start (never
//! a held-out one) and (a) *corrections*: plays the arm's current model
//! from it, and a playback that stops short is taken over by the scripted
//! operator (or, `--retake-failures`, taught again from its start) and
//! kept if the operator ended it with the part placed; (b)
//! *fresh demonstrations* (the paper's remedy): the operator teaches a
//! whole demonstration from it. After a round that added an episode, the
//! arm is refitted (the trainer's fit, the job's parameters) and played
//! from every held-out start. An arm stops at `--episodes` (12): the
//! fresh arm gets there in 10 rounds, the corrections arm only after as
//! many failed playbacks whose takeover placed the part, so it plays up
//! to `--rounds` starts. The baseline replays, open loop, the fresh
//! arm's demonstration whose block started nearest each held-out start.
//! Success is eq. 3 ending with the block within 2 mm and 3 deg.
//!
//! Everything runs in this process on lockstep simulated cells through
//! the edge's own loops (teaching, playback, takeover) and the trainer's
//! fit; `vtp improve --sim` runs the corrections arm through the fleet's
//! services and times it from correction to running.

use crate::demo::teach_one;
use crate::progress::Bars;
use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;
use serde::Serialize;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::time::Instant;
use vtp_edge::evaluation::{
    CorrectBy, EvaluationConfig, StartPose, TakeoverConfig, evaluate_all, evaluate_and_correct,
    evaluate_replay,
};
use vtp_edge::scenario::{self, GOAL, HOME_DEMONSTRATION_STARTS};
use vtp_edge::spool::{EpisodeSummary, Spool};
use vtp_edge::takeover::PlayedModel;
use vtp_edge::teach::TeachConfig;
use vtp_proto::ids::{CellId, TaskId};
use vtp_proto::jobs::JobSpec;
use vtp_proto::model::ContentHash;
use vtp_proto::{ImageSize, Model};
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_trainer::fit::{Demonstration, FitConfig, fit_model};

/// `vtp bench coverage`.
#[derive(clap::Args)]
pub struct CoverageArgs {
    /// Training starts after the first two demonstrations, at most (each
    /// adds at most one episode to each arm; an arm stops taking them at
    /// `--episodes`). The corrections arm adds an episode only when its
    /// model fails, so it needs more starts than the fresh arm.
    #[arg(long, default_value_t = 40, value_parser = clap::value_parser!(u32).range(1..))]
    rounds: u32,
    /// Episodes at which an arm stops: both curves run to the same count
    /// (the product target: 90 % held-out success with at most 12).
    #[arg(long, default_value_t = 12, value_parser = clap::value_parser!(u32).range(3..))]
    episodes: u32,
    /// Held-out starts every model is scored on.
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u32).range(1..))]
    held_out: u32,
    /// Seed of the training starts (the held-out starts derive from it).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// How much a correction's frames weigh in the corrections arm's fit
    /// against a whole demonstration's: 1 counts every frame once; 2 fits
    /// each correction twice; 0.5 fits each demonstration twice instead
    /// (PCA and BPM both see the copies). Sirius found about half the
    /// weight on interventions best.
    #[arg(long, default_value_t = 1.0, value_parser = correction_weight)]
    correction_weight: f64,
    /// Fit only the last this many frames of each correction (0: all of
    /// it). A takeover from a failed state is long (the operator backs
    /// off, goes round the part, pushes again): several demonstrations'
    /// frames, most of them views no playback from a start sees.
    #[arg(long, default_value_t = 0)]
    correction_tail: usize,
    /// Only the corrections arm (measuring what trains on a correction
    /// without paying for the fresh arm and replay again).
    #[arg(long)]
    corrections_only: bool,
    /// In the corrections arm, retake a stopped playback (the edge's
    /// retake: the hand back at home, the part put back where the
    /// playback found it, and the start taught again from its beginning,
    /// a whole demonstration) instead of taking over where it stopped.
    /// Demonstrations only where the model fails: the paper's remedy aimed
    /// by the failures. (Whole demonstrations then, so nothing for
    /// `--correction-weight` or `--correction-tail` to weigh.)
    #[arg(long, conflicts_with_all = ["correction_weight", "correction_tail"])]
    retake_failures: bool,
    /// In the corrections arm, the operator also looks at every playback
    /// eq. 3 ended and rejects one that left the part off (beyond 2 mm or
    /// 3 deg), as a person at the cell would; a rejected playback is
    /// corrected like a stopped one.
    #[arg(long)]
    operator_inspects: bool,
    /// Also draw the curves (success against episodes) as an SVG here.
    #[arg(long, value_name = "FILE.svg")]
    plot: Option<PathBuf>,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
}

/// `--correction-weight`: a whole number of copies, or one over one.
fn correction_weight(text: &str) -> Result<f64, String> {
    let weight: f64 = text
        .parse()
        .map_err(|_| format!("{text:?} is not a number"))?;
    let copies = if weight >= 1.0 { weight } else { 1.0 / weight };
    if weight.is_finite() && weight > 0.0 && (copies - copies.round()).abs() < 1e-6 && copies <= 8.0
    {
        Ok(weight)
    } else {
        Err("give 1 to 8 (copies of each correction) or 1/2 to 1/8 as 0.5, 0.333...".into())
    }
}

/// How many times each episode of an arm enters its fit, so that a
/// correction weighs `weight` of a demonstration: (demonstration copies,
/// correction copies).
fn copies_for(weight: f64) -> (usize, usize) {
    if weight >= 1.0 {
        (1, weight.round() as usize)
    } else {
        ((1.0 / weight).round() as usize, 1)
    }
}

/// The benchmark's result, as `--json` prints it.
#[derive(Clone, Debug, Serialize)]
pub struct CoverageReport {
    pub seed: u64,
    /// A correction's weight in the corrections arm's fit, against a
    /// demonstration's.
    pub correction_weight: f64,
    /// Frames fitted of each correction, its last ones (0: all).
    pub correction_tail: usize,
    /// The corrections arm taught failed starts again from their
    /// beginning instead of taking them over.
    pub retake_failures: bool,
    /// The operator also rejected playbacks eq. 3 ended with the part off.
    pub operator_inspects: bool,
    pub held_out_starts: Vec<StartPose>,
    /// Corrections from failed playbacks.
    pub corrections: Vec<CoveragePoint>,
    /// How the corrections arm's rounds went.
    pub correction_rounds: CorrectionRounds,
    /// Where each arm stopped taking episodes (`--episodes`).
    pub episodes_per_arm: u32,
    /// Fresh whole demonstrations (the paper's remedy).
    pub fresh_demonstrations: Vec<CoveragePoint>,
    /// Conventional replay of the nearest of the fresh arm's
    /// demonstrations.
    pub replay: Vec<CoveragePoint>,
    pub seconds: f64,
}

/// The corrections arm's rounds: each plays the arm's model from a new
/// training start, and only a stopped playback whose takeover placed the
/// part adds an episode.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CorrectionRounds {
    /// Training starts played.
    pub played: u32,
    /// Eq. 3 ended the playback (no correction needed).
    pub not_stopped: u32,
    /// Stopped, but the takeover could not place the part.
    pub unrecovered: u32,
}

/// One model (or replay set) scored from the held-out starts.
#[derive(Clone, Debug, Serialize)]
pub struct CoveragePoint {
    /// The round after which it was fitted (0: the first two
    /// demonstrations).
    pub round: u32,
    /// Episodes in all, and the corrections among them.
    pub episodes: usize,
    pub corrections: usize,
    /// Captured frames fitted.
    pub frames: usize,
    /// Held-out starts placed (eq. 3 ended within 2 mm and 3 deg).
    pub placed: usize,
    pub held_out: usize,
    pub success_rate: f64,
    /// Eq. 3 said done with the block not placed.
    pub false_successes: usize,
    /// PCA and BPM, s (0 for replay).
    pub fit_seconds: f64,
}

pub fn run(args: &CoverageArgs) -> Result<()> {
    let report = measure(args)?;
    if let Some(path) = &args.plot {
        let svg = plot(&report)?;
        vtp_files::write_atomically(path, svg.as_bytes(), vtp_files::Access::Shared)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_report(&report);
    }
    Ok(())
}

/// An arm's episodes and model.
struct Arm {
    episodes: Vec<EpisodeSummary>,
    corrections: usize,
    model: Option<Model>,
}

fn measure(args: &CoverageArgs) -> Result<CoverageReport> {
    let started = Instant::now();
    let progress = Bars::new(args.json);
    let spool_dir = tempfile::tempdir()?;
    let spool = Spool::open(spool_dir.path())?;
    let cell: CellId = "cell-1".parse()?;
    let task: TaskId = "push".parse()?;
    let held_out = scenario::held_out_starts(args.seed, args.held_out as usize);
    let training = scenario::home_starts(args.seed, args.rounds as usize);
    // Each of the three curves is scored at the start and after each
    // episode it adds, up to `--episodes`.
    let arms = if args.corrections_only { 1 } else { 3 };
    let full = args.episodes as usize;
    let points = 1 + full.saturating_sub(HOME_DEMONSTRATION_STARTS.len()) as u64;
    let total = arms * points * held_out.len() as u64;
    let bar = progress.bar("coverage", total);
    let mut base = Vec::new();
    let mut starts_taught: Vec<StartPose> = Vec::new();
    for (index, start) in HOME_DEMONSTRATION_STARTS.iter().enumerate() {
        base.push(teach_one(&spool, &cell, &task, start, index as u64 + 1)?.summary);
        starts_taught.push(*start);
    }
    let mut corrections = Arm {
        episodes: base.clone(),
        corrections: 0,
        model: None,
    };
    let mut fresh = Arm {
        episodes: base,
        corrections: 0,
        model: None,
    };
    let (demonstration_copies, correction_copies) = copies_for(args.correction_weight);
    let score = |arm: &mut Arm, round: u32| -> Result<CoveragePoint> {
        let demonstrations = arm.episodes.len() - arm.corrections;
        let fitted: Vec<Fitted> = (0..arm.episodes.len())
            .map(|index| match index < demonstrations {
                true => Fitted {
                    copies: demonstration_copies,
                    tail: None,
                },
                false => Fitted {
                    copies: correction_copies,
                    tail: (args.correction_tail > 0).then_some(args.correction_tail),
                },
            })
            .collect();
        let (model, frames, fit_seconds) = fit(&spool, &arm.episodes, &fitted)?;
        let (placed, false_successes) = score_model(&model, &held_out, &bar)?;
        arm.model = Some(model);
        Ok(point(
            round,
            arm,
            frames,
            placed,
            false_successes,
            fit_seconds,
            held_out.len(),
        ))
    };
    let mut rounds = CorrectionRounds::default();
    let mut corrections_curve = vec![score(&mut corrections, 0)?];
    let mut fresh_curve = Vec::new();
    let mut replay_curve = Vec::new();
    if !args.corrections_only {
        fresh_curve.push(score(&mut fresh, 0)?);
        replay_curve.push(score_replay(
            &spool,
            &fresh,
            &starts_taught,
            &held_out,
            0,
            &bar,
        )?);
    }
    for (index, start) in training.iter().enumerate() {
        let round = index as u32 + 1;
        let seed = 100 + u64::from(round);
        let fresh_full = args.corrections_only || fresh.episodes.len() >= full;
        if corrections.episodes.len() >= full && fresh_full {
            break;
        }
        if corrections.episodes.len() < full {
            bar.set_message(format!("round {round}: corrections"));
            let by = if args.retake_failures {
                CorrectBy::Retaking
            } else {
                CorrectBy::TakingOver
            };
            let correcting = Correcting {
                by,
                inspect: args.operator_inspects,
            };
            match correct(&spool, &cell, &task, &corrections, *start, seed, correcting)? {
                Round::Corrected(episode) => {
                    corrections.episodes.push(episode);
                    corrections.corrections += 1;
                    corrections_curve.push(score(&mut corrections, round)?);
                }
                Round::NotStopped => rounds.not_stopped += 1,
                Round::Unrecovered => rounds.unrecovered += 1,
            }
            rounds.played = round;
        }
        if fresh_full {
            continue;
        }
        bar.set_message(format!("round {round}: a fresh demonstration"));
        // A demonstration the operator gave up on is not one.
        if let Ok(taught) = teach_one(&spool, &cell, &task, start, seed) {
            fresh.episodes.push(taught.summary);
            starts_taught.push(*start);
            fresh_curve.push(score(&mut fresh, round)?);
            replay_curve.push(score_replay(
                &spool,
                &fresh,
                &starts_taught,
                &held_out,
                round,
                &bar,
            )?);
        }
    }
    bar.finish_with_message("done");
    Ok(CoverageReport {
        seed: args.seed,
        correction_weight: args.correction_weight,
        correction_tail: args.correction_tail,
        retake_failures: args.retake_failures,
        operator_inspects: args.operator_inspects,
        held_out_starts: held_out,
        corrections: corrections_curve,
        correction_rounds: rounds,
        episodes_per_arm: args.episodes,
        fresh_demonstrations: fresh_curve,
        replay: replay_curve,
        seconds: started.elapsed().as_secs_f64(),
    })
}

fn point(
    round: u32,
    arm: &Arm,
    frames: usize,
    placed: usize,
    false_successes: usize,
    fit_seconds: f64,
    held_out: usize,
) -> CoveragePoint {
    CoveragePoint {
        round,
        episodes: arm.episodes.len(),
        corrections: arm.corrections,
        frames,
        placed,
        held_out,
        success_rate: placed as f64 / held_out.max(1) as f64,
        false_successes,
        fit_seconds,
    }
}

/// How an episode enters an arm's fit.
struct Fitted {
    /// Times it is fitted (its weight).
    copies: usize,
    /// Only its last this many frames (a correction's `--correction-tail`).
    tail: Option<usize>,
}

/// The trainer's fit of `episodes` as `fitted` says for each, with a
/// job's parameters; the frames are those fitted (copies not counted).
fn fit(
    spool: &Spool,
    episodes: &[EpisodeSummary],
    fitted: &[Fitted],
) -> Result<(Model, usize, f64)> {
    let steps = episodes
        .iter()
        .zip(fitted)
        .map(|(e, fitted)| {
            let mut steps = spool.read(&e.cell, e.episode)?.all_steps()?;
            if let Some(tail) = fitted.tail {
                steps.drain(..steps.len().saturating_sub(tail));
            }
            Ok(steps)
        })
        .collect::<Result<Vec<_>>>()?;
    let frames = steps.iter().map(Vec::len).sum();
    let demonstrations: Vec<Demonstration> = steps
        .iter()
        .zip(fitted)
        .flat_map(|(s, fitted)| std::iter::repeat_n(s, fitted.copies))
        .map(|s| Demonstration::from_steps(s))
        .collect();
    let spec = JobSpec::paper("cell-1".parse()?, "push".parse()?);
    let config = FitConfig::of_job(&spec);
    let started = Instant::now();
    let outcome = fit_model(ImageSize::VGA, &demonstrations, &config, &mut |_| {
        ControlFlow::Continue(())
    })?;
    Ok((outcome.model, frames, started.elapsed().as_secs_f64()))
}

/// Held-out starts placed by `model`, and its false successes.
fn score_model(
    model: &Model,
    starts: &[StartPose],
    bar: &crate::progress::Progress,
) -> Result<(usize, usize)> {
    let runs: Vec<(StartPose, EvaluationConfig)> = starts
        .iter()
        .enumerate()
        .map(|(index, start)| (*start, scenario::held_out_playback(index)))
        .collect();
    let (mut placed, mut false_successes) = (0, 0);
    for (_, played) in evaluate_all(model, &runs, &|| bar.inc(1)) {
        let played = played?;
        placed += usize::from(played.terminated && played.placed());
        false_successes += usize::from(played.false_success());
    }
    Ok((placed, false_successes))
}

/// Conventional replay: from each held-out start, the fresh arm's
/// demonstration whose block started nearest, open loop.
fn score_replay(
    spool: &Spool,
    arm: &Arm,
    taught_from: &[StartPose],
    starts: &[StartPose],
    round: u32,
    bar: &crate::progress::Progress,
) -> Result<CoveragePoint> {
    let (mut placed, mut false_successes) = (0, 0);
    for (index, start) in starts.iter().enumerate() {
        let nearest = taught_from
            .iter()
            .enumerate()
            .min_by(|(_, a), (_, b)| {
                let distance = |s: &StartPose| {
                    (s.block.x_mm - start.block.x_mm).hypot(s.block.y_mm - start.block.y_mm)
                };
                distance(a).total_cmp(&distance(b))
            })
            .map(|(i, _)| i)
            .ok_or_else(|| anyhow!("no demonstration to replay"))?;
        let episode = &arm.episodes[nearest];
        let reader = spool.read(&episode.cell, episode.episode)?;
        let config = scenario::held_out_playback(index);
        let replayed = evaluate_replay(&reader, *start, &config)?;
        // Replay has no eq. 3: it ends where the taught movements end.
        placed += usize::from(replayed.placed());
        false_successes += usize::from(replayed.false_success());
        bar.inc(1);
    }
    Ok(point(
        round,
        arm,
        0,
        placed,
        false_successes,
        0.0,
        starts.len(),
    ))
}

/// How the corrections arm corrects its playbacks.
#[derive(Clone, Copy)]
struct Correcting {
    by: CorrectBy,
    /// The operator rejects a playback eq. 3 ended with the part off.
    inspect: bool,
}

/// What a round's playback of the corrections arm gave.
enum Round {
    /// Eq. 3 ended it: nothing to correct.
    NotStopped,
    /// Stopped, and the operator's takeover placed the part: a correction.
    Corrected(EpisodeSummary),
    /// Stopped, and the takeover did not place the part (pushed past the
    /// goal or turned: a pusher cannot pull it back): no episode.
    Unrecovered,
}

/// Plays `arm`'s model from `start`; a playback that stops short is
/// corrected by the scripted operator as `correcting` says (taking it over
/// or retaking it; with the operator inspecting, a playback eq. 3 ended
/// with the part off is corrected too), and the correction kept if the
/// operator ended it with the part placed.
fn correct(
    spool: &Spool,
    cell: &CellId,
    task: &TaskId,
    arm: &Arm,
    start: StartPose,
    seed: u64,
    correcting: Correcting,
) -> Result<Round> {
    let model = arm.model.as_ref().context("the arm has a model")?;
    let operator = OperatorConfig {
        seed,
        ..OperatorConfig::default()
    };
    let takeover = TakeoverConfig {
        teach: TeachConfig::scripted(cell.clone(), task.clone(), &operator),
        operator,
        played: PlayedModel {
            version: None,
            artifact: ContentHash::of(&model.encode()),
            started_unix_ms: vtp_auth::now_unix_ms(),
        },
        by: correcting.by,
        inspect: correcting.inspect,
    };
    let config = EvaluationConfig::lockstep(GOAL, Lamps::original(), seed);
    let result = evaluate_and_correct(model, start, &config, &takeover, spool)?;
    Ok(match result.correction {
        Some(correction) if correction.placed() => Round::Corrected(correction.episode),
        Some(_) => Round::Unrecovered,
        None if result.abandoned.is_some() => Round::Unrecovered,
        None => Round::NotStopped,
    })
}

fn print_report(report: &CoverageReport) {
    println!(
        "Success from {} held-out starts (hand at home, block at random: x 255-275 mm, y -20-50 mm, \
         +-10 deg), seed {}",
        report.held_out_starts.len(),
        report.seed
    );
    let (corrected_by, not_recovered, added) = if report.retake_failures {
        (
            "stopped playbacks retaken (the start taught again from its beginning: a whole \
             demonstration where the model failed)"
                .to_owned(),
            "retakes not placed",
            "retakes",
        )
    } else {
        (
            format!(
                "corrections from failed playbacks (each weighs {} of a demonstration){}",
                match copies_for(report.correction_weight) {
                    (1, 1) => "as much as one".to_owned(),
                    (1, n) => format!("{n} times as much as one"),
                    (n, _) => format!("1/{n}"),
                },
                match report.correction_tail {
                    0 => String::new(),
                    tail => format!(", its last {tail} frames"),
                }
            ),
            "stopped and not recovered by the takeover",
            "corrections",
        )
    };
    let rounds = &report.correction_rounds;
    let weighed = format!(
        "{corrected_by}: {} training starts played, {} not stopped, {} {not_recovered}, {} \
         {added} (each arm stops at {} episodes)",
        rounds.played,
        rounds.not_stopped,
        rounds.unrecovered,
        report
            .corrections
            .last()
            .map_or(0, |point| point.corrections),
        report.episodes_per_arm
    );
    for (name, curve) in [
        (weighed.as_str(), &report.corrections),
        (
            "fresh demonstrations (the paper's remedy)",
            &report.fresh_demonstrations,
        ),
        (
            "conventional replay of the nearest demonstration",
            &report.replay,
        ),
    ] {
        if curve.is_empty() {
            continue;
        }
        println!();
        println!("{name}");
        println!(
            "  {:>5}  {:>8}  {:>11}  {:>6}  {:>15}  {:>6}  {:>6}",
            "round", "episodes", "corrections", "frames", "placed", "false", "fit s"
        );
        for point in curve {
            println!(
                "  {:>5}  {:>8}  {:>11}  {:>6}  {:>15}  {:>6}  {:>6.1}",
                point.round,
                point.episodes,
                point.corrections,
                point.frames,
                format!(
                    "{} of {} ({:.0} %)",
                    point.placed,
                    point.held_out,
                    100.0 * point.success_rate
                ),
                point.false_successes,
                point.fit_seconds
            );
        }
    }
    println!();
    println!("{:.0} s in all", report.seconds);
}

/// The three curves: held-out success (%) against episodes.
fn plot(report: &CoverageReport) -> Result<String> {
    let most = [
        &report.corrections,
        &report.fresh_demonstrations,
        &report.replay,
    ]
    .iter()
    .flat_map(|curve| curve.iter().map(|p| p.episodes))
    .max()
    .unwrap_or(2)
    .max(3);
    crate::demo::svg((640, 420), "the coverage curves", |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("Held-out success against episodes", ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(1.5f64..most as f64 + 0.5, 0f64..100f64)?;
        chart
            .configure_mesh()
            // Episodes are whole: one tick each.
            .x_labels(most)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .x_desc("episodes fitted (demonstrations and corrections)")
            .y_desc("held-out starts placed, %")
            .draw()?;
        for (name, curve, colour) in [
            ("corrections", &report.corrections, RGBColor(40, 90, 220)),
            (
                "fresh demonstrations",
                &report.fresh_demonstrations,
                RGBColor(30, 160, 60),
            ),
            (
                "replay of the nearest",
                &report.replay,
                RGBColor(150, 150, 150),
            ),
        ] {
            let points: Vec<(f64, f64)> = curve
                .iter()
                .map(|p| (p.episodes as f64, 100.0 * p.success_rate))
                .collect();
            chart
                .draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(2))
                });
            chart.draw_series(
                points
                    .into_iter()
                    .map(|p| Circle::new(p, 3, colour.filled())),
            )?;
        }
        crate::demo::legend(&mut chart, SeriesLabelPosition::UpperLeft)
    })
}
