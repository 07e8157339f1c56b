use super::*;
use crate::simulated::{DriverClock, SimulatedCell, SimulatedCellConfig};
use crate::spool::Spool;
use crate::teach::{TeachConfig, teach};
use std::ops::ControlFlow;
use std::sync::OnceLock;
use vtp_sim::camera::CameraConfig;
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_sim::world::BlockPose;
use vtp_trainer::fit::{Demonstration, FitConfig, fit_model};

fn clean_tick() -> TickObservation {
    TickObservation {
        frame_wait: Duration::from_millis(30),
        compute: Duration::from_millis(1),
        novelty: 0.1,
        divergence_mm: 0.2,
        operator_stop: false,
        steps: 10,
        score_error: 500.0,
        position_error_mm: 20.0,
        hand_mm: [280.0, 15.0],
    }
}

/// One goal at (300, 15), approached along +x.
fn goal_along_x() -> Vec<GoalApproach> {
    vec![GoalApproach {
        hand_mm: [300.0, 15.0],
        direction: [1.0, 0.0],
    }]
}

/// A playback as the watchdog sees it: per tick, dE_S and the hand's x
/// (the hand at y = 15, level with the goal).
fn run_watchdog(ticks: &[(f32, f32)]) -> Option<(u64, StopCause)> {
    run_watchdog_at(ticks, 15.0)
}

/// The same with the hand at `hand_y`.
fn run_watchdog_at(ticks: &[(f32, f32)], hand_y: f32) -> Option<(u64, StopCause)> {
    let mut monitor = SafetyMonitor::new(&PlaybackConfig::default(), 0.5, goal_along_x());
    for (index, &(score_error, hand_x)) in ticks.iter().enumerate() {
        let tick = TickObservation {
            steps: index as u64 + 1,
            score_error,
            position_error_mm: (300.0 - hand_x).hypot(15.0 - hand_y),
            hand_mm: [hand_x, hand_y],
            ..clean_tick()
        };
        if let Some(cause) = monitor.check(&tick) {
            return Some((tick.steps, cause));
        }
    }
    None
}

#[test]
fn the_watchdog_stops_a_stalled_playback_within_3_s_of_its_closest_view() {
    // Converging to 200 at step 40, then stuck there with noise, the hand
    // still 10 mm short.
    let mut ticks: Vec<(f32, f32)> = (0..40)
        .map(|t| (1000.0 - 20.0 * t as f32, 250.0 + t as f32))
        .collect();
    ticks.extend((0..300).map(|t| (205.0 + (t % 3) as f32, 290.0)));
    let (step, cause) = run_watchdog(&ticks).expect("a stalled playback must be stopped");
    let StopCause::NoProgress {
        closest_score_error,
        closest_step,
        ..
    } = cause
    else {
        panic!("stopped by {cause}");
    };
    assert_eq!((closest_score_error, closest_step), (205.0, 41));
    assert!(step - closest_step < 90, "stopped at {step}");
    assert!(
        cause
            .to_string()
            .starts_with("no progress towards the goal for 2.0 s"),
        "{cause}"
    );
}

#[test]
fn the_watchdog_stops_a_view_that_drifts_while_the_hand_creeps() {
    // The hand creeps towards the goal (progress in dE_P) while the view
    // gets worse from step 30: the closest-view rule still stops it within
    // 85 ticks of the closest view.
    let ticks: Vec<(f32, f32)> = (0..300)
        .map(|t| {
            let view = if t < 30 {
                900.0 - 10.0 * t as f32
            } else {
                600.0 + t as f32
            };
            (view, 200.0 + 0.6 * t as f32)
        })
        .collect();
    let (step, cause) = run_watchdog(&ticks).expect("a drifting view must be stopped");
    assert!(
        matches!(
            cause,
            StopCause::NoProgress {
                closest_step: 30,
                ..
            }
        ),
        "{cause}"
    );
    assert_eq!(step, 30 + 85);
}

