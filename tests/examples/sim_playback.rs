//! Diagnostic, not a test: teach two demonstrations on the simulated cell
//! with the scripted operator, fit a model per lighting measure, and play
//! each back in-process (policy -> world, no edge agent, no MXT, but the
//! edge loop's rules: envelope clamp, novelty stop, time limit) from the
//! demonstrations' starts, their midpoint and a spread of starts inside and
//! outside the demonstrations' range, under `original` and `darker` lamps.
//! Prints one line per playback and a summary per model and lamps.
//!
//!     cargo run --release -p vtp-tests --example sim_playback [none|normalize|diversify|all]
//!
//! Environment: STARTS=core plays only the demos' starts and midpoint;
//! LAMPS=original|darker one lamp setting; TOL and PAT set BPM's relative
//! tolerance and patience; PSEED the playback camera's noise seed (1 = the
//! teaching seed); MAXSTEPS the time limit in ticks (default 1800, the
//! edge's 60 s); NOVELTY overrides the model's novelty stop level (`inf`:
//! never); WORKERS playback threads (default 2); TRACE prints demonstration
//! 1's playback beside its teaching every 10 steps (TRACE=k: start k, beside
//! its demonstration if it is one's start). ALIGNED: the blocks turned to
//! face the goal, the hand behind (one smooth push each). VARY=seed: play
//! on a run-to-run variation of the cell (friction, placement), as
//! `vtp_edge::evaluation` does. REPEAT, DIST, CORR,
//! PROP, DFROM: more and disturbed demonstrations (see `teach`); COMPONENTS,
//! PNOISE, PCOPIES: the fit's components and previous-movement noise; TS,
//! TP: eq. 3's thresholds; ONLY=1 fits on demonstration 1 alone (Table I).
//!
//! Error: distance of the block's centre from the goal (the operator's
//! target), and for the demos' starts also from where that demonstration
//! ended (the paper's definition).

use std::ops::ControlFlow;
use std::sync::Mutex;
use vtp_edge::playback::{PlaybackConfig, TaughtWorkspace, advance_target, clamp_step};
use vtp_policy::{ComponentPrecision, Policy};
use vtp_proto::{ImageSize, LightingMeasure, Model};
use vtp_sim::camera::{Camera, CameraConfig};
use vtp_sim::disturbance::{Disturbance, DisturbanceConfig};
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_sim::teach::{SimDemonstration, Task, demonstrate_disturbed};
use vtp_sim::world::{BlockPose, World, WorldConfig};
use vtp_trainer::fit::{Demonstration, FitConfig, fit_model};

use vtp_sim::scenario::GOAL_MM as GOAL;
const GOAL_POSE: BlockPose = BlockPose {
    x_mm: GOAL[0],
    y_mm: GOAL[1],
    theta_rad: 0.0,
};

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The demonstrations' tasks: block at (265, y), hand 65 mm behind and
/// offset sideways, as in the edge tests; with `ALIGNED` set, the block is
/// turned to face the goal and the hand 65 mm behind it along that line.
fn demo_tasks() -> [Task; 2] {
    if std::env::var_os("ALIGNED").is_some() {
        return [
            aligned_task(265.0, -10.0, None),
            aligned_task(265.0, 40.0, None),
        ];
    }
    [task(265.0, -10.0, -20.0), task(265.0, 40.0, 10.0)]
}

fn task(x: f32, y: f32, hand_offset_y: f32) -> Task {
    Task {
        block: BlockPose {
            x_mm: x,
            y_mm: y,
            theta_rad: 0.0,
        },
        hand_mm: [x - 65.0, y + hand_offset_y],
        goal_mm: GOAL,
    }
}

/// Block at (x, y) turned by `theta` (default: facing the goal), hand
/// 65 mm behind its centre along its axis.
fn aligned_task(x: f32, y: f32, theta: Option<f32>) -> Task {
    let theta = theta.unwrap_or_else(|| (GOAL[1] - y).atan2(GOAL[0] - x));
    Task {
        block: BlockPose {
            x_mm: x,
            y_mm: y,
            theta_rad: theta,
        },
        hand_mm: [x - 65.0 * theta.cos(), y - 65.0 * theta.sin()],
        goal_mm: GOAL,
    }
}

