//! A valid model artifact of any size without fitting anything: seeded
//! random basis and weights, with health-check probes recorded as the
//! trainer records them. For deployment tests and the rollout benchmark,
//! where what matters is that the artifact is real (decodes, passes a
//! cell's health check, has the paper's size) and not what it plays.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vtp_policy::{PolicyError, probe};
use vtp_proto::{
    BpmParams, Envelope, Goal, ImageSize, LightingMeasure, Model, Network, NoveltyReference,
    PcaBasis, Preprocessing, StopReason, Termination, TrainingMeta,
};

/// Hidden units of the synthetic network (the paper's 50).
const HIDDEN: usize = 50;

/// A model for `image` frames with `components` factor scores; `seed`
/// makes its bytes (two seeds: two different artifacts). At VGA with 50
/// components it is the paper's size (33 MB, the components half floats).
pub fn probed_model(image: ImageSize, components: usize, seed: u64) -> Result<Model, PolicyError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pixels = image.pixels();
    let inputs = components + 2;
    // Rows of unit length, so factor scores have gray-level magnitudes.
    let row_scale = 2.0 / (pixels as f32).sqrt();
    let mut uniform = move |scale: f32| (rng.random::<f32>() - 0.5) * scale;
    let mean: Vec<f32> = (0..pixels).map(|_| 110.0 + uniform(60.0)).collect();
    let mut basis: Vec<f32> = (0..components * pixels)
        .map(|_| uniform(row_scale * 1.7))
        .collect();
    // As the artifact stores them, so the probes are what a cell computes.
    vtp_proto::model::components::round_to_stored(&mut basis);
    let mut model = Model {
        image,
        preprocessing: Preprocessing::None,
        pca: PcaBasis {
            component_count: components as u32,
            mean,
            components: basis,
            eigenvalues: (0..components).map(|k| 1000.0 / (k + 1) as f32).collect(),
            total_variance: 5000.0,
        },
        network: Network {
            inputs: inputs as u32,
            hidden: HIDDEN as u32,
            outputs: 2,
            hidden_weights: (0..HIDDEN * inputs).map(|_| uniform(0.5)).collect(),
            hidden_bias: (0..HIDDEN).map(|_| uniform(0.5)).collect(),
            output_weights: (0..2 * HIDDEN).map(|_| uniform(0.5)).collect(),
            output_bias: vec![0.0; 2],
            input_mean: vec![0.0; inputs],
            input_scale: vec![0.01; inputs],
            output_mean: vec![0.0; 2],
            output_scale: vec![1.0; 2],
        },
        termination: Termination {
            score_threshold: 400.0,
            position_threshold_mm: 1.5,
            goals: vec![Goal {
                scores: vec![0.0; components],
                hand_mm: [300.0, 0.0],
            }],
        },
        novelty: NoveltyReference {
            sample_count: 1,
            samples: vec![0.0; components],
            spread: 100.0,
            stop_threshold: 3.0,
        },
        envelope: Envelope {
            max_step_mm: 1.5,
            hand_min_mm: [200.0, -40.0],
            hand_max_mm: [320.0, 40.0],
        },
        training: TrainingMeta {
            frames: 0,
            training_images: 0,
            demonstrations: 0,
            lighting: LightingMeasure::None,
            bpm: BpmParams::default(),
            epochs: 0,
            final_residual: 0.0,
            stop_reason: StopReason::Converged,
            pca_seconds: 0.0,
            bpm_seconds: 0.0,
            trainer_version: format!("synthetic seed {seed}"),
        },
        probes: Vec::new(),
        calibration: None,
        goal_residual: None,
    };
    let frames: Vec<Vec<u8>> = (0..probe::PROBES_PER_MODEL)
        .map(|_| {
            (0..pixels)
                .map(|_| (uniform(256.0) + 128.0) as u8)
                .collect()
        })
        .collect();
    let inputs: Vec<(&[u8], [f32; 2])> = frames
        .iter()
        .map(|frame| (frame.as_slice(), [0.5, -0.5]))
        .collect();
    model.probes = probe::record(&model, &inputs)?;
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;
    use vtp_policy::ComponentPrecision;

    #[test]
    fn a_synthetic_model_decodes_and_passes_a_health_check() {
        let image = ImageSize {
            width: 64,
            height: 48,
        };
        let model = probed_model(image, 5, 1).unwrap();
        let decoded = Model::decode(&model.encode()).unwrap();
        probe::check(&decoded, ComponentPrecision::Int8).unwrap();
        assert_ne!(
            probed_model(image, 5, 2).unwrap().encode(),
            model.encode(),
            "another seed, other bytes"
        );
    }
}