#[test]
fn the_watchdog_stops_an_overrun_past_the_goal() {
    // Approaching well, then pushing on past the goal at 0.2 mm a tick.
    // Straight through the goal, the hand is moving away from it once
    // 1.5 mm past; 5 mm beside it, the overrun rule stops it 3 mm past.
    let ticks: Vec<(f32, f32)> = (0..200)
        .map(|t| (900.0 - 4.0 * t as f32, 280.0 + 0.2 * t as f32))
        .collect();
    let (step, cause) = run_watchdog(&ticks).expect("an overrun must be stopped");
    assert!(matches!(cause, StopCause::Retreat { .. }), "{cause}");
    assert_eq!(step, 109);
    let (step, cause) = run_watchdog_at(&ticks, 20.0).expect("an overrun must be stopped");
    let StopCause::Overrun { past_mm, limit_mm } = cause else {
        panic!("stopped by {cause}");
    };
    assert!(past_mm > limit_mm && past_mm < limit_mm + 0.3, "{past_mm}");
    assert!((116..=117).contains(&step), "{step}");
    assert!(cause.to_string().contains("past the goal"), "{cause}");
}

#[test]
fn the_watchdog_stops_a_hand_moving_away_from_the_goal() {
    // The hand comes to 10 mm of the goal, then turns back at 0.2 mm a
    // tick (while the view still seems to improve).
    let ticks: Vec<(f32, f32)> = (0..200)
        .map(|t| {
            let x = if t < 50 {
                240.0 + t as f32
            } else {
                290.0 - 0.2 * (t - 50) as f32
            };
            (1500.0 - 5.0 * t as f32, x)
        })
        .collect();
    let (step, cause) = run_watchdog(&ticks).expect("a retreat must be stopped");
    assert!(matches!(cause, StopCause::Retreat { .. }), "{cause}");
    assert_eq!(step, 59);
}

/// A taught push from 60 mm to the goal with dE_S = 100 per mm.
fn taught_corridor() -> ViewCorridor {
    let distances: Vec<f32> = (0..=120).rev().map(|k| k as f32 * 0.5).collect();
    ViewCorridor::from_curves(&[vtp_proto::CalibrationCurve {
        score_errors: distances.iter().map(|d| 100.0 * d).collect(),
        position_errors_mm: distances,
    }])
}

#[test]
fn the_view_corridor_is_what_the_demonstrations_showed() {
    let corridor = taught_corridor();
    assert!((corridor.expected(10.0).unwrap() - 1000.0).abs() < 1e-3);
    assert!((corridor.expected(2.25).unwrap() - 225.0).abs() < 1e-3);
    assert_eq!(corridor.expected(45.0), None);
}

#[test]
fn the_watchdog_stops_a_part_ahead_of_the_hand() {
    let monitor = || {
        SafetyMonitor::new(&PlaybackConfig::default(), 0.5, goal_along_x())
            .with_corridor(taught_corridor(), 1.0)
    };
    let tick = |score_error: f32, hand_x: f32| TickObservation {
        score_error,
        position_error_mm: 300.0 - hand_x,
        hand_mm: [hand_x, 15.0],
        ..clean_tick()
    };
    // The hand 11 mm from the goal (T_P 1 mm): the demonstrations' view
    // 10 mm off was 1000 away; 800 is the part in the hand, 500 the part
    // well ahead of it.
    assert_eq!(monitor().check(&tick(800.0, 289.0)), None);
    let cause = monitor().check(&tick(500.0, 289.0)).expect("part ahead");
    assert!(
        matches!(cause, StopCause::PartAhead { fraction, hand_mm } if (fraction - 0.5).abs() < 1e-3 && (hand_mm - 11.0).abs() < 1e-3),
        "{cause}"
    );
    // Inside T_P eq. 3 judges, and beyond the reach nothing was taught.
    assert_eq!(monitor().check(&tick(10.0, 299.5)), None);
    assert_eq!(monitor().check(&tick(100.0, 250.0)), None);
}

