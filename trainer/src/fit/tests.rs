use super::*;
use crate::synthetic::{self, SyntheticDemo};
use vtp_policy::{ComponentPrecision, Policy, termination};

const SMALL: ImageSize = ImageSize {
    width: 160,
    height: 120,
};

fn borrowed(demos: &[SyntheticDemo]) -> Vec<Demonstration<'_>> {
    demos
        .iter()
        .map(|d| Demonstration {
            frames: d.frames.iter().map(Vec::as_slice).collect(),
            movements: d.movements.clone(),
            hand_mm: d.hand_mm.clone(),
        })
        .collect()
}

fn quiet(_: &EpochReport) -> ControlFlow<()> {
    ControlFlow::Continue(())
}

/// RMS of (predicted - taught) movement over all steps, given the taught
/// previous movement, relative to the RMS taught movement.
fn relative_replay_error(model: &Model, demos: &[SyntheticDemo]) -> f64 {
    let mut policy = Policy::new(model, ComponentPrecision::F32).unwrap();
    let (mut error, mut norm) = (0f64, 0f64);
    for demo in demos {
        for step in 0..demo.frames.len() {
            let previous = if step == 0 {
                [0.0, 0.0]
            } else {
                demo.movements[step - 1]
            };
            let decided = policy
                .step(&demo.frames[step], previous, demo.hand_mm[step])
                .unwrap();
            for axis in 0..2 {
                error += ((decided.movement[axis] - demo.movements[step][axis]) as f64).powi(2);
                norm += (demo.movements[step][axis] as f64).powi(2);
            }
        }
    }
    (error / norm).sqrt()
}

#[test]
fn fitted_model_reproduces_the_demonstrations() {
    let demos = synthetic::demonstrations(SMALL, &synthetic::paper_plans(), 1);
    let config = FitConfig {
        components: 20,
        ..FitConfig::default()
    };
    let outcome = fit_model(SMALL, &borrowed(&demos), &config, &mut quiet).unwrap();
    let model = Model::decode(&outcome.model.encode()).unwrap();
    assert_eq!(model.training.frames, 817);
    assert_eq!(model.termination.goals.len(), 2);
    let error = relative_replay_error(&model, &demos);
    assert!(error < 0.25, "relative movement error {error}");

    // The last view of each demonstration, at its last pose, terminates;
    // its first view does not.
    let mut policy = Policy::new(&model, ComponentPrecision::F32).unwrap();
    for demo in &demos {
        let last = demo.frames.len() - 1;
        let end = policy
            .step(&demo.frames[last], [0.0, 0.0], demo.hand_mm[last])
            .unwrap();
        assert!(end.termination.terminated, "{:?}", end.termination);
        assert!(end.novelty < 0.05, "training view novelty {}", end.novelty);
        let start = policy
            .step(&demo.frames[0], [0.0, 0.0], demo.hand_mm[0])
            .unwrap();
        assert!(!start.termination.terminated);
    }

    // It carries probes of the first, a middle and the last view, and a
    // cell playing it with int8 components passes its health check.
    assert_eq!(model.probes.len(), vtp_policy::probe::PROBES_PER_MODEL);
    assert_eq!(model.probes[0].frame, demos[0].frames[0]);
    let last = demos.last().unwrap();
    assert_eq!(model.probes[2].frame, last.frames[last.frames.len() - 1]);
    vtp_policy::probe::check(&model, ComponentPrecision::Int8).unwrap();
}

