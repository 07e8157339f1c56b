use super::*;
use crate::evaluation::{
    CorrectBy, EvaluationConfig, StartPose, TakeoverConfig, evaluate_and_correct,
};
use crate::playback::tests::taught;
use crate::scenario::GOAL;
use crate::simulated::{DriverClock, SimulatedCell, SimulatedCellConfig};
use crate::teleop::{TeleopError, TeleopInput};
use vtp_proto::episode::EpisodeKind;
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;

fn takeover_config(model: &vtp_proto::Model) -> TakeoverConfig {
    let operator = OperatorConfig {
        seed: 5,
        ..OperatorConfig::default()
    };
    TakeoverConfig {
        teach: TeachConfig::scripted(
            "cell-1".parse().unwrap(),
            "push".parse().unwrap(),
            &operator,
        ),
        operator,
        played: PlayedModel {
            version: Some("push@2".parse().unwrap()),
            artifact: ContentHash::of(&model.encode()),
            started_unix_ms: 1_797_000_000_000,
        },
        by: CorrectBy::TakingOver,
        inspect: false,
    }
}

#[test]
fn a_stopped_playback_is_taken_over_and_recorded_as_a_complete_linked_correction() {
    let taught = taught();
    let spool_dir = tempfile::tempdir().unwrap();
    let spool = Spool::open(spool_dir.path()).unwrap();
    let takeover = takeover_config(&taught.model);
    // From the first demonstration's start, stopped by the time limit
    // after 40 ticks with the block on its way: a playback stopped short
    // (as by the watchdog or the stop button) with the part where a person
    // can drive it home.
    let (block, hand_mm, ..) = taught.ends[0];
    let start = StartPose { block, hand_mm };
    let mut config = EvaluationConfig::lockstep(GOAL, Lamps::original(), 21);
    config.playback.max_steps = 40;
    let result = evaluate_and_correct(&taught.model, start, &config, &takeover, &spool).unwrap();
    let playback = &result.evaluation;
    assert_eq!(
        playback.cause,
        crate::playback::StopCause::TimeLimit { steps: 40 }
    );
    let correction = result.correction.expect("a stopped playback is taken over");
    eprintln!(
        "playback: {} after {} steps, block at {:?}; takeover: {} steps, {:.2} mm, {:.1} deg",
        playback.cause,
        playback.steps,
        playback.block_end,
        correction.episode.steps,
        correction.positional_error_mm,
        correction.orientational_error_deg
    );
    assert!(
        correction.placed(),
        "the operator drove the part home: {:.2} mm, {:.1} deg",
        correction.positional_error_mm,
        correction.orientational_error_deg
    );

    // In the spool, complete, and naming the playback it continues.
    let reader = spool
        .read(&correction.episode.cell, correction.episode.episode)
        .unwrap();
    assert!(reader.complete);
    reader.check_complete().unwrap();
    assert_eq!(reader.steps(), correction.episode.steps);
    assert!(reader.steps() > 10, "{} steps", reader.steps());
    let EpisodeKind::Correction(linked) = &reader.start.kind else {
        panic!("recorded as {}", reader.start.kind.name());
    };
    assert_eq!(linked.model, takeover.played.version);
    assert_eq!(linked.artifact, takeover.played.artifact);
    assert_eq!(
        linked.playback_started_unix_ms,
        takeover.played.started_unix_ms
    );
    assert_eq!(linked.policy_steps, playback.steps);
    assert_eq!(linked.stop_kind, playback.cause.name());
    assert_eq!(linked.stop_reason, playback.cause.to_string());
    assert_eq!(linked.policy_steps_recorded, 0);
    assert!((0..reader.steps()).all(|sequence| reader.start.operator_drove(sequence)));

    // The takeover starts where the playback left the arm, not back at
    // the start.
    let held = *playback.outcome.hand_path_mm.last().unwrap();
    let first = reader.step(0).unwrap().hand_mm;
    let moved_from_held = (first[0] - held[0]).hypot(first[1] - held[1]);
    assert!(
        moved_from_held < 2.0,
        "first step at {first:?}, the arm held at {held:?}"
    );
    let from_start = (first[0] - hand_mm[0]).hypot(first[1] - hand_mm[1]);
    assert!(from_start > 5.0, "the takeover began at the home pose");
}

