//! Back-propagation with momentum (BPM) for the 3-layer network of eq. 1.
//!
//! Network: sigmoid hidden layer, linear output (what [`vtp_policy::mlp`]
//! runs). Inputs and targets are standardised (mean 0, deviation 1 per
//! column) before training and the scaling goes into the model, so factor
//! scores in the thousands and movements of a millimetre weigh alike.
//!
//! Update, per mini-batch of B samples (B = M is full batch):
//! `v <- momentum * v - learning_rate * grad(E)`, `w <- w + v`, with
//! `E = 1 / (2B) * sum |y - f(x)|^2` on the standardised problem.
//!
//! Each batch's gradient is the sum of its two halves' (the first
//! `ceil(B / 2)` samples and the rest), computed on two cores (a
//! [`vtp_policy::pair`] helper kept for the descent: a batch of 32
//! samples takes about 10 us, and a pool's wake-up costs a good part of
//! that) or one after the other: the same bits either way. Which is faster
//! depends on the machine, so each descent times both on its first
//! epochs and keeps the faster ([`vtp_policy::cores`]). On the bench problem an
//! epoch took 2.2 ms on two cores against 3.2 on one on one 2-core VM
//! (Intel, shared caches); on another (AMD EPYC) two cores took 2.6 ms
//! and one 1.9 (AVX2's kernel; AVX-512's, several samples side by side,
//! takes 1.35 on one).
//!
//! Stopping: the residual (mean squared error per output, standardised) of
//! each epoch is recorded. BPM stops when the best residual has improved by
//! less than `relative_tolerance` (a fraction) over the last `patience`
//! epochs ("converged"), or at `max_epochs`, or when `time_budget_s` runs
//! out (the paper: 300 s), or when the caller cancels.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use std::ops::ControlFlow;
use std::time::Instant;
use vtp_policy::cores::CoreChoice;
use vtp_proto::{BpmParams, Network, StopReason};

/// Input/target pairs, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainingSet {
    /// Values per input row.
    pub input_width: usize,
    /// Values per target row.
    pub target_width: usize,
    /// `len x input_width`.
    pub inputs: Vec<f32>,
    /// `len x target_width`.
    pub targets: Vec<f32>,
    /// The first this many input columns are coordinates in one
    /// orthonormal basis (factor scores): they are standardised with one
    /// common deviation, so that distances between inputs stay distances
    /// between views and a component of little variance (mostly noise)
    /// does not weigh as much as the first one. The other columns get
    /// their own deviation each.
    pub shared_scale_columns: usize,
}

impl TrainingSet {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.inputs.len().checked_div(self.input_width).unwrap_or(0)
    }

    /// No samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Why BPM cannot run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BpmError {
    #[error("training set is empty")]
    Empty,
    #[error("training set arrays disagree: {0}")]
    Shape(String),
    #[error("invalid BPM parameter: {0}")]
    Params(String),
    #[error("training diverged at epoch {epoch} (residual is not finite): lower the learning rate")]
    Diverged { epoch: u32 },
}

/// Reported after every epoch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpochReport {
    /// 1-based epoch number.
    pub epoch: u32,
    /// Mean squared error per output over the epoch (standardised units).
    pub residual: f32,
    /// Seconds since training started.
    pub elapsed_s: f64,
}

/// A trained network and how training went.
#[derive(Clone, Debug)]
pub struct BpmOutcome {
    /// The network, with its scaling, ready for [`vtp_policy::mlp::Mlp`].
    pub network: Network,
    /// Residual of each epoch.
    pub residual_history: Vec<f32>,
    /// Mean squared error per output of the final weights over the whole
    /// set (standardised units).
    pub final_residual: f32,
    /// Epochs run.
    pub epochs: u32,
    /// Why it stopped.
    pub stop_reason: StopReason,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Started from the [`WarmStart`] given; `false` without one, or when
    /// it did not fit (its shape, or non-finite carried weights), in which
    /// case training started from random weights instead.
    pub warm_started: bool,
}

/// Weights in training layout: the input-to-hidden matrix is stored
/// input-major (`inputs x hidden`), as the batch kernel's padded layout
/// (`kernel::Packed`) has it, so that converting is a copy per row.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Weights {
    pub(crate) inputs: usize,
    pub(crate) hidden: usize,
    pub(crate) outputs: usize,
    /// `inputs x hidden`.
    pub(crate) input_hidden: Vec<f32>,
    pub(crate) hidden_bias: Vec<f32>,
    /// `outputs x hidden`.
    pub(crate) hidden_output: Vec<f32>,
    pub(crate) output_bias: Vec<f32>,
}

