//! The model artifact: everything a cell needs to play a taught task back.
//!
//! Byte layout of an encoded artifact (format version 5):
//!
//! ```text
//! offset 0       4 bytes   magic "VTPM"
//! offset 4       u16 LE    format version (MODEL_FORMAT_VERSION)
//! offset 6       ...       postcard encoding of `Model`; large f32 arrays
//!                          are length-prefixed little-endian byte strings,
//!                          the components little-endian half floats
//! last 32 bytes            blake3 of everything before them
//! ```
//!
//! Format 4 is the same with f32 components (see [`components`] for why
//! they are half floats now, and how both are read).
//!
//! The trailing checksum makes a damaged file an error of its own: before
//! it, most flipped bits in the body decoded into another, plausible model
//! (a flag turned normalization on). Versions 1 (no probes) and 2 (no
//! termination calibration) have no checksum; they are still read, and
//! [`format_of`] lets a reader say so. Version 3 (no goal residual) is
//! read with its checksum.
//!
//! [`Model::decode`] is strict: wrong magic, another version, a checksum
//! that does not match, a truncated or over-long body, and arrays whose
//! sizes do not agree with each other are all errors. The [`ContentHash`] (blake3 of the encoded bytes) names an
//! artifact wherever it is stored or sent.
//!
//! Factor scores are in gray-level units: frames enter the projection as u8
//! values 0..=255 (after the optional normalization look-up table), so the
//! paper's threshold T_S = 400 has its meaning on the same scale.

use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::fmt;

/// First bytes of every encoded model.
pub const MODEL_MAGIC: [u8; 4] = *b"VTPM";
/// The format version this build writes (it reads 1 to this).
pub const MODEL_FORMAT_VERSION: u16 = 5;
const HEADER_LEN: usize = 6;
/// Length of the trailing blake3 checksum of formats 3 to 5.
const CHECKSUM_LEN: usize = 32;

/// The format version in an artifact's header, if it has one: format 1 and
/// 2 files carry no checksum of their own, which a person should be told.
pub fn format_of(bytes: &[u8]) -> Option<u16> {
    (bytes.len() >= HEADER_LEN && bytes[..4] == MODEL_MAGIC)
        .then(|| u16::from_le_bytes([bytes[4], bytes[5]]))
}

/// A trained view-based policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Model {
    /// Size of the frames the model was trained on; a camera with another
    /// size cannot play it back.
    pub image: ImageSize,
    /// What is done to every frame before projection, in teaching and in
    /// playback alike.
    pub preprocessing: Preprocessing,
    /// The PCA basis that turns a frame into factor scores.
    pub pca: PcaBasis,
    /// The 3-layer network of eq. 1: (FS(t), Movement(t-1)) -> Movement(t).
    pub network: Network,
    /// Eq. 2-3: when playback has reached the goal.
    pub termination: Termination,
    /// Reference for the emergency-stop novelty score.
    pub novelty: NoveltyReference,
    /// What the demonstrations did, to keep playback inside it.
    pub envelope: Envelope,
    /// How the model was made, for lineage and for people.
    pub training: TrainingMeta,
    /// Frames with the outputs the trainer computed for them: a cell's
    /// health check replays them before it activates the model, so a build
    /// that computes differently (or an artifact that decodes but is not
    /// what was trained) never drives the robot.
    pub probes: Vec<Probe>,
    /// How eq. 3's thresholds were chosen from the demonstrations, and the
    /// rule that ends playback at the view's closest approach; `None` in
    /// models of format 1 and 2, which end at eq. 3's first crossing.
    pub calibration: Option<Calibration>,
    /// Eq. 3's check of what the scores cannot see; `None` in models of
    /// format 1 to 3, which end on the scores and the hand alone.
    pub goal_residual: Option<GoalResidual>,
}

