//! PCA of teaching frames by the snapshot ("Gram") method.
//!
//! With M frames of D pixels and M << D, the principal components are
//! obtained from the M x M matrix `Gc = Xc Xc^T` of centred frames: if
//! `Gc v = lambda v`, then `u = Xc^T v / sqrt(lambda)` is a unit principal
//! component and `sqrt(lambda) v` are the factor scores of all M frames
//! along it. Steps and where they run:
//!
//! 1. `G = X X^T` exactly in integers from the u8 frames ([`crate::gram`]);
//!    centring is algebra on G (`Gc = G - r 1^T/M - 1 r^T/M + s/M^2`, with
//!    r the row sums and s their sum), done exactly in i128 and rounded
//!    once to f64, so no centred copy of the frames is ever made.
//! 2. Eigen-decomposition of `Gc` (faer, f64).
//! 3. Back-projection `U = V^T Xc / sqrt(lambda)` (faer f32 matmul) over
//!    blocks of pixels, centring each block as it is converted; the mean
//!    frame falls out of the same pass.
//!
//! Sign convention (deterministic): each component is oriented so that the
//! largest-magnitude factor score among the frames is positive (the rule
//! scikit-learn applies to U in `svd_flip`).

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};
use rayon::prelude::*;
use std::time::Instant;

/// Pixels per back-projection block, and frames per tile of it: each
/// frame is read 2 KiB at a time, and a tile of centred pixels is
/// 32 x 2048 f32 (256 KiB, in L2), the block's 50 x 2048 sums 400 KiB.
/// Blocks of 256 pixels down all M frames read 256 bytes from each frame
/// in turn, which stalled on memory: at M = 2158 the back-projection took
/// 2.1-2.5 s, tiled 1.2-1.4 s. 4096 x 16 gave each tile's product only 16
/// frames' depth against 800 KiB of sums: 0.30 s at the bench's 817
/// frames, 0.26 s as now.
const BACKPROJECT_PIXELS: usize = 2048;
const BACKPROJECT_FRAMES: usize = 32;
/// Eigenvalues below this fraction of the total variance count as zero.
const RANK_TOLERANCE: f64 = 1e-10;

/// Why PCA cannot be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PcaError {
    #[error("no frames to fit")]
    Empty,
    #[error("asked for 0 principal components")]
    NoComponents,
    #[error("frames have no pixels")]
    EmptyFrames,
    #[error(
        "{frames} frames give at most {} principal components, {components} requested: record more frames or ask for fewer components",
        frames.saturating_sub(1)
    )]
    TooFewFrames { frames: usize, components: usize },
    #[error("frame {index} has {found} pixels, frame 0 has {expected}")]
    FrameSize {
        index: usize,
        expected: usize,
        found: usize,
    },
    #[error(
        "the frames span only {rank} independent directions, {requested} components requested (are the frames identical?)"
    )]
    RankDeficient { rank: usize, requested: usize },
    #[error("eigen-decomposition failed: {0}")]
    Eigen(String),
}

/// Wall-clock seconds of each PCA step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PcaTimings {
    /// Integer Gram matrix.
    pub gram_s: f64,
    /// Centring and eigen-decomposition.
    pub eigen_s: f64,
    /// Back-projection (components and mean).
    pub backproject_s: f64,
    /// All of it.
    pub total_s: f64,
}

/// A fitted PCA.
#[derive(Clone, Debug)]
pub struct PcaFit {
    /// Frames fitted, M.
    pub frames: usize,
    /// Pixels per frame, D.
    pub pixels: usize,
    /// Components, N.
    pub components_count: usize,
    /// Mean frame (D values, gray levels).
    pub mean: Vec<f32>,
    /// N x D, orthonormal rows, strongest first.
    pub components: Vec<f32>,
    /// Variance along each component: `lambda / (M - 1)`.
    pub eigenvalues: Vec<f32>,
    /// M x N factor scores of the fitted frames.
    pub scores: Vec<f32>,
    /// Total variance of the frames (sum over all M - 1 components).
    pub total_variance: f64,
    /// Where the time went.
    pub timings: PcaTimings,
}