impl Weights {
    fn zeros(inputs: usize, hidden: usize, outputs: usize) -> Weights {
        Weights {
            inputs,
            hidden,
            outputs,
            input_hidden: vec![0.0; inputs * hidden],
            hidden_bias: vec![0.0; hidden],
            hidden_output: vec![0.0; outputs * hidden],
            output_bias: vec![0.0; outputs],
        }
    }

    /// Uniform in +-sqrt(2 / (fan_in + fan_out)) (Glorot's bound for the
    /// logistic function), biases 0.
    fn initial(inputs: usize, hidden: usize, outputs: usize, rng: &mut ChaCha8Rng) -> Weights {
        use rand::Rng;
        let mut weights = Weights::zeros(inputs, hidden, outputs);
        let first = (2.0 / (inputs + hidden) as f32).sqrt();
        let second = (2.0 / (hidden + outputs) as f32).sqrt();
        weights
            .input_hidden
            .iter_mut()
            .for_each(|w| *w = rng.random_range(-first..first));
        weights
            .hidden_output
            .iter_mut()
            .for_each(|w| *w = rng.random_range(-second..second));
        weights
    }

    fn slices_mut(&mut self) -> [&mut Vec<f32>; 4] {
        [
            &mut self.input_hidden,
            &mut self.hidden_bias,
            &mut self.hidden_output,
            &mut self.output_bias,
        ]
    }
}

/// Everything one descent updates: weights, their velocities (momentum)
/// and the two halves of each batch (gradient and scratch), in the
/// kernel's padded layout.
struct Descent {
    weights: Packed,
    velocity: Packed,
    /// Every batch is split in two halves whose gradients are added
    /// ([`half`]): the first half's memory.
    first: Half,
    /// The second half's (computed on the helper, when there is one).
    second: Half,
    /// The helper thread that takes second halves, kept for the whole
    /// descent (it spins between batches, parks when none come); `None`
    /// on one core or for batches too small to split.
    pair: Option<Pair>,
}

impl Descent {
    /// `helper`: start a helper thread for second halves (where there is
    /// a second core).
    fn new(weights: &Weights, helper: bool) -> Descent {
        let (inputs, hidden, outputs) = (weights.inputs, weights.hidden, weights.outputs);
        let packed = Packed::from_weights(weights);
        Descent {
            first: Half::new(&packed),
            second: Half::new(&packed),
            pair: helper.then(Pair::new).filter(Pair::has_helper),
            velocity: Packed::zeros(inputs, hidden, outputs),
            weights: packed,
        }
    }

    /// Whether each batch's second half goes to a helper thread: with two
    /// cores or more and batches large enough to split. Asked once per
    /// descent (the core count comes from the system).
    fn wants_helper(params: &BpmParams) -> bool {
        let two_cores = std::thread::available_parallelism().is_ok_and(|cores| cores.get() >= 2);
        two_cores && params.batch_size as usize >= 2 * MIN_SAMPLES_PER_HALF
    }