/// The part of a view the components leave unexplained (RMS over the
/// pixels, gray levels: what least squares on the component rows, as a
/// cell's int8 projection rounds them, leaves of `x - mean`), at the goal.
/// Eq. 2 compares factor scores only, and near the goal the hand and arm
/// dominate them: a part at the goal turned 13 deg is as near the goal's
/// scores (dE_S about 200) as a hand 1 mm off (T_S about 280), because a
/// turned part at the goal is a view no demonstration showed, and most of
/// what makes it different lies outside the components. That is where the
/// residual sees it: about 1.8 at the goal, 3.7 turned 3 deg, 7 turned 13
/// deg. Playback ends only on a view whose residual is below `threshold`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GoalResidual {
    /// The largest residual of the demonstrations' held goal views
    /// (camera noise and flicker, which no component explains).
    pub floor: f32,
    /// A view with a larger residual is not the goal, whatever its scores.
    pub threshold: f32,
}

/// The paper's Fig. 4 made from a model's own demonstrations: the relation
/// of dE_S and dE_P on each demonstration's final approach, and what was
/// read off it. Only what a real cell has is used (views and hand
/// positions, never the object's pose).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The hand distance from a goal the task must reach, mm: T_P, and the
    /// point of the approach where T_S is read off.
    pub tolerance_mm: f32,
    /// dE_S of the demonstrations' held goal views against their own goal
    /// (camera noise and flicker): the least T_S could be.
    pub noise_floor: f32,
    /// Whether T_S and T_P were given explicitly rather than read off.
    pub explicit: bool,
    /// Ticks inside eq. 3 without a view closer to the goal after which
    /// playback ends: it ends at the closest approach, not at the first
    /// crossing (which is, by construction, as far from the goal as eq. 3
    /// allows).
    pub settle_ticks: u32,
    /// Per goal (the same order as `Termination::goals`), the unit
    /// direction the hand travelled on its final approach, (x, y): a hand
    /// that goes on past every goal along it is pushing the part past.
    pub approach_directions: Vec<[f32; 2]>,
    /// Per demonstration, every captured frame's dE_S and dE_P against
    /// that demonstration's goal: the points of Fig. 4.
    pub curves: Vec<CalibrationCurve>,
}

/// One demonstration's (dE_S, dE_P) per captured frame, in step order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationCurve {
    /// dE_S of each frame against the demonstration's goal view.
    pub score_errors: Vec<f32>,
    /// dE_P of each frame's hand against the goal's hand, mm.
    pub position_errors_mm: Vec<f32>,
}

/// One health-check probe: a teaching frame, and what the trainer's forward
/// pass made of it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Probe {
    /// The frame as captured (before the model's preprocessing), D pixels.
    #[serde(with = "crate::byte_string")]
    pub frame: Vec<u8>,
    /// Movement(t-1) fed to the network with it, mm.
    pub previous_movement_mm: [f32; 2],
    /// Factor scores the trainer computed (f32 components), N values.
    pub scores: Vec<f32>,
    /// The network's Movement(t) for `scores` and the previous movement, mm.
    pub movement_mm: [f32; 2],
}

/// Width and height in pixels of a grey u8 frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageSize {
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

impl ImageSize {
    /// The paper's camera: 640 x 480.
    pub const VGA: ImageSize = ImageSize {
        width: 640,
        height: 480,
    };

    /// Number of pixels, the PCA dimension D.
    pub fn pixels(self) -> usize {
        self.width as usize * self.height as usize
    }
}

impl fmt::Display for ImageSize {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(formatter, "{}x{}", self.width, self.height)
    }
}

/// Per-frame gray-level preprocessing applied before projection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Preprocessing {
    /// Frames are projected as captured.
    None,
    /// Gray-level normalization, eq. 5, per frame (teaching and playback).
    Normalize,
}

impl fmt::Display for Preprocessing {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(match self {
            Preprocessing::None => "none",
            Preprocessing::Normalize => "gray-level normalization (eq. 5)",
        })
    }
}

