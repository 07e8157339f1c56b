//! BPM's batch kernel: the forward and backward passes of one mini-batch,
//! laid out for the vector unit.
//!
//! Why a batch at a time and not a sample at a time: the per-sample pass
//! loaded and stored every row of the input-to-hidden gradient for every
//! sample (load/store-bound) and called libm's `expf` fifty times. Here
//! the gradient of a batch is summed in registers over its samples and
//! written once, and the sigmoid runs eight hidden units at a time.
//!
//! Every multiply-add is `f32::mul_add` (one rounding): the vector path
//! compiles it to FMA instructions and the portable path to an exact
//! software fma, so both give the same bits on every machine.

use super::{TrainingSet, Weights};

/// Hidden units per vector lane group (one AVX2 register of f32).
pub(super) const LANES: usize = 8;

/// Eight hidden units' values.
pub(super) type Lane = [f32; LANES];

/// Most lane groups summed at once (a block; see [`batch`]'s `G`): the
/// widest block the kernel is compiled for.
pub(super) const BLOCK: usize = 8;

/// Samples side by side on the AVX-512 path (see [`batch`]), each in 7
/// lane groups' accumulators (a block of [`AVX512_GROUPS`] holds 50 hidden
/// units): 28 of the 32 registers. Measured on the bench problem, one core
/// of an AMD EPYC (Zen 5): 1 sample 0.56 s, 2 samples 0.51 s, 3 samples
/// 0.48-0.49 s, 4 samples 0.47-0.48 s.
pub(super) const AVX512_SAMPLES: usize = 4;
/// Lane groups per block on the AVX-512 path.
pub(super) const AVX512_GROUPS: usize = BLOCK;
/// Samples side by side on the AVX2 path, in blocks of [`AVX2_GROUPS`]:
/// 8 accumulators of its 16 registers, with room for the broadcast
/// inputs. Measured as above, AVX2's kernel: 1 sample in blocks of 8 lane
/// groups 0.72-0.73 s, 2 in blocks of 4 0.64 s, 3 in blocks of 3 0.67 s,
/// 5 in blocks of 2 0.81 s (and earlier, on an Intel VM, 2 in blocks of
/// 8, 14 accumulators, slower than 1: 381 against 328 ns a sample).
pub(super) const AVX2_SAMPLES: usize = 2;
/// Lane groups per block on the AVX2 path.
pub(super) const AVX2_GROUPS: usize = 4;

/// Weights with the hidden units padded to whole lane groups. The padding
/// lanes start at zero and stay zero: their activations are masked to 0,
/// so every gradient that reaches them is 0.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Packed {
    /// Input values per sample.
    pub(super) inputs: usize,
    /// Real hidden units (the padding excluded).
    pub(super) hidden: usize,
    /// Output values per sample.
    pub(super) outputs: usize,
    /// Lane groups per row of hidden units: `ceil(hidden / LANES)`.
    pub(super) chunks: usize,
    /// `inputs x chunks`.
    pub(super) input_hidden: Vec<Lane>,
    /// `chunks`.
    pub(super) hidden_bias: Vec<Lane>,
    /// `outputs x chunks`.
    pub(super) hidden_output: Vec<Lane>,
    /// `outputs`.
    pub(super) output_bias: Vec<f32>,
}

impl Packed {
    pub(super) fn zeros(inputs: usize, hidden: usize, outputs: usize) -> Packed {
        let chunks = hidden.div_ceil(LANES);
        Packed {
            inputs,
            hidden,
            outputs,
            chunks,
            input_hidden: vec![[0.0; LANES]; inputs * chunks],
            hidden_bias: vec![[0.0; LANES]; chunks],
            hidden_output: vec![[0.0; LANES]; outputs * chunks],
            output_bias: vec![0.0; outputs],
        }
    }