/// Fits N components to frames of equal size.
pub fn fit(frames: &[&[u8]], n: usize) -> Result<PcaFit, PcaError> {
    fit_with_gram(frames, n, crate::gram::gram_u8)
}

/// [`fit`] with the frames' Gram matrix (`M x M`, row-major, exact) made
/// by `gram`, e.g. from blocks kept by [`crate::gram_cache`].
pub fn fit_with_gram(
    frames: &[&[u8]],
    n: usize,
    gram: impl FnOnce(&[&[u8]]) -> Vec<i64>,
) -> Result<PcaFit, PcaError> {
    let started = Instant::now();
    let m = frames.len();
    if m == 0 {
        return Err(PcaError::Empty);
    }
    if n == 0 {
        return Err(PcaError::NoComponents);
    }
    let d = frames[0].len();
    if d == 0 {
        return Err(PcaError::EmptyFrames);
    }
    if let Some((index, frame)) = frames.iter().enumerate().find(|(_, f)| f.len() != d) {
        return Err(PcaError::FrameSize {
            index,
            expected: d,
            found: frame.len(),
        });
    }
    if m <= n {
        return Err(PcaError::TooFewFrames {
            frames: m,
            components: n,
        });
    }

    let gram = gram(frames);
    assert_eq!(gram.len(), m * m, "a Gram matrix is M x M");
    let gram_s = started.elapsed().as_secs_f64();

    let eigen_started = Instant::now();
    let centred = centre_gram(&gram, m);
    drop(gram);
    let total_gram_variance: f64 = (0..m).map(|i| centred[(i, i)]).sum();
    let floor = RANK_TOLERANCE * total_gram_variance.max(f64::MIN_POSITIVE);
    let (values, vectors) = match strongest_by_subspace(&centred, n) {
        Some(pairs) => pairs,
        None => strongest_by_full_decomposition(&centred, n)?,
    };
    let rank = values.iter().filter(|&&value| value > floor).count();
    if rank < n {
        return Err(PcaError::RankDeficient { rank, requested: n });
    }
    let mut scores = vec![0f32; m * n];
    let mut back_projection = Mat::<f32>::zeros(n, m);
    let mut eigenvalues = Vec::with_capacity(n);
    for k in 0..n {
        let lambda = values[k];
        let largest = (0..m)
            .max_by(|&a, &b| vectors[(a, k)].abs().total_cmp(&vectors[(b, k)].abs()))
            .expect("m > 0");
        let sign = if vectors[(largest, k)] < 0.0 {
            -1.0
        } else {
            1.0
        };
        let root = lambda.sqrt();
        for i in 0..m {
            let v = sign * vectors[(i, k)];
            scores[i * n + k] = (root * v) as f32;
            back_projection[(k, i)] = (v / root) as f32;
        }
        eigenvalues.push((lambda / (m - 1) as f64) as f32);
    }
    let eigen_s = eigen_started.elapsed().as_secs_f64();

    let backproject_started = Instant::now();
    let mut mean = vec![0f32; d];
    let mut components = vec![0f32; n * d];
    back_project(frames, back_projection.as_ref(), &mut mean, &mut components);
    normalise_rows(&mut components, d);
    let backproject_s = backproject_started.elapsed().as_secs_f64();

    Ok(PcaFit {
        frames: m,
        pixels: d,
        components_count: n,
        mean,
        components,
        eigenvalues,
        scores,
        total_variance: total_gram_variance / (m - 1) as f64,
        timings: PcaTimings {
            gram_s,
            eigen_s,
            backproject_s,
            total_s: started.elapsed().as_secs_f64(),
        },
    })
}

