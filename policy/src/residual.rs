//! The goal residual: how much of a view the components leave unexplained
//! (see [`vtp_proto::GoalResidual`] for why eq. 3 needs it).
//!
//! `residual(x) = |r| / sqrt(D)`, the RMS over the pixels in gray levels,
//! with `r` what least squares on the component rows leaves of `x - mean`.
//! The rows are the int8 rows a cell projects with by default
//! ([`ComponentPrecision::Int8`]: `c_k ~ scale_k q_k`), because then the
//! check needs no pass over the components of its own: `|r|^2 = |x -
//! mean|^2 - t^T G^-1 t`, with `t_k = q_k . (x - mean)` the exact integer
//! sums the step's projection has just made and `G = Q Q^T` the quantized
//! rows' Gram matrix, exact integers factored once per basis (the scales
//! cancel). The only pass left is `|x - mean|^2` over the pixels, f32
//! lanes per tile of [`TILE`] pixels summed across tiles in f64: a whole
//! frame's difference of squares summed in f32 could not resolve a
//! residual this small; summed this way it does (the known answer of a VGA
//! ramp below, to 1e-3). It used to be a second projection on the half
//! float rows (31 MB read at VGA, about 2 ms on two threads, on every tick
//! eq. 3 held): the slowest playback steps were those.
//!
//! The span of the int8 rows is not quite the model's: rounding each row
//! moves it about 1 % of its length off it, so a view far from the mean
//! keeps a little more residual than the stored rows would leave. The
//! trainer calibrates the threshold with this same function on the same
//! rows (the quantization is deterministic), so a cell and its trainer
//! agree to the bit; a cell playing with f32 components projects the
//! checked view a second time with the int8 rows, on those ticks only.
//!
//! Playback measures it only on the ticks where eq. 3 already holds on the
//! scores and the hand.

use crate::projection::{ComponentPrecision, Partial, ProjectionError, Projector};
use std::sync::Arc;
use vtp_proto::{GoalResidual, ImageSize, PcaBasis};

/// Pixels per tile of `|x - mean|^2`: an f32 lane sums 128 squares of a
/// tile before the f64 sum takes it.
pub const TILE: usize = 1024;

/// The int8 rows and their factored Gram matrix: what a residual is
/// measured against. Cheap to clone: shared.
#[derive(Clone)]
pub struct ResidualBasis {
    /// The rows quantized as a cell's int8 projection stores them, and the
    /// mean.
    projector: Projector,
    /// The Cholesky factor of the quantized rows' Gram matrix (N x N,
    /// lower, row-major); a zero column for a row dependent on those
    /// before it.
    gram_factor: Arc<Vec<f64>>,
}

impl ResidualBasis {
    /// The basis of `n` rows of `components` (row-major, as a model stores
    /// them) and the `mean`, for frames of `image`: what a trainer
    /// calibrates with before it has a model.
    pub fn new(
        components: &[f32],
        mean: &[f32],
        n: usize,
        image: ImageSize,
    ) -> Result<ResidualBasis, ProjectionError> {
        let projector = Projector::of_rows(components, mean, n, image, ComponentPrecision::Int8)?;
        Ok(ResidualBasis::of_int8(projector))
    }

    /// The basis of a model's PCA, sharing `projector`'s quantized rows
    /// when it projects with int8 (what a playback does by default) and
    /// quantizing them otherwise.
    pub fn for_projector(
        projector: &Projector,
        basis: &PcaBasis,
    ) -> Result<ResidualBasis, ProjectionError> {
        match projector.precision() {
            ComponentPrecision::Int8 => Ok(ResidualBasis::of_int8(projector.clone())),
            ComponentPrecision::F32 => {
                Projector::new(basis, projector.image(), ComponentPrecision::Int8)
                    .map(ResidualBasis::of_int8)
            }
        }
    }

    fn of_int8(projector: Projector) -> ResidualBasis {
        let n = projector.component_count();
        let gram = projector
            .quantized_gram()
            .expect("an int8 projector has a quantized Gram matrix");
        ResidualBasis {
            projector,
            gram_factor: Arc::new(cholesky(gram, n)),
        }
    }

    /// The residual of a (preprocessed) frame of the basis's size,
    /// projecting it here.
    pub fn residual(&self, frame: &[u8]) -> f32 {
        self.residual_with(frame, None, &mut Scratch::default())
    }

    /// [`residual`](Self::residual) with sums kept in `scratch` (no
    /// allocation once it has held this basis's); `projected`: the frame's
    /// partial sums from this basis's own projector, if the caller has
    /// them already (then nothing is projected again).
    fn residual_with(
        &self,
        frame: &[u8],
        projected: Option<&[&Partial]>,
        scratch: &mut Scratch,
    ) -> f32 {
        let pixels = self.projector.image().pixels();
        assert_eq!(frame.len(), pixels, "residual: frame size");
        let n = self.projector.component_count();
        scratch.fit(&self.projector, n);
        let Scratch {
            centred,
            solved,
            partials,
        } = scratch;
        let filled = match projected {
            Some(projected) => self.projector.centred_sums(projected, centred),
            None => {
                let [first, second] = partials;
                self.projector.accumulate_frame(frame, first, second);
                self.projector.centred_sums(&[first, second], centred)
            }
        };
        // A basis is built on int8 rows only (`of_int8`), whose sums are
        // exact: f32 rows would leave `centred` stale.
        assert!(filled, "residual: the basis's rows are int8");
        let deviation = deviation_squared(frame, self.projector.mean());
        let explained = explained_squared(&self.gram_factor, centred, solved);
        ((deviation - explained).max(0.0) / pixels as f64).sqrt() as f32
    }
}

