//! The retraining loop through the real services on loopback (router
//! with mutual TLS, trainer, registry, two cells), each in one run of the
//! binary: `vtp improve --sim` end to end (two demonstrations, then two
//! rounds of play, retake, retrain by the trainer on its own, canary
//! rollout and held-out scoring), and `vtp bench retrain`, which times
//! that path for a demonstration; and `vtp bench coverage`, the learning
//! curves offline.

mod common;

use common::{json, refused, vtp};

/// Its rounds' starts give a playback that stops short and a takeover the
/// scripted operator ends at the goal (found by running seeds; if the
/// simulator or the policy changes, another seed may be needed: the
/// assertion below says so).
const SEED: &str = "4";

#[test]
fn two_rounds_turn_failed_playbacks_into_corrections_the_fleet_learns_from() {
    let directory = tempfile::tempdir().unwrap();
    let data = directory.path().join("data");
    let run = json(&vtp(&[
        "improve",
        "--sim",
        "--rounds",
        "2",
        "--held-out",
        "2",
        "--canary-successes",
        "1",
        "--seed",
        SEED,
        "--data",
        data.to_str().unwrap(),
        "--json",
    ]));
    let rounds = run["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), 2);
    let corrections: Vec<&serde_json::Value> = rounds
        .iter()
        .filter(|round| !round["correction"].is_null())
        .collect();
    assert!(
        !corrections.is_empty(),
        "no round of seed {SEED} was corrected (pick another seed): {rounds:#?}"
    );
    // One curve point for the first model and one per correction: each
    // version was fitted by the trainer on its own, on one more correction.
    let curve = run["curve"].as_array().unwrap();
    assert_eq!(curve.len(), 1 + corrections.len(), "{curve:#?}");
    for (index, point) in curve.iter().enumerate() {
        assert_eq!(point["demonstrations"], 2);
        assert_eq!(point["corrections"], index);
        assert_eq!(point["held_out"], 2);
        assert!(point["frames"].as_u64().unwrap() > 200);
        assert!(point["fit_seconds"].as_f64().unwrap() > 0.0);
        if index > 0 {
            let whole = point["correction_to_active_seconds"].as_f64().unwrap();
            assert!(
                whole > 0.0,
                "measured from the correction to the canary running it"
            );
            // Its parts, by the job's and the version's own times, add up
            // to it (to the clocks' milliseconds and the polls between).
            let latency = &point["latency"];
            let parts: f64 = ["stream_s", "queue_s", "fit_s", "publish_s", "rollout_s"]
                .iter()
                .map(|part| latency[part].as_f64().unwrap())
                .sum();
            assert!(latency["fit_s"].as_f64().unwrap() > 0.0, "{latency}");
            assert!(
                (parts - whole).abs() < 1.0,
                "{parts} s of parts, {whole} s in all"
            );
            assert!(
                point["frames"].as_u64().unwrap() > curve[index - 1]["frames"].as_u64().unwrap()
            );
        }
    }
    for (round, point) in corrections.iter().zip(&curve[1..]) {
        // The round names the version trained on its correction, and the
        // correction was retaken from a stop, or from an end of eq. 3 the
        // inspecting operator rejected (the part not placed).
        assert_eq!(round["retrained"], point["version"]);
        if round["ended"] == "reached the goal" {
            assert_eq!(round["placed"], false, "{round}");
        }
        let correction = &round["correction"];
        assert_eq!(correction["kind"], "retake", "the default correction");
        assert!(correction["steps"].as_u64().unwrap() > 10);
        assert!(correction["orientational_error_deg"].as_f64().unwrap() <= 3.0);
    }
    // Every version went out as a canary on cell-1 by the fleet manager's
    // policy; all but the last were released or stopped by then.
    let rollouts = run["rollouts"].as_array().unwrap();
    assert_eq!(rollouts.len(), curve.len());
    for (rollout, point) in rollouts.iter().zip(curve) {
        assert_eq!(rollout["version"], point["version"]);
    }
    for (index, rollout) in rollouts[..rollouts.len() - 1].iter().enumerate() {
        let state = rollout["state"].as_str().unwrap();
        assert!(state == "succeeded" || state == "aborted", "{rollout}");
        // Only the run stops a rollout here, and only for the next one.
        let superseded = &rollout["superseded_by"];
        match state {
            "aborted" => assert_eq!(superseded, &rollouts[index + 1]["version"], "{rollout}"),
            _ => assert!(superseded.is_null(), "{rollout}"),
        }
    }
    assert!(rollouts.last().unwrap()["superseded_by"].is_null());
    // The cells reported every playback: the rounds' (taken over ones
    // counted as corrected) and the held-out ones, per version.
    let field = run["fleet"]["field"].as_array().unwrap();
    let reported: u64 = field.iter().map(|r| r["playbacks"].as_u64().unwrap()).sum();
    assert_eq!(reported, 2 + 2 * curve.len() as u64, "{field:#?}");
    let corrected: u64 = field.iter().map(|r| r["corrected"].as_u64().unwrap()).sum();
    assert_eq!(corrected, corrections.len() as u64);
    // The history names the fleet manager for every rollout.
    let history = run["fleet"]["history"].as_array().unwrap();
    assert!(
        history
            .iter()
            .all(|row| row["requested_by"] == "fleet-manager-ben"),
        "{history:#?}"
    );
}

#[test]
fn without_sim_it_says_how_the_loop_runs_on_a_real_cell() {
    refused(
        &vtp(&["improve"]),
        &["--sim", "vtp play --take-over", "--canary-successes"],
    );
}

#[test]
fn the_retrain_benchmark_times_a_demonstration_to_its_version_on_the_cell() {
    let directory = tempfile::tempdir().unwrap();
    let data = directory.path().join("data");
    let report = json(&vtp(&[
        "bench",
        "retrain",
        "--demos",
        "1",
        "--runs",
        "1",
        "--data",
        data.to_str().unwrap(),
        "--json",
    ]));
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 1);
    let run = &runs[0];
    // The trainer fitted push@1 on the first demonstration by itself, and
    // push@2 on both once the timed one was complete.
    assert_eq!(run["version"], "push@2");
    assert_eq!(run["episodes"], 2);
    let total = run["total_s"].as_f64().unwrap();
    assert!(total > 0.0);
    assert_eq!(report["median_s"].as_f64().unwrap(), total);
    let latency = &run["latency"];
    let parts: f64 = ["stream_s", "queue_s", "fit_s", "publish_s", "rollout_s"]
        .iter()
        .map(|part| latency[part].as_f64().unwrap())
        .sum();
    assert!(
        (parts - total).abs() < 0.01,
        "{parts} s of parts, {total} s in all"
    );
    for part in ["fit_s", "publish_s", "rollout_s"] {
        assert!(latency[part].as_f64().unwrap() > 0.0, "{part}: {latency}");
    }
    // PCA and BPM are parts of the fit.
    let (pca, bpm) = (
        run["pca_s"].as_f64().unwrap(),
        run["bpm_s"].as_f64().unwrap(),
    );
    assert!(pca > 0.0 && bpm > 0.0, "{run}");
    assert!(
        pca + bpm <= latency["fit_s"].as_f64().unwrap() + 0.01,
        "{run}"
    );
    assert!(run["epochs"].as_u64().unwrap() >= 1, "{run}");
}