/// The `n` largest eigenvalues of `centred`, strongest first, and their
/// unit eigenvectors as the columns of an `M x n` matrix, by faer's full
/// decomposition. (The caller counts the rank among them: below `n`, the
/// count among the strongest `n` is the whole rank.)
fn strongest_by_full_decomposition(
    centred: &Mat<f64>,
    n: usize,
) -> Result<(Vec<f64>, Mat<f64>), PcaError> {
    let m = centred.nrows();
    let decomposition = centred
        .self_adjoint_eigen(Side::Lower)
        .map_err(|error| PcaError::Eigen(format!("{error:?}")))?;
    let all_vectors = decomposition.U();
    let all_values = decomposition.S().column_vector();
    // faer sorts ascending: the k-th strongest is column m - 1 - k.
    let values = (0..n).map(|k| all_values[m - 1 - k]).collect();
    let vectors = Mat::from_fn(m, n, |i, k| all_vectors[(i, m - 1 - k)]);
    Ok((values, vectors))
}

/// Frames from which the strongest components are found by subspace
/// iteration: a full decomposition costs about M^3 (0.8 s at 2158 frames,
/// 5 s at 4000), the iteration about M^2 per step. Below this the full
/// decomposition is cheap, and exact.
pub const SUBSPACE_MIN_FRAMES: usize = 1200;
/// Steps of subspace iteration before falling back to the full
/// decomposition.
const SUBSPACE_MAX_STEPS: usize = 40;
/// Converged when every wanted pair's residual `|G v - theta v|` is at most
/// this fraction of the strongest `theta`. Relative to the strongest, not
/// to its own: a weak component inside a cluster of nearly equal
/// eigenvalues has no one direction to converge to (any orthonormal basis
/// of the cluster serves, as a full decomposition's choice would), while
/// its residual against the strongest still bounds the variance it misses.
const SUBSPACE_TOLERANCE: f64 = 1e-7;

/// The `n` strongest eigenpairs of `centred` (as
/// [`strongest_by_full_decomposition`]) by subspace iteration with
/// Rayleigh-Ritz on `2n` vectors from a seeded start; `None` below
/// [`SUBSPACE_MIN_FRAMES`] or when it has not converged in
/// [`SUBSPACE_MAX_STEPS`]. Rayleigh-Ritz makes the returned vectors exactly
/// orthonormal and `V^T G V` diagonal, so components and scores are
/// consistent whatever the residual.
fn strongest_by_subspace(centred: &Mat<f64>, n: usize) -> Option<(Vec<f64>, Mat<f64>)> {
    use rand::{Rng, SeedableRng};
    let m = centred.nrows();
    let width = (2 * n).max(n + 16);
    if m < SUBSPACE_MIN_FRAMES || width >= m / 2 {
        return None;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed_5ab5_9ace);
    let start = Mat::from_fn(m, width, |_, _| rng.random_range(-1.0..1.0f64));
    let times = |block: MatRef<'_, f64>| {
        let mut product = Mat::<f64>::zeros(m, block.ncols());
        matmul(
            product.as_mut(),
            Accum::Replace,
            centred.as_ref(),
            block,
            1.0,
            Par::rayon(0),
        );
        product
    };
    let mut basis = times(start.as_ref()).qr().compute_thin_Q();
    for _ in 0..SUBSPACE_MAX_STEPS {
        let image = times(basis.as_ref());
        // Rayleigh-Ritz on the span of `basis`.
        let mut projected = Mat::<f64>::zeros(width, width);
        matmul(
            projected.as_mut(),
            Accum::Replace,
            basis.transpose(),
            image.as_ref(),
            1.0,
            Par::Seq,
        );
        let symmetric = Mat::from_fn(width, width, |i, j| {
            0.5 * (projected[(i, j)] + projected[(j, i)])
        });
        let small = symmetric.self_adjoint_eigen(Side::Lower).ok()?;
        let ritz = small.U();
        let thetas = small.S().column_vector();
        let strongest = Mat::from_fn(width, n, |i, k| ritz[(i, width - 1 - k)]);
        let values: Vec<f64> = (0..n).map(|k| thetas[width - 1 - k]).collect();
        let mut vectors = Mat::<f64>::zeros(m, n);
        matmul(
            vectors.as_mut(),
            Accum::Replace,
            basis.as_ref(),
            strongest.as_ref(),
            1.0,
            Par::rayon(0),
        );
        let mut mapped = Mat::<f64>::zeros(m, n);
        matmul(
            mapped.as_mut(),
            Accum::Replace,
            image.as_ref(),
            strongest.as_ref(),
            1.0,
            Par::rayon(0),
        );
        let scale = values[0].abs().max(f64::MIN_POSITIVE);
        let converged = (0..n).all(|k| {
            let residual: f64 = (0..m)
                .map(|i| (mapped[(i, k)] - values[k] * vectors[(i, k)]).powi(2))
                .sum::<f64>()
                .sqrt();
            residual <= SUBSPACE_TOLERANCE * scale
        });
        if converged {
            return Some((values, vectors));
        }
        basis = image.qr().compute_thin_Q();
    }
    None
}