/// Lighting measure used at training time (eq. 5 or eq. 6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum LightingMeasure {
    /// Frames used as captured.
    None,
    /// Eq. 5 on every frame, in teaching and in playback.
    Normalize,
    /// Eq. 6: extra teaching frames fabricated with these gammas (the paper:
    /// 0.8, 0.9, 1.1, 1.2); playback uses frames as captured.
    Diversify {
        /// Gammas of the fabricated copies; 1.0 (the original) is implied.
        gammas: Vec<f32>,
    },
}

impl LightingMeasure {
    /// The preprocessing that playback must apply for this measure.
    pub fn preprocessing(&self) -> Preprocessing {
        match self {
            LightingMeasure::Normalize => Preprocessing::Normalize,
            LightingMeasure::None | LightingMeasure::Diversify { .. } => Preprocessing::None,
        }
    }
}

impl fmt::Display for LightingMeasure {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LightingMeasure::None => formatter.write_str("none"),
            LightingMeasure::Normalize => formatter.write_str("gray-level normalization (eq. 5)"),
            LightingMeasure::Diversify { gammas } => {
                let gammas: Vec<String> = gammas.iter().map(|g| format!("{g}")).collect();
                write!(
                    formatter,
                    "gray-level diversification (eq. 6), gammas {}",
                    gammas.join(", ")
                )
            }
        }
    }
}

/// Mean and principal components of the teaching frames. Encoded by
/// hand ([`components`]): the components are stored as half floats.
#[derive(Clone, Debug, PartialEq)]
pub struct PcaBasis {
    /// N, the number of factor scores (the paper: 50).
    pub component_count: u32,
    /// Mean frame, D values in gray levels.
    pub mean: Vec<f32>,
    /// N orthonormal rows of D values, row-major; row k gives score k.
    /// Stored as half floats: values not already rounded with
    /// [`components::round_to_stored`] change when encoded.
    pub components: Vec<f32>,
    /// Variance (gray levels squared) along each component, descending; a
    /// person reads how much of the view each score explains.
    pub eigenvalues: Vec<f32>,
    /// Total variance of the training views (all components), so that the
    /// share the N scores explain can be shown.
    pub total_variance: f32,
}

/// The 3-layer feed-forward network: sigmoid hidden layer, linear output.
///
/// Forward: `x' = (x - input_mean) * input_scale`,
/// `h = sigmoid(hidden_weights x' + hidden_bias)`,
/// `y' = output_weights h + output_bias`, `y = y' * output_scale + output_mean`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Network {
    /// Input width: N factor scores + 2 previous-movement components.
    pub inputs: u32,
    /// Hidden units (the paper: 50).
    pub hidden: u32,
    /// Output width: 2 (dx, dy of eq. 4).
    pub outputs: u32,
    /// `hidden x inputs`, row-major.
    pub hidden_weights: Vec<f32>,
    /// `hidden` biases.
    pub hidden_bias: Vec<f32>,
    /// `outputs x hidden`, row-major.
    pub output_weights: Vec<f32>,
    /// `outputs` biases.
    pub output_bias: Vec<f32>,
    /// Subtracted from each raw input: the training inputs' mean, so that
    /// factor scores in the thousands and movements in mm train alike.
    pub input_mean: Vec<f32>,
    /// Multiplies each centred input (1 / training standard deviation).
    pub input_scale: Vec<f32>,
    /// Added to each scaled output: the training targets' mean.
    pub output_mean: Vec<f32>,
    /// Multiplies each network output (the training targets' deviation).
    pub output_scale: Vec<f32>,
}

/// Termination condition, eq. 3: `dE_S < T_S and dE_P < T_P`, for any one
/// of the goals.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Termination {
    /// T_S, RMS factor-score error (gray levels; the paper: 400).
    pub score_threshold: f32,
    /// T_P, hand distance in mm (the paper: 1.5).
    pub position_threshold_mm: f32,
    /// One goal per demonstration: demonstrations from different starts
    /// may end with the hand in different places, and a mean of those
    /// places would be a goal no demonstration reached.
    pub goals: Vec<Goal>,
}

