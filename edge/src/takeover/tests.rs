use super::*;
use crate::evaluation::{EvaluationConfig, StartPose, TakeoverConfig, evaluate_and_correct};
use crate::playback::tests::taught;
use crate::scenario::GOAL;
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