#[test]
fn the_watchdog_leaves_a_converging_playback_alone() {
    // A slow start (the hand travels to the part: the view does not come
    // closer for 70 ticks, the hand does), then a steady approach.
    let mut ticks: Vec<(f32, f32)> = (0..70).map(|t| (1500.0, 230.0 + 0.5 * t as f32)).collect();
    ticks.extend((0..120).map(|t| (1500.0 - 11.0 * t as f32, 265.0 + 0.29 * t as f32)));
    assert_eq!(run_watchdog(&ticks), None);
    // Open-loop replay has no view errors: no watchdog.
    let replay: Vec<(f32, f32)> = (0..300).map(|_| (f32::NAN, 250.0)).collect();
    assert_eq!(run_watchdog(&replay), None);
}

#[test]
fn stop_causes_read_as_words_and_serialise_by_kind() {
    let cause = StopCause::Novelty {
        novelty: 0.6,
        limit: 0.5,
    };
    assert_eq!(
        cause.to_string(),
        "the view is unlike anything taught (novelty 0.600, limit 0.500)"
    );
    assert_eq!(
        serde_json::to_string(&cause).unwrap(),
        r#"{"kind":"novelty","novelty":0.6,"limit":0.5}"#
    );
    assert_eq!(
        StopCause::TimeLimit { steps: 1800 }.to_string(),
        "time limit: 1800 steps (60 s) without reaching the goal"
    );
    let outside = StopCause::OutsideTaughtWorkspace {
        target_mm: [181.0, -52.5],
        workspace: TaughtWorkspace::of(&taught_envelope(), TAUGHT_WORKSPACE_MARGIN_MM),
    };
    assert_eq!(
        outside.to_string(),
        "the next target (181.0, -52.5) mm lies outside the taught workspace (x 180.0 to 360.0 mm, \
         y -50.0 to 70.0 mm: the demonstrations' hand range and a 20 mm margin); the hand was held"
    );
    for cause in [
        StopCause::Terminated,
        StopCause::Operator,
        StopCause::ReplayEnded,
        StopCause::TimeLimit { steps: 3 },
        outside,
    ] {
        let text = cause.to_string();
        assert!(!text.contains('{') && !text.contains("::"), "{text}");
    }
}

/// The two demonstrations' hand range: x 200-340 mm, y -30-50 mm.
fn taught_envelope() -> vtp_proto::Envelope {
    vtp_proto::Envelope {
        max_step_mm: 3.0,
        hand_min_mm: [200.0, -30.0],
        hand_max_mm: [340.0, 50.0],
    }
}

#[test]
fn the_taught_workspace_is_the_demonstrations_range_and_the_margin() {
    let workspace = TaughtWorkspace::of(&taught_envelope(), TAUGHT_WORKSPACE_MARGIN_MM);
    assert_eq!(workspace.low_mm, [180.0, -50.0]);
    assert_eq!(workspace.high_mm, [360.0, 70.0]);
    for inside in [[180.0, -50.0], [360.0, 70.0], [270.0, 10.0], [200.0, 65.0]] {
        assert!(workspace.contains(inside), "{inside:?}");
    }
    for outside in [
        [179.9, 10.0],
        [360.1, 10.0],
        [270.0, -50.1],
        [270.0, 70.1],
        [f32::NAN, 10.0],
        [270.0, f32::INFINITY],
    ] {
        assert!(!workspace.contains(outside), "{outside:?}");
    }
    // Every start of the scenario's spreads lies inside (the margin's
    // reason), with a model taught on exactly the demonstrations' starts.
    let scenario = TaughtWorkspace::of(
        &vtp_proto::Envelope {
            hand_min_mm: crate::scenario::DEMONSTRATION_STARTS[0].hand_mm,
            hand_max_mm: crate::scenario::DEMONSTRATION_STARTS[1].hand_mm,
            ..taught_envelope()
        },
        TAUGHT_WORKSPACE_MARGIN_MM,
    );
    let spreads = crate::scenario::spread_starts(false)
        .into_iter()
        .map(|(start, _)| start)
        .chain(crate::scenario::trust_starts(
            crate::scenario::TRUST_SEED,
            crate::scenario::TRUST_STARTS,
        ));
    for start in spreads {
        assert!(scenario.contains(start.hand_mm), "{:?}", start.hand_mm);
    }
}