/// The end of one demonstration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    /// Factor scores of the demonstration's last view.
    pub scores: Vec<f32>,
    /// Hand position (x, y in mm, robot base frame) at its last step.
    pub hand_mm: [f32; 2],
}

/// What the training views looked like, for the novelty score.
///
/// Novelty of a view = distance from its factor scores to the nearest
/// reference sample, divided by `spread`. 0 means "seen in training"; 1
/// means as far from anything seen as a typical training view is from the
/// mean view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoveltyReference {
    /// Number of reference samples (rows of `samples`).
    pub sample_count: u32,
    /// Factor scores of training views, `sample_count x N`, row-major; a
    /// deterministic subsample when training had more frames.
    #[serde(with = "crate::f32_bytes")]
    pub samples: Vec<f32>,
    /// RMS distance of the training views' scores from their mean.
    pub spread: f32,
    /// Suggested emergency-stop level for the novelty score.
    pub stop_threshold: f32,
}

/// The taught envelope: playback clamps its steps to it and refuses or
/// stops a hand target outside its hand range (plus a margin).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Envelope {
    /// Largest movement of one step in the demonstrations, mm.
    pub max_step_mm: f32,
    /// Smallest hand x, y reached in the demonstrations, mm.
    pub hand_min_mm: [f32; 2],
    /// Largest hand x, y reached in the demonstrations, mm.
    pub hand_max_mm: [f32; 2],
}

/// Parameters of back-propagation with momentum.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BpmParams {
    /// Hidden units (the paper: 50).
    pub hidden: u32,
    /// Step size on the scaled problem.
    pub learning_rate: f32,
    /// Momentum factor (the paper: 0.9).
    pub momentum: f32,
    /// Samples per weight update; the sample count means full batch.
    pub batch_size: u32,
    /// Seed of weight initialisation and sample order.
    pub seed: u64,
    /// Upper bound on epochs.
    pub max_epochs: u32,
    /// Wall-clock budget in seconds (the paper: 300).
    pub time_budget_s: f32,
    /// Converged when the best residual improved by less than this
    /// fraction over `patience` epochs.
    pub relative_tolerance: f32,
    /// Window, in epochs, of the convergence test.
    pub patience: u32,
}

impl Default for BpmParams {
    fn default() -> Self {
        BpmParams {
            hidden: 50,
            learning_rate: 0.05,
            momentum: 0.9,
            batch_size: 32,
            seed: 1,
            max_epochs: 5000,
            time_budget_s: 300.0,
            relative_tolerance: 0.01,
            patience: 25,
        }
    }
}

/// Why BPM stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum StopReason {
    /// The residual converged (see [`BpmParams::relative_tolerance`]).
    Converged,
    /// `max_epochs` reached first.
    EpochLimit,
    /// The time budget ran out first.
    TimeBudget,
    /// Someone cancelled the run.
    Cancelled,
}

impl fmt::Display for StopReason {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(match self {
            StopReason::Converged => "converged",
            StopReason::EpochLimit => "epoch limit reached",
            StopReason::TimeBudget => "time budget spent",
            StopReason::Cancelled => "cancelled",
        })
    }
}

/// How a model was made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingMeta {
    /// Captured frames used (before diversification).
    pub frames: u32,
    /// Frames PCA and BPM saw (captured + fabricated).
    pub training_images: u32,
    /// Demonstrations (episodes) used.
    pub demonstrations: u32,
    /// Lighting measure used.
    pub lighting: LightingMeasure,
    /// BPM parameters used.
    pub bpm: BpmParams,
    /// Epochs BPM ran.
    pub epochs: u32,
    /// Final mean squared error on the scaled training targets.
    pub final_residual: f32,
    /// Why BPM stopped.
    pub stop_reason: StopReason,
    /// Seconds spent in PCA.
    pub pca_seconds: f32,
    /// Seconds spent in BPM.
    pub bpm_seconds: f32,
    /// Version of the software that trained it.
    pub trainer_version: String,
}