#[test]
fn lighting_measures_build_the_right_images() {
    let plans = synthetic::paper_plans();
    let demos = synthetic::demonstrations(SMALL, &plans[..1], 2);
    let base = FitConfig {
        components: 10,
        bpm: BpmParams {
            max_epochs: 5,
            ..BpmParams::default()
        },
        ..FitConfig::default()
    };
    let diversified = FitConfig {
        lighting: LightingMeasure::Diversify {
            gammas: vec![0.8, 0.9, 1.1, 1.2],
        },
        ..base.clone()
    };
    let outcome = fit_model(SMALL, &borrowed(&demos), &diversified, &mut quiet).unwrap();
    // The paper: 336 captured images, five times as many for training.
    assert_eq!(outcome.model.training.frames, 336);
    assert_eq!(outcome.model.training.training_images, 1680);
    assert_eq!(outcome.model.preprocessing, vtp_proto::Preprocessing::None);
    // The goal image and its four fabricated copies are all goals, with
    // the demonstration's last hand pose: in other light the view can come
    // near one of them.
    let goals = &outcome.model.termination.goals;
    assert_eq!(goals.len(), 5);
    assert!(goals.iter().all(|g| g.hand_mm == goals[0].hand_mm));
    let distinct = goals
        .windows(2)
        .all(|pair| termination::score_error(&pair[0].scores, &pair[1].scores) > 1.0);
    assert!(distinct, "the copies' scores are the original's");

    let normalized = FitConfig {
        lighting: LightingMeasure::Normalize,
        ..base
    };
    let outcome = fit_model(SMALL, &borrowed(&demos), &normalized, &mut quiet).unwrap();
    assert_eq!(outcome.model.training.training_images, 336);
    assert_eq!(
        outcome.model.preprocessing,
        vtp_proto::Preprocessing::Normalize
    );
    // PCA saw the normalized frames: its mean is theirs.
    let normalized_frames: Vec<Vec<u8>> = demos[0]
        .frames
        .iter()
        .map(|f| lighting::normalize(f))
        .collect();
    for pixel in (0..SMALL.pixels()).step_by(97) {
        let expected = normalized_frames
            .iter()
            .map(|f| f[pixel] as f64)
            .sum::<f64>()
            / 336.0;
        let found = outcome.model.pca.mean[pixel] as f64;
        assert!(
            (expected - found).abs() < 1e-3,
            "pixel {pixel}: {found} vs {expected}"
        );
    }
}

#[test]
fn bad_demonstrations_are_refused() {
    let demos = synthetic::demonstrations(SMALL, &synthetic::paper_plans()[..1], 3);
    let config = FitConfig::default();
    assert!(matches!(
        fit_model(SMALL, &[], &config, &mut quiet),
        Err(FitError::NoDemonstrations)
    ));
    let mut short = borrowed(&demos);
    short[0].movements.pop();
    assert!(matches!(
        fit_model(SMALL, &short, &config, &mut quiet),
        Err(FitError::Lengths { .. })
    ));
    let wrong = ImageSize {
        width: 320,
        height: 240,
    };
    let error = fit_model(wrong, &borrowed(&demos), &config, &mut quiet).unwrap_err();
    assert!(error.to_string().contains("320x240"), "{error}");
}

#[test]
fn interpolation_gap_is_the_widest_distance_to_the_other_demonstration() {
    // N = 1: demonstration 0 at 0 and 1, demonstration 1 at 4; spread 2.
    let scores = [0.0, 1.0, 4.0];
    let sources = [(0, 0), (0, 1), (1, 0)];
    // 0 -> 4 is 4, 1 -> 4 is 3, 4 -> 1 is 3: the widest is 4, over 2.
    assert_eq!(interpolation_gap(&scores, &sources, 1, 2.0), 2.0);
    // One demonstration has no gap.
    assert_eq!(interpolation_gap(&scores[..2], &sources[..2], 1, 2.0), 0.0);
}

#[test]
fn previous_noise_copies_perturb_only_the_previous_movement() {
    let set = TrainingSet {
        input_width: 4,
        target_width: 2,
        inputs: vec![10.0, 20.0, 0.5, -0.5, 30.0, 40.0, 1.0, 1.0],
        targets: vec![0.1, 0.2, 0.3, 0.4],
        shared_scale_columns: 2,
    };
    let noisy = with_noisy_copies(set.clone(), 3, 0.2, 0.0, 7);
    assert_eq!(noisy.inputs.len(), 4 * set.inputs.len());
    assert_eq!(noisy.targets.len(), 4 * set.targets.len());
    assert_eq!(noisy.inputs[..8], set.inputs[..]);
    for (copy, row) in noisy.inputs.chunks_exact(4).enumerate().skip(2) {
        let original = &set.inputs[(copy % 2) * 4..(copy % 2) * 4 + 4];
        // Scores and targets as taught; the movement moved, a little.
        assert_eq!(row[..2], original[..2]);
        assert_eq!(
            noisy.targets[copy * 2..copy * 2 + 2],
            set.targets[(copy % 2) * 2..(copy % 2) * 2 + 2]
        );
        for axis in 2..4 {
            let moved = (row[axis] - original[axis]).abs();
            assert!(moved > 0.0 && moved < 1.2, "row {copy}: {row:?}");
        }
    }
    assert_eq!(
        with_noisy_copies(set.clone(), 3, 0.2, 0.0, 7).inputs,
        noisy.inputs
    );
    assert_eq!(
        with_noisy_copies(set.clone(), 3, 0.0, 0.0, 7).inputs,
        set.inputs
    );
}

