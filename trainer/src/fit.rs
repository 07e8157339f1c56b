//! From demonstrations to a model: training images, PCA, training set, BPM,
//! goal and novelty reference.
//!
//! Training set (eq. 1): one sample per training image at step t of a
//! demonstration, input `(FS(t), Movement(t - 1))`, target `Movement(t)`;
//! the first step of a demonstration has previous movement (0, 0). With
//! diversification (eq. 6) every fabricated image keeps the movements of
//! the frame it was made from.

use crate::bpm::{self, BpmError, BpmOutcome, EpochReport, TrainingSet};
use crate::gram_cache::{GramCache, GramReuse, Group, GroupKey, Variant};
use crate::pca::{self, PcaError, PcaTimings};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use std::borrow::Cow;
use std::ops::ControlFlow;
use std::sync::{Arc, Mutex};
use std::time::Instant;
use vtp_policy::calibration::{self, CalibrationError, CalibrationSettings, DemonstrationErrors};
use vtp_policy::lighting::{self, GrayLut, LightingError};
use vtp_policy::novelty::{self, NoveltyError};
use vtp_policy::{PolicyError, probe};
use vtp_proto::{
    BpmParams, Envelope, Goal, GoalResidual, ImageSize, LightingMeasure, Model, PcaBasis,
    Termination, TrainingMeta,
};

/// One demonstration as fitting needs it, borrowed from wherever it lives.
#[derive(Clone, Debug)]
pub struct Demonstration<'a> {
    /// Grey frames, one per step, all of the model's image size.
    pub frames: Vec<&'a [u8]>,
    /// Commanded movement (dx, dy) in mm at each step.
    pub movements: Vec<[f32; 2]>,
    /// Hand position (x, y) in mm at each step; the last one is the goal.
    pub hand_mm: Vec<[f32; 2]>,
}

impl<'a> Demonstration<'a> {
    /// A recorded episode's steps as a demonstration: its frames borrowed,
    /// its commanded movements, the hand's (x, y). What every reader of a
    /// spool or a trainer store fits from.
    pub fn from_steps(steps: &'a [vtp_proto::episode::Step]) -> Demonstration<'a> {
        Demonstration {
            frames: steps.iter().map(|s| s.frame.as_slice()).collect(),
            movements: steps.iter().map(|s| s.movement_mm).collect(),
            hand_mm: steps.iter().map(|s| [s.hand_mm[0], s.hand_mm[1]]).collect(),
        }
    }
}

/// What to fit.
#[derive(Clone, Debug)]
pub struct FitConfig {
    /// N, factor scores (the paper: 50).
    pub components: usize,
    /// Lighting measure (none, eq. 5, eq. 6).
    pub lighting: LightingMeasure,
    /// BPM parameters.
    pub bpm: BpmParams,
    /// T_S of eq. 3 given explicitly; `None` reads it off the
    /// demonstrations ([`vtp_policy::calibration`]).
    pub score_threshold: Option<f32>,
    /// T_P of eq. 3 given explicitly, mm; `None`: the calibration's
    /// tolerance.
    pub position_threshold_mm: Option<f32>,
    /// How eq. 3 is calibrated from the demonstrations (tolerance, where
    /// playback ends).
    pub calibration: CalibrationSettings,
    /// At most this many views kept as novelty reference.
    pub novelty_samples: usize,
    /// Emergency-stop level written into the model.
    pub novelty_stop: f32,
    /// Deviation of the seeded Gaussian noise added to the previous
    /// movement input of extra copies of the training set, mm (see
    /// [`with_noisy_copies`]). Consecutive taught movements differ by
    /// a few hundredths of a millimetre, so without it the network learns
    /// to copy Movement(t - 1) and ignore the view; in closed loop its own
    /// small errors then feed back and the hand drifts off the taught
    /// path. The noise makes the view carry the decision.
    pub previous_noise_mm: f32,
    /// Noisy copies added (0: none).
    pub previous_noise_copies: usize,
    /// Deviation of the seeded Gaussian noise added to each factor score
    /// of the noisy copies, as a fraction of that score's own deviation
    /// over the training images (0: the scores are copied as they are).
    /// A start between the demonstrations shows views none of them showed;
    /// without it the network maps such a view to whatever its fit to a
    /// few paths happens to give there (measured: a first move backwards,
    /// an approach that misses the block's back). Jittered views teach it
    /// that views near a taught one call for the taught movement, so it
    /// interpolates between demonstrations instead. Measured on the
    /// coverage task, 20 held-out starts, 3 fit seeds: 12 demonstrations
    /// place 14-18 of 20 with 0.3 and 9-10 without.
    pub score_noise: f32,
}

impl FitConfig {
    /// What a training job with `spec` fits: its N, lighting measure and
    /// BPM parameters, the rest as [`FitConfig::default`].
    pub fn of_job(spec: &vtp_proto::jobs::JobSpec) -> FitConfig {
        FitConfig {
            components: spec.components as usize,
            lighting: spec.lighting.clone(),
            bpm: spec.bpm_params(),
            ..FitConfig::default()
        }
    }
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            components: 50,
            lighting: LightingMeasure::None,
            bpm: BpmParams::default(),
            score_threshold: None,
            position_threshold_mm: None,
            calibration: CalibrationSettings::default(),
            novelty_samples: 4096,
            novelty_stop: novelty::DEFAULT_STOP_THRESHOLD,
            previous_noise_mm: 0.2,
            previous_noise_copies: 8,
            score_noise: 0.3,
        }
    }
}

