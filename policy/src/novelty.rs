//! Novelty of a view, for the emergency stop.
//!
//! A network asked about a view far from every training view extrapolates,
//! and the paper shows extrapolation fails. Novelty measures that distance
//! in factor-score space (components are orthonormal, so this is the
//! distance between the views' projections in pixel space):
//!
//! `novelty = min_i ||FS - FS_i|| / spread`, with `FS_i` the reference
//! training views and `spread` their RMS distance from their mean. A
//! training view scores 0; a view as far from any training view as a
//! typical training view is from the mean view scores 1.

use vtp_proto::NoveltyReference;

/// Default emergency-stop level written into new models.
pub const DEFAULT_STOP_THRESHOLD: f32 = 0.5;

/// Why a reference cannot be built or used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NoveltyError {
    #[error("novelty reference needs at least one training view")]
    Empty,
    #[error("novelty reference has {values} values, not a multiple of N = {n}")]
    Shape { values: usize, n: usize },
}

/// Builds the reference from training factor scores (`count x n`,
/// row-major), keeping at most `max_samples` rows by even striding.
pub fn build_reference(
    scores: &[f32],
    n: usize,
    max_samples: usize,
    stop_threshold: f32,
) -> Result<NoveltyReference, NoveltyError> {
    if n == 0 || !scores.len().is_multiple_of(n) {
        return Err(NoveltyError::Shape {
            values: scores.len(),
            n,
        });
    }
    let count = scores.len() / n;
    if count == 0 || max_samples == 0 {
        return Err(NoveltyError::Empty);
    }
    let mut mean = vec![0f64; n];
    for row in scores.chunks_exact(n) {
        for (m, &value) in mean.iter_mut().zip(row) {
            *m += value as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= count as f64);
    let mut sum_squares = 0f64;
    for row in scores.chunks_exact(n) {
        for (m, &value) in mean.iter().zip(row) {
            sum_squares += (value as f64 - m).powi(2);
        }
    }
    let spread = (sum_squares / count as f64).sqrt() as f32;
    let kept = count.min(max_samples);
    let mut samples = Vec::with_capacity(kept * n);
    for index in 0..kept {
        let row = index * count / kept;
        samples.extend_from_slice(&scores[row * n..(row + 1) * n]);
    }
    Ok(NoveltyReference {
        sample_count: kept as u32,
        samples,
        // A reference of identical views has no spread; any distance at all
        // is then novel, which a tiny positive spread expresses.
        spread: if spread > 0.0 {
            spread
        } else {
            f32::MIN_POSITIVE
        },
        stop_threshold,
    })
}

/// Scores views against a reference.
#[derive(Clone, Debug)]
pub struct NoveltyDetector {
    n: usize,
    samples: Vec<f32>,
    spread: f32,
    stop_threshold: f32,
}

impl NoveltyDetector {
    /// Checks the reference against N.
    pub fn new(reference: &NoveltyReference, n: usize) -> Result<NoveltyDetector, NoveltyError> {
        if n == 0 || reference.samples.len() != reference.sample_count as usize * n {
            return Err(NoveltyError::Shape {
                values: reference.samples.len(),
                n,
            });
        }
        if reference.sample_count == 0 {
            return Err(NoveltyError::Empty);
        }
        Ok(NoveltyDetector {
            n,
            samples: reference.samples.clone(),
            spread: reference.spread,
            stop_threshold: reference.stop_threshold,
        })
    }

    /// Novelty of a view's factor scores (see the module docs).
    pub fn score(&self, scores: &[f32]) -> f32 {
        assert_eq!(scores.len(), self.n, "novelty input width");
        let mut best = f32::INFINITY;
        for sample in self.samples.chunks_exact(self.n) {
            let mut distance = 0f32;
            for (&a, &b) in scores.iter().zip(sample) {
                distance += (a - b) * (a - b);
                // Most samples are far: stop summing once this one lost.
                if distance >= best {
                    break;
                }
            }
            best = best.min(distance);
        }
        best.sqrt() / self.spread
    }

    /// The model's suggested emergency-stop level.
    pub fn stop_threshold(&self) -> f32 {
        self.stop_threshold
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Four training views at the corners of a square of side 2 around 0,
    /// in N = 2: spread = sqrt(2).
    fn square() -> Vec<f32> {
        vec![1.0, 1.0, 1.0, -1.0, -1.0, 1.0, -1.0, -1.0]
    }

    #[test]
    fn spread_and_distances_of_a_known_set() {
        let reference = build_reference(&square(), 2, 100, 0.5).unwrap();
        assert!((reference.spread - 2f32.sqrt()).abs() < 1e-6);
        let detector = NoveltyDetector::new(&reference, 2).unwrap();
        assert_eq!(detector.score(&[1.0, -1.0]), 0.0);
        // (3, 1) is 2 from (1, 1): novelty 2 / sqrt(2).
        assert!((detector.score(&[3.0, 1.0]) - 2f32.sqrt()).abs() < 1e-6);
        // The centre is sqrt(2) from every corner: novelty 1.
        assert!((detector.score(&[0.0, 0.0]) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn farther_views_are_more_novel() {
        let detector =
            NoveltyDetector::new(&build_reference(&square(), 2, 100, 0.5).unwrap(), 2).unwrap();
        let scores: Vec<f32> = (0..10)
            .map(|step| detector.score(&[1.0 + step as f32, 1.0]))
            .collect();
        assert!(
            scores.windows(2).all(|pair| pair[0] < pair[1]),
            "{scores:?}"
        );
    }

    #[test]
    fn subsampling_keeps_evenly_spaced_rows() {
        let scores: Vec<f32> = (0..100).map(|i| i as f32).collect(); // N = 1
        let reference = build_reference(&scores, 1, 10, 0.5).unwrap();
        assert_eq!(
            reference.samples,
            (0..10).map(|i| (i * 10) as f32).collect::<Vec<_>>()
        );
    }

    #[test]
    fn degenerate_inputs() {
        assert_eq!(build_reference(&[], 2, 10, 0.5), Err(NoveltyError::Empty));
        assert!(matches!(
            build_reference(&[1.0; 3], 2, 10, 0.5),
            Err(NoveltyError::Shape { .. })
        ));
        let same = build_reference(&[5.0; 6], 2, 10, 0.5).unwrap();
        let detector = NoveltyDetector::new(&same, 2).unwrap();
        assert_eq!(detector.score(&[5.0, 5.0]), 0.0);
        assert!(detector.score(&[5.0, 5.1]) > 1e6);
    }
}
