//! Health-check probes: a few teaching frames stored in the artifact with
//! what the trainer's forward pass made of them ([`vtp_proto::Probe`]).
//!
//! A cell replays them before it activates a model ([`check`]): the factor
//! scores its projector computes must agree with the stored ones within
//! the projector's own error bound (int8 quantization) plus f32 rounding,
//! and its network must turn the stored scores into the stored movement.
//! Scores and network are checked separately so each tolerance has a
//! reason; a probe that disagrees means this build, this CPU path or these
//! bytes do not compute what was trained, and the model must not move the
//! robot.

use crate::lighting;
use crate::mlp::Mlp;
use crate::policy::{Policy, PolicyError};
use crate::projection::ComponentPrecision;
use vtp_proto::{Model, Preprocessing, Probe};

/// Probes a trainer stores per model: first, middle and last teaching view
/// cover the start, the approach and the goal.
pub const PROBES_PER_MODEL: usize = 3;

/// Relative f32 rounding allowed on a factor score: sums of 307,200
/// products in another order (another kernel, another thread split)
/// differ by far less.
const SCORE_RELATIVE_TOLERANCE: f32 = 1e-3;

/// Movement difference allowed from the same scores through the same
/// weights, mm: only operation order differs.
const MOVEMENT_TOLERANCE_MM: f32 = 1e-3;

/// What a passed check measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbeCheck {
    /// Probes replayed.
    pub probes: usize,
    /// Largest |score - stored score| over all probes and components.
    pub worst_score_difference: f32,
    /// Largest movement difference, mm.
    pub worst_movement_difference_mm: f32,
}

/// Why a model fails its health check.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProbeFailure {
    #[error(
        "the model carries no probe frames (it was made before health checks existed): re-train it"
    )]
    NoProbes,
    #[error("this cell cannot run the model: {0}")]
    Policy(#[from] PolicyError),
    #[error(
        "probe {probe}: factor score {component} is {found}, the trainer computed {expected} (at most {allowed} apart): this cell does not compute what was trained"
    )]
    Scores {
        probe: usize,
        component: usize,
        found: f32,
        expected: f32,
        allowed: f32,
    },
    #[error(
        "probe {probe}: the network gives ({:.4}, {:.4}) mm, the trainer computed ({:.4}, {:.4}) mm: this cell does not compute what was trained",
        found[0], found[1], expected[0], expected[1]
    )]
    Movement {
        probe: usize,
        found: [f32; 2],
        expected: [f32; 2],
    },
}

/// Probes for a just-fitted `model` from `(frame, previous movement)`
/// pairs, computed with f32 components (the model's own numbers).
pub fn record(model: &Model, inputs: &[(&[u8], [f32; 2])]) -> Result<Vec<Probe>, PolicyError> {
    let mut policy = Policy::new(model, ComponentPrecision::F32)?;
    let mut probes = Vec::with_capacity(inputs.len());
    for &(frame, previous_movement_mm) in inputs {
        let step = policy.step(frame, previous_movement_mm, [0.0, 0.0])?;
        probes.push(Probe {
            frame: frame.to_vec(),
            previous_movement_mm,
            scores: policy.scores().to_vec(),
            movement_mm: step.movement,
        });
    }
    Ok(probes)
}

/// Replays `model`'s probes as a cell playing with `precision` would.
pub fn check(model: &Model, precision: ComponentPrecision) -> Result<ProbeCheck, ProbeFailure> {
    if model.probes.is_empty() {
        return Err(ProbeFailure::NoProbes);
    }
    let mut policy = Policy::new(model, precision)?;
    let network = Mlp::new(&model.network).map_err(PolicyError::from)?;
    let n = model.component_count();
    let mut input = vec![0f32; n + 2];
    let mut passed = ProbeCheck {
        probes: model.probes.len(),
        worst_score_difference: 0.0,
        worst_movement_difference_mm: 0.0,
    };
    for (index, probe) in model.probes.iter().enumerate() {
        let projected = match model.preprocessing {
            Preprocessing::Normalize => lighting::normalize(&probe.frame),
            Preprocessing::None => probe.frame.clone(),
        };
        let quantization = policy.projector().error_bound(&projected) as f32;
        let scores = policy.encode(&probe.frame)?;
        for (component, (&found, &expected)) in scores.iter().zip(&probe.scores).enumerate() {
            let allowed = quantization + SCORE_RELATIVE_TOLERANCE * expected.abs().max(1.0);
            let difference = (found - expected).abs();
            // NaN is outside every tolerance.
            if difference.is_nan() || difference > allowed {
                return Err(ProbeFailure::Scores {
                    probe: index,
                    component,
                    found,
                    expected,
                    allowed,
                });
            }
            passed.worst_score_difference = passed.worst_score_difference.max(difference);
        }
        input[..n].copy_from_slice(&probe.scores);
        input[n..].copy_from_slice(&probe.previous_movement_mm);
        let mut movement = [0f32; 2];
        network.forward(&input, &mut movement);
        let difference = (movement[0] - probe.movement_mm[0])
            .abs()
            .max((movement[1] - probe.movement_mm[1]).abs());
        if difference.is_nan() || difference > MOVEMENT_TOLERANCE_MM {
            return Err(ProbeFailure::Movement {
                probe: index,
                found: movement,
                expected: probe.movement_mm,
            });
        }
        passed.worst_movement_difference_mm = passed.worst_movement_difference_mm.max(difference);
    }
    Ok(passed)
}

#[cfg(test)]
mod tests;