    pub(super) fn from_weights(weights: &Weights) -> Packed {
        let (inputs, hidden, outputs) = (weights.inputs, weights.hidden, weights.outputs);
        let mut packed = Packed::zeros(inputs, hidden, outputs);
        let stride = packed.chunks * LANES;
        let rows = |values: &[f32], into: &mut [Lane]| {
            let into = into.as_flattened_mut();
            for (row, source) in values.chunks_exact(hidden).enumerate() {
                into[row * stride..row * stride + hidden].copy_from_slice(source);
            }
        };
        rows(&weights.input_hidden, &mut packed.input_hidden);
        rows(&weights.hidden_bias, &mut packed.hidden_bias);
        rows(&weights.hidden_output, &mut packed.hidden_output);
        packed.output_bias.copy_from_slice(&weights.output_bias);
        packed
    }

    pub(super) fn to_weights(&self) -> Weights {
        let (hidden, stride) = (self.hidden, self.chunks * LANES);
        let rows = |values: &[Lane]| -> Vec<f32> {
            values
                .as_flattened()
                .chunks_exact(stride)
                .flat_map(|row| row[..hidden].iter().copied())
                .collect()
        };
        Weights {
            inputs: self.inputs,
            hidden,
            outputs: self.outputs,
            input_hidden: rows(&self.input_hidden),
            hidden_bias: rows(&self.hidden_bias),
            hidden_output: rows(&self.hidden_output),
            output_bias: self.output_bias.clone(),
        }
    }

    /// Every value, padding included, as four flat slices in one order.
    pub(super) fn values_mut(&mut self) -> [&mut [f32]; 4] {
        [
            self.input_hidden.as_flattened_mut(),
            self.hidden_bias.as_flattened_mut(),
            self.hidden_output.as_flattened_mut(),
            &mut self.output_bias,
        ]
    }

    /// [`Packed::values_mut`], read only.
    pub(super) fn values(&self) -> [&[f32]; 4] {
        [
            self.input_hidden.as_flattened(),
            self.hidden_bias.as_flattened(),
            self.hidden_output.as_flattened(),
            &self.output_bias,
        ]
    }

    /// 1 on the last lane group's real hidden units, 0 on its padding.
    fn last_lane_mask(&self) -> Lane {
        let real = self.hidden - (self.chunks - 1) * LANES;
        std::array::from_fn(|lane| if lane < real { 1.0 } else { 0.0 })
    }
}

/// A batch's activations and deltas, kept between the passes.
#[derive(Default)]
pub(super) struct BatchScratch {
    /// `batch x chunks` hidden activations.
    hidden: Vec<Lane>,
    /// `batch x chunks` back-propagated deltas.
    delta: Vec<Lane>,
    /// `outputs x batch` output errors `f(x) - y`: one output's errors
    /// side by side, as the gradient sums them.
    errors: Vec<f32>,
    /// `inputs x batch`: the batch's inputs transposed, for the same
    /// reason.
    inputs: Vec<f32>,
    /// `batch` ones: the hidden biases' gradient is the deltas' plain sum.
    ones: Vec<f32>,
}

impl BatchScratch {
    fn fit(&mut self, batch: usize, weights: &Packed) {
        self.hidden.resize(batch * weights.chunks, [0.0; LANES]);
        self.delta.resize(batch * weights.chunks, [0.0; LANES]);
        self.errors.resize(batch * weights.outputs, 0.0);
        self.inputs.resize(batch * weights.inputs, 0.0);
        self.ones.resize(batch, 1.0);
    }
}

/// Calls `$f::<$leading.., W>($args)` for the run-time width `$width` in
/// `1..=BLOCK`, so that each width's accumulators are a fixed-size
/// register array.
macro_rules! with_width {
    ($width:expr, $f:ident::<$($leading:tt),*>($($arg:expr),*)) => {
        match $width {
            1 => $f::<$($leading,)* 1>($($arg),*),
            2 => $f::<$($leading,)* 2>($($arg),*),
            3 => $f::<$($leading,)* 3>($($arg),*),
            4 => $f::<$($leading,)* 4>($($arg),*),
            5 => $f::<$($leading,)* 5>($($arg),*),
            6 => $f::<$($leading,)* 6>($($arg),*),
            7 => $f::<$($leading,)* 7>($($arg),*),
            _ => $f::<$($leading,)* BLOCK>($($arg),*),
        }
    };
}