/// blake3 hash of an encoded artifact.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ContentHash(pub [u8; 32]);

impl ContentHash {
    /// Hash of these bytes.
    pub fn of(bytes: &[u8]) -> ContentHash {
        ContentHash(*blake3::hash(bytes).as_bytes())
    }
}

/// A [`ContentHash`] computed piece by piece (e.g. as chunks arrive), equal
/// to [`ContentHash::of`] the concatenated pieces.
#[derive(Clone, Default)]
pub struct ContentHasher(blake3::Hasher);

impl ContentHasher {
    /// Adds the next piece.
    pub fn update(&mut self, bytes: &[u8]) {
        self.0.update(bytes);
    }

    /// The hash of every piece added.
    pub fn finish(&self) -> ContentHash {
        ContentHash(*self.0.finalize().as_bytes())
    }
}

impl fmt::Display for ContentHash {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        for byte in self.0 {
            write!(formatter, "{byte:02x}")?;
        }
        Ok(())
    }
}

impl fmt::Debug for ContentHash {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(formatter, "ContentHash({self})")
    }
}

/// Why bytes are not a valid model artifact.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("artifact is {0} bytes, shorter than its 6-byte header")]
    TooShort(usize),
    #[error("not a vtp model artifact (magic bytes {0:02x?}, expected \"VTPM\")")]
    BadMagic([u8; 4]),
    #[error(
        "model format version {found} is not supported (this build reads versions 1 to {MODEL_FORMAT_VERSION}); re-export the model with a matching vtp"
    )]
    UnsupportedVersion { found: u16 },
    #[error("model artifact is corrupt or from an incompatible vtp build: {0}")]
    Malformed(String),
    #[error("model artifact has {0} unexpected trailing bytes")]
    TrailingBytes(usize),
    #[error(
        "model artifact is damaged: its checksum does not match its contents (a flipped or lost byte); fetch or copy the file again"
    )]
    Checksum,
    #[error("model artifact is inconsistent: {0}")]
    Inconsistent(String),
}

impl Model {
    /// Encodes the artifact (header + postcard body + checksum).
    pub fn encode(&self) -> Vec<u8> {
        let mut bytes = Vec::with_capacity(HEADER_LEN + self.approximate_size() + CHECKSUM_LEN);
        bytes.extend_from_slice(&MODEL_MAGIC);
        bytes.extend_from_slice(&MODEL_FORMAT_VERSION.to_le_bytes());
        let mut bytes = postcard::to_extend(self, bytes).expect("encoding to a Vec cannot fail");
        let checksum = *blake3::hash(&bytes).as_bytes();
        bytes.extend_from_slice(&checksum);
        bytes
    }