#[test]
fn a_step_out_of_the_taught_workspace_stops_and_leaves_the_target() {
    let config = PlaybackConfig::default();
    let envelope = taught_envelope();
    let workspace = TaughtWorkspace::of(&envelope, config.workspace_margin_mm);
    // Inside: the target moves by the (clamped) step, z untouched.
    let mut target = [358.0, 10.0, 24.0];
    let step = clamp_step(&config, &envelope, [1.5, 0.0]);
    assert_eq!(step, [1.5, 0.0]);
    advance_target(&workspace, &mut target, step).unwrap();
    assert_eq!(target, [359.5, 10.0, 24.0]);
    // A step that is too long is shortened to 1.2 x the largest taught one.
    let long = clamp_step(&config, &envelope, [30.0, 40.0]);
    assert!((long[0].hypot(long[1]) - 3.6).abs() < 1e-5, "{long:?}");
    // The next step would leave: stop, the target stays where it was.
    let cause = advance_target(&workspace, &mut target, [1.0, 0.0]).unwrap_err();
    assert_eq!(
        cause,
        StopCause::OutsideTaughtWorkspace {
            target_mm: [360.5, 10.0],
            workspace,
        }
    );
    assert!(cause.is_safety_stop());
    assert_eq!(target, [359.5, 10.0, 24.0]);
    // So does a movement the network got wrong (NaN).
    assert!(advance_target(&workspace, &mut target, [f32::NAN, 0.0]).is_err());
    assert_eq!(target, [359.5, 10.0, 24.0]);
    assert_eq!(
        serde_json::to_value(&cause).unwrap()["kind"],
        "outside_taught_workspace"
    );
}

#[test]
fn each_safety_rule_fires_on_a_constructed_case() {
    let config = PlaybackConfig {
        max_steps: 100,
        ..PlaybackConfig::default()
    };
    let mut monitor = SafetyMonitor::new(&config, 0.5, Vec::new());
    assert_eq!(monitor.check(&clean_tick()), None);
    let cases = [
        (
            TickObservation {
                operator_stop: true,
                ..clean_tick()
            },
            "Operator",
        ),
        (
            TickObservation {
                frame_wait: Duration::from_millis(150),
                ..clean_tick()
            },
            "FrameTimeout",
        ),
        (
            TickObservation {
                novelty: 0.9,
                ..clean_tick()
            },
            "Novelty",
        ),
        (
            TickObservation {
                divergence_mm: 6.0,
                ..clean_tick()
            },
            "Divergence",
        ),
        (
            TickObservation {
                compute: Duration::from_millis(25),
                ..clean_tick()
            },
            "LoopOverrun",
        ),
        (
            TickObservation {
                steps: 100,
                ..clean_tick()
            },
            "TimeLimit",
        ),
    ];
    for (tick, expected) in cases {
        let cause = monitor.check(&tick).expect(expected);
        assert!(format!("{cause:?}").starts_with(expected), "{cause:?}");
        monitor = SafetyMonitor::new(&config, 0.5, Vec::new());
        assert!(cause.is_safety_stop());
    }
    // The config's novelty level overrides the model's.
    let mut strict = SafetyMonitor::new(
        &PlaybackConfig {
            novelty_stop: Some(0.05),
            ..config
        },
        0.5,
        Vec::new(),
    );
    assert!(matches!(
        strict.check(&clean_tick()),
        Some(StopCause::Novelty { .. })
    ));
}

use crate::scenario::GOAL_MM as GOAL;

pub(crate) struct Taught {
    pub(crate) model: Model,
    _spool_dir: tempfile::TempDir,
    spool: Spool,
    /// (start block, start hand, end block, end hand) of each episode.
    pub(crate) ends: Vec<(BlockPose, [f32; 2], BlockPose, [f32; 2])>,
}

/// A fresh simulated cell and the product's driver on it, in lockstep.
fn cell_at(block: BlockPose, hand: [f32; 2], lamps: Lamps) -> (SimulatedCell, RobotDriver) {
    varied_cell_at(block, hand, lamps, None)
}

fn varied_cell_at(
    block: BlockPose,
    hand: [f32; 2],
    lamps: Lamps,
    variation: Option<u64>,
) -> (SimulatedCell, RobotDriver) {
    SimulatedCell::start_with_driver(
        &SimulatedCellConfig {
            block,
            hand_mm: hand,
            lamps,
            camera: CameraConfig {
                seed: 77,
                ..CameraConfig::default()
            },
            variation,
        },
        DriverClock::Lockstep,
    )
    .unwrap()
}