/// Runs `$body` with `$start` and `$width` over `0..$chunks` in blocks of
/// at most `$groups` (at most [`BLOCK`]) lane groups. A macro, not a
/// function taking a closure: a closure is compiled without the caller's
/// vector features, and its `mul_add`s would become calls.
macro_rules! for_blocks {
    ($chunks:expr, $groups:expr, |$start:ident, $width:ident| $body:expr) => {{
        let mut $start = 0;
        while $start < $chunks {
            let $width = ($chunks - $start).min($groups).min(BLOCK);
            $body;
            $start += $width;
        }
    }};
}

/// The sum of `1/2 |f(x) - y|^2`'s squared errors over `samples` (each
/// sample's in f32, their sum in f64); with `gradient`, that loss's
/// gradient over the batch is written there (not added).
///
/// `S`: samples (and gradient rows) whose sums run side by side, each in
/// its own accumulators, `G` lane groups at a time. One lane group's sum
/// is a chain of dependent multiply-adds; a sample's 7 lane groups (50
/// hidden units) are too few chains to keep the FMA units busy, and each
/// weight loaded serves `S` samples. `S x G` accumulators must fit the
/// registers ([`AVX512_SAMPLES`], [`AVX2_SAMPLES`]). Every sum still runs
/// in the same order, so neither changes a bit.
#[inline(always)]
pub(super) fn batch<const S: usize, const G: usize>(
    weights: &Packed,
    set: &TrainingSet,
    samples: &[usize],
    scratch: &mut BatchScratch,
    gradient: Option<&mut Packed>,
) -> f64 {
    scratch.fit(samples.len(), weights);
    forward_hidden::<S, G>(weights, set, samples, scratch);
    let total = output_errors(weights, set, samples, scratch);
    if let Some(gradient) = gradient {
        backward::<S, G>(weights, set, samples, scratch, gradient);
    }
    total
}

/// The hidden activations of every sample of the batch, `S` samples at a
/// time (the remainder one at a time).
#[inline(always)]
fn forward_hidden<const S: usize, const G: usize>(
    weights: &Packed,
    set: &TrainingSet,
    samples: &[usize],
    scratch: &mut BatchScratch,
) {
    let chunks = weights.chunks;
    let mut groups = samples.chunks_exact(S);
    let mut rows = scratch.hidden.chunks_exact_mut(chunks * S);
    for (group, hidden) in (&mut groups).zip(&mut rows) {
        let group: &[usize; S] = group.try_into().expect("S samples");
        for_blocks!(chunks, G, |start, width| {
            with_width!(
                width,
                forward_block::<S>(weights, set, group, start, hidden)
            )
        });
    }
    let rest = groups.remainder();
    let hidden = rows.into_remainder();
    for (&sample, hidden) in rest.iter().zip(hidden.chunks_exact_mut(chunks)) {
        for_blocks!(chunks, G, |start, width| {
            with_width!(
                width,
                forward_block::<1>(weights, set, &[sample], start, hidden)
            )
        });
    }
    let mask = weights.last_lane_mask();
    // Plain loops, not `for_each`: a closure would be compiled without the
    // caller's vector features (and its `mul_add` become a call).
    for hidden in scratch.hidden.chunks_exact_mut(chunks) {
        for lanes in hidden.iter_mut() {
            sigmoid_lanes(lanes);
        }
        let last = &mut hidden[chunks - 1];
        for lane in 0..LANES {
            last[lane] *= mask[lane];
        }
    }
}

/// Pre-activations of lane groups `start..start + W` of `S` samples, into
/// their rows of `hidden` (`S x chunks`).
#[inline(always)]
fn forward_block<const S: usize, const W: usize>(
    weights: &Packed,
    set: &TrainingSet,
    samples: &[usize; S],
    start: usize,
    hidden: &mut [Lane],
) {
    let (chunks, width) = (weights.chunks, set.input_width);
    let bias: [Lane; W] = weights.hidden_bias[start..start + W]
        .try_into()
        .expect("W lane groups");
    let mut accumulators = [bias; S];
    let inputs: [&[f32]; S] =
        std::array::from_fn(|slot| &set.inputs[samples[slot] * width..][..width]);
    for (index, row) in weights.input_hidden.chunks_exact(chunks).enumerate() {
        let row: &[Lane; W] = row[start..start + W].try_into().expect("W lane groups");
        for slot in 0..S {
            let x = inputs[slot][index];
            for (accumulator, weight) in accumulators[slot].iter_mut().zip(row) {
                for lane in 0..LANES {
                    accumulator[lane] = x.mul_add(weight[lane], accumulator[lane]);
                }
            }
        }
    }
    for (slot, accumulators) in accumulators.iter().enumerate() {
        hidden[slot * chunks + start..][..W].copy_from_slice(accumulators);
    }
}