/// A start at fraction `s` of the way from demo 1's start to demo 2's (in
/// [0, 1] inside their range), shifted `dx` mm along x.
fn between(s: f32, dx: f32) -> Task {
    let [a, b] = demo_tasks();
    let lerp = |p: f32, q: f32| p + (q - p) * s;
    if std::env::var_os("ALIGNED").is_some() {
        return aligned_task(
            a.block.x_mm + dx,
            lerp(a.block.y_mm, b.block.y_mm),
            Some(lerp(a.block.theta_rad, b.block.theta_rad)),
        );
    }
    task(
        a.block.x_mm + dx,
        lerp(a.block.y_mm, b.block.y_mm),
        lerp(a.hand_mm[1] - a.block.y_mm, b.hand_mm[1] - b.block.y_mm),
    )
}

struct Start {
    name: String,
    task: Task,
    /// Inside the range of the demonstrations' starts.
    inside: bool,
    /// Index of the demonstration it is the start of.
    demo: Option<usize>,
}

fn starts(core_only: bool) -> Vec<Start> {
    let [a, b] = demo_tasks();
    let mut starts = vec![
        Start {
            name: "demo1".into(),
            task: a,
            inside: true,
            demo: Some(0),
        },
        Start {
            name: "demo2".into(),
            task: b,
            inside: true,
            demo: Some(1),
        },
        Start {
            name: "middle".into(),
            task: between(0.5, 0.0),
            inside: true,
            demo: None,
        },
    ];
    if core_only {
        return starts;
    }
    if std::env::var("STARTS").as_deref() == Ok("wide") {
        return wide_starts(starts);
    }
    // Inside: between the two starts, and up to 5 mm nearer or farther.
    for s in [0.1, 0.3, 0.5, 0.7, 0.9] {
        for dx in [-5.0, 0.0, 5.0] {
            if s == 0.5 && dx == 0.0 {
                continue; // the midpoint, above
            }
            starts.push(Start {
                name: format!("in s={s:.1} dx={dx:+.0}"),
                task: between(s, dx),
                inside: true,
                demo: None,
            });
        }
    }
    // Outside: beyond either start sideways, or farther back / nearer.
    for (s, dx) in [
        (-0.2, 0.0),
        (-0.4, 0.0),
        (1.2, 0.0),
        (1.4, 0.0),
        (0.5, -15.0),
        (0.5, 15.0),
        (0.0, -15.0),
        (1.0, 15.0),
    ] {
        starts.push(Start {
            name: format!("out s={s:.1} dx={dx:+.0}"),
            task: between(s, dx),
            inside: false,
            demo: None,
        });
    }
    starts
}

/// STARTS=wide: the core starts plus a seeded spread of blocks in x
/// 255-275, y -20..50, theta +-10 deg, half with the hand placed as the
/// demonstrations place it (65 mm behind, offset interpolated) and half from
/// the home pose (200, 10).
fn wide_starts(mut starts: Vec<Start>) -> Vec<Start> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(env("SSEED", 7));
    let count: usize = env("COUNT", 40);
    let [a, b] = demo_tasks();
    for index in 0..count {
        let x: f32 = rng.random_range(255.0..275.0);
        let y: f32 = rng.random_range(-20.0..50.0);
        let theta: f32 = rng.random_range(-10.0f32..10.0).to_radians();
        let s = (y - a.block.y_mm) / (b.block.y_mm - a.block.y_mm);
        let inside = (0.0..=1.0).contains(&s) && (260.0..=270.0).contains(&x);
        let home = index % 2 == 1;
        let hand = if home {
            [200.0, 10.0]
        } else {
            let offset = (a.hand_mm[1] - a.block.y_mm)
                + ((b.hand_mm[1] - b.block.y_mm) - (a.hand_mm[1] - a.block.y_mm))
                    * s.clamp(0.0, 1.0);
            [x - 65.0, y + offset]
        };
        starts.push(Start {
            name: format!(
                "w{index} {x:.0},{y:.0},{:+.0}{}",
                theta.to_degrees(),
                if home { " home" } else { "" }
            ),
            task: Task {
                block: BlockPose {
                    x_mm: x,
                    y_mm: y,
                    theta_rad: theta,
                },
                hand_mm: hand,
                goal_mm: GOAL,
            },
            inside,
            demo: None,
        });
    }
    starts
}

