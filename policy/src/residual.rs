//! The goal residual: how much of a view the components leave unexplained
//! (see [`vtp_proto::GoalResidual`] for why eq. 3 needs it).
//!
//! `residual(x) = |r| / sqrt(D)` with `r = (x - mean) - sum_k FS_k row_k`,
//! the RMS over the pixels in gray levels, `FS` the least-squares scores
//! on the rows as stored. So `|r|^2 = |x - mean|^2 - s^T G^-1 s` with
//! `s` the rows' dot products with `x - mean` and `G` the stored rows'
//! Gram matrix (N x N, factored once per basis). The rows are orthonormal
//! only to about 1e-4 once rounded to half floats, and a plain
//! `sum s_k^2` would carry that error whole into a difference this
//! small. Both terms are taken in one pass over the rows, tile by tile of
//! [`TILE`] pixels: each tile's dot
//! products are f32 lanes over a few KB, summed across tiles in f64. A
//! difference of squares summed in f32 over a whole frame could not
//! resolve a residual this small; summed this way it does (the known
//! answer of a VGA ramp below, to 1e-3). The rows are kept as the half
//! floats the model stores (exact: the trainer rounds them so), 31 MB at
//! VGA rather than 61: the check reads every row once, and the memory it
//! reads is its time. Two threads take half the tiles each.
//!
//! Playback measures it only on the ticks where eq. 3 already holds on the
//! scores and the hand; the trainer calibrates the threshold with the same
//! function, so a cell and its trainer agree to the bit.

use half::f16;
use std::sync::Arc;
use vtp_proto::{GoalResidual, PcaBasis};

/// Pixels per tile: a tile of the view and one row's tile (4 KB and 2 KB)
/// stay in the first-level cache while the rows stream past; an f32 lane
/// sums 128 products of a tile before the f64 sum takes it.
pub const TILE: usize = 1024;

/// Components as half floats and the mean: what a residual is measured
/// against. Cheap to clone: shared.
#[derive(Clone)]
pub struct ResidualBasis {
    /// N x D, orthonormal rows, as a model stores them.
    rows: Arc<Vec<f16>>,
    /// The mean frame, D values.
    mean: Arc<Vec<f32>>,
    /// The Cholesky factor of the stored rows' Gram matrix (N x N, lower,
    /// row-major); a zero column for a row dependent on those before it.
    gram_factor: Arc<Vec<f64>>,
}

impl ResidualBasis {
    /// `rows` (N x D) rounded to half floats, as a model stores them (the
    /// trainer's already are: exact), and the `mean` (D values).
    pub fn new(rows: &[f32], mean: &[f32]) -> ResidualBasis {
        let rows: Vec<f16> = rows.iter().map(|&v| f16::from_f32(v)).collect();
        let gram_factor = cholesky(gram_of(&rows, mean.len()), rows.len() / mean.len().max(1));
        ResidualBasis {
            rows: Arc::new(rows),
            mean: Arc::new(mean.to_vec()),
            gram_factor: Arc::new(gram_factor),
        }
    }

    /// The residual of a (preprocessed) frame of the basis's size.
    pub fn residual(&self, frame: &[u8]) -> f32 {
        self.residual_with(frame, &mut Scratch::default())
    }

    /// [`residual`](Self::residual) with sums kept in `scratch` (no
    /// allocation once it has held this basis's).
    pub fn residual_with(&self, frame: &[u8], scratch: &mut Scratch) -> f32 {
        residual_of(&self.rows, &self.gram_factor, &self.mean, frame, scratch)
    }
}

/// A model's residual basis and its eq. 3 threshold, kept beside the int8
/// components playback projects with. Cheap to clone: shared.
#[derive(Clone)]
pub struct ResidualMeter {
    basis: ResidualBasis,
    /// Sums of a check, kept: a playback step allocates nothing.
    scratch: Scratch,
    /// The model's threshold (and floor, for people).
    goal: GoalResidual,
}