    /// One epoch on the widest vector unit available, each batch's halves
    /// on two cores with `helper` (and a helper to use); returns the
    /// summed squared error. Every path does the same arithmetic in the
    /// same order (every multiply-add is one `mul_add`, and the halves are
    /// split and added alike), so all give bit-identical weights.
    fn epoch_vector(
        &mut self,
        set: &TrainingSet,
        order: &[usize],
        params: &BpmParams,
        helper: bool,
    ) -> f64 {
        #[cfg(target_arch = "x86_64")]
        if vtp_policy::cpu::has_avx512_fma() {
            // SAFETY: AVX-512 (F, VL), AVX2 and FMA were detected.
            return unsafe { self.epoch_avx512(set, order, params, helper) };
        }
        #[cfg(target_arch = "x86_64")]
        if vtp_policy::cpu::has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected.
            return unsafe { self.epoch_avx2(set, order, params, helper) };
        }
        self.epoch_body::<1, { kernel::BLOCK }>(set, order, params, helper)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,avx512f,avx512vl")]
    fn epoch_avx512(
        &mut self,
        set: &TrainingSet,
        order: &[usize],
        params: &BpmParams,
        helper: bool,
    ) -> f64 {
        self.epoch_body::<{ kernel::AVX512_SAMPLES }, { kernel::AVX512_GROUPS }>(
            set, order, params, helper,
        )
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn epoch_avx2(
        &mut self,
        set: &TrainingSet,
        order: &[usize],
        params: &BpmParams,
        helper: bool,
    ) -> f64 {
        self.epoch_body::<{ kernel::AVX2_SAMPLES }, { kernel::AVX2_GROUPS }>(
            set, order, params, helper,
        )
    }

    /// The epoch's batches; with `helper`, each batch's second half is
    /// offered to the pair's helper. `S`, `G`: samples side by side and
    /// lane groups at a time in the kernel ([`kernel::batch`]).
    #[inline(always)]
    fn epoch_body<const S: usize, const G: usize>(
        &mut self,
        set: &TrainingSet,
        order: &[usize],
        params: &BpmParams,
        helper: bool,
    ) -> f64 {
        let mut total = 0f64;
        for batch in order.chunks(params.batch_size as usize) {
            let (first, second) = batch.split_at(batch.len().div_ceil(2));
            let both = !second.is_empty();
            let step = params.learning_rate / batch.len() as f32;
            let Descent {
                weights,
                velocity,
                first: own,
                second: other,
                pair,
            } = self;
            match pair.as_mut().filter(|_| helper && both) {
                Some(pair) => {
                    let weights: &Packed = weights;
                    // The closures call the halves' dispatching `compute`:
                    // a closure is compiled without this function's vector
                    // features (see `kernel`).
                    pair.join(
                        true,
                        || own.compute(weights, set, first),
                        || other.compute(weights, set, second),
                    );
                }
                None => {
                    own.compute_body::<S, G>(weights, set, first);
                    if both {
                        other.compute_body::<S, G>(weights, set, second);
                    }
                }
            }
            total += own.total + if both { other.total } else { 0.0 };
            let other = both.then_some(&other.gradient);
            descend_step(
                weights,
                velocity,
                &own.gradient,
                other,
                step,
                params.momentum,
            );
        }
        total
    }

    /// The summed squared error of every sample, the weights unchanged.
    fn squared_error(&mut self, set: &TrainingSet) -> f64 {
        #[cfg(target_arch = "x86_64")]
        if vtp_policy::cpu::has_avx512_fma() {
            // SAFETY: AVX-512 (F, VL), AVX2 and FMA were detected.
            return unsafe { self.squared_error_avx512(set) };
        }
        #[cfg(target_arch = "x86_64")]
        if vtp_policy::cpu::has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected.
            return unsafe { self.squared_error_avx2(set) };
        }
        self.squared_error_body::<1, { kernel::BLOCK }>(set)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,avx512f,avx512vl")]
    fn squared_error_avx512(&mut self, set: &TrainingSet) -> f64 {
        self.squared_error_body::<{ kernel::AVX512_SAMPLES }, { kernel::AVX512_GROUPS }>(set)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn squared_error_avx2(&mut self, set: &TrainingSet) -> f64 {
        self.squared_error_body::<{ kernel::AVX2_SAMPLES }, { kernel::AVX2_GROUPS }>(set)
    }

    #[inline(always)]
    fn squared_error_body<const S: usize, const G: usize>(&mut self, set: &TrainingSet) -> f64 {
        let samples: Vec<usize> = (0..set.len()).collect();
        let mut total = 0.0;
        // A plain loop: a closure would be compiled without the vector
        // features (see `kernel`).
        for batch in samples.chunks(ERROR_BATCH) {
            total +=
                kernel::batch::<S, G>(&self.weights, set, batch, &mut self.first.scratch, None);
        }
        total
    }
}

/// Samples per kernel call when only the error is wanted: a few hundred
/// keeps the scratch in cache.
const ERROR_BATCH: usize = 256;

/// Batches of fewer than twice this many samples run on one core: their
/// halves would take about as long as handing one over.
const MIN_SAMPLES_PER_HALF: usize = 8;

/// `v <- momentum * v - step * g`, `w <- w + v`, where the batch's
/// gradient `g` is `one`'s plus `other`'s (its two halves).
#[inline(always)]
fn descend_step(
    weights: &mut Packed,
    velocity: &mut Packed,
    one: &Packed,
    other: Option<&Packed>,
    step: f32,
    momentum: f32,
) {
    let others = other.map(Packed::values);
    for (index, ((w, v), g)) in weights
        .values_mut()
        .into_iter()
        .zip(velocity.values_mut())
        .zip(one.values())
        .enumerate()
    {
        match &others {
            Some(others) => {
                for (((w, v), &g), &h) in w.iter_mut().zip(v.iter_mut()).zip(g).zip(others[index]) {
                    *v = momentum * *v - step * (g + h);
                    *w += *v;
                }
            }
            None => {
                for ((w, v), &g) in w.iter_mut().zip(v.iter_mut()).zip(g) {
                    *v = momentum * *v - step * g;
                    *w += *v;
                }
            }
        }
    }
}

/// Column means and inverse deviations; constant columns get scale 1.
/// The first `shared` columns get one inverse deviation, that of their
/// pooled variance (the RMS of their deviations).
fn standardisation(values: &[f32], width: usize, shared: usize) -> (Vec<f32>, Vec<f32>) {
    let rows = values.len() / width;
    let mut mean = vec![0f64; width];
    for row in values.chunks_exact(width) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += v as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= rows as f64);
    let mut variance = vec![0f64; width];
    for row in values.chunks_exact(width) {
        for ((s, &v), m) in variance.iter_mut().zip(row).zip(&mean) {
            *s += (v as f64 - m).powi(2);
        }
    }
    let shared = shared.min(width);
    if shared > 0 {
        let pooled = variance[..shared].iter().sum::<f64>() / shared as f64;
        variance[..shared].iter_mut().for_each(|v| *v = pooled);
    }
    let scale = variance
        .iter()
        .zip(&mean)
        .enumerate()
        .map(|(column, (&s, m))| {
            let deviation = (s / rows as f64).sqrt();
            // A shared deviation is judged against the columns' largest mean.
            let m = if column < shared {
                mean[..shared].iter().fold(0f64, |a, b| a.max(b.abs()))
            } else {
                m.abs()
            };
            if deviation > 1e-9 * m.max(1.0) {
                (1.0 / deviation) as f32
            } else {
                1.0
            }
        })
        .collect();
    (mean.into_iter().map(|m| m as f32).collect(), scale)
}

fn standardise(values: &[f32], width: usize, mean: &[f32], scale: &[f32]) -> Vec<f32> {
    values
        .chunks_exact(width)
        .flat_map(|row| {
            row.iter()
                .zip(mean.iter().zip(scale))
                .map(|(&v, (&m, &s))| (v - m) * s)
        })
        .collect()
}

/// A training set in standardised units and the scaling that made it.
#[derive(Clone, Debug)]
pub struct Standardised {
    /// `(x - input_mean) * input_scale`, `(y - target_mean) * target_scale`.
    pub set: TrainingSet,
    /// Column means of the inputs.
    pub input_mean: Vec<f32>,
    /// Inverse column deviations of the inputs (1 for constant columns).
    pub input_scale: Vec<f32>,
    /// Column means of the targets.
    pub target_mean: Vec<f32>,
    /// Inverse column deviations of the targets.
    pub target_scale: Vec<f32>,
}

/// Standardises every column of inputs and targets: the problem BPM
/// actually solves (and the one to hand to a peer for comparison).
pub fn standardise_set(set: &TrainingSet) -> Standardised {
    let (input_mean, input_scale) =
        standardisation(&set.inputs, set.input_width, set.shared_scale_columns);
    let (target_mean, target_scale) = standardisation(&set.targets, set.target_width, 0);
    Standardised {
        set: TrainingSet {
            input_width: set.input_width,
            target_width: set.target_width,
            inputs: standardise(&set.inputs, set.input_width, &input_mean, &input_scale),
            targets: standardise(&set.targets, set.target_width, &target_mean, &target_scale),
            shared_scale_columns: set.shared_scale_columns,
        },
        input_mean,
        input_scale,
        target_mean,
        target_scale,
    }
}

fn check(set: &TrainingSet, params: &BpmParams) -> Result<(), BpmError> {
    if set.input_width == 0 || set.target_width == 0 {
        return Err(BpmError::Shape(
            "input and target widths must be positive".into(),
        ));
    }
    if !set.inputs.len().is_multiple_of(set.input_width)
        || !set.targets.len().is_multiple_of(set.target_width)
    {
        return Err(BpmError::Shape(
            "array length is not a multiple of its width".into(),
        ));
    }
    if set.is_empty() {
        return Err(BpmError::Empty);
    }
    if set.targets.len() / set.target_width != set.len() {
        return Err(BpmError::Shape(format!(
            "{} input rows but {} target rows",
            set.len(),
            set.targets.len() / set.target_width
        )));
    }
    if set
        .inputs
        .iter()
        .chain(&set.targets)
        .any(|v| !v.is_finite())
    {
        return Err(BpmError::Shape(
            "training set holds a non-finite value".into(),
        ));
    }
    let problems = [
        (params.hidden == 0, "hidden must be at least 1"),
        (params.batch_size == 0, "batch_size must be at least 1"),
        (
            !(params.learning_rate > 0.0 && params.learning_rate.is_finite()),
            "learning_rate must be positive",
        ),
        (
            !(0.0..1.0).contains(&params.momentum),
            "momentum must be in [0, 1)",
        ),
        (params.max_epochs == 0, "max_epochs must be at least 1"),
        (params.patience == 0, "patience must be at least 1"),
        (
            params.time_budget_s.is_nan() || params.time_budget_s <= 0.0,
            "time_budget_s must be positive",
        ),
    ];
    match problems.iter().find(|(bad, _)| *bad) {
        Some((_, what)) => Err(BpmError::Params((*what).into())),
        None => Ok(()),
    }
}

/// Trains a network on `set`. `on_epoch` sees every epoch and may cancel.
pub fn train(
    set: &TrainingSet,
    params: &BpmParams,
    on_epoch: &mut dyn FnMut(&EpochReport) -> ControlFlow<()>,
) -> Result<BpmOutcome, BpmError> {
    train_from(set, params, None, on_epoch)
}

/// [`train`] from `warm`'s network carried over to this set's scaling
/// (the same function of the inputs, up to the map's accuracy), or from
/// random weights without it.
pub fn train_from(
    set: &TrainingSet,
    params: &BpmParams,
    warm: Option<WarmStart<'_>>,
    on_epoch: &mut dyn FnMut(&EpochReport) -> ControlFlow<()>,
) -> Result<BpmOutcome, BpmError> {
    check(set, params)?;
    let started = Instant::now();
    let Standardised {
        set: scaled,
        input_mean,
        input_scale,
        target_mean,
        target_scale: target_deviation_inverse,
    } = standardise_set(set);
    let hidden = params.hidden as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let carried = warm.map(|warm| {
        carried_over(
            &warm,
            hidden,
            set.target_width,
            (&input_mean, &input_scale),
            (&target_mean, &target_deviation_inverse),
        )
    });
    // A start that does not fit costs the time it would have saved, never
    // the fit.
    let warm_started = matches!(carried, Some(Ok(_)));
    let initial = match carried {
        Some(Ok(weights)) => weights,
        _ => Weights::initial(set.input_width, hidden, set.target_width, &mut rng),
    };
    let (weights, history, stop_reason) =
        descend(&scaled, params, initial, &mut rng, started, on_epoch)?;
    let final_residual = mean_squared_error(&weights, &scaled);
    Ok(BpmOutcome {
        network: to_network(
            &weights,
            input_mean,
            input_scale,
            target_mean,
            target_deviation_inverse
                .iter()
                .map(|&inverse| 1.0 / inverse)
                .collect(),
        ),
        epochs: history.len() as u32,
        residual_history: history,
        final_residual,
        stop_reason,
        seconds: started.elapsed().as_secs_f64(),
        warm_started,
    })
}

/// The descent loop on an already standardised set.
fn descend(
    set: &TrainingSet,
    params: &BpmParams,
    weights: Weights,
    rng: &mut ChaCha8Rng,
    started: Instant,
    on_epoch: &mut dyn FnMut(&EpochReport) -> ControlFlow<()>,
) -> Result<(Weights, Vec<f32>, StopReason), BpmError> {
    let outputs = weights.outputs;
    let mut descent = Descent::new(&weights, Descent::wants_helper(params));
    let mut order: Vec<usize> = (0..set.len()).collect();
    let mut history = Vec::new();
    // best_so_far[e] = lowest residual up to epoch e.
    let mut best_so_far: Vec<f32> = Vec::new();
    let full_batch = params.batch_size as usize >= set.len();
    let outputs_total = (set.len() * outputs) as f64;
    // A set larger than the caches (a 12-demonstration retrain's is 4 MB)
    // is copied into each epoch's shuffled order: the kernel then reads
    // each batch from one stretch instead of rows scattered where the
    // prefetcher cannot follow. A smaller one is read where it is: the
    // copy would cost more than it saves, and a full batch needs no order.
    // The same values either way.
    let mut cores = CoreChoice::new(descent.pair.is_some(), CORE_TRIAL_EPOCHS);
    let mut shuffled = (!full_batch
        && set.inputs.len() * size_of::<f32>() >= SHUFFLED_COPY_MIN_BYTES)
        .then(|| (set.clone(), (0..set.len()).collect::<Vec<usize>>()));
    let stop_reason = loop {
        if !full_batch {
            order.shuffle(rng);
        }
        let total = match &mut shuffled {
            Some((copy, in_order)) => {
                gather(set, &order, copy);
                cores.run(|helper| descent.epoch_vector(copy, in_order, params, helper))
            }
            None => cores.run(|helper| descent.epoch_vector(set, &order, params, helper)),
        };
        let residual = (total / outputs_total) as f32;
        let epoch_number = history.len() as u32 + 1;
        if !residual.is_finite() {
            return Err(BpmError::Diverged {
                epoch: epoch_number,
            });
        }
        history.push(residual);
        let best = best_so_far.last().map_or(residual, |&b| b.min(residual));
        best_so_far.push(best);
        let elapsed_s = started.elapsed().as_secs_f64();
        let report = EpochReport {
            epoch: epoch_number,
            residual,
            elapsed_s,
        };
        if on_epoch(&report).is_break() {
            break StopReason::Cancelled;
        }
        let patience = params.patience as usize;
        if best_so_far.len() > patience {
            let before = best_so_far[best_so_far.len() - 1 - patience];
            if before - best <= params.relative_tolerance * before {
                break StopReason::Converged;
            }
        }
        if epoch_number >= params.max_epochs {
            break StopReason::EpochLimit;
        }
        if elapsed_s >= params.time_budget_s as f64 {
            break StopReason::TimeBudget;
        }
    };
    Ok((descent.weights.to_weights(), history, stop_reason))
}

/// Epochs of each kind (two cores, one) a descent times before it keeps
/// the faster ([`CoreChoice`]): few against the hundreds a fit runs,
/// enough that one epoch slowed by something else running does not
/// decide.
const CORE_TRIAL_EPOCHS: usize = 3;

/// Training sets whose inputs take at least this many bytes are copied
/// into each epoch's order (see `descend`). Measured with the
/// `bpm_epochs` example: at 7353 samples (1.5 MB) copying made `vtp
/// bench`'s BPM about 10 % slower; at 20880 (4.3 MB) it made an epoch 22 %
/// faster.
const SHUFFLED_COPY_MIN_BYTES: usize = 3 << 20;

/// `into`'s rows = `set`'s rows in `order` (`into` already has `set`'s
/// shape).
fn gather(set: &TrainingSet, order: &[usize], into: &mut TrainingSet) {
    let (inputs, targets) = (set.input_width, set.target_width);
    for (slot, &sample) in order.iter().enumerate() {
        into.inputs[slot * inputs..(slot + 1) * inputs]
            .copy_from_slice(&set.inputs[sample * inputs..(sample + 1) * inputs]);
        into.targets[slot * targets..(slot + 1) * targets]
            .copy_from_slice(&set.targets[sample * targets..(sample + 1) * targets]);
    }
}

/// Mean squared error per output of `weights` over a standardised set.
pub(crate) fn mean_squared_error(weights: &Weights, set: &TrainingSet) -> f32 {
    let total = Descent::new(weights, false).squared_error(set);
    (total / (set.len() * weights.outputs) as f64) as f32
}

/// Converts training layout + scaling into the artifact's network.
fn to_network(
    weights: &Weights,
    input_mean: Vec<f32>,
    input_scale: Vec<f32>,
    output_mean: Vec<f32>,
    output_scale: Vec<f32>,
) -> Network {
    let (inputs, hidden) = (weights.inputs, weights.hidden);
    let mut hidden_weights = vec![0f32; hidden * inputs];
    for i in 0..inputs {
        for j in 0..hidden {
            hidden_weights[j * inputs + i] = weights.input_hidden[i * hidden + j];
        }
    }
    Network {
        inputs: inputs as u32,
        hidden: hidden as u32,
        outputs: weights.outputs as u32,
        hidden_weights,
        hidden_bias: weights.hidden_bias.clone(),
        output_weights: weights.hidden_output.clone(),
        output_bias: weights.output_bias.clone(),
        input_mean,
        input_scale,
        output_mean,
        output_scale,
    }
}

mod half;
mod kernel;
mod warm;
use half::Half;
use kernel::Packed;
use vtp_policy::pair::Pair;
pub use warm::WarmStart;
use warm::carried_over;

#[cfg(test)]
mod tests;