/// Why fitting failed.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("no demonstrations to fit")]
    NoDemonstrations,
    #[error(
        "demonstration {demonstration}: {frames} frames, {movements} movements, {poses} hand poses (they must match)"
    )]
    Lengths {
        demonstration: usize,
        frames: usize,
        movements: usize,
        poses: usize,
    },
    #[error(
        "demonstration {demonstration} frame {step} has {found} pixels, the model's image {image} has {expected}"
    )]
    FrameSize {
        demonstration: usize,
        step: usize,
        found: usize,
        expected: usize,
        image: ImageSize,
    },
    #[error("PCA: {0}")]
    Pca(#[from] PcaError),
    #[error("BPM: {0}")]
    Bpm(#[from] BpmError),
    #[error("lighting: {0}")]
    Lighting(#[from] LightingError),
    #[error("goal residual: {0}")]
    GoalResidual(#[from] vtp_policy::projection::ProjectionError),
    #[error("novelty reference: {0}")]
    Novelty(#[from] NoveltyError),
    #[error("recording the health-check probes: {0}")]
    Probe(#[from] PolicyError),
    #[error("calibrating eq. 3: {0}")]
    Calibration(#[from] CalibrationError),
}

/// What a fit may take from earlier fits instead of computing it again.
/// The default takes nothing.
#[derive(Clone, Copy, Default)]
pub struct Reuse<'a> {
    /// Gram blocks kept between fits.
    pub gram: Option<KeptGram<'a>>,
    /// A model fitted earlier on some of these demonstrations, the same
    /// way (image, N, hidden units, lighting): BPM starts from its network,
    /// carried into the new PCA basis, instead of from random weights. One
    /// that does not match is not used. Unlike the Gram blocks this changes
    /// the model: it is the earlier one refined, not a fresh fit.
    pub warm_start: Option<&'a Model>,
}

/// Gram blocks kept between fits, and what the demonstrations are.
#[derive(Clone, Copy)]
pub struct KeptGram<'a> {
    /// The blocks, shared by the fits of one trainer.
    pub cache: &'a Mutex<GramCache>,
    /// Each demonstration's identity, in their order: its content (the
    /// same identity must mean the same frames); `None` for one whose
    /// blocks are never kept.
    pub identities: &'a [Option<Arc<str>>],
}

/// A fitted model and how fitting went.
#[derive(Debug)]
pub struct FitOutcome {
    /// The artifact.
    pub model: Model,
    /// PCA step timings.
    pub pca_timings: PcaTimings,
    /// BPM run, with its residual history.
    pub bpm: BpmOutcome,
    /// The eq. 1 samples BPM was trained on (raw units).
    pub training_set: TrainingSet,
    /// How much of the Gram matrix came from earlier fits.
    pub gram_reuse: GramReuse,
    /// Whether BPM started from [`Reuse::warm_start`]'s network (not when
    /// it was fitted another way or did not carry over).
    pub warm_started: bool,
    /// Where the time outside PCA and BPM went.
    pub stages: StageTimings,
}

/// Seconds spent on the fit's stages other than PCA and BPM: small at 2
/// demonstrations, but each grows with the frames, and a retrain's budget
/// is the sum.
#[derive(Clone, Copy, Debug, Default)]
pub struct StageTimings {
    /// Light measure on every frame (normalization, gamma copies).
    pub preprocess_s: f64,
    /// Eq. 3's goal residual over the demonstrations' views.
    pub goal_residual_s: f64,
    /// Eq. 1's training set and its noisy copies.
    pub training_set_s: f64,
    /// Eq. 3's thresholds, the novelty reference and the probes.
    pub termination_s: f64,
}

/// Fits a model to demonstrations. `on_epoch` sees BPM's progress and may
/// cancel it.
pub fn fit_model(
    image: ImageSize,
    demonstrations: &[Demonstration<'_>],
    config: &FitConfig,
    on_epoch: &mut dyn FnMut(&EpochReport) -> ControlFlow<()>,
) -> Result<FitOutcome, FitError> {
    fit_model_reusing(image, demonstrations, config, Reuse::default(), on_epoch)
}

/// [`fit_model`] taking what `reuse` offers from earlier fits: kept Gram
/// blocks give the same model as without them; a warm start gives the
/// earlier model refined (see [`Reuse::warm_start`]).
pub fn fit_model_reusing(
    image: ImageSize,
    demonstrations: &[Demonstration<'_>],
    config: &FitConfig,
    reuse: Reuse<'_>,
    on_epoch: &mut dyn FnMut(&EpochReport) -> ControlFlow<()>,
) -> Result<FitOutcome, FitError> {
    check(image, demonstrations)?;
    let captured: usize = demonstrations.iter().map(|d| d.frames.len()).sum();
    let mut stages = StageTimings::default();
    let mut stage_started = Instant::now();
    let mut lap = || {
        let seconds = stage_started.elapsed().as_secs_f64();
        stage_started = Instant::now();
        seconds
    };

    // Training images, in order: every captured frame (preprocessed), then
    // each diversification gamma's copies. `sources[i]` = (demo, step).
    let mut images: Vec<Cow<'_, [u8]>> = Vec::new();
    let mut sources: Vec<(usize, usize)> = Vec::new();
    let captured_images = || {
        demonstrations.iter().enumerate().flat_map(|(demo, d)| {
            d.frames
                .iter()
                .enumerate()
                .map(move |(step, frame)| (demo, step, *frame))
        })
    };
    for (demo, step, frame) in captured_images() {
        images.push(match config.lighting {
            LightingMeasure::Normalize => Cow::Owned(lighting::normalize(frame)),
            _ => Cow::Borrowed(frame),
        });
        sources.push((demo, step));
    }
    if let LightingMeasure::Diversify { gammas } = &config.lighting {
        for &gamma in gammas {
            let lut = GrayLut::gamma(gamma)?;
            for (demo, step, frame) in captured_images() {
                images.push(Cow::Owned(lut.applied(frame)));
                sources.push((demo, step));
            }
        }
    }
    let rows: Vec<&[u8]> = images.iter().map(|image| image.as_ref()).collect();
    stages.preprocess_s = lap();
    let mut gram_reuse = GramReuse::default();
    let mut fit = match reuse.gram {
        Some(KeptGram { cache, identities }) => {
            let groups = image_groups(demonstrations, identities, &config.lighting);
            pca::fit_with_gram(&rows, config.components, |rows| {
                let mut cache = crate::lock_ignoring_poison(cache);
                let (gram, how) = cache.gram(rows, &groups);
                gram_reuse = how;
                gram
            })?
        }
        None => pca::fit(&rows, config.components)?,
    };
    // The components as the artifact stores them (half floats), before
    // anything is computed from them: the goal residual and the probes are
    // then what a cell computes from the decoded model.
    vtp_proto::model::components::round_to_stored(&mut fit.components);
    lap();
    let goal_residual = goal_residual(
        demonstrations,
        &rows[..captured],
        &fit,
        image,
        &config.calibration,
    )?;
    stages.goal_residual_s = lap();
    drop(rows);
    drop(images);
    let n = config.components;

    let set = training_set(demonstrations, &sources, &fit.scores, n);
    let set = with_noisy_copies(
        set,
        config.previous_noise_copies,
        config.previous_noise_mm,
        if demonstrations.len() >= SCORE_NOISE_MIN_DEMONSTRATIONS {
            config.score_noise
        } else {
            0.0
        },
        config.bpm.seed,
    );
    let carried = reuse
        .warm_start
        .and_then(|earlier| carried_input_map(earlier, image, &fit, config));
    let warm = carried
        .as_ref()
        .map(|(earlier, map, offset)| bpm::WarmStart {
            network: &earlier.network,
            input_map: map,
            input_offset: offset,
        });
    stages.training_set_s = lap();
    let outcome = bpm::train_from(&set, &config.bpm, warm, on_epoch)?;
    lap();
    let warm_started = outcome.warm_started;

    // One goal per demonstration and training image of its last view: the
    // captured view, and under diversification each gamma's copy too, so
    // that in other light the view can still be near a goal image (eq. 2
    // measures against the goal image, and the fabricated copies are the
    // goal as it looks in that light).
    let last_steps: Vec<usize> = demonstrations.iter().map(|d| d.frames.len() - 1).collect();
    let goals: Vec<Goal> = sources
        .iter()
        .enumerate()
        .filter(|(_, (demo, step))| *step == last_steps[*demo])
        .map(|(row, &(demo, step))| Goal {
            scores: fit.scores[row * n..(row + 1) * n].to_vec(),
            hand_mm: demonstrations[demo].hand_mm[step],
        })
        .collect();
    let calibrated = calibrate_termination(demonstrations, &fit.scores, n, config)?;
    let mut calibration = calibrated.calibration;
    // Each goal approaches as its demonstration did.
    calibration.approach_directions = sources
        .iter()
        .filter(|(demo, step)| *step == last_steps[*demo])
        .map(|&(demo, _)| calibration.approach_directions[demo])
        .collect();
    let mut novelty =
        novelty::build_reference(&fit.scores, n, config.novelty_samples, config.novelty_stop)?;
    novelty.stop_threshold = novelty.stop_threshold.max(interpolation_gap(
        &fit.scores[..captured * n],
        &sources[..captured],
        n,
        novelty.spread,
    ));

    let mut envelope = Envelope {
        max_step_mm: 0.0,
        hand_min_mm: [f32::INFINITY; 2],
        hand_max_mm: [f32::NEG_INFINITY; 2],
    };
    for demo in demonstrations {
        for movement in &demo.movements {
            envelope.max_step_mm = envelope.max_step_mm.max(movement[0].hypot(movement[1]));
        }
        for hand in &demo.hand_mm {
            for axis in 0..2 {
                envelope.hand_min_mm[axis] = envelope.hand_min_mm[axis].min(hand[axis]);
                envelope.hand_max_mm[axis] = envelope.hand_max_mm[axis].max(hand[axis]);
            }
        }
    }
    // A demonstration that never moved still has a (tiny) envelope.
    envelope.max_step_mm = envelope.max_step_mm.max(1e-3);

    let mut model = Model {
        image,
        preprocessing: config.lighting.preprocessing(),
        pca: PcaBasis {
            component_count: n as u32,
            mean: fit.mean,
            components: fit.components,
            eigenvalues: fit.eigenvalues,
            total_variance: fit.total_variance as f32,
        },
        network: outcome.network.clone(),
        termination: Termination {
            score_threshold: calibrated.score_threshold,
            position_threshold_mm: calibrated.position_threshold_mm,
            goals,
        },
        novelty,
        envelope,
        training: TrainingMeta {
            frames: captured as u32,
            training_images: sources.len() as u32,
            demonstrations: demonstrations.len() as u32,
            lighting: config.lighting.clone(),
            bpm: config.bpm.clone(),
            epochs: outcome.epochs,
            final_residual: outcome.final_residual,
            stop_reason: outcome.stop_reason,
            pca_seconds: fit.timings.total_s as f32,
            bpm_seconds: outcome.seconds as f32,
            trainer_version: env!("CARGO_PKG_VERSION").to_string(),
        },
        probes: Vec::new(),
        calibration: Some(calibration),
        goal_residual: Some(goal_residual),
    };
    model.probes = probe::record(&model, &probe_inputs(demonstrations))?;
    stages.termination_s = lap();
    Ok(FitOutcome {
        model,
        pca_timings: fit.timings,
        bpm: outcome,
        training_set: set,
        gram_reuse,
        warm_started,
        stages,
    })
}

/// How this fit's BPM inputs (its factor scores, then the previous
/// movement) map onto `earlier`'s, if `earlier` was fitted the same way:
/// an image's earlier scores are `U_e (x - m_e)`, and `x - m` is `U^T s`
/// up to what the new basis leaves out, so `s_e = U_e U^T s + U_e (m - m_e)`;
/// the previous movement is the same input in both.
fn carried_input_map<'m>(
    earlier: &'m Model,
    image: ImageSize,
    fit: &pca::PcaFit,
    config: &FitConfig,
) -> Option<(&'m Model, Vec<f32>, Vec<f32>)> {
    let n = fit.components_count;
    let inputs = n + 2;
    let same_way = earlier.image == image
        && earlier.pca.component_count as usize == n
        && earlier.pca.mean.len() == fit.pixels
        && earlier.network.inputs as usize == inputs
        && earlier.network.hidden == config.bpm.hidden
        && earlier.network.outputs == 2
        && earlier.training.lighting == config.lighting;
    if !same_way {
        return None;
    }
    let d = fit.pixels;
    let earlier_basis = MatRef::from_row_major_slice(&earlier.pca.components, n, d);
    let basis = MatRef::from_row_major_slice(&fit.components, n, d);
    let mut rotation = Mat::<f32>::zeros(n, n);
    matmul(
        rotation.as_mut(),
        Accum::Replace,
        earlier_basis,
        basis.transpose(),
        1.0f32,
        Par::rayon(0),
    );
    let mean_shift: Vec<f32> = fit
        .mean
        .iter()
        .zip(&earlier.pca.mean)
        .map(|(new, old)| new - old)
        .collect();
    let mut map = vec![0f32; inputs * inputs];
    let mut offset = vec![0f32; inputs];
    for i in 0..n {
        for j in 0..n {
            map[i * inputs + j] = rotation[(i, j)];
        }
        let component = &earlier.pca.components[i * d..(i + 1) * d];
        offset[i] = component
            .iter()
            .zip(&mean_shift)
            .map(|(&u, &shift)| u as f64 * shift as f64)
            .sum::<f64>() as f32;
    }
    map[n * inputs + n] = 1.0;
    map[(n + 1) * inputs + n + 1] = 1.0;
    Some((earlier, map, offset))
}

/// The groups of training images in the order [`fit_model_reusing`] makes
/// them: each demonstration's frames as captured (or normalised), then,
/// for each diversification gamma, each demonstration's copy.
fn image_groups(
    demonstrations: &[Demonstration<'_>],
    identities: &[Option<Arc<str>>],
    lighting: &LightingMeasure,
) -> Vec<Group> {
    let mut variants = vec![match lighting {
        LightingMeasure::Normalize => Variant::Normalized,
        _ => Variant::Captured,
    }];
    if let LightingMeasure::Diversify { gammas } = lighting {
        variants.extend(gammas.iter().map(|gamma| Variant::Gamma(gamma.to_bits())));
    }
    let mut groups = Vec::with_capacity(variants.len() * demonstrations.len());
    let mut first_row = 0;
    for variant in variants {
        for (index, demo) in demonstrations.iter().enumerate() {
            let key = identities
                .get(index)
                .cloned()
                .flatten()
                .map(|episode| GroupKey { episode, variant });
            groups.push(Group {
                key,
                first_row,
                rows: demo.frames.len(),
            });
            first_row += demo.frames.len();
        }
    }
    groups
}

/// Eq. 3's thresholds from the captured views' factor scores (the first
/// rows of `scores`, in demonstration order), each demonstration against
/// its own goal view (its last frame); explicit thresholds in `config`
/// replace what is read off, and the calibration records that.
fn calibrate_termination(
    demonstrations: &[Demonstration<'_>],
    scores: &[f32],
    n: usize,
    config: &FitConfig,
) -> Result<calibration::Calibrated, FitError> {
    let mut score_errors: Vec<Vec<f32>> = Vec::with_capacity(demonstrations.len());
    let mut first_row = 0;
    for demo in demonstrations {
        let rows = &scores[first_row * n..(first_row + demo.frames.len()) * n];
        let goal = &rows[rows.len() - n..];
        score_errors.push(
            rows.chunks_exact(n)
                .map(|row| vtp_policy::termination::score_error(row, goal))
                .collect(),
        );
        first_row += demo.frames.len();
    }
    let errors: Vec<DemonstrationErrors<'_>> = demonstrations
        .iter()
        .zip(&score_errors)
        .map(|(demo, errors)| DemonstrationErrors {
            score_errors: errors,
            hand_mm: &demo.hand_mm,
        })
        .collect();
    let mut settings = config.calibration.clone();
    if let Some(position) = config.position_threshold_mm {
        settings.tolerance_mm = position;
        settings.tolerance_given = true;
    }
    if config.score_threshold.is_some() {
        settings.score_threshold = config.score_threshold;
    }
    Ok(calibration::calibrate(&errors, &settings)?)
}

/// The factor scores of the noisy copies are jittered only for this many
/// demonstrations or more ([`FitConfig::score_noise`]). The jitter teaches
/// the views between demonstrations; one or two demonstrations have few
/// such views to teach, and it costs them precision: measured with two (the
/// demo's fits), held-out success was unchanged (5 and 7 of 20 with 0.3,
/// 4 and 7 without) while from the demonstrations' own starts and under
/// darker lamps the error grew (0.51 to 0.70 mm; 0.43 to 1.98 mm with
/// normalization). From four demonstrations on it helps (5-6 to 8-10 of
/// 20).
pub const SCORE_NOISE_MIN_DEMONSTRATIONS: usize = 3;

/// Held goal views per demonstration whose residual is measured: spread
/// over the hold, enough to see its noise, few enough that the fit hardly
/// notices (each is one pass over the half-float components).
const RESIDUAL_VIEWS_PER_DEMONSTRATION: usize = 4;

/// What rounding a frame to u8 leaves unexplained at the least, RMS gray
/// levels (`1 / sqrt(12)`): the floor never goes under it, so noise-free
/// demonstrations still leave a goal room for a real camera.
const ROUNDING_RESIDUAL: f32 = 0.288_675_13;

/// Eq. 3's goal residual (see [`vtp_proto::GoalResidual`]): the largest
/// residual of the demonstrations' held goal views (`images`: the captured
/// views as projected, in demonstration order), times the settings'
/// factor.
fn goal_residual(
    demonstrations: &[Demonstration<'_>],
    images: &[&[u8]],
    fit: &pca::PcaFit,
    image: ImageSize,
    settings: &CalibrationSettings,
) -> Result<GoalResidual, FitError> {
    use rayon::prelude::*;
    let mut held: Vec<&[u8]> = Vec::new();
    let mut first = 0;
    for demo in demonstrations {
        let goal = *demo.hand_mm.last().expect("checked non-empty");
        let steps: Vec<usize> = (0..demo.hand_mm.len())
            .filter(|&step| {
                vtp_policy::termination::position_error(demo.hand_mm[step], goal)
                    <= settings.hold_mm
            })
            .collect();
        let picks = RESIDUAL_VIEWS_PER_DEMONSTRATION.min(steps.len());
        for pick in 0..picks {
            let step = steps[pick * (steps.len() - 1) / (picks - 1).max(1)];
            held.push(images[first + step]);
        }
        first += demo.frames.len();
    }
    let basis = vtp_policy::residual::ResidualBasis::new(
        &fit.components,
        &fit.mean,
        fit.components_count,
        image,
    )?;
    let floor = held
        .par_iter()
        .map(|view| basis.residual(view))
        .reduce(|| 0.0, f32::max);
    Ok(GoalResidual {
        floor,
        threshold: settings.residual_factor * floor.max(ROUNDING_RESIDUAL),
    })
}

/// The health-check probes' inputs: the first, middle and last captured
/// view (start, approach, goal), each with its eq. 1 previous movement.
fn probe_inputs<'a>(demonstrations: &[Demonstration<'a>]) -> Vec<(&'a [u8], [f32; 2])> {
    let steps: Vec<(usize, usize)> = demonstrations
        .iter()
        .enumerate()
        .flat_map(|(demo, d)| (0..d.frames.len()).map(move |step| (demo, step)))
        .collect();
    let picks = (0..probe::PROBES_PER_MODEL)
        .map(|k| k * (steps.len() - 1) / (probe::PROBES_PER_MODEL - 1).max(1));
    picks
        .map(|index| {
            let (demo, step) = steps[index];
            let previous = if step == 0 {
                [0.0, 0.0]
            } else {
                demonstrations[demo].movements[step - 1]
            };
            (demonstrations[demo].frames[step], previous)
        })
        .collect()
}

/// Eq. 1 samples: for training image `i`, made from step `t` of
/// demonstration `d` (`sources[i] = (d, t)`), input `(scores[i],
/// Movement_d(t - 1))` (zero at t = 0) and target `Movement_d(t)`.
pub fn training_set(
    demonstrations: &[Demonstration<'_>],
    sources: &[(usize, usize)],
    scores: &[f32],
    n: usize,
) -> TrainingSet {
    let mut set = TrainingSet {
        input_width: n + 2,
        target_width: 2,
        inputs: Vec::with_capacity(sources.len() * (n + 2)),
        targets: Vec::with_capacity(sources.len() * 2),
        shared_scale_columns: n,
    };
    for (index, &(demo, step)) in sources.iter().enumerate() {
        let movements = &demonstrations[demo].movements;
        let previous = if step == 0 {
            [0.0, 0.0]
        } else {
            movements[step - 1]
        };
        set.inputs
            .extend_from_slice(&scores[index * n..(index + 1) * n]);
        set.inputs.extend_from_slice(&previous);
        set.targets.extend_from_slice(&movements[step]);
    }
    set
}

/// The widest gap between demonstrations, in novelty units: the largest
/// distance from a captured view of one demonstration to the nearest view
/// of the others, over the training views' spread. A view between two
/// demonstrations is that far from the nearest taught view, so playback
/// from starts inside their range must tolerate that much novelty (0 for
/// one demonstration).
pub fn interpolation_gap(scores: &[f32], sources: &[(usize, usize)], n: usize, spread: f32) -> f32 {
    let mut gap = 0f32;
    for (row, &(demo, _)) in scores.chunks_exact(n).zip(sources) {
        let nearest = scores
            .chunks_exact(n)
            .zip(sources)
            .filter(|(_, (other, _))| *other != demo)
            .map(|(other, _)| {
                row.iter()
                    .zip(other)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f32>()
            })
            .fold(f32::INFINITY, f32::min);
        if nearest.is_finite() {
            gap = gap.max(nearest.sqrt() / spread);
        }
    }
    gap
}

/// The set followed by `copies` copies of itself whose inputs carry
/// seeded Gaussian noise: the previous movement (the last two columns) of
/// deviation `deviation_mm`, each factor score of `score_noise` times
/// that score's deviation over the set. Targets are copied as they are.
pub fn with_noisy_copies(
    mut set: TrainingSet,
    copies: usize,
    deviation_mm: f32,
    score_noise: f32,
    seed: u64,
) -> TrainingSet {
    use rand::{Rng, SeedableRng};
    if copies == 0 || (deviation_mm <= 0.0 && score_noise <= 0.0) {
        return set;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x05ee_d0fa_015e);
    let width = set.input_width;
    let (inputs, targets) = (set.inputs.clone(), set.targets.clone());
    let rows = (inputs.len() / width).max(1) as f64;
    let mut score_deviation = vec![0f32; width - 2];
    if score_noise > 0.0 {
        for (column, deviation) in score_deviation.iter_mut().enumerate() {
            let values = inputs.chunks_exact(width).map(|row| row[column] as f64);
            let mean = values.clone().sum::<f64>() / rows;
            let variance = values.map(|v| (v - mean).powi(2)).sum::<f64>() / rows;
            *deviation = score_noise * variance.sqrt() as f32;
        }
    }
    let mut gaussian = move || {
        // Box-Muller.
        let radius = (-2.0 * (1.0 - rng.random::<f64>()).ln()).sqrt();
        let angle = std::f64::consts::TAU * rng.random::<f64>();
        (radius * angle.cos()) as f32
    };
    for _ in 0..copies {
        for row in inputs.chunks_exact(width) {
            if score_noise > 0.0 {
                for (&value, &deviation) in row[..width - 2].iter().zip(&score_deviation) {
                    set.inputs.push(value + deviation * gaussian());
                }
            } else {
                set.inputs.extend_from_slice(&row[..width - 2]);
            }
            for &value in &row[width - 2..] {
                set.inputs.push(value + deviation_mm * gaussian());
            }
        }
        set.targets.extend_from_slice(&targets);
    }
    set
}

fn check(image: ImageSize, demonstrations: &[Demonstration<'_>]) -> Result<(), FitError> {
    if demonstrations.is_empty() {
        return Err(FitError::NoDemonstrations);
    }
    let expected = image.pixels();
    for (index, demo) in demonstrations.iter().enumerate() {
        if demo.frames.is_empty()
            || demo.movements.len() != demo.frames.len()
            || demo.hand_mm.len() != demo.frames.len()
        {
            return Err(FitError::Lengths {
                demonstration: index,
                frames: demo.frames.len(),
                movements: demo.movements.len(),
                poses: demo.hand_mm.len(),
            });
        }
        if let Some((step, frame)) = demo
            .frames
            .iter()
            .enumerate()
            .find(|(_, f)| f.len() != expected)
        {
            return Err(FitError::FrameSize {
                demonstration: index,
                step,
                found: frame.len(),
                expected,
                image,
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests;