impl ResidualMeter {
    /// A meter for the model's basis and goal residual. The basis must be
    /// consistent (as [`vtp_proto::Model::validate`] checks).
    pub fn new(basis: &PcaBasis, goal: &GoalResidual) -> ResidualMeter {
        ResidualMeter {
            basis: ResidualBasis::new(&basis.components, &basis.mean),
            scratch: Scratch::default(),
            goal: goal.clone(),
        }
    }

    /// The threshold a goal view must be under.
    pub fn threshold(&self) -> f32 {
        self.goal.threshold
    }

    /// The residual of a (preprocessed) frame of the basis's size.
    pub fn residual(&mut self, frame: &[u8]) -> f32 {
        self.basis.residual_with(frame, &mut self.scratch)
    }
}

fn residual_of(
    rows: &[f16],
    gram_factor: &[f64],
    mean: &[f32],
    frame: &[u8],
    scratch: &mut Scratch,
) -> f32 {
    let pixels = mean.len();
    assert!(
        frame.len() == pixels && rows.len().is_multiple_of(pixels.max(1)),
        "residual: frame {}, mean {}, rows {}",
        frame.len(),
        pixels,
        rows.len()
    );
    if pixels == 0 {
        return 0.0;
    }
    let components = rows.len() / pixels;
    let split = halfway(pixels);
    scratch.fit(components);
    let Scratch { head, tail, solved } = scratch;
    let (deviation_head, deviation_tail) = rayon::join(
        || sums(rows, mean, frame, &mut head[..], 0..split),
        || sums(rows, mean, frame, &mut tail[..], split..pixels),
    );
    for (score, tail) in head.iter_mut().zip(tail.iter()) {
        *score += tail;
    }
    let explained = explained_squared(gram_factor, head, solved);
    let squared = (deviation_head + deviation_tail - explained).max(0.0);
    (squared / pixels as f64).sqrt() as f32
}

/// Where the two threads' halves of `pixels` meet: at a fixed tile,
/// whatever the threads, so the same sums come in the same order on every
/// machine (the residual's and the Gram matrix's alike).
fn halfway(pixels: usize) -> usize {
    (pixels.div_ceil(TILE) / 2) * TILE
}

/// Per-residual sums, kept so that a playback step allocates nothing.
#[derive(Clone, Default)]
pub struct Scratch {
    /// Scores over the first half of the tiles, then over all.
    head: Vec<f64>,
    /// Scores over the second half.
    tail: Vec<f64>,
    /// `L^-1 s`.
    solved: Vec<f64>,
}

impl Scratch {
    fn fit(&mut self, components: usize) {
        for buffer in [&mut self.head, &mut self.tail, &mut self.solved] {
            buffer.resize(components, 0.0);
        }
    }
}

/// The lower triangle (diagonal included) of `G` of the stored rows (N x
/// N, row-major; the upper part is left zero, nothing reads it), tile by
/// tile: each tile's rows as f32, every pair's dot, summed in f64; two
/// threads take half the tiles each.
fn gram_of(rows: &[f16], pixels: usize) -> Vec<f64> {
    if pixels == 0 {
        return Vec::new();
    }
    let components = rows.len() / pixels;
    let split = halfway(pixels);
    let part = |range: std::ops::Range<usize>| {
        let mut gram = vec![0f64; components * components];
        let mut tile_rows = vec![0f32; components * TILE];
        let mut start = range.start;
        while start < range.end {
            let end = (start + TILE).min(range.end);
            let width = end - start;
            for (component, tile) in tile_rows.chunks_mut(TILE).enumerate() {
                for (value, half) in tile[..width]
                    .iter_mut()
                    .zip(&rows[component * pixels + start..component * pixels + end])
                {
                    *value = half.to_f32();
                }
            }
            for j in 0..components {
                let row_j = &tile_rows[j * TILE..j * TILE + width];
                for k in 0..=j {
                    gram[j * components + k] += dot(row_j, &tile_rows[k * TILE..k * TILE + width]);
                }
            }
            start = end;
        }
        gram
    };
    let (head, tail) = rayon::join(|| part(0..split), || part(split..pixels));
    head.iter().zip(&tail).map(|(h, t)| h + t).collect()
}