/// A model's residual basis and its eq. 3 threshold, kept beside the
/// components playback projects with. Cheap to clone: shared.
#[derive(Clone)]
pub struct ResidualMeter {
    basis: ResidualBasis,
    /// Whether the basis's rows are the playback's own (int8 playback):
    /// then the step's partial sums are the residual's too.
    shares_projection: bool,
    /// Sums of a check, kept: a playback step allocates nothing.
    scratch: Scratch,
    /// The model's threshold (and floor, for people).
    goal: GoalResidual,
}

impl ResidualMeter {
    /// A meter for the model's basis and goal residual beside the
    /// playback's `projector`. The basis must be consistent (as
    /// [`vtp_proto::Model::validate`] checks).
    pub fn new(
        projector: &Projector,
        basis: &PcaBasis,
        goal: &GoalResidual,
    ) -> Result<ResidualMeter, ProjectionError> {
        Ok(ResidualMeter {
            basis: ResidualBasis::for_projector(projector, basis)?,
            shares_projection: projector.precision() == ComponentPrecision::Int8,
            scratch: Scratch::default(),
            goal: goal.clone(),
        })
    }

    /// The threshold a goal view must be under.
    pub fn threshold(&self) -> f32 {
        self.goal.threshold
    }

    /// The residual of a (preprocessed) frame of the basis's size;
    /// `partials`: the playback projector's sums of that frame, used when
    /// they are the basis's own.
    pub fn residual(&mut self, frame: &[u8], partials: &[&Partial]) -> f32 {
        let projected = self.shares_projection.then_some(partials);
        self.basis
            .residual_with(frame, projected, &mut self.scratch)
    }
}

/// Per-residual sums, kept so that a playback step allocates nothing.
#[derive(Clone, Default)]
pub struct Scratch {
    /// `t`, the rows' centred sums.
    centred: Vec<f64>,
    /// `L^-1 t`.
    solved: Vec<f64>,
    /// The two halves' projection sums, when the frame is projected here.
    partials: [Partial; 2],
}

impl Scratch {
    fn fit(&mut self, projector: &Projector, components: usize) {
        for buffer in [&mut self.centred, &mut self.solved] {
            buffer.resize(components, 0.0);
        }
        for partial in &mut self.partials {
            if !partial.fits(components) {
                *partial = projector.partial();
            }
        }
    }
}

