//! Models for the tests of what carries models (the registry, transfers,
//! deployments): valid, small, distinct. Behind the `test-support`
//! feature, which only dev-dependencies turn on.

use crate::ImageSize;
use crate::model::{
    BpmParams, Envelope, Goal, LightingMeasure, Model, Network, NoveltyReference, PcaBasis,
    Preprocessing, StopReason, Termination, TrainingMeta,
};

/// A valid model over `image`: one component, a 3-1-2 network, no probes
/// (so it fails a cell's health check: use the trainer's
/// `synthetic_model` where that matters). `tag`, its trainer version, makes
/// its bytes and hash distinct.
pub fn small_model(image: ImageSize, tag: &str) -> Model {
    let pixels = image.pixels();
    Model {
        image,
        preprocessing: Preprocessing::None,
        pca: PcaBasis {
            component_count: 1,
            mean: (0..pixels).map(|i| (i % 251) as f32).collect(),
            components: vec![0.5; pixels],
            eigenvalues: vec![1.0],
            total_variance: 1.0,
        },
        network: Network {
            inputs: 3,
            hidden: 1,
            outputs: 2,
            hidden_weights: vec![0.1, 0.2, 0.3],
            hidden_bias: vec![0.0],
            output_weights: vec![1.0, -1.0],
            output_bias: vec![0.0, 0.0],
            input_mean: vec![0.0; 3],
            input_scale: vec![1.0; 3],
            output_mean: vec![0.0; 2],
            output_scale: vec![1.0; 2],
        },
        termination: Termination {
            score_threshold: 400.0,
            position_threshold_mm: 1.5,
            goals: vec![Goal {
                scores: vec![1.0],
                hand_mm: [300.0, 0.0],
            }],
        },
        novelty: NoveltyReference {
            sample_count: 1,
            samples: vec![1.0],
            spread: 1.0,
            stop_threshold: 1.0,
        },
        envelope: Envelope {
            max_step_mm: 1.5,
            hand_min_mm: [200.0, -30.0],
            hand_max_mm: [300.0, 40.0],
        },
        training: TrainingMeta {
            frames: 1,
            training_images: 1,
            demonstrations: 1,
            lighting: LightingMeasure::None,
            bpm: BpmParams::default(),
            epochs: 1,
            final_residual: 0.5,
            stop_reason: StopReason::Converged,
            pca_seconds: 0.0,
            bpm_seconds: 0.0,
            trainer_version: tag.into(),
        },
        probes: Vec::new(),
        calibration: None,
        goal_residual: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_models_decode_and_differ_by_tag() {
        let image = ImageSize {
            width: 4,
            height: 3,
        };
        let (a, b) = (
            small_model(image, "a").encode(),
            small_model(image, "b").encode(),
        );
        assert_ne!(a, b);
        assert_eq!(Model::decode(&a).unwrap(), small_model(image, "a"));
    }
}