    /// Decodes and checks an artifact; see the module docs for what is
    /// rejected.
    pub fn decode(bytes: &[u8]) -> Result<Model, ArtifactError> {
        if bytes.len() < HEADER_LEN {
            return Err(ArtifactError::TooShort(bytes.len()));
        }
        let magic = [bytes[0], bytes[1], bytes[2], bytes[3]];
        if magic != MODEL_MAGIC {
            return Err(ArtifactError::BadMagic(magic));
        }
        let found = u16::from_le_bytes([bytes[4], bytes[5]]);
        // Older versions are the current body without its last fields:
        // postcard concatenates fields, so appending what an absent field
        // encodes as (an empty probe list, length 0; no calibration and no
        // goal residual, the `None` tag 0) makes them a current body.
        let older = |missing: &[u8]| {
            let mut body = Vec::with_capacity(bytes.len() - HEADER_LEN + missing.len());
            body.extend_from_slice(&bytes[HEADER_LEN..]);
            body.extend_from_slice(missing);
            Cow::Owned(body)
        };
        let checked = || {
            if bytes.len() < HEADER_LEN + CHECKSUM_LEN {
                return Err(ArtifactError::Malformed(format!(
                    "{} bytes leave no room for the body and its 32-byte checksum",
                    bytes.len()
                )));
            }
            let (content, checksum) = bytes.split_at(bytes.len() - CHECKSUM_LEN);
            if blake3::hash(content).as_bytes() != checksum {
                return Err(ArtifactError::Checksum);
            }
            Ok(&content[HEADER_LEN..])
        };
        let body = match found {
            // Format 4 is format 5 with f32 components, which the basis's
            // reader tells by their length.
            MODEL_FORMAT_VERSION | 4 => Cow::Borrowed(checked()?),
            3 => {
                let mut body = checked()?.to_vec();
                body.push(0);
                Cow::Owned(body)
            }
            // A version-1 model plays, but no cell's health check passes it
            // (it has no probes).
            1 => older(&[0, 0, 0]),
            2 => older(&[0, 0]),
            found => return Err(ArtifactError::UnsupportedVersion { found }),
        };
        let (model, rest): (Model, &[u8]) = postcard::take_from_bytes(&body)
            .map_err(|error| ArtifactError::Malformed(error.to_string()))?;
        if !rest.is_empty() {
            return Err(ArtifactError::TrailingBytes(rest.len()));
        }
        model.validate()?;
        Ok(model)
    }

    /// N, the number of factor scores.
    pub fn component_count(&self) -> usize {
        self.pca.component_count as usize
    }