#[test]
fn score_noise_jitters_each_score_by_its_own_spread() {
    // Two score columns of very different spread (deviation 10 and 0.1),
    // then the previous movement.
    let rows = 2000;
    let mut inputs = Vec::new();
    for row in 0..rows {
        let sign = if row % 2 == 0 { 1.0 } else { -1.0 };
        inputs.extend_from_slice(&[10.0 * sign, 0.1 * sign, 0.5, -0.5]);
    }
    let set = TrainingSet {
        input_width: 4,
        target_width: 2,
        targets: (0..rows * 2).map(|i| i as f32).collect(),
        inputs,
        shared_scale_columns: 2,
    };
    let noisy = with_noisy_copies(set.clone(), 2, 0.0, 0.3, 7);
    assert_eq!(noisy.inputs[..set.inputs.len()], set.inputs[..]);
    assert_eq!(
        noisy.targets[..],
        [&set.targets[..], &set.targets[..], &set.targets[..]].concat()[..]
    );
    let copied = &noisy.inputs[set.inputs.len()..];
    let deviation = |column: usize| {
        let squares: f64 = copied
            .chunks_exact(4)
            .zip(set.inputs.chunks_exact(4).cycle())
            .map(|(noisy, taught)| ((noisy[column] - taught[column]) as f64).powi(2))
            .sum();
        (squares / (2 * rows) as f64).sqrt()
    };
    // 0.3 of each column's own deviation, within sampling error (4000
    // draws: about 1.1 %).
    assert!((deviation(0) - 3.0).abs() < 0.1, "{}", deviation(0));
    assert!((deviation(1) - 0.03).abs() < 0.001, "{}", deviation(1));
    // No movement noise asked for: the previous movement as taught.
    assert_eq!(deviation(2), 0.0);
    assert_eq!(deviation(3), 0.0);
    // Seeded.
    assert_eq!(
        with_noisy_copies(set.clone(), 2, 0.0, 0.3, 7).inputs,
        noisy.inputs
    );
    assert_ne!(with_noisy_copies(set, 2, 0.0, 0.3, 8).inputs, noisy.inputs);
}

#[test]
fn recorded_steps_become_a_demonstration_with_their_frames_borrowed() {
    let step = |sequence: u64| vtp_proto::episode::Step {
        sequence,
        capture_ns: sequence * 33_333_333,
        frame: vec![sequence as u8; 4],
        movement_mm: [1.0, -0.5 * sequence as f32],
        hand_mm: [200.0 + sequence as f32, 10.0, 24.0],
    };
    let steps = [step(0), step(1)];
    let demonstration = Demonstration::from_steps(&steps);
    assert_eq!(demonstration.frames, [&[0u8; 4][..], &[1u8; 4][..]]);
    assert!(std::ptr::eq(
        demonstration.frames[1],
        steps[1].frame.as_slice()
    ));
    assert_eq!(demonstration.movements, [[1.0, 0.0], [1.0, -0.5]]);
    assert_eq!(
        demonstration.hand_mm,
        [[200.0, 10.0], [201.0, 10.0]],
        "the height is left out"
    );
}

#[test]
fn kept_gram_blocks_give_the_same_model_and_only_new_frames_are_computed() {
    let demos = synthetic::demonstrations(SMALL, &synthetic::paper_plans(), 1);
    let config = FitConfig {
        components: 20,
        lighting: LightingMeasure::Diversify {
            gammas: vec![0.8, 1.2],
        },
        bpm: BpmParams {
            max_epochs: 3,
            ..BpmParams::default()
        },
        ..FitConfig::default()
    };
    let all = borrowed(&demos);
    let cache = Mutex::new(GramCache::new());
    let identities: Vec<Option<Arc<str>>> = vec![Some("first".into()), Some("second".into())];
    // The second (longer) demonstration alone, then both: the second fit
    // reuses the first fit's blocks (under each variant) and computes the
    // rest. (Kept the other way round, the new rows against all would cost
    // more than the whole triangle, which is then computed instead:
    // `gram_cache`.)
    let reuse = |identities| Reuse {
        gram: Some(KeptGram {
            cache: &cache,
            identities,
        }),
        warm_start: None,
    };
    fit_model_reusing(
        SMALL,
        &all[1..],
        &config,
        reuse(&identities[1..]),
        &mut quiet,
    )
    .unwrap();
    let reused = fit_model_reusing(SMALL, &all, &config, reuse(&identities), &mut quiet).unwrap();
    let fresh = fit_model(SMALL, &all, &config, &mut quiet).unwrap();
    // The same model but for how long its steps took.
    let untimed = |mut model: Model| {
        model.training.pca_seconds = 0.0;
        model.training.bpm_seconds = 0.0;
        model.encode()
    };
    assert!(
        untimed(reused.model) == untimed(fresh.model),
        "a model fitted with kept Gram blocks differs from a fresh fit"
    );
    let (kept, images) = (demos[1].frames.len(), 3 * 817);
    // The 6 block pairs of the second demonstration's 3 variants.
    assert_eq!(reused.gram_reuse.reused_products, 6 * kept * kept);
    assert_eq!(
        reused.gram_reuse.computed_products,
        (images - 3 * kept) * images
    );
    assert_eq!(fresh.gram_reuse, GramReuse::default());
}

