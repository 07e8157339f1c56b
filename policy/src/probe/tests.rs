use super::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vtp_proto::{
    BpmParams, Envelope, Goal, ImageSize, LightingMeasure, Network, NoveltyReference, PcaBasis,
    StopReason, Termination, TrainingMeta,
};

const IMAGE: ImageSize = ImageSize {
    width: 64,
    height: 48,
};
const N: usize = 4;
const HIDDEN: usize = 6;

/// A seeded model with non-trivial basis and weights, no probes yet.
fn model(preprocessing: Preprocessing) -> Model {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let d = IMAGE.pixels();
    let inputs = N + 2;
    let mut uniform = |scale: f32| (rng.random::<f32>() - 0.5) * scale;
    Model {
        image: IMAGE,
        preprocessing,
        pca: PcaBasis {
            component_count: N as u32,
            mean: (0..d).map(|_| 100.0 + uniform(40.0)).collect(),
            components: (0..N * d).map(|_| uniform(0.05)).collect(),
            eigenvalues: vec![4.0, 3.0, 2.0, 1.0],
            total_variance: 12.0,
        },
        network: Network {
            inputs: inputs as u32,
            hidden: HIDDEN as u32,
            outputs: 2,
            hidden_weights: (0..HIDDEN * inputs).map(|_| uniform(2.0)).collect(),
            hidden_bias: (0..HIDDEN).map(|_| uniform(1.0)).collect(),
            output_weights: (0..2 * HIDDEN).map(|_| uniform(2.0)).collect(),
            output_bias: vec![0.1, -0.1],
            input_mean: vec![0.0; inputs],
            input_scale: vec![0.05, 0.05, 0.05, 0.05, 1.0, 1.0],
            output_mean: vec![0.0; 2],
            output_scale: vec![1.5; 2],
        },
        termination: Termination {
            score_threshold: 400.0,
            position_threshold_mm: 1.5,
            goals: vec![Goal {
                scores: vec![0.0; N],
                hand_mm: [0.0, 0.0],
            }],
        },
        novelty: NoveltyReference {
            sample_count: 1,
            samples: vec![0.0; N],
            spread: 1.0,
            stop_threshold: 0.5,
        },
        envelope: Envelope {
            max_step_mm: 1.5,
            hand_min_mm: [0.0, 0.0],
            hand_max_mm: [1.0, 1.0],
        },
        training: TrainingMeta {
            frames: 3,
            training_images: 3,
            demonstrations: 1,
            lighting: LightingMeasure::None,
            bpm: BpmParams::default(),
            epochs: 1,
            final_residual: 0.0,
            stop_reason: StopReason::Converged,
            pca_seconds: 0.0,
            bpm_seconds: 0.0,
            trainer_version: "test".into(),
        },
        probes: Vec::new(),
        calibration: None,
        goal_residual: None,
    }
}

fn frames() -> Vec<Vec<u8>> {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    (0..PROBES_PER_MODEL)
        .map(|_| (0..IMAGE.pixels()).map(|_| rng.random::<u8>()).collect())
        .collect()
}

/// `model` with probes recorded from seeded frames.
fn probed(preprocessing: Preprocessing) -> Model {
    let mut model = model(preprocessing);
    let frames = frames();
    let inputs: Vec<(&[u8], [f32; 2])> = frames
        .iter()
        .enumerate()
        .map(|(i, frame)| (frame.as_slice(), [i as f32 * 0.5, -0.25]))
        .collect();
    model.probes = record(&model, &inputs).unwrap();
    model
}

#[test]
fn recorded_probes_pass_at_both_precisions_and_with_normalization() {
    for preprocessing in [Preprocessing::None, Preprocessing::Normalize] {
        let model = probed(preprocessing);
        assert_eq!(model.probes.len(), PROBES_PER_MODEL);
        // Known answer: the stored movement is the network's output for
        // the stored scores, and those are not all zero.
        assert!(
            model
                .probes
                .iter()
                .any(|p| p.scores.iter().any(|s| s.abs() > 1.0))
        );
        let f32_check = check(&model, ComponentPrecision::F32).unwrap();
        assert_eq!(f32_check.probes, PROBES_PER_MODEL);
        assert!(f32_check.worst_score_difference < 1e-2, "{f32_check:?}");
        let int8_check = check(&model, ComponentPrecision::Int8).unwrap();
        assert!(int8_check.worst_movement_difference_mm <= MOVEMENT_TOLERANCE_MM);
        // The artifact round trip keeps them.
        assert_eq!(Model::decode(&model.encode()).unwrap().probes, model.probes);
    }
}

#[test]
fn a_model_without_probes_fails() {
    assert_eq!(
        check(&model(Preprocessing::None), ComponentPrecision::F32),
        Err(ProbeFailure::NoProbes)
    );
}

#[test]
fn a_basis_other_than_the_probed_one_fails_on_scores() {
    let mut model = probed(Preprocessing::None);
    // The artifact decodes and is consistent, but its basis is not the one
    // the trainer probed (one component row flipped).
    let d = IMAGE.pixels();
    for value in &mut model.pca.components[2 * d..3 * d] {
        *value = -*value;
    }
    match check(&model, ComponentPrecision::Int8) {
        Err(ProbeFailure::Scores { component: 2, .. }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_network_other_than_the_probed_one_fails_on_movement() {
    let mut model = probed(Preprocessing::None);
    model.network.output_bias[1] += 0.01;
    let error = check(&model, ComponentPrecision::F32).unwrap_err();
    assert!(
        matches!(error, ProbeFailure::Movement { probe: 0, .. }),
        "{error}"
    );
    assert!(
        error
            .to_string()
            .contains("does not compute what was trained")
    );
}

#[test]
fn preprocessing_other_than_the_probed_one_fails() {
    let mut model = probed(Preprocessing::None);
    model.preprocessing = Preprocessing::Normalize;
    assert!(matches!(
        check(&model, ComponentPrecision::F32),
        Err(ProbeFailure::Scores { .. })
    ));
}