/// The outputs' errors, and each sample's delta at the hidden units;
/// returns the summed squared error.
#[inline(always)]
fn output_errors(
    weights: &Packed,
    set: &TrainingSet,
    samples: &[usize],
    scratch: &mut BatchScratch,
) -> f64 {
    let (chunks, outputs, batch) = (weights.chunks, weights.outputs, samples.len());
    let mut total = 0f64;
    for (slot, &sample) in samples.iter().enumerate() {
        let target = &set.targets[sample * set.target_width..(sample + 1) * set.target_width];
        let hidden = &scratch.hidden[slot * chunks..(slot + 1) * chunks];
        let mut squared_error = 0f32;
        for (output, &target) in target.iter().enumerate() {
            let row = &weights.hidden_output[output * chunks..(output + 1) * chunks];
            let mut sums = [0f32; LANES];
            for (weight, activation) in row.iter().zip(hidden) {
                for lane in 0..LANES {
                    sums[lane] = weight[lane].mul_add(activation[lane], sums[lane]);
                }
            }
            let error = weights.output_bias[output] + lane_sum(sums) - target;
            scratch.errors[output * batch + slot] = error;
            squared_error = error.mul_add(error, squared_error);
        }
        total += squared_error as f64;
        for chunk in 0..chunks {
            let mut back = [0f32; LANES];
            for output in 0..outputs {
                let error = scratch.errors[output * batch + slot];
                let weight = weights.hidden_output[output * chunks + chunk];
                for lane in 0..LANES {
                    back[lane] = error.mul_add(weight[lane], back[lane]);
                }
            }
            let activation = scratch.hidden[slot * chunks + chunk];
            let mut delta = [0f32; LANES];
            for lane in 0..LANES {
                let h = activation[lane];
                delta[lane] = back[lane] * (h * (1.0 - h));
            }
            scratch.delta[slot * chunks + chunk] = delta;
        }
    }
    total
}

/// The batch's gradient from its errors and deltas: every sum over the
/// batch runs in registers, in the batch's order; the input-to-hidden
/// rows `S` at a time.
#[inline(always)]
fn backward<const S: usize, const G: usize>(
    weights: &Packed,
    set: &TrainingSet,
    samples: &[usize],
    scratch: &mut BatchScratch,
    gradient: &mut Packed,
) {
    let (chunks, batch) = (weights.chunks, samples.len());
    for (slot, &sample) in samples.iter().enumerate() {
        let input = &set.inputs[sample * set.input_width..(sample + 1) * set.input_width];
        for (index, &x) in input.iter().enumerate() {
            scratch.inputs[index * batch + slot] = x;
        }
    }
    for output in 0..weights.outputs {
        let errors = &scratch.errors[output * batch..(output + 1) * batch];
        gradient.output_bias[output] = errors.iter().sum();
        let row = &mut gradient.hidden_output[output * chunks..(output + 1) * chunks];
        weighted_sums::<1, G>(errors, &scratch.hidden, chunks, row);
    }
    weighted_sums::<1, G>(
        &scratch.ones,
        &scratch.delta,
        chunks,
        &mut gradient.hidden_bias,
    );
    let mut groups = scratch.inputs.chunks_exact(batch * S);
    let mut rows = gradient.input_hidden.chunks_exact_mut(chunks * S);
    for (xs, sums) in (&mut groups).zip(&mut rows) {
        weighted_sums::<S, G>(xs, &scratch.delta, chunks, sums);
    }
    let rest = groups.remainder();
    let sums = rows.into_remainder();
    for (xs, sums) in rest.chunks_exact(batch).zip(sums.chunks_exact_mut(chunks)) {
        weighted_sums::<1, G>(xs, &scratch.delta, chunks, sums);
    }
}