#[test]
fn a_retrain_starts_bpm_from_the_earlier_model_and_still_reproduces_the_demonstrations() {
    let demos = synthetic::demonstrations(SMALL, &synthetic::paper_plans(), 1);
    let config = FitConfig {
        components: 20,
        ..FitConfig::default()
    };
    let all = borrowed(&demos);
    let earlier = fit_model(SMALL, &all[..1], &config, &mut quiet)
        .unwrap()
        .model;
    let cold = fit_model(SMALL, &all, &config, &mut quiet).unwrap();
    let reuse = Reuse {
        gram: None,
        warm_start: Some(&earlier),
    };
    let warm = fit_model_reusing(SMALL, &all, &config, reuse, &mut quiet).unwrap();
    assert!(warm.warm_started && !cold.warm_started);
    assert!(
        warm.bpm.epochs < cold.bpm.epochs,
        "{} epochs warm, {} cold",
        warm.bpm.epochs,
        cold.bpm.epochs
    );
    let (warm_error, cold_error) = (
        relative_replay_error(&warm.model, &demos),
        relative_replay_error(&cold.model, &demos),
    );
    assert!(
        warm_error < 0.1 && warm_error < cold_error * 1.5,
        "replay error {warm_error} warm, {cold_error} cold"
    );
    // A model fitted another way (other N) is not started from.
    let other = FitConfig {
        components: 10,
        ..config.clone()
    };
    let unlike = fit_model(SMALL, &all[..1], &other, &mut quiet)
        .unwrap()
        .model;
    let reuse = Reuse {
        gram: None,
        warm_start: Some(&unlike),
    };
    let fresh = fit_model_reusing(SMALL, &all, &config, reuse, &mut quiet).unwrap();
    assert!(!fresh.warm_started);
    assert_eq!(fresh.bpm.epochs, cold.bpm.epochs);
}

#[test]
fn a_goal_view_the_components_do_not_explain_does_not_end_playback() {
    let demos = synthetic::demonstrations(SMALL, &synthetic::paper_plans(), 1);
    let config = FitConfig {
        components: 20,
        ..FitConfig::default()
    };
    let model = fit_model(SMALL, &borrowed(&demos), &config, &mut quiet)
        .unwrap()
        .model;
    let goal = model.goal_residual.clone().expect("a fitted model has one");
    assert!(
        goal.floor > 0.0 && goal.threshold >= 2.0 * goal.floor,
        "{goal:?}"
    );
    let demo = &demos[0];
    let last = demo.frames.len() - 1;
    // The goal view with a fine checkerboard (+-40 gray levels) over a
    // 30 x 30 patch: a change the smooth components hardly see (dE_S
    // stays inside T_S) but the residual does.
    let mut altered = demo.frames[last].clone();
    for y in 40..70 {
        for x in 60..90 {
            let pixel = &mut altered[y * SMALL.width as usize + x];
            let delta: i16 = if (x + y) % 2 == 0 { 40 } else { -40 };
            *pixel = (*pixel as i16 + delta).clamp(0, 255) as u8;
        }
    }
    let step = |model: &Model, frame: &[u8]| {
        Policy::new(model, ComponentPrecision::F32)
            .unwrap()
            .step(frame, [0.0, 0.0], demo.hand_mm[last])
            .unwrap()
            .termination
    };
    let unchecked = Model {
        goal_residual: None,
        ..model.clone()
    };
    assert!(
        step(&unchecked, &altered).terminated,
        "eq. 2 alone passes it"
    );
    let checked = step(&model, &altered);
    assert!(!checked.terminated, "{checked:?}");
    assert!(checked.residual.unwrap() > goal.threshold);
    // The goal view itself still ends playback, its residual measured.
    let at_goal = step(&model, &demo.frames[last]);
    assert!(at_goal.terminated, "{at_goal:?}");
    assert!(at_goal.residual.unwrap() <= goal.floor * 1.01);
}