/// The lower Cholesky factor of `gram` (N x N; only its lower triangle is
/// read, and the factor is written over it). A pivot that is not clearly
/// positive (a row in the span of those before it, or all zero) gets a
/// zero column: that row explains nothing the others do not.
fn cholesky(mut gram: Vec<f64>, n: usize) -> Vec<f64> {
    let largest = (0..n).map(|i| gram[i * n + i]).fold(0.0, f64::max);
    for j in 0..n {
        let mut pivot = gram[j * n + j];
        for k in 0..j {
            pivot -= gram[j * n + k] * gram[j * n + k];
        }
        if pivot <= 1e-9 * largest.max(f64::MIN_POSITIVE) {
            for i in j..n {
                gram[i * n + j] = 0.0;
            }
            continue;
        }
        let root = pivot.sqrt();
        gram[j * n + j] = root;
        for i in j + 1..n {
            let mut value = gram[i * n + j];
            for k in 0..j {
                value -= gram[i * n + k] * gram[j * n + k];
            }
            gram[i * n + j] = value / root;
        }
    }
    gram
}

/// `s^T G^-1 s` from `G`'s factor `L`: `|y|^2` with `L y = s`.
fn explained_squared(factor: &[f64], scores: &[f64], solved: &mut [f64]) -> f64 {
    let n = scores.len();
    solved.fill(0.0);
    let mut total = 0.0;
    for i in 0..n {
        let diagonal = factor[i * n + i];
        if diagonal == 0.0 {
            continue;
        }
        let mut value = scores[i];
        for k in 0..i {
            value -= factor[i * n + k] * solved[k];
        }
        solved[i] = value / diagonal;
        total += solved[i] * solved[i];
    }
    total
}

/// Over `range` of the pixels: `|x - mean|^2` and each row's dot with
/// `x - mean`.
fn sums(
    rows: &[f16],
    mean: &[f32],
    frame: &[u8],
    scores: &mut [f64],
    range: std::ops::Range<usize>,
) -> f64 {
    let pixels = mean.len();
    let mut deviation_squared = 0f64;
    scores.fill(0.0);
    let mut deviation = [0f32; TILE];
    let mut start = range.start;
    while start < range.end {
        let end = (start + TILE).min(range.end);
        let width = end - start;
        let deviation = &mut deviation[..width];
        for ((d, &x), &m) in deviation
            .iter_mut()
            .zip(&frame[start..end])
            .zip(&mean[start..end])
        {
            *d = x as f32 - m;
        }
        deviation_squared += dot(deviation, deviation);
        for (component, score) in scores.iter_mut().enumerate() {
            let offset = component * pixels;
            *score += dot_half(&rows[offset + start..offset + end], deviation);
        }
        start = end;
    }
    deviation_squared
}

/// A row's tile (half floats) dotted with the view's: eight f32 lanes,
/// products and sums in that order, then f64; with F16C the same
/// arithmetic eight lanes at a time, so every processor gives the same
/// bits.
fn dot_half(row: &[f16], deviation: &[f32]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") && std::arch::is_x86_feature_detected!("f16c") {
        // SAFETY: the features are present (checked just above).
        return unsafe { dot_half_f16c(row, deviation) };
    }
    dot_half_portable(row, deviation)
}

fn dot_half_portable(row: &[f16], deviation: &[f32]) -> f64 {
    let mut lanes = [0f32; 8];
    let mut rows8 = row.chunks_exact(8);
    let mut deviations8 = deviation.chunks_exact(8);
    for (r, d) in (&mut rows8).zip(&mut deviations8) {
        for lane in 0..8 {
            lanes[lane] += r[lane].to_f32() * d[lane];
        }
    }
    lanes.iter().map(|&v| v as f64).sum::<f64>()
        + dot_half_tail(rows8.remainder(), deviations8.remainder())
}