/// `|x - mean|^2`: f32 lanes over each tile of [`TILE`] pixels, summed
/// across tiles in f64, in a fixed order (every machine gives the same
/// bits).
fn deviation_squared(frame: &[u8], mean: &[f32]) -> f64 {
    let mut total = 0f64;
    let mut deviation = [0f32; TILE];
    for (pixels, means) in frame.chunks(TILE).zip(mean.chunks(TILE)) {
        let deviation = &mut deviation[..pixels.len()];
        for ((d, &x), &m) in deviation.iter_mut().zip(pixels).zip(means) {
            *d = f32::from(x) - m;
        }
        total += dot(deviation, deviation);
    }
    total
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

    const VGA: ImageSize = ImageSize {
        width: 640,
        height: 480,
    };

    /// Two orthonormal rows over 4 pixels: (1,1,0,0)/sqrt2 and
    /// (0,0,1,1)/sqrt2 (exact in int8: every value is the row's largest).
    fn rows() -> Vec<f32> {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        vec![h, h, 0.0, 0.0, 0.0, 0.0, h, h]
    }

    fn four_pixels(rows: &[f32], mean: &[f32]) -> ResidualBasis {
        let image = ImageSize {
            width: 2,
            height: 2,
        };
        ResidualBasis::new(rows, mean, rows.len() / 4, image).unwrap()
    }

    #[test]
    fn a_view_in_the_components_span_has_no_residual() {
        let mean = vec![10.0; 4];
        // x - mean = (5, 5, -3, -3): 5 sqrt2 row 0 - 3 sqrt2 row 1.
        let residual = four_pixels(&rows(), &mean).residual(&[15, 15, 7, 7]);
        assert!(residual.abs() < 1e-5, "{residual}");
    }

    #[test]
    fn the_residual_is_the_rms_of_what_the_components_miss() {
        let mean = vec![10.0; 4];
        // x - mean = (6, 4, -3, -3): the rows explain (5, 5, -3, -3) and
        // miss (1, -1, 0, 0), RMS over 4 pixels = sqrt(2 / 4).
        let residual = four_pixels(&rows(), &mean).residual(&[16, 14, 7, 7]);
        assert!((residual - 0.5f32.sqrt()).abs() < 1e-6, "{residual}");
    }

    #[test]
    fn a_dependent_row_explains_nothing_more() {
        // The second row repeats the first: the span is one row's.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let rows = vec![h, h, 0.0, 0.0, h, h, 0.0, 0.0];
        let mean = vec![10.0; 4];
        // x - mean = (6, 4, 2, 0): the row explains (5, 5, 0, 0), misses
        // (1, -1, 2, 0): RMS sqrt(6 / 4).
        let residual = four_pixels(&rows, &mean).residual(&[16, 14, 12, 10]);
        assert!((residual - 1.5f32.sqrt()).abs() < 1e-5, "{residual}");
    }

    #[test]
    fn a_whole_frame_is_resolved_where_a_difference_of_squares_is_not() {
        // VGA, one component along a ramp (values 0 to 127 in pairs: exact
        // in int8), a large explained part and a small unexplained one
        // (+-1 on alternate pixels, orthogonal to the ramp's pairs): the
        // residual must be 1 to f32 precision.
        let pixels = VGA.pixels();
        let ramp: Vec<f32> = (0..pixels / 2)
            .flat_map(|i| {
                let v = (i % 128) as f32;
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
                (20.0 + ramp[i] + noise) as u8
            })
            .collect();
        let residual = ResidualBasis::new(&row, &mean, 1, VGA)
            .unwrap()
            .residual(&frame);
        assert!((residual - 1.0).abs() < 1e-3, "{residual}");
    }

    /// VGA, 7 rows of smooth patterns with overlapping supports, made
    /// orthonormal in f64 and then tilted (each row takes a tenth of the
    /// one before it); a view that is part explained and part not.
    fn tilted_rows_and_a_view() -> (Vec<Vec<f64>>, Vec<f32>, Vec<u8>) {
        let pixels = VGA.pixels();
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
        let mean: Vec<f32> = (0..pixels).map(|i| 100.0 + (i % 13) as f32).collect();
        let frame: Vec<u8> = (0..pixels)
            .map(|i| {
                (mean[i] + 40.0 * rows[2][i] as f32 * 500.0 + ((i * 7919) % 9) as f32 - 4.0) as u8
            })
            .collect();
        (rows, mean, frame)
    }

    #[test]
    fn many_components_over_many_tiles_match_a_double_precision_projection_on_the_int8_rows() {
        let (rows, mean, frame) = tilted_rows_and_a_view();
        let pixels = VGA.pixels();
        let flat: Vec<f32> = rows.iter().flatten().map(|&v| v as f32).collect();
        // The reference: least squares on the rows as int8 stores them
        // (each row over its own largest magnitude times 127, rounded half
        // away from zero), in f64.
        let quantized: Vec<Vec<f64>> = flat
            .chunks(pixels)
            .map(|row| {
                let largest = row.iter().fold(0f32, |max, v| max.max(v.abs()));
                let scale = largest / 127.0;
                row.iter().map(|&v| (v / scale).round() as f64).collect()
            })
            .collect();
        // An orthonormal basis of their span (Gram-Schmidt twice, f64),
        // then the view's remainder off it.
        let mut basis: Vec<Vec<f64>> = Vec::new();
        for row in &quantized {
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
        let residual = ResidualBasis::new(&flat, &mean, rows.len(), VGA)
            .unwrap()
            .residual(&frame) as f64;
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
    fn a_trainer_and_cells_of_either_precision_get_the_same_bits() {
        let (rows, mean, frame) = tilted_rows_and_a_view();
        let basis = PcaBasis {
            component_count: rows.len() as u32,
            mean: mean.clone(),
            components: rows.iter().flatten().map(|&v| v as f32).collect(),
            eigenvalues: vec![1.0; rows.len()],
            total_variance: rows.len() as f32,
        };
        let trainer = ResidualBasis::new(&basis.components, &mean, rows.len(), VGA)
            .unwrap()
            .residual(&frame);
        let goal = GoalResidual {
            floor: 1.0,
            threshold: 2.0,
        };
        for precision in [ComponentPrecision::Int8, ComponentPrecision::F32] {
            let projector = Projector::new(&basis, VGA, precision).unwrap();
            let mut meter = ResidualMeter::new(&projector, &basis, &goal).unwrap();
            // The playback's own sums of the frame, as a step leaves them.
            let split = projector.split_chunk();
            let (head, tail) = frame.split_at(split * crate::projection::CHUNK);
            let (mut first, mut second) = (projector.partial(), projector.partial());
            projector.accumulate(0, head, &mut first);
            projector.accumulate(split, tail, &mut second);
            let cell = meter.residual(&frame, &[&first, &second]);
            assert_eq!(cell.to_bits(), trainer.to_bits(), "{precision:?}");
            // Again, from the kept scratch.
            let again = meter.residual(&frame, &[&first, &second]);
            assert_eq!(again.to_bits(), trainer.to_bits(), "{precision:?}");
        }
    }
}
