//! One playback step: frame -> (normalize) -> factor scores -> network,
//! with the termination check and the novelty score.

use crate::cores::CoreChoice;
use crate::lighting::{GrayLut, Histogram};
use crate::mlp::{Mlp, MlpError};
use crate::novelty::{NoveltyDetector, NoveltyError};
use crate::pair::Pair;
use crate::projection::{CHUNK, ComponentPrecision, Partial, ProjectionError, Projector};
use crate::residual::ResidualMeter;
use crate::termination::{self, Settling, TerminationCheck};
use vtp_proto::{Model, Preprocessing, Termination};

/// Why a model cannot be played back or a frame not processed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Projection(#[from] ProjectionError),
    #[error(transparent)]
    Network(#[from] MlpError),
    #[error(transparent)]
    Novelty(#[from] NoveltyError),
    #[error("network takes {inputs} inputs, expected N + 2 = {expected}")]
    NetworkInputs { inputs: usize, expected: usize },
}

/// What one step decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// Movement(t) = (dx, dy) in mm, eq. 4.
    pub movement: [f32; 2],
    /// Eq. 2-3 for this view and hand position.
    pub termination: TerminationCheck,
    /// Playback ends here at the goal: eq. 3 holds and the view has come
    /// as close as it will ([`Settling`]; the first crossing for models
    /// without a calibration).
    pub reached_goal: bool,
    /// Novelty of this view (see [`crate::novelty`]).
    pub novelty: f32,
}

/// A model ready for the 30 Hz loop; holds its own scratch buffers and its
/// own helper thread, so a step allocates nothing (see
/// `tests/no_allocation.rs`).
pub struct Policy {
    preprocessing: Preprocessing,
    projector: Projector,
    network: Mlp,
    termination: Termination,
    /// Where inside eq. 3 playback ends; reset by every new `Policy`.
    settling: Settling,
    novelty: NoveltyDetector,
    /// Eq. 3's goal-view check, for models that have one.
    residual: Option<ResidualMeter>,
    /// The normalized frame (empty without normalization).
    normalized: Vec<u8>,
    /// Partial projection sums of the two halves of the frame.
    partials: [Partial; 2],
    /// Factor scores of the last step.
    scores: Vec<f32>,
    /// Network input: scores, then the previous movement.
    network_input: Vec<f32>,
    /// The second core's half of each step (`pair`'s module docs: why
    /// not rayon's pool).
    pair: Pair,
    /// Whether steps use the second core: timed over the first steps of
    /// each playback ([`crate::cores`]: on some machines a step paced at
    /// 30 Hz is faster on one).
    cores: CoreChoice,
}

/// Steps of each kind (two cores, one) a playback times before it keeps
/// the faster: 16 steps, about half a second of the first playback
/// second, every one of them well inside the tick either way.
pub const STEP_CORE_TRIALS: usize = 8;

impl Policy {
    /// Prepares a decoded model for playback.
    pub fn new(model: &Model, precision: ComponentPrecision) -> Result<Policy, PolicyError> {
        let projector = Projector::new(&model.pca, model.image, precision)?;
        let network = Mlp::new(&model.network)?;
        let n = projector.component_count();
        if network.inputs() != n + 2 || network.outputs() != 2 {
            return Err(PolicyError::NetworkInputs {
                inputs: network.inputs(),
                expected: n + 2,
            });
        }
        let novelty = NoveltyDetector::new(&model.novelty, n)?;
        let residual = model
            .goal_residual
            .as_ref()
            .map(|goal| ResidualMeter::new(&projector, &model.pca, goal))
            .transpose()?;
        Ok(Policy::ready(model, projector, network, novelty, residual))
    }

    /// A policy for the next playback of the same model, as `Policy::new`
    /// would make it, sharing this one's prepared (quantized) components
    /// instead of preparing them again: what playing one model many times
    /// costs at each start.
    pub fn for_next_playback(&self, model: &Model) -> Policy {
        Policy::ready(
            model,
            self.projector.clone(),
            self.network.clone(),
            self.novelty.clone(),
            self.residual.clone(),
        )
    }