#[test]
fn the_coverage_benchmark_scores_both_arms_and_replay_on_the_same_held_out_starts() {
    let directory = tempfile::tempdir().unwrap();
    let plot = directory.path().join("coverage.svg");
    let report = json(&vtp(&[
        "bench",
        "coverage",
        "--rounds",
        "1",
        "--held-out",
        "2",
        "--plot",
        plot.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(report["held_out_starts"].as_array().unwrap().len(), 2);
    let corrections = report["corrections"].as_array().unwrap();
    let fresh = report["fresh_demonstrations"].as_array().unwrap();
    let replay = report["replay"].as_array().unwrap();
    // Both arms start from the same two demonstrations, scored alike.
    assert_eq!(corrections[0]["episodes"], 2);
    assert_eq!(corrections[0]["placed"], fresh[0]["placed"]);
    assert_eq!(corrections[0]["frames"], fresh[0]["frames"]);
    // The fresh arm taught one more demonstration; replay follows it.
    assert_eq!(fresh.len(), 2, "{fresh:#?}");
    assert_eq!(fresh[1]["episodes"], 3);
    assert_eq!(fresh[1]["corrections"], 0);
    assert_eq!(replay.len(), fresh.len());
    assert!(corrections.len() <= 2);
    for point in corrections.iter().chain(fresh).chain(replay) {
        assert_eq!(point["held_out"], 2);
        let rate = point["success_rate"].as_f64().unwrap();
        assert_eq!(rate, point["placed"].as_f64().unwrap() / 2.0);
    }
    // The plot: an SVG with its axes named and the three curves' legend.
    let svg = std::fs::read_to_string(&plot).unwrap();
    assert!(svg.starts_with("<svg"), "{}", &svg[..80.min(svg.len())]);
    for text in [
        "episodes fitted",
        "held-out starts placed, %",
        "corrections",
        "fresh demonstrations",
        "replay of the nearest",
    ] {
        assert!(svg.contains(text), "the plot lacks {text}");
    }
}

#[test]
fn retaking_failures_teaches_whole_demonstrations_only_where_the_model_failed() {
    let report = json(&vtp(&[
        "bench",
        "coverage",
        "--rounds",
        "2",
        "--held-out",
        "2",
        "--corrections-only",
        "--retake-failures",
        "--json",
    ]));
    assert_eq!(report["retake_failures"], true);
    assert!(
        report["fresh_demonstrations"]
            .as_array()
            .unwrap()
            .is_empty()
    );
    let curve = report["corrections"].as_array().unwrap();
    let rounds = &report["correction_rounds"];
    let played = rounds["played"].as_u64().unwrap();
    let placed_by_the_model = rounds["not_stopped"].as_u64().unwrap();
    let not_taught = rounds["unrecovered"].as_u64().unwrap();
    assert_eq!(played, 2, "{rounds}");
    // Every start whose playback stopped became one retake (a whole
    // demonstration, counted as a correction), and each was scored as it
    // came.
    let added = curve.len() as u64 - 1;
    assert_eq!(played, placed_by_the_model + added + not_taught, "{rounds}");
    for (index, point) in curve.iter().enumerate() {
        assert_eq!(point["episodes"], 2 + index as u64, "{point}");
        assert_eq!(point["corrections"], index as u64, "{point}");
        assert_eq!(point["held_out"], 2);
    }
    // The two-demonstration model places about one start in five, so the
    // first rounds fail and teach.
    assert!(added >= 1, "{curve:#?}");
}