/// DUMP=FILE: the per-frame calibration data of each demonstration
/// against its own goal (dE_S, dE_P, block error and turn) as CSV.
fn dump_demonstrations(model: &Model, demos: &[SimDemonstration], lighting: &LightingMeasure) {
    let Ok(path) = std::env::var("DUMP") else {
        return;
    };
    use std::io::Write;
    let mut out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(format!("{path}.demos.csv"))
        .unwrap();
    let goals = &model.termination.goals;
    for (i, a) in goals.iter().enumerate() {
        for (j, b) in goals.iter().enumerate().skip(i + 1) {
            eprintln!(
                "goal {i} hand {:?} vs goal {j} hand {:?}: dE_S {:.1}, dE_P {:.2}",
                a.hand_mm,
                b.hand_mm,
                vtp_policy::termination::score_error(&a.scores, &b.scores),
                vtp_policy::termination::position_error(a.hand_mm, b.hand_mm)
            );
        }
    }
    let mut policy = Policy::new(model, ComponentPrecision::Int8).unwrap();
    for (d, demo) in demos.iter().enumerate() {
        let goal = &model.termination.goals[d.min(model.termination.goals.len() - 1)];
        let end_hand = *demo.hand_mm.last().unwrap();
        for (t, frame) in demo.frames.iter().enumerate() {
            let scores = policy.encode(frame).unwrap().to_vec();
            let des = vtp_policy::termination::score_error(&scores, &goal.scores);
            let hand = demo.hand_mm[t];
            let dep = (hand[0] - end_hand[0]).hypot(hand[1] - end_hand[1]);
            let block = demo.blocks[t];
            writeln!(
                out,
                "{lighting:?},{d},{t},{des:.1},{dep:.3},{:.3},{:.3},{:.2},{:.2}",
                block.distance_mm(&demo.final_block),
                block.distance_mm(&GOAL_POSE),
                block.angle_error_rad(&GOAL_POSE).to_degrees(),
                demo.movements[t][0].hypot(demo.movements[t][1]),
            )
            .unwrap();
        }
    }
}

/// The demonstrations: `REPEAT` (default 1) rounds over the two starts;
/// with `DIST` > 0 (mm) the executed motion is disturbed (correlation
/// `CORR`) in every round from `DFROM` on (default 0: all rounds).
fn teach() -> Vec<SimDemonstration> {
    let mut camera = Camera::new(CameraConfig::default(), Lamps::original());
    let mut demos = Vec::new();
    let mut first = 0;
    let repeat: usize = env("REPEAT", 1);
    let disturbed_from: usize = env("DFROM", 0);
    for round in 0..repeat {
        for (i, task) in demo_tasks().iter().enumerate() {
            let seed = (round * 2 + i) as u64 + 1;
            let mut disturbance = Disturbance::new(DisturbanceConfig {
                deviation_mm: if round >= disturbed_from {
                    env("DIST", 0.0)
                } else {
                    0.0
                },
                correlation: env("CORR", 0.0),
                proportional: std::env::var_os("PROP").is_some(),
                seed,
            });
            let demo = demonstrate_disturbed(
                &WorldConfig::default(),
                Some(&mut camera),
                *task,
                &OperatorConfig {
                    seed,
                    ..OperatorConfig::default()
                },
                &mut disturbance,
                first,
            );
            first += demo.frames.len() as u64;
            let turns = demo
                .movements
                .windows(2)
                .filter(|pair| pair[0][0] * pair[1][0] < 0.0 || pair[0][1] * pair[1][1] < 0.0)
                .count();
            eprintln!(
                "demo {} (round {round}): {} frames, reached {}, final {:?} ({:.2} mm from the goal), {} sign changes of a movement axis",
                i + 1,
                demo.frames.len(),
                demo.reached,
                demo.final_block,
                demo.final_block.distance_mm(&GOAL_POSE),
                turns
            );
            demos.push(demo);
        }
    }
    demos
}