fn dot_half_tail(row: &[f16], deviation: &[f32]) -> f64 {
    row.iter()
        .zip(deviation)
        .map(|(r, d)| (r.to_f32() * d) as f64)
        .sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,f16c")]
unsafe fn dot_half_f16c(row: &[f16], deviation: &[f32]) -> f64 {
    use std::arch::x86_64::*;
    assert_eq!(row.len(), deviation.len());
    let whole = row.len() / 8 * 8;
    let mut lanes = _mm256_setzero_ps();
    let mut index = 0;
    while index < whole {
        // SAFETY: index + 8 <= whole <= both lengths.
        unsafe {
            let halves = _mm_loadu_si128(row.as_ptr().add(index).cast());
            let values = _mm256_cvtph_ps(halves);
            let view = _mm256_loadu_ps(deviation.as_ptr().add(index));
            lanes = _mm256_add_ps(lanes, _mm256_mul_ps(values, view));
        }
        index += 8;
    }
    let mut sums = [0f32; 8];
    // SAFETY: eight f32 fill the 32-byte store.
    unsafe { _mm256_storeu_ps(sums.as_mut_ptr(), lanes) };
    sums.iter().map(|&v| v as f64).sum::<f64>() + dot_half_tail(&row[whole..], &deviation[whole..])
}

/// A tile's dot product: eight f32 lanes (vectorized), then f64.
fn dot(a: &[f32], b: &[f32]) -> f64 {
    let mut lanes = [0f32; 8];
    let mut a8 = a.chunks_exact(8);
    let mut b8 = b.chunks_exact(8);
    for (x, y) in (&mut a8).zip(&mut b8) {
        for lane in 0..8 {
            lanes[lane] += x[lane] * y[lane];
        }
    }
    let tail: f64 = a8
        .remainder()
        .iter()
        .zip(b8.remainder())
        .map(|(x, y)| (x * y) as f64)
        .sum();
    lanes.iter().map(|&v| v as f64).sum::<f64>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two orthonormal rows over 4 pixels: (1,1,0,0)/sqrt2 and (0,0,1,1)/sqrt2.
    fn rows() -> Vec<f32> {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        vec![h, h, 0.0, 0.0, 0.0, 0.0, h, h]
    }

    #[test]
    fn a_view_in_the_components_span_has_no_residual() {
        let mean = vec![10.0; 4];
        // x - mean = (5, 5, -3, -3): 5 sqrt2 row 0 - 3 sqrt2 row 1.
        let residual = ResidualBasis::new(&rows(), &mean).residual(&[15, 15, 7, 7]);
        assert!(residual.abs() < 1e-5, "{residual}");
    }

    #[test]
    fn the_residual_is_the_rms_of_what_the_components_miss() {
        let mean = vec![10.0; 4];
        // x - mean = (6, 4, -3, -3): the rows explain (5, 5, -3, -3) and
        // miss (1, -1, 0, 0), RMS over 4 pixels = sqrt(2 / 4).
        let residual = ResidualBasis::new(&rows(), &mean).residual(&[16, 14, 7, 7]);
        assert!((residual - 0.5f32.sqrt()).abs() < 1e-6, "{residual}");
    }

    #[test]
    fn a_whole_frame_is_resolved_where_a_difference_of_squares_is_not() {
        // VGA, one component along a smooth ramp; a large explained part
        // and a small unexplained one (+-1 on alternate pixels, orthogonal
        // to the ramp's pairs): the residual must be 1 to f32 precision.
        let pixels = 640 * 480;
        let ramp: Vec<f32> = (0..pixels / 2)
            .flat_map(|i| {
                let v = ((i % 50) * 4) as f32;
                [v, v]
            })
            .collect();
        let norm = ramp
            .iter()
            .map(|v| (*v as f64) * (*v as f64))
            .sum::<f64>()
            .sqrt() as f32;
        let row: Vec<f32> = ramp.iter().map(|v| v / norm).collect();
        let mean = vec![20.0; pixels];
        let frame: Vec<u8> = (0..pixels)
            .map(|i| {
                let noise = if i % 2 == 0 { 1.0 } else { -1.0 };
                (20.0 + ramp[i] * 0.25 + noise) as u8
            })
            .collect();
        let residual = ResidualBasis::new(&row, &mean).residual(&frame);
        assert!((residual - 1.0).abs() < 1e-3, "{residual}");
    }

    #[test]
    fn many_components_over_many_tiles_match_a_double_precision_projection() {
        // VGA, 7 rows of smooth patterns with overlapping supports, made
        // orthonormal in f64 and then tilted (each row takes a tenth of the
        // one before it: far from the 1e-4 a model's rows are off by, so a
        // sum of squared scores would be far off here), stored as half
        // floats; a view that is part explained and part not.
        let pixels = 640 * 480;
        let mut rows: Vec<Vec<f64>> = Vec::new();
        for k in 0..7 {
            let mut row: Vec<f64> = (0..pixels)
                .map(|i| ((i as f64) * 0.001 * (k + 1) as f64).sin() + 0.1 * k as f64)
                .collect();
            for earlier in &rows {
                let along: f64 = row.iter().zip(earlier).map(|(a, b)| a * b).sum();
                row.iter_mut()
                    .zip(earlier)
                    .for_each(|(a, b)| *a -= along * b);
            }
            let norm = row.iter().map(|v| v * v).sum::<f64>().sqrt();
            row.iter_mut().for_each(|v| *v /= norm);
            rows.push(row);
        }
        for k in (1..rows.len()).rev() {
            let before = rows[k - 1].clone();
            rows[k]
                .iter_mut()
                .zip(&before)
                .for_each(|(v, b)| *v += 0.1 * b);
        }
        let flat: Vec<f32> = rows.iter().flatten().map(|&v| v as f32).collect();
        let mean: Vec<f32> = (0..pixels).map(|i| 100.0 + (i % 13) as f32).collect();
        let frame: Vec<u8> = (0..pixels)
            .map(|i| {
                (mean[i] + 40.0 * rows[2][i] as f32 * 500.0 + ((i * 7919) % 9) as f32 - 4.0) as u8
            })
            .collect();
        // The reference: least squares on the stored (half-float) rows, in
        // f64.
        let stored: Vec<Vec<f64>> = rows
            .iter()
            .map(|row| {
                row.iter()
                    .map(|&v| f16::from_f32(v as f32).to_f64())
                    .collect()
            })
            .collect();
        // An orthonormal basis of their span (Gram-Schmidt twice, f64),
        // then the view's remainder off it.
        let mut basis: Vec<Vec<f64>> = Vec::new();
        for row in &stored {
            let mut q = row.clone();
            for _ in 0..2 {
                for earlier in &basis {
                    let along: f64 = q.iter().zip(earlier).map(|(a, b)| a * b).sum();
                    q.iter_mut().zip(earlier).for_each(|(a, b)| *a -= along * b);
                }
            }
            let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            q.iter_mut().for_each(|v| *v /= norm);
            basis.push(q);
        }
        let mut remainder: Vec<f64> = (0..pixels)
            .map(|i| frame[i] as f64 - mean[i] as f64)
            .collect();
        for q in &basis {
            let score: f64 = q.iter().zip(&remainder).map(|(a, b)| a * b).sum();
            remainder
                .iter_mut()
                .zip(q)
                .for_each(|(r, v)| *r -= score * v);
        }
        let expected = (remainder.iter().map(|r| r * r).sum::<f64>() / pixels as f64).sqrt();
        let residual = ResidualBasis::new(&flat, &mean).residual(&frame) as f64;
        assert!(
            (residual - expected).abs() < 1e-3 * expected,
            "{residual} against {expected}"
        );
        assert!(
            expected > 1.0,
            "the view has a residual to measure: {expected}"
        );
    }

    #[test]
    fn the_vector_unit_and_the_portable_loop_give_the_same_bits() {
        // Every tail length, a whole tile and more, subnormal halves too.
        for length in [0, 1, 5, 7, 8, 9, 1024, 1029] {
            let row: Vec<f16> = (0..length)
                .map(|i| match i % 5 {
                    0 => f16::from_bits(0x0001 + i as u16 % 7), // subnormal
                    _ => f16::from_f32(((i * 37) % 101) as f32 / 97.0 - 0.5),
                })
                .collect();
            let view: Vec<f32> = (0..length)
                .map(|i| ((i * 13) % 255) as f32 - 127.5)
                .collect();
            assert_eq!(
                dot_half(&row, &view).to_bits(),
                dot_half_portable(&row, &view).to_bits(),
                "length {length}"
            );
        }
    }
}