#[test]
fn a_playback_eq3_ended_offers_no_takeover() {
    let taught = taught();
    let spool_dir = tempfile::tempdir().unwrap();
    let spool = Spool::open(spool_dir.path()).unwrap();
    let (_, _, end_block, end_hand) = taught.ends[0];
    let start = StartPose {
        block: end_block,
        hand_mm: end_hand,
    };
    let config = EvaluationConfig::lockstep(GOAL, Lamps::original(), 21);
    let result = evaluate_and_correct(
        &taught.model,
        start,
        &config,
        &takeover_config(&taught.model),
        &spool,
    )
    .unwrap();
    assert!(result.evaluation.terminated, "{}", result.evaluation.cause);
    assert!(result.correction.is_none());
    assert!(spool.episodes().unwrap().is_empty(), "nothing was recorded");
}

#[test]
fn a_stopped_playback_is_retaken_from_its_start_and_recorded_as_a_linked_retake() {
    let taught = taught();
    let spool_dir = tempfile::tempdir().unwrap();
    let spool = Spool::open(spool_dir.path()).unwrap();
    let takeover = TakeoverConfig {
        by: CorrectBy::Retaking,
        ..takeover_config(&taught.model)
    };
    // Stopped after 40 ticks with the block pushed on its way, as in the
    // takeover's test.
    let (block, hand_mm, ..) = taught.ends[0];
    let start = StartPose { block, hand_mm };
    let mut config = EvaluationConfig::lockstep(GOAL, Lamps::original(), 21);
    config.playback.max_steps = 40;
    let result = evaluate_and_correct(&taught.model, start, &config, &takeover, &spool).unwrap();
    let playback = &result.evaluation;
    let pushed = (playback.block_end[0] - block.x_mm).hypot(playback.block_end[1] - block.y_mm);
    assert!(pushed > 1.0, "the playback moved the block {pushed} mm");
    let retake = result.correction.expect("a stopped playback is retaken");
    assert_eq!(retake.kind, "retake");
    assert!(
        retake.placed(),
        "the operator taught the start to the goal: {:.2} mm, {:.1} deg",
        retake.positional_error_mm,
        retake.orientational_error_deg
    );

    let reader = spool
        .read(&retake.episode.cell, retake.episode.episode)
        .unwrap();
    assert!(reader.complete);
    let EpisodeKind::Retake(linked) = &reader.start.kind else {
        panic!("recorded as {}", reader.start.kind.name());
    };
    assert_eq!(linked.model, takeover.played.version);
    assert_eq!(linked.policy_steps, playback.steps);
    assert_eq!(linked.stop_kind, playback.cause.name());
    assert!((0..reader.steps()).all(|sequence| reader.start.operator_drove(sequence)));
    // It starts back where the playback started the hand, not where the
    // playback left it.
    let first = reader.step(0).unwrap().hand_mm;
    let from_start = (first[0] - hand_mm[0]).hypot(first[1] - hand_mm[1]);
    assert!(
        from_start < 1.0,
        "first step at {first:?}, the start at {hand_mm:?}"
    );
}

/// Presses the emergency stop at its `at`-th poll.
struct StopAt {
    at: u32,
    polls: u32,
}

impl Teleop for StopAt {
    fn name(&self) -> &str {
        "stop button"
    }
    fn poll(&mut self) -> Result<TeleopInput, TeleopError> {
        self.polls += 1;
        Ok(TeleopInput {
            emergency_stop: self.polls >= self.at,
            ..TeleopInput::default()
        })
    }
}