fn fit(demos: &[SimDemonstration], lighting: LightingMeasure) -> Model {
    let borrowed: Vec<Demonstration> = demos
        .iter()
        .map(|d| Demonstration {
            frames: d.frames.iter().map(Vec::as_slice).collect(),
            movements: d.movements.clone(),
            hand_mm: d.hand_mm.clone(),
        })
        .collect();
    let defaults = FitConfig::default();
    let t = std::time::Instant::now();
    let outcome = fit_model(
        ImageSize::VGA,
        &borrowed,
        &FitConfig {
            lighting: lighting.clone(),
            bpm: vtp_proto::BpmParams {
                relative_tolerance: env("TOL", defaults.bpm.relative_tolerance),
                patience: env("PAT", defaults.bpm.patience),
                ..defaults.bpm.clone()
            },
            components: env("COMPONENTS", defaults.components),
            score_threshold: std::env::var("TS").ok().and_then(|v| v.parse().ok()),
            position_threshold_mm: std::env::var("TP").ok().and_then(|v| v.parse().ok()),
            previous_noise_mm: env("PNOISE", defaults.previous_noise_mm),
            previous_noise_copies: env("PCOPIES", defaults.previous_noise_copies),
            ..defaults
        },
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    eprintln!(
        "fit {lighting:?}: {:.2} s, {} training images, bpm epochs {} residual {:.5} stop {:?}, T_S {:.0}, T_P {:.2}, floor {:.1}, novelty stop {:.2}",
        t.elapsed().as_secs_f64(),
        outcome.model.training.training_images,
        outcome.bpm.epochs,
        outcome.bpm.final_residual,
        outcome.bpm.stop_reason,
        outcome.model.termination.score_threshold,
        outcome.model.termination.position_threshold_mm,
        outcome
            .model
            .calibration
            .as_ref()
            .map_or(f32::NAN, |c| c.noise_floor),
        outcome.model.novelty.stop_threshold,
    );
    outcome.model
}

struct Run {
    terminated: bool,
    cause: String,
    steps: u32,
    error_goal_mm: f32,
    error_demo_mm: Option<f32>,
    block: BlockPose,
    max_novelty: f32,
    final_score_error: f32,
    /// Nearest eq. 3 came to holding: (closeness, dE_S, dE_P, block error).
    nearest: (f32, f32, f32, f32),
}

/// The edge's playback loop (`vtp_edge::playback::play`) in-process: the
/// hand goes exactly where it is sent.
fn play(
    model: &Model,
    start: &Start,
    lamps: Lamps,
    demos: &[SimDemonstration],
    trace: bool,
) -> Run {
    let task = start.task;
    // VARY=seed: a run-to-run variation of the cell (friction, placement),
    // as `vtp_edge::evaluation` plays on.
    let mut world = match std::env::var("VARY")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
    {
        Some(seed) => {
            let variation = vtp_sim::world::Variation::of(seed);
            World::new(
                &variation.apply(&WorldConfig::default()),
                variation.place(task.block),
                task.hand_mm,
            )
        }
        None => World::new(&WorldConfig::default(), task.block, task.hand_mm),
    };
    let mut camera = Camera::new(
        CameraConfig {
            seed: env("PSEED", 99),
            ..CameraConfig::default()
        },
        lamps,
    );
    let mut policy = Policy::new(model, ComponentPrecision::Int8).unwrap();
    let novelty_stop: f32 = env("NOVELTY", model.novelty.stop_threshold);
    let max_steps: u32 = env("MAXSTEPS", 1800);
    // The edge's clamp, with its default margins.
    let clamp = PlaybackConfig {
        novelty_stop: Some(novelty_stop),
        max_steps: max_steps as u64,
        ..PlaybackConfig::default()
    };
    // The edge's safety rules and watchdog on what each tick saw.
    let mut monitor = vtp_edge::playback::SafetyMonitor::for_model(&clamp, model);
    let mut target = task.hand_mm;
    let mut previous = [0.0f32, 0.0];
    let mut steps = 0;
    let mut cause = String::from("time limit");
    let mut terminated = false;
    let mut max_novelty = 0f32;
    let mut final_score_error = f32::NAN;
    // Nearest eq. 3 came to holding: (closeness, dE_S, dE_P, block error).
    let mut nearest = (f32::INFINITY, 0.0, 0.0, 0.0);
    let mut frame = vec![0u8; ImageSize::VGA.pixels()];
    let mut trace_rows = String::new();
    for step in 0..max_steps {
        camera.render_into(&world, step as u64, &mut frame);
        let hand = world.hand_mm();
        let decision = policy.step(&frame, previous, hand).unwrap();
        steps = step + 1;
        max_novelty = max_novelty.max(decision.novelty);
        final_score_error = decision.termination.score_error;
        let closeness = (decision.termination.score_error / model.termination.score_threshold)
            .max(decision.termination.position_error_mm / model.termination.position_threshold_mm);
        if closeness < nearest.0 {
            nearest = (
                closeness,
                decision.termination.score_error,
                decision.termination.position_error_mm,
                world.block().distance_mm(&GOAL_POSE),
            );
        }
        {
            use std::fmt::Write;
            let block = world.block();
            let _ = writeln!(
                trace_rows,
                "{},{step},{:.1},{:.3},{},{:.3},{:.2},{:.3},{:.1},{:.1},{:.3},{:.3}",
                start.name,
                decision.termination.score_error,
                decision.termination.position_error_mm,
                decision.termination.goal,
                block.distance_mm(&GOAL_POSE),
                block.angle_error_rad(&GOAL_POSE).to_degrees(),
                decision.novelty,
                hand[0],
                hand[1],
                decision.movement[0],
                decision.movement[1],
            );
        }
        if trace && step % 10 == 0 {
            let taught = |values: &[[f32; 2]]| {
                values
                    .get(step as usize)
                    .map_or("[-]".to_owned(), |v| format!("[{:.2}, {:.2}]", v[0], v[1]))
            };
            let block = world.block();
            eprintln!(
                "  t={step} out [{:.2}, {:.2}] taught {} hand [{:.1}, {:.1}] taught {} block [{:.1}, {:.1}, {:+.2}] novelty {:.3} dES {:.0} dEP {:.1} goal {}",
                decision.movement[0],
                decision.movement[1],
                taught(&demos[start.demo.unwrap_or(0)].movements),
                hand[0],
                hand[1],
                taught(&demos[start.demo.unwrap_or(0)].hand_mm),
                block.x_mm,
                block.y_mm,
                block.theta_rad,
                decision.novelty,
                decision.termination.score_error,
                decision.termination.position_error_mm,
                decision.termination.goal,
            );
        }
        if decision.reached_goal {
            terminated = true;
            cause = "terminated".into();
            break;
        }
        let tick = vtp_edge::playback::TickObservation {
            frame_wait: std::time::Duration::ZERO,
            compute: std::time::Duration::ZERO,
            novelty: decision.novelty,
            divergence_mm: 0.0,
            operator_stop: false,
            steps: steps as u64,
            score_error: decision.termination.score_error,
            position_error_mm: decision.termination.position_error_mm,
            hand_mm: hand,
        };
        if let Some(stop) = monitor.check(&tick) {
            let (closest, at) = monitor.closest_view();
            cause = format!("{} [closest {closest:.0}@{at}]", stop.name());
            break;
        }
        let movement = clamp_step(&clamp, &model.envelope, decision.movement);
        let workspace = TaughtWorkspace::of(&model.envelope, clamp.workspace_margin_mm);
        if let Err(stop) = advance_target(&workspace, &mut target, movement) {
            cause = stop.name().into();
            break;
        }
        world.step(target);
        previous = movement;
    }
    if let Ok(path) = std::env::var("DUMP") {
        use std::io::Write;
        let mut out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(format!("{path}.{lamps}.runs.csv"))
            .unwrap();
        out.write_all(trace_rows.as_bytes()).unwrap();
    }
    let block = world.block();
    Run {
        terminated,
        cause,
        steps,
        error_goal_mm: block.distance_mm(&GOAL_POSE),
        error_demo_mm: start.demo.map(|d| block.distance_mm(&demos[d].final_block)),
        block,
        max_novelty,
        final_score_error,
        nearest,
    }
}

fn main() {
    let measures = match std::env::args().nth(1).as_deref() {
        Some("normalize") => vec![LightingMeasure::Normalize],
        Some("diversify") => vec![LightingMeasure::Diversify {
            gammas: vec![0.8, 0.9, 1.1, 1.2],
        }],
        Some("all") => vec![
            LightingMeasure::None,
            LightingMeasure::Normalize,
            LightingMeasure::Diversify {
                gammas: vec![0.8, 0.9, 1.1, 1.2],
            },
        ],
        _ => vec![LightingMeasure::None],
    };
    let lamp_settings = match std::env::var("LAMPS").as_deref() {
        Ok("original") => vec![Lamps::original()],
        Ok("darker") => vec![Lamps::darker()],
        _ => vec![Lamps::original(), Lamps::darker()],
    };
    let demos = teach();
    let starts = starts(std::env::var("STARTS").as_deref() == Ok("core"));
    let workers: usize = env("WORKERS", 2);
    let mut summary = Vec::new();
    for lighting in measures {
        // ONLY=1: fit on demonstration 1 alone, as Table I does.
        let fitted = if std::env::var("ONLY").as_deref() == Ok("1") {
            &demos[..1]
        } else {
            &demos[..]
        };
        let model = fit(fitted, lighting.clone());
        dump_demonstrations(&model, fitted, &lighting);
        for &lamps in &lamp_settings {
            let next = Mutex::new(0usize);
            let runs: Mutex<Vec<(usize, Run)>> = Mutex::new(Vec::new());
            std::thread::scope(|scope| {
                for _ in 0..workers.max(1) {
                    scope.spawn(|| {
                        loop {
                            let index = {
                                let mut next = next.lock().unwrap();
                                *next += 1;
                                *next - 1
                            };
                            let Some(start) = starts.get(index) else {
                                break;
                            };
                            // TRACE=k traces start k (default 0).
                            let trace = std::env::var("TRACE")
                                .is_ok_and(|v| v.parse().unwrap_or(0) == index)
                                && lamps == Lamps::original();
                            let run = play(&model, start, lamps, &demos, trace);
                            runs.lock().unwrap().push((index, run));
                        }
                    });
                }
            });
            let mut runs = runs.into_inner().unwrap();
            runs.sort_by_key(|(index, _)| *index);
            for (index, run) in &runs {
                let start = &starts[*index];
                eprintln!(
                    "{lighting:?} {lamps} {:<16} {:<10} after {:4} steps: error {:5.2} mm{} (block {:.1}, {:.1}, {:+.3} rad), dES {:.0}, max novelty {:.2}; nearest eq. 3: dES {:.0} dEP {:.1} error {:.2}",
                    start.name,
                    run.cause,
                    run.steps,
                    run.error_goal_mm,
                    run.error_demo_mm
                        .map(|e| format!(" ({e:.2} mm from its demo's end)"))
                        .unwrap_or_default(),
                    run.block.x_mm,
                    run.block.y_mm,
                    run.block.theta_rad,
                    run.final_score_error,
                    run.max_novelty,
                    run.nearest.1,
                    run.nearest.2,
                    run.nearest.3,
                );
            }
            let group = |inside: bool| {
                let chosen: Vec<&Run> = runs
                    .iter()
                    .filter(|(index, _)| starts[*index].inside == inside)
                    .map(|(_, run)| run)
                    .collect();
                let terminated = chosen.iter().filter(|run| run.terminated).count();
                let within = chosen
                    .iter()
                    .filter(|run| run.terminated && run.error_goal_mm <= 2.0)
                    .count();
                let errors: Vec<f32> = chosen.iter().map(|run| run.error_goal_mm).collect();
                let median = {
                    let mut sorted = errors.clone();
                    sorted.sort_by(f32::total_cmp);
                    sorted.get(sorted.len() / 2).copied().unwrap_or(f32::NAN)
                };
                format!(
                    "{terminated}/{} terminated, {within} terminated within 2 mm, median error {median:.2} mm",
                    chosen.len()
                )
            };
            let demo_errors: Vec<String> = runs
                .iter()
                .filter(|(index, _)| {
                    starts[*index].demo.is_some() || starts[*index].name == "middle"
                })
                .map(|(index, run)| {
                    format!(
                        "{} {:.2} mm{}",
                        starts[*index].name,
                        run.error_goal_mm,
                        if run.terminated {
                            ""
                        } else {
                            " (not terminated)"
                        }
                    )
                })
                .collect();
            summary.push(format!(
                "{lighting:?} {lamps}: {}; inside {}; outside {}",
                demo_errors.join(", "),
                group(true),
                group(false)
            ));
        }
    }
    eprintln!("summary:");
    for line in summary {
        eprintln!("  {line}");
    }
}