    /// Checks that every array has the size the others imply.
    pub fn validate(&self) -> Result<(), ArtifactError> {
        let pixels = self.image.pixels();
        let components = self.component_count();
        let net = &self.network;
        let (inputs, hidden, outputs) = (
            net.inputs as usize,
            net.hidden as usize,
            net.outputs as usize,
        );
        let checks: [(&str, usize, usize); 14] = [
            ("mean length vs image pixels", self.pca.mean.len(), pixels),
            (
                "components length vs N x pixels",
                self.pca.components.len(),
                components * pixels,
            ),
            ("eigenvalues vs N", self.pca.eigenvalues.len(), components),
            ("network inputs vs N + 2", inputs, components + 2),
            ("network outputs vs 2", outputs, 2),
            (
                "hidden weights vs hidden x inputs",
                net.hidden_weights.len(),
                hidden * inputs,
            ),
            ("hidden bias vs hidden", net.hidden_bias.len(), hidden),
            (
                "output weights vs outputs x hidden",
                net.output_weights.len(),
                outputs * hidden,
            ),
            ("output bias vs outputs", net.output_bias.len(), outputs),
            ("input mean vs inputs", net.input_mean.len(), inputs),
            ("input scale vs inputs", net.input_scale.len(), inputs),
            ("output mean vs outputs", net.output_mean.len(), outputs),
            ("output scale vs outputs", net.output_scale.len(), outputs),
            (
                "novelty samples vs count x N",
                self.novelty.samples.len(),
                self.novelty.sample_count as usize * components,
            ),
        ];
        for (what, found, expected) in checks {
            if found != expected {
                return Err(ArtifactError::Inconsistent(format!(
                    "{what}: {found} != {expected}"
                )));
            }
        }
        if pixels == 0 || components == 0 || hidden == 0 {
            return Err(ArtifactError::Inconsistent(
                "image, N and hidden layer must be non-empty".into(),
            ));
        }
        let envelope = &self.envelope;
        let envelope_ok = envelope.max_step_mm.is_finite()
            && envelope.max_step_mm > 0.0
            && (0..2).all(|axis| {
                envelope.hand_min_mm[axis].is_finite()
                    && envelope.hand_max_mm[axis].is_finite()
                    && envelope.hand_min_mm[axis] <= envelope.hand_max_mm[axis]
            });
        if !envelope_ok {
            return Err(ArtifactError::Inconsistent(format!(
                "envelope {envelope:?}"
            )));
        }
        if self.termination.goals.is_empty() {
            return Err(ArtifactError::Inconsistent(
                "termination has no goal".into(),
            ));
        }
        if let Some(goal) = self
            .termination
            .goals
            .iter()
            .find(|goal| goal.scores.len() != components)
        {
            return Err(ArtifactError::Inconsistent(format!(
                "goal scores vs N: {} != {components}",
                goal.scores.len()
            )));
        }
        for (index, probe) in self.probes.iter().enumerate() {
            let consistent = probe.frame.len() == pixels
                && probe.scores.len() == components
                && probe
                    .scores
                    .iter()
                    .chain(&probe.previous_movement_mm)
                    .chain(&probe.movement_mm)
                    .all(|value| value.is_finite());
            if !consistent {
                return Err(ArtifactError::Inconsistent(format!(
                    "probe {index}: {} pixels (image has {pixels}), {} scores (N = {components}), or a non-finite value",
                    probe.frame.len(),
                    probe.scores.len()
                )));
            }
        }
        if self.novelty.sample_count == 0 {
            return Err(ArtifactError::Inconsistent(
                "novelty reference has no samples".into(),
            ));
        }
        let thresholds_ok = [
            self.termination.score_threshold,
            self.termination.position_threshold_mm,
        ]
        .iter()
        .all(|value| value.is_finite() && *value > 0.0);
        if !thresholds_ok {
            return Err(ArtifactError::Inconsistent(format!(
                "termination thresholds T_S = {}, T_P = {} must be positive",
                self.termination.score_threshold, self.termination.position_threshold_mm
            )));
        }
        if let Some(residual) = &self.goal_residual
            && !(residual.floor.is_finite()
                && residual.threshold.is_finite()
                && residual.floor >= 0.0
                && residual.threshold > 0.0)
        {
            return Err(ArtifactError::Inconsistent(format!(
                "goal residual floor {} and threshold {} must be finite, the threshold positive",
                residual.floor, residual.threshold
            )));
        }
        if let Some(calibration) = &self.calibration {
            let directions = calibration.approach_directions.len();
            if directions != self.termination.goals.len() {
                return Err(ArtifactError::Inconsistent(format!(
                    "calibration has {directions} approach directions for {} goals",
                    self.termination.goals.len()
                )));
            }
            let finite = calibration.tolerance_mm.is_finite()
                && calibration.noise_floor.is_finite()
                && calibration
                    .approach_directions
                    .iter()
                    .flatten()
                    .all(|value| value.is_finite());
            if !finite {
                return Err(ArtifactError::Inconsistent(
                    "non-finite value in the termination calibration".into(),
                ));
            }
            if let Some(curve) = calibration
                .curves
                .iter()
                .find(|curve| curve.score_errors.len() != curve.position_errors_mm.len())
            {
                return Err(ArtifactError::Inconsistent(format!(
                    "calibration curve has {} view errors and {} hand errors",
                    curve.score_errors.len(),
                    curve.position_errors_mm.len()
                )));
            }
        }
        let finite = [
            &self.pca.mean,
            &self.pca.components,
            &net.hidden_weights,
            &net.output_weights,
            &net.input_scale,
            &net.output_scale,
        ]
        .iter()
        .all(|values| values.iter().all(|value| value.is_finite()))
            && self.termination.goals.iter().all(|goal| {
                goal.scores
                    .iter()
                    .chain(&goal.hand_mm)
                    .all(|v| v.is_finite())
            });
        if !finite {
            return Err(ArtifactError::Inconsistent(
                "non-finite value in basis, network or goal".into(),
            ));
        }
        Ok(())
    }

    fn approximate_size(&self) -> usize {
        let probes: usize = self.probes.iter().map(|probe| probe.frame.len()).sum();
        4 * (self.pca.mean.len() + self.novelty.samples.len())
            + 2 * self.pca.components.len()
            + probes
            + 4096
    }
}

pub mod components;
#[cfg(test)]
mod tests;