#[test]
fn an_emergency_stop_on_the_way_back_halts_the_arm_where_it_is() {
    let home = [200.0, 10.0];
    let block = vtp_sim::world::BlockPose {
        x_mm: 265.0,
        y_mm: 10.0,
        theta_rad: 0.0,
    };
    let (cell, driver) = SimulatedCell::start_with_driver(
        &SimulatedCellConfig::nominal(block, home, 3),
        DriverClock::Lockstep,
    )
    .unwrap();
    let mut camera = cell.camera();
    let mut frame = vec![0u8; camera.image().pixels()];
    // The arm away from home, then halted as a safety stop leaves it.
    let z = driver.status().commanded_mm[2];
    driver.set_target([200.0, 90.0, z]).unwrap();
    for _ in 0..90 {
        camera.capture(&mut frame).unwrap();
    }
    driver.halt();
    let away = cell.ground_truth().hand_mm;
    assert!(away[1] > 85.0, "{away:?}");

    // Stopped at the first tick on the way: in lockstep the controller
    // runs as fast as the driver talks, so the arm may have moved some
    // way by then, but it must not move on after the stop.
    let mut stop = StopAt { at: 1, polls: 0 };
    let returned = return_to_start([home[0], home[1], z], &mut camera, &mut stop, &driver, None);
    assert!(
        matches!(returned, Err(TeachError::EmergencyStop { steps: 0 })),
        "{returned:?}"
    );
    assert!(driver.is_halted());
    let at_stop = driver.status().commanded_mm;
    for _ in 0..30 {
        camera.capture(&mut frame).unwrap();
    }
    // The cycle in progress may still carry it on: at most one cycle at
    // the speed limit (200 mm/s x 7.1 ms = 1.4 mm).
    let held = cell.ground_truth().hand_mm;
    assert!(
        (held[0] - at_stop[0]).hypot(held[1] - at_stop[1]) < 2.0,
        "the arm moved on after the stop: at {at_stop:?} then, {held:?} now"
    );
    assert!(
        held[1] > home[1] + 10.0,
        "the arm got home before the first tick's stop: {held:?}"
    );
    // Asked to wait for the operator's start, an operator who never
    // presses it moves nothing.
    let mut nobody = crate::teleop::HandsOff;
    let waited = return_to_start(
        [home[0], home[1], z],
        &mut camera,
        &mut nobody,
        &driver,
        Some(10),
    );
    assert!(
        matches!(waited, Err(TeachError::NeverStarted { .. })),
        "{waited:?}"
    );
    assert!(driver.is_halted());
    // Started, it gets home.
    let mut press = Press(true);
    let ticks = return_to_start(
        [home[0], home[1], z],
        &mut camera,
        &mut press,
        &driver,
        Some(10),
    )
    .unwrap();
    let back = cell.ground_truth().hand_mm;
    assert!(
        (back[0] - home[0]).hypot(back[1] - home[1]) < 1.0,
        "{back:?} after {ticks} ticks"
    );
    driver.stop().unwrap();
}

/// Presses start once.
struct Press(bool);

impl Teleop for Press {
    fn name(&self) -> &str {
        "start button"
    }
    fn poll(&mut self) -> Result<TeleopInput, TeleopError> {
        let start_episode = std::mem::take(&mut self.0);
        Ok(TeleopInput {
            start_episode,
            ..TeleopInput::default()
        })
    }
}