/// Prefix of the taught spool's directory.
const TAUGHT_DIR_PREFIX: &str = "vtp-edge-taught-";

/// A directory for the taught spool. It lives in a static, which is never
/// dropped, so every test run leaves its directory (about 250 MB) behind:
/// clear those of runs that ended over ten minutes ago first (this crate's
/// tests take well under a minute; repeated runs filled a disk before).
fn taught_spool_dir() -> tempfile::TempDir {
    let stale_after = std::time::Duration::from_secs(600);
    if let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) {
        for entry in entries.flatten() {
            let stale = entry
                .metadata()
                .and_then(|m| m.modified())
                .is_ok_and(|modified| modified.elapsed().is_ok_and(|age| age > stale_after));
            if stale
                && entry
                    .file_name()
                    .to_string_lossy()
                    .starts_with(TAUGHT_DIR_PREFIX)
            {
                let _ = std::fs::remove_dir_all(entry.path());
            }
        }
    }
    tempfile::Builder::new()
        .prefix(TAUGHT_DIR_PREFIX)
        .tempdir()
        .unwrap()
}

/// Two demonstrations taught through the product path, and a model: the
/// blocks square to the table's x axis, the hand behind and off to the
/// side (the operator pushes them in legs).
pub(crate) fn taught() -> &'static Taught {
    static TAUGHT: OnceLock<Taught> = OnceLock::new();
    TAUGHT.get_or_init(|| {
        teach_and_fit([
            (
                BlockPose {
                    x_mm: 265.0,
                    y_mm: -10.0,
                    theta_rad: 0.0,
                },
                [200.0, -30.0],
            ),
            (
                BlockPose {
                    x_mm: 265.0,
                    y_mm: 40.0,
                    theta_rad: 0.0,
                },
                [200.0, 50.0],
            ),
        ])
    })
}