/// For each of `S` rows of `scalars` (`S x slots`): its row of `sums` (`S
/// x chunks`) is the sum over slots of `scalars[slot] * lanes[slot]`,
/// where `lanes` is `slots x chunks`.
#[inline(always)]
fn weighted_sums<const S: usize, const G: usize>(
    scalars: &[f32],
    lanes: &[Lane],
    chunks: usize,
    sums: &mut [Lane],
) {
    for_blocks!(chunks, G, |start, width| {
        with_width!(
            width,
            weighted_sums_block::<S>(scalars, lanes, chunks, start, sums)
        )
    });
}

/// [`weighted_sums`] for lane groups `start..start + W`, summed in
/// registers in the slots' order.
#[inline(always)]
fn weighted_sums_block<const S: usize, const W: usize>(
    scalars: &[f32],
    lanes: &[Lane],
    chunks: usize,
    start: usize,
    sums: &mut [Lane],
) {
    let slots = scalars.len() / S;
    let mut accumulators = [[[0f32; LANES]; W]; S];
    for (slot, row) in lanes.chunks_exact(chunks).take(slots).enumerate() {
        let row: &[Lane; W] = row[start..start + W].try_into().expect("W lane groups");
        for (which, accumulators) in accumulators.iter_mut().enumerate() {
            let scalar = scalars[which * slots + slot];
            for (accumulator, values) in accumulators.iter_mut().zip(row) {
                for lane in 0..LANES {
                    accumulator[lane] = scalar.mul_add(values[lane], accumulator[lane]);
                }
            }
        }
    }
    for (which, accumulators) in accumulators.iter().enumerate() {
        sums[which * chunks + start..][..W].copy_from_slice(accumulators);
    }
}

/// The lanes' sum as a fixed tree, the same on every path.
#[inline(always)]
fn lane_sum(lanes: Lane) -> f32 {
    let quads = [
        lanes[0] + lanes[4],
        lanes[1] + lanes[5],
        lanes[2] + lanes[6],
        lanes[3] + lanes[7],
    ];
    (quads[0] + quads[2]) + (quads[1] + quads[3])
}

/// `1 / (1 + e^-z)` for eight values at once, in place. `e^x` is
/// Cephes' `expf` (range reduction by ln 2, a degree-6 polynomial, the
/// exponent set in the bits), written so that it vectorizes: within a few
/// units in the last place of libm's sigmoid over the whole range.
#[inline(always)]
pub(super) fn sigmoid_lanes(values: &mut Lane) {
    // Beyond these e^x leaves f32's normal range; the sigmoid is then 0 or
    // 1 to f32 precision anyway.
    const EXP_MIN: f32 = -87.0;
    const EXP_MAX: f32 = 88.0;
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HIGH: f32 = 0.693_359_4;
    const LN2_LOW: f32 = -2.121_944_4e-4;
    // Adding and subtracting 1.5 * 2^23 rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    const POLYNOMIAL: [f32; 6] = [
        1.987_569_1e-4,
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        0.5,
    ];
    for value in values.iter_mut() {
        // NaN stays NaN (clamp passes it on), so a diverging BPM is seen.
        let x = (-*value).clamp(EXP_MIN, EXP_MAX);
        let rounded = x * LOG2_E + ROUND;
        let n = rounded - ROUND;
        let r = n.mul_add(-LN2_LOW, n.mul_add(-LN2_HIGH, x));
        let mut p = POLYNOMIAL[0];
        for &c in &POLYNOMIAL[1..] {
            p = p.mul_add(r, c);
        }
        let e = (p * r).mul_add(r, r) + 1.0;
        // n itself sits in the low bits of `rounded` (an integer cast
        // would not vectorize: it saturates). 2^n = (n + 127) << 23.
        let n_bits = rounded.to_bits().wrapping_sub(ROUND.to_bits());
        let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
        *value = 1.0 / (1.0 + e * scale);
    }
}