/// `Gc = G - r 1^T / M - 1 r^T / M + s / M^2`, exact in i128 (as
/// `M^2 Gc`), rounded once.
fn centre_gram(gram: &[i64], m: usize) -> Mat<f64> {
    let row_sums: Vec<i128> = gram
        .chunks_exact(m)
        .map(|row| row.iter().map(|&v| v as i128).sum())
        .collect();
    let total: i128 = row_sums.iter().sum();
    let mi = m as i128;
    let m_squared = (m * m) as f64;
    Mat::from_fn(m, m, |i, j| {
        let scaled =
            mi * mi * gram[i * m + j] as i128 - mi * row_sums[i] - mi * row_sums[j] + total;
        scaled as f64 / m_squared
    })
}

/// Mean frame and `components = back_projection . (X - mean)`, block by
/// block of pixels in parallel, each block tile by tile of frames.
fn back_project(
    frames: &[&[u8]],
    back_projection: MatRef<'_, f32>,
    mean: &mut [f32],
    components: &mut [f32],
) {
    let m = frames.len();
    let n = back_projection.nrows();
    let d = mean.len();
    let components = MatMut::from_row_major_slice_mut(components, n, d);
    mean.par_chunks_mut(BACKPROJECT_PIXELS)
        .zip(components.par_col_chunks_mut(BACKPROJECT_PIXELS))
        .enumerate()
        .for_each_init(
            || vec![0f32; BACKPROJECT_FRAMES * BACKPROJECT_PIXELS],
            |centred, (block, (block_mean, mut block_components))| {
                let start = block * BACKPROJECT_PIXELS;
                let width = block_mean.len();
                let mut sums = [0u32; BACKPROJECT_PIXELS];
                for frame in frames {
                    for (sum, &pixel) in sums.iter_mut().zip(&frame[start..start + width]) {
                        *sum += pixel as u32;
                    }
                }
                for (value, &sum) in block_mean.iter_mut().zip(&sums) {
                    *value = (sum as f64 / m as f64) as f32;
                }
                for first in (0..m).step_by(BACKPROJECT_FRAMES) {
                    let tile = &frames[first..(first + BACKPROJECT_FRAMES).min(m)];
                    for (i, frame) in tile.iter().enumerate() {
                        let row = &mut centred[i * width..(i + 1) * width];
                        for ((out, &pixel), &average) in row
                            .iter_mut()
                            .zip(&frame[start..start + width])
                            .zip(block_mean.iter())
                        {
                            *out = pixel as f32 - average;
                        }
                    }
                    let centred_tile = MatRef::from_row_major_slice(
                        &centred[..tile.len() * width],
                        tile.len(),
                        width,
                    );
                    matmul(
                        block_components.as_mut(),
                        if first == 0 {
                            Accum::Replace
                        } else {
                            Accum::Add
                        },
                        back_projection.subcols(first, tile.len()),
                        centred_tile,
                        1.0f32,
                        Par::Seq,
                    );
                }
            },
        );
}

/// Rescales each row to unit length (removes f32 rounding of the
/// back-projection; mathematically the rows are unit already).
fn normalise_rows(components: &mut [f32], d: usize) {
    components.par_chunks_mut(d).for_each(|row| {
        let norm = row.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt();
        if norm > 0.0 {
            let inverse = (1.0 / norm) as f32;
            row.iter_mut().for_each(|v| *v *= inverse);
        }
    });
}

#[cfg(test)]
mod tests;