/// Teaches one demonstration from each start through the edge loop into a
/// fresh spool and fits a model on them with `vtp fit`'s code.
fn teach_and_fit(starts: [(BlockPose, [f32; 2]); 2]) -> Taught {
    let spool_dir = taught_spool_dir();
    let spool = Spool::open(spool_dir.path()).unwrap();
    let mut ends = Vec::new();
    let mut episodes = Vec::new();
    for (index, (block, hand)) in starts.into_iter().enumerate() {
        let (cell, driver) = SimulatedCell::start_with_driver(
            &SimulatedCellConfig::nominal(block, hand, index as u64 + 1),
            DriverClock::Lockstep,
        )
        .unwrap();
        let operator = OperatorConfig {
            seed: index as u64 + 1,
            ..OperatorConfig::default()
        };
        let mut teleop = cell.scripted_operator(operator.clone(), GOAL);
        let config = TeachConfig::scripted(
            "cell-1".parse().unwrap(),
            "push".parse().unwrap(),
            &operator,
        );
        let summary = teach(&config, &mut cell.camera(), &mut teleop, &driver, &spool).unwrap();
        driver.stop().unwrap();
        let truth = cell.ground_truth();
        ends.push((block, hand, truth.block, truth.hand_mm));
        episodes.push(summary);
    }
    let steps: Vec<Vec<vtp_proto::episode::Step>> = episodes
        .iter()
        .map(|e| spool.read(&e.cell, e.episode).unwrap().all_steps().unwrap())
        .collect();
    let demonstrations: Vec<Demonstration> = steps
        .iter()
        .map(|episode| Demonstration::from_steps(episode))
        .collect();
    let config = FitConfig {
        components: 50,
        ..FitConfig::default()
    };
    let model = fit_model(
        vtp_proto::ImageSize::VGA,
        &demonstrations,
        &config,
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap()
    .model;
    Taught {
        model,
        _spool_dir: spool_dir,
        spool,
        ends,
    }
}

#[test]
fn a_model_fitted_on_simulated_demonstrations_carries_calibrated_thresholds() {
    let taught = taught();
    let model = &taught.model;
    let calibration = model
        .calibration
        .as_ref()
        .expect("fitted models are calibrated");
    assert!(!calibration.explicit);
    // T_P is the tolerance; T_S what the final approach showed there: on
    // the simulated cell 250-400 (the paper picked 400 for 1.5 mm).
    assert_eq!(model.termination.position_threshold_mm, 1.0);
    let t_s = model.termination.score_threshold;
    assert!((200.0..=450.0).contains(&t_s), "T_S {t_s}");
    // Camera noise on held views is small against it.
    assert!(calibration.noise_floor > 0.0 && calibration.noise_floor < t_s / 5.0);
    // Every goal was approached pushing towards +x (the goal is at larger
    // x than every start).
    assert_eq!(
        calibration.approach_directions.len(),
        model.termination.goals.len()
    );
    for direction in &calibration.approach_directions {
        assert!(direction[0] > 0.8, "{direction:?}");
    }
    assert_eq!(
        calibration.curves.len() as u32,
        model.training.demonstrations
    );
}

#[test]
fn playback_from_the_goal_terminates_at_once() {
    let taught = taught();
    let (_, _, end_block, end_hand) = taught.ends[0];
    let (cell, driver) = cell_at(end_block, end_hand, Lamps::original());
    let outcome = play(
        &PlaybackConfig::lockstep(),
        &taught.model,
        &mut cell.camera(),
        &driver,
        None,
    )
    .unwrap();
    assert_eq!(outcome.cause, StopCause::Terminated, "{outcome:?}");
    // Ends once the view has not come closer for the settling ticks.
    let settle = taught.model.calibration.as_ref().unwrap().settle_ticks as u64;
    assert!(outcome.steps <= 3 + settle, "{} steps", outcome.steps);
    assert!(!driver.is_halted());
    driver.stop().unwrap();
}

#[test]
fn novelty_and_time_limit_stop_and_halt_the_robot() {
    let taught = taught();
    let (start_block, start_hand, ..) = taught.ends[0];
    // Any view is too novel for a zero level: stop at the first tick.
    let (cell, driver) = cell_at(start_block, start_hand, Lamps::original());
    let strict = PlaybackConfig {
        novelty_stop: Some(0.0),
        ..PlaybackConfig::lockstep()
    };
    let outcome = play(&strict, &taught.model, &mut cell.camera(), &driver, None).unwrap();
    assert!(
        matches!(outcome.cause, StopCause::Novelty { .. }),
        "{outcome:?}"
    );
    assert_eq!(outcome.steps, 1);
    assert!(driver.is_halted());
    driver.stop().unwrap();

    let (cell, driver) = cell_at(start_block, start_hand, Lamps::original());
    let short = PlaybackConfig {
        max_steps: 5,
        novelty_stop: Some(f32::INFINITY),
        ..PlaybackConfig::lockstep()
    };
    let outcome = play(&short, &taught.model, &mut cell.camera(), &driver, None).unwrap();
    assert_eq!(outcome.cause, StopCause::TimeLimit { steps: 5 });
    assert_eq!(outcome.hand_path_mm.len(), 5);
    assert!(outcome.compute_ms_max > 0.0);
    driver.stop().unwrap();
}

#[test]
fn playback_refuses_a_start_outside_the_taught_workspace_and_stops_at_its_edge() {
    let taught = taught();
    let (start_block, start_hand, ..) = taught.ends[0];
    let envelope = &taught.model.envelope;
    // The hand 5 mm beyond the margin below the taught range: refused
    // before a frame is taken or the arm commanded.
    let below = envelope.hand_min_mm[1] - TAUGHT_WORKSPACE_MARGIN_MM - 5.0;
    let (cell, driver) = cell_at(start_block, [start_hand[0], below], Lamps::original());
    let before = driver.status().commanded_mm;
    let error = play(
        &PlaybackConfig::lockstep(),
        &taught.model,
        &mut cell.camera(),
        &driver,
        None,
    )
    .unwrap_err();
    assert!(
        matches!(error, PlaybackError::StartOutsideTaughtWorkspace { .. }),
        "{error}"
    );
    assert!(
        error.to_string().contains("refused before moving"),
        "{error}"
    );
    assert_eq!(driver.status().commanded_mm, before);
    driver.stop().unwrap();

    // A model taught to stay within 0.5 mm of this start: playback moves
    // towards the part and stops at the first target beyond, the hand
    // never commanded out of it.
    let mut narrow = taught.model.clone();
    narrow.envelope.hand_min_mm = start_hand.map(|v| v - 0.5);
    narrow.envelope.hand_max_mm = start_hand.map(|v| v + 0.5);
    let config = PlaybackConfig {
        workspace_margin_mm: 0.0,
        ..PlaybackConfig::lockstep()
    };
    let workspace = TaughtWorkspace::of(&narrow.envelope, 0.0);
    let (cell, driver) = cell_at(start_block, start_hand, Lamps::original());
    let outcome = play(&config, &narrow, &mut cell.camera(), &driver, None).unwrap();
    let StopCause::OutsideTaughtWorkspace { target_mm, .. } = outcome.cause else {
        panic!("{outcome:?}");
    };
    assert!(!workspace.contains(target_mm));
    assert!(driver.is_halted());
    let commanded = driver.status().commanded_mm;
    assert!(
        workspace.contains([commanded[0], commanded[1]]),
        "{commanded:?}"
    );
    for hand in &outcome.hand_path_mm {
        assert!(workspace.contains(*hand), "{hand:?}");
    }
    driver.stop().ok();
}

#[test]
fn replay_reproduces_a_demonstration_from_its_own_start() {
    let taught = taught();
    let (start_block, start_hand, end_block, _) = taught.ends[0];
    // Another run of the cell: friction and block placement vary, as when
    // a person puts the block back.
    let (cell, driver) = varied_cell_at(start_block, start_hand, Lamps::original(), Some(1234));
    let episode = taught.spool.read(&"cell-1".parse().unwrap(), 0).unwrap();
    let outcome = replay(
        &PlaybackConfig::lockstep(),
        &episode,
        &mut cell.camera(),
        &driver,
    )
    .unwrap();
    driver.stop().unwrap();
    assert_eq!(outcome.cause, StopCause::ReplayEnded);
    let reached = cell.ground_truth().block;
    let error = reached.distance_mm(&end_block);
    assert!(
        error < 2.0,
        "replay ended {error} mm from the demonstration's end ({reached:?} vs {end_block:?})"
    );
}

/// Issue 4's accuracy requirement, through the product path: the model
/// fitted on the two demonstrations taught through the edge loop (see
/// [`taught`]), played on fresh, varied simulated cells from each
/// demonstration's start (`evaluation::evaluate_model`: MXT driver,
/// camera source, the 30 Hz loop and its safety rules), must terminate by
/// eq. 3 with the block within 2 mm of the goal, on several runs of the
/// cell (camera noise and run-to-run variation seeded differently).
#[test]
fn playback_from_the_demonstrations_starts_reaches_the_goal() {
    use crate::evaluation::{EvaluationConfig, StartPose, evaluate_all, evaluate_model};
    let goal = crate::scenario::GOAL;
    let taught = taught();
    let runs: Vec<((usize, u64), (StartPose, EvaluationConfig))> = taught
        .ends
        .iter()
        .enumerate()
        .flat_map(|(index, &(block, hand_mm, ..))| {
            [11, 12, 13].map(|seed| {
                (
                    (index + 1, seed),
                    (
                        StartPose { block, hand_mm },
                        EvaluationConfig::lockstep(goal, Lamps::original(), seed),
                    ),
                )
            })
        })
        .collect();
    let (names, runs): (Vec<_>, Vec<_>) = runs.into_iter().unzip();
    let results = evaluate_all(&taught.model, &runs, &|| {});
    let mut failures = Vec::new();
    let mut started = Vec::new();
    for (&(demonstration, seed), (started_unix_ms, result)) in names.iter().zip(&results) {
        let result = result.as_ref().unwrap();
        started.push(*started_unix_ms);
        eprintln!(
            "demonstration {demonstration} start, run {seed}: {:?} after {} steps, {:.2} mm, {:.1} deg",
            result.cause, result.steps, result.positional_error_mm, result.orientational_error_deg
        );
        // The trust issue's target: within 1 mm of the goal (the
        // paper: 0.5 and 1.8 mm).
        if !result.terminated || result.positional_error_mm > 1.0 {
            failures.push((
                demonstration,
                seed,
                result.cause.clone(),
                result.positional_error_mm,
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "not terminated within 1 mm (demonstration, run, cause, mm): {failures:?}"
    );
    // Side by side is the same as one after another: lockstep playback
    // depends on its seed alone. Each run has its own start time.
    let (start, config) = &runs[runs.len() - 1];
    let alone = evaluate_model(&taught.model, *start, config).unwrap();
    let beside = results[runs.len() - 1].1.as_ref().unwrap();
    assert_eq!(
        (
            alone.steps,
            &alone.cause,
            alone.block_end,
            &alone.outcome.hand_path_mm
        ),
        (
            beside.steps,
            &beside.cause,
            beside.block_end,
            &beside.outcome.hand_path_mm
        )
    );
    started.sort_unstable();
    started.dedup();
    assert_eq!(started.len(), runs.len(), "distinct start times");
}

#[test]
fn a_playback_known_to_fail_is_stopped_promptly_short_of_an_overrun() {
    use crate::evaluation::{EvaluationConfig, StartPose, evaluate_model};
    use crate::scenario::HOME_HAND_MM;
    let goal = crate::scenario::GOAL;
    // From the home pose with the block between the demonstrations' starts
    // the two-demonstration model pushes the block by its corner (measured
    // with the sim_playback diagnostic); it must be stopped, not told done.
    let taught = taught();
    let mut failed = 0;
    for (x, y, theta) in [(265.0, 3.0, 0.0f32), (259.0, 1.0, -1.0)] {
        let start = StartPose {
            block: BlockPose {
                x_mm: x,
                y_mm: y,
                theta_rad: theta.to_radians(),
            },
            hand_mm: HOME_HAND_MM,
        };
        let config = EvaluationConfig::lockstep(goal, Lamps::original(), 21);
        let result = evaluate_model(&taught.model, start, &config).unwrap();
        eprintln!(
            "{x},{y},{theta} from home: {} after {} steps, {:.2} mm, {:.1} deg, {:.1} mm past, {:.1} s after the closest view",
            result.cause,
            result.steps,
            result.positional_error_mm,
            result.orientational_error_deg,
            result.past_goal_mm,
            result.after_closest_s()
        );
        assert!(!result.false_success(), "eq. 3 said done: {}", result.cause);
        if !result.terminated {
            failed += 1;
            assert!(result.stopped_promptly(), "{}", result.cause);
            assert!(result.outcome.steps - result.outcome.closest_step <= 90);
            assert!(
                result.past_goal_mm < 5.0,
                "{:.1} mm past",
                result.past_goal_mm
            );
        }
    }
    assert!(failed > 0, "no start failed: the test would show nothing");
}

#[test]
fn an_outcome_counts_the_goal_views_the_residual_refused() {
    use vtp_policy::termination::TerminationCheck;
    let check = |residual: Option<f32>, terminated: bool| TerminationCheck {
        score_error: 10.0,
        position_error_mm: 0.5,
        goal: 0,
        terminated,
        residual,
    };
    let mut refused = RefusedGoalViews::default();
    assert_eq!(refused.to_string(), "", "nothing refused, nothing said");
    // Refused twice; a view eq. 3 accepted, and one the residual was not
    // measured on (dE_S or dE_P did not hold), are not refusals.
    for (residual, terminated) in [
        (Some(7.5), false),
        (Some(3.0), true),
        (None, false),
        (Some(6.1), false),
    ] {
        refused.observe(&check(residual, terminated), 5.4);
    }
    assert_eq!(
        refused,
        RefusedGoalViews {
            ticks: 2,
            largest_residual: 7.5,
            threshold: 5.4
        }
    );
    let said = refused.to_string();
    assert!(
        said.starts_with("2 views passed") && said.contains("7.5 against 5.4"),
        "{said}"
    );
}
