//! The goal residual: how much of a view the components leave unexplained
//! (see [`vtp_proto::GoalResidual`] for why eq. 3 needs it).
//!
//! `residual(x) = |r| / sqrt(D)` with `r = (x - mean) - sum_k FS_k row_k`,
//! the RMS over the pixels in gray levels. It is computed as modified
//! Gram-Schmidt: each orthonormal row's score is taken from what the rows
//! before it left, and removed. That never forms `|x - mean|^2 - |FS|^2`,
//! a difference of two numbers far larger than the residual's square,
//! which f32 sums cannot resolve over a whole frame. It costs two
//! passes over the frame per component, so playback measures it only on
//! the ticks where eq. 3 already holds on the scores and the hand.

use std::sync::Arc;
use vtp_proto::{GoalResidual, PcaBasis};

/// The exact (f32) components of a model, kept for the residual even when
/// playback projects with int8 ones. Cheap to clone: shared.
#[derive(Clone)]
pub struct ResidualMeter {
    /// N x D, orthonormal rows, as stored in the model.
    rows: Arc<Vec<f32>>,
    /// The mean frame, D values.
    mean: Arc<Vec<f32>>,
    /// The model's threshold (and floor, for people).
    goal: GoalResidual,
    /// `x - mean` and then the residual: scratch, so a check allocates
    /// nothing.
    remainder: Vec<f32>,
}

impl ResidualMeter {
    /// A meter for the model's basis and goal residual. The basis must be
    /// consistent (as [`vtp_proto::Model::validate`] checks).
    pub fn new(basis: &PcaBasis, goal: &GoalResidual) -> ResidualMeter {
        ResidualMeter {
            rows: Arc::new(basis.components.clone()),
            mean: Arc::new(basis.mean.clone()),
            goal: goal.clone(),
            remainder: vec![0.0; basis.mean.len()],
        }
    }

    /// The threshold a goal view must be under.
    pub fn threshold(&self) -> f32 {
        self.goal.threshold
    }

    /// The residual of a (preprocessed) frame of the basis's size.
    pub fn residual(&mut self, frame: &[u8]) -> f32 {
        view_residual(&self.rows, &self.mean, frame, &mut self.remainder)
    }
}

/// The residual of `frame` (D pixels) against `rows` (N x D orthonormal)
/// and `mean`, using `remainder` (D values) as scratch.
pub fn view_residual(rows: &[f32], mean: &[f32], frame: &[u8], remainder: &mut [f32]) -> f32 {
    let pixels = mean.len();
    assert!(
        frame.len() == pixels
            && remainder.len() == pixels
            && rows.len().is_multiple_of(pixels.max(1)),
        "residual: frame {}, mean {}, scratch {}, rows {}",
        frame.len(),
        pixels,
        remainder.len(),
        rows.len()
    );
    if pixels == 0 {
        return 0.0;
    }
    for ((r, &x), &m) in remainder.iter_mut().zip(frame).zip(mean) {
        *r = x as f32 - m;
    }
    for row in rows.chunks_exact(pixels) {
        let score = dot(row, remainder);
        for (r, &v) in remainder.iter_mut().zip(row) {
            *r -= score * v;
        }
    }
    (dot(remainder, remainder) as f64 / pixels as f64).sqrt() as f32
}

/// A dot product summed in blocks (f32 lanes within a block, f64 across
/// blocks): fast, and accurate over a whole frame.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    const BLOCK: usize = 1024;
    let mut total = 0f64;
    for (a, b) in a.chunks(BLOCK).zip(b.chunks(BLOCK)) {
        let mut lanes = [0f32; 8];
        let mut a8 = a.chunks_exact(8);
        let mut b8 = b.chunks_exact(8);
        for (x, y) in (&mut a8).zip(&mut b8) {
            for lane in 0..8 {
                lanes[lane] += x[lane] * y[lane];
            }
        }
        let tail: f32 = a8
            .remainder()
            .iter()
            .zip(b8.remainder())
            .map(|(x, y)| x * y)
            .sum();
        total += lanes.iter().map(|&v| v as f64).sum::<f64>() + tail as f64;
    }
    total as f32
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
        let mut scratch = vec![0.0; 4];
        // x - mean = (5, 5, -3, -3): 5 sqrt2 row 0 - 3 sqrt2 row 1.
        let residual = view_residual(&rows(), &mean, &[15, 15, 7, 7], &mut scratch);
        assert!(residual.abs() < 1e-5, "{residual}");
    }

    #[test]
    fn the_residual_is_the_rms_of_what_the_components_miss() {
        let mean = vec![10.0; 4];
        let mut scratch = vec![0.0; 4];
        // x - mean = (6, 4, -3, -3): the rows explain (5, 5, -3, -3) and
        // miss (1, -1, 0, 0), RMS over 4 pixels = sqrt(2 / 4).
        let residual = view_residual(&rows(), &mean, &[16, 14, 7, 7], &mut scratch);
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
        let norm = ramp.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt() as f32;
        let row: Vec<f32> = ramp.iter().map(|v| v / norm).collect();
        let mean = vec![20.0; pixels];
        let frame: Vec<u8> = (0..pixels)
            .map(|i| {
                let noise = if i % 2 == 0 { 1.0 } else { -1.0 };
                (20.0 + ramp[i] * 0.25 + noise) as u8
            })
            .collect();
        let mut scratch = vec![0.0; pixels];
        let residual = view_residual(&row, &mean, &frame, &mut scratch);
        assert!((residual - 1.0).abs() < 1e-3, "{residual}");
    }
}