    /// The checked parts of `model` with a playback's state at its start.
    fn ready(
        model: &Model,
        projector: Projector,
        network: Mlp,
        novelty: NoveltyDetector,
        residual: Option<ResidualMeter>,
    ) -> Policy {
        let n = projector.component_count();
        let pair = Pair::new();
        let normalized = match model.preprocessing {
            Preprocessing::Normalize => vec![0; model.image.pixels()],
            Preprocessing::None => Vec::new(),
        };
        Policy {
            preprocessing: model.preprocessing,
            partials: [projector.partial(), projector.partial()],
            projector,
            network,
            termination: model.termination.clone(),
            settling: Settling::new(model.calibration.as_ref()),
            novelty,
            residual,
            normalized,
            scores: vec![0.0; n],
            network_input: vec![0.0; n + 2],
            cores: CoreChoice::new(pair.has_helper(), STEP_CORE_TRIALS),
            pair,
        }
    }

    /// Whether its steps run on two cores: `None` while its first steps
    /// still time both ways ([`STEP_CORE_TRIALS`]).
    pub fn two_cores(&self) -> Option<bool> {
        self.cores.chosen()
    }

    /// Factor scores of the last frame stepped.
    pub fn scores(&self) -> &[f32] {
        &self.scores
    }

    /// The projector (for error bounds and precision).
    pub fn projector(&self) -> &Projector {
        &self.projector
    }

    /// Factor scores of a frame, with the model's preprocessing, into
    /// [`scores`](Self::scores).
    pub fn encode(&mut self, frame: &[u8]) -> Result<&[f32], PolicyError> {
        self.projector.check(frame)?;
        let split = self.projector.split_chunk() * CHUNK;
        let split = split.min(frame.len());
        let [first, second] = &mut self.partials;
        let projector = &self.projector;
        let pair = &mut self.pair;
        let normalized = &mut self.normalized;
        let preprocessing = self.preprocessing;
        first.clear();
        second.clear();
        let (head, tail) = frame.split_at(split);
        self.cores.run(|two_cores| match preprocessing {
            Preprocessing::None => {
                pair.join(
                    two_cores,
                    || projector.accumulate(0, head, first),
                    || projector.accumulate(split / CHUNK, tail, second),
                );
            }
            Preprocessing::Normalize => {
                let (mut histogram, rest) =
                    pair.join(two_cores, || Histogram::of(head), || Histogram::of(tail));
                histogram.merge(&rest);
                let lut = match histogram.stats() {
                    Some(stats) => GrayLut::normalization(stats),
                    None => GrayLut::identity(),
                };
                let (normalized_head, normalized_tail) = normalized.split_at_mut(split);
                pair.join(
                    two_cores,
                    || {
                        lut.apply(head, normalized_head);
                        projector.accumulate(0, normalized_head, first);
                    },
                    || {
                        lut.apply(tail, normalized_tail);
                        projector.accumulate(split / CHUNK, normalized_tail, second);
                    },
                );
            }
        });
        self.projector.finish(&[first, second], &mut self.scores);
        Ok(&self.scores)
    }

    /// One playback step: eq. 1 for this frame, the previous movement and
    /// the hand position (for eq. 3).
    pub fn step(
        &mut self,
        frame: &[u8],
        previous_movement: [f32; 2],
        hand_mm: [f32; 2],
    ) -> Result<Step, PolicyError> {
        self.encode(frame)?;
        let n = self.scores.len();
        self.network_input[..n].copy_from_slice(&self.scores);
        self.network_input[n..].copy_from_slice(&previous_movement);
        let mut movement = [0f32; 2];
        self.network.forward(&self.network_input, &mut movement);
        let mut termination = termination::check(&self.termination, &self.scores, hand_mm);
        if termination.terminated
            && let Some(meter) = &mut self.residual
        {
            // The view the scores were taken from: normalized or raw.
            let view = match self.preprocessing {
                Preprocessing::Normalize => &self.normalized[..],
                Preprocessing::None => frame,
            };
            let [first, second] = &self.partials;
            let residual = meter.residual(view, &[first, second]);
            termination.residual = Some(residual);
            termination.terminated = residual < meter.threshold();
        }
        Ok(Step {
            movement,
            reached_goal: self.settling.reached(&termination),
            termination,
            novelty: self.novelty.score(&self.scores),
        })
    }
}