#[test]
fn an_inspecting_operator_rejects_a_playback_eq3_ended_with_the_part_off_and_retakes_it() {
    let taught = taught();
    // Started where a demonstration ended, the model's goal in view: eq. 3
    // ends the playback at once. The operator's goal lies 8 mm further on,
    // so to the operator the part is off.
    let (_, _, end_block, end_hand) = taught.ends[0];
    let start = StartPose {
        block: end_block,
        hand_mm: end_hand,
    };
    let mut config = EvaluationConfig::lockstep(GOAL, Lamps::original(), 21);
    config.goal.position_mm[0] = end_block.x_mm + 8.0;
    config.goal.position_mm[1] = end_block.y_mm;
    for inspect in [false, true] {
        let spool_dir = tempfile::tempdir().unwrap();
        let spool = Spool::open(spool_dir.path()).unwrap();
        let takeover = TakeoverConfig {
            by: CorrectBy::Retaking,
            inspect,
            ..takeover_config(&taught.model)
        };
        let result =
            evaluate_and_correct(&taught.model, start, &config, &takeover, &spool).unwrap();
        assert!(result.evaluation.terminated, "{}", result.evaluation.cause);
        assert!(!result.evaluation.placed());
        let Some(retake) = result.correction else {
            assert!(!inspect, "the inspecting operator let it pass");
            assert!(spool.episodes().unwrap().is_empty(), "nothing was recorded");
            continue;
        };
        assert!(inspect, "a playback eq. 3 ended was corrected uninspected");
        let reader = spool
            .read(&retake.episode.cell, retake.episode.episode)
            .unwrap();
        let EpisodeKind::Retake(linked) = &reader.start.kind else {
            panic!("recorded as {}", reader.start.kind.name());
        };
        assert_eq!(linked.stop_kind, REJECTED_KIND);
        assert!(
            linked
                .stop_reason
                .contains("rejected by the operator: the part is 8."),
            "{}",
            linked.stop_reason
        );
        assert!(retake.placed(), "the operator pushed it on to its goal");
    }
}

/// Gives one scripted input per poll, then nothing.
struct Answers(std::collections::VecDeque<TeleopInput>);

impl Teleop for Answers {
    fn name(&self) -> &str {
        "scripted answers"
    }
    fn poll(&mut self) -> Result<TeleopInput, TeleopError> {
        Ok(self.0.pop_front().unwrap_or_default())
    }
}

#[test]
fn the_operator_answers_whether_the_part_is_placed_on_the_teleop_device() {
    let block = vtp_sim::world::BlockPose {
        x_mm: 265.0,
        y_mm: 10.0,
        theta_rad: 0.0,
    };
    let (cell, driver) = SimulatedCell::start_with_driver(
        &SimulatedCellConfig::nominal(block, [200.0, 10.0], 3),
        DriverClock::Lockstep,
    )
    .unwrap();
    let mut camera = cell.camera();
    let nothing = TeleopInput::default();
    let accept = TeleopInput {
        accept: true,
        ..nothing
    };
    let reject = TeleopInput {
        reject: true,
        ..nothing
    };
    let both = TeleopInput {
        accept: true,
        reject: true,
        ..nothing
    };
    let stop = TeleopInput {
        emergency_stop: true,
        reject: true,
        ..nothing
    };
    // The stick and the episode button are no answer.
    let fidget = TeleopInput {
        stick: [1.0, 0.0],
        start_episode: true,
        ..nothing
    };
    let cases = [
        (vec![nothing, nothing, reject], Verdict::NotPlaced),
        (vec![fidget, accept], Verdict::Placed),
        // Both buttons at once is asked again.
        (vec![both, reject], Verdict::NotPlaced),
        (vec![stop], Verdict::EmergencyStop),
        (vec![fidget, both], Verdict::NoAnswer { ticks: 5 }),
    ];
    for (inputs, expected) in cases {
        let mut teleop = Answers(inputs.clone().into());
        let verdict = ask_operator(&mut camera, &mut teleop, 5).unwrap();
        assert_eq!(verdict, expected, "{inputs:?}");
    }
    // Asking moves nothing: the arm holds where it is.
    let hand = cell.ground_truth().hand_mm;
    assert!((hand[0] - 200.0).hypot(hand[1] - 10.0) < 0.5, "{hand:?}");
    driver.stop().unwrap();
}
