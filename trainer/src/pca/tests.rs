use super::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Frames = 128 + sum over 3 planted orthonormal directions (amplitudes
/// ~40, 25, 12 gray levels per unit-normalized pattern) + noise of +-1.
fn planted(m: usize, d: usize) -> (Vec<Vec<u8>>, Vec<Vec<f64>>) {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // Three orthonormal patterns by Gram-Schmidt of random vectors.
    let mut basis: Vec<Vec<f64>> = Vec::new();
    for _ in 0..3 {
        let mut v: Vec<f64> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
        for b in &basis {
            let dot: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
            v.iter_mut().zip(b).for_each(|(x, y)| *x -= dot * y);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x /= norm);
        basis.push(v);
    }
    let amplitudes = [40.0, 25.0, 12.0];
    let frames = (0..m)
        .map(|_| {
            let coefficients: Vec<f64> = amplitudes
                .iter()
                .map(|a| a * (d as f64).sqrt() * rng.random_range(-1.0..1.0) / 3.0)
                .collect();
            (0..d)
                .map(|p| {
                    let signal: f64 = (0..3).map(|k| coefficients[k] * basis[k][p]).sum();
                    (128.0 + signal + rng.random_range(-1.0..1.0))
                        .round()
                        .clamp(0.0, 255.0) as u8
                })
                .collect()
        })
        .collect();
    (frames, basis)
}

fn as_rows(frames: &[Vec<u8>]) -> Vec<&[u8]> {
    frames.iter().map(Vec::as_slice).collect()
}

#[test]
fn recovers_a_planted_subspace() {
    let (frames, basis) = planted(80, 3000);
    let fit = fit(&as_rows(&frames), 3).unwrap();
    let d = fit.pixels;
    for (k, planted) in basis.iter().enumerate() {
        // Length of the planted direction's projection onto the fitted span.
        let projected: f64 = (0..3)
            .map(|j| {
                let row = &fit.components[j * d..(j + 1) * d];
                let dot: f64 = row.iter().zip(planted).map(|(&a, b)| a as f64 * b).sum();
                dot * dot
            })
            .sum::<f64>()
            .sqrt();
        assert!(projected > 0.999, "planted direction {k}: {projected}");
    }
    assert!(fit.eigenvalues[0] > fit.eigenvalues[1] && fit.eigenvalues[1] > fit.eigenvalues[2]);
}

#[test]
fn components_are_orthonormal_and_scores_are_projections() {
    let (frames, _) = planted(60, 2500);
    let n = 10;
    let fit = fit(&as_rows(&frames), n).unwrap();
    let d = fit.pixels;
    let row = |k: usize| &fit.components[k * d..(k + 1) * d];
    for a in 0..n {
        for b in 0..n {
            let dot: f64 = row(a)
                .iter()
                .zip(row(b))
                .map(|(&x, &y)| x as f64 * y as f64)
                .sum();
            let expected = if a == b { 1.0 } else { 0.0 };
            assert!((dot - expected).abs() < 1e-4, "<c{a}, c{b}> = {dot}");
        }
    }
    for (i, frame) in frames.iter().enumerate() {
        for k in 0..n {
            let projected: f64 = row(k)
                .iter()
                .zip(frame.iter().zip(&fit.mean))
                .map(|(&c, (&x, &m))| c as f64 * (x as f64 - m as f64))
                .sum();
            let score = fit.scores[i * n + k] as f64;
            assert!(
                (projected - score).abs() < 1e-2 + 1e-4 * score.abs(),
                "{projected} vs {score}"
            );
        }
    }
}

#[test]
fn reconstruction_error_equals_discarded_variance() {
    let (frames, _) = planted(50, 2000);
    let n = 5;
    let fit = fit(&as_rows(&frames), n).unwrap();
    let d = fit.pixels;
    let mut residual = 0f64;
    for (i, frame) in frames.iter().enumerate() {
        for p in 0..d {
            let reconstructed: f64 = (0..n)
                .map(|k| fit.scores[i * n + k] as f64 * fit.components[k * d + p] as f64)
                .sum();
            let centred = frame[p] as f64 - fit.mean[p] as f64;
            residual += (centred - reconstructed).powi(2);
        }
    }
    let kept: f64 = fit.eigenvalues.iter().map(|&v| v as f64).sum();
    let discarded = (fit.total_variance - kept) * (fit.frames - 1) as f64;
    assert!(
        (residual - discarded).abs() < 1e-3 * discarded,
        "residual {residual} vs discarded {discarded}"
    );
}

#[test]
fn deterministic_with_sign_convention() {
    let (frames, _) = planted(40, 1000);
    let a = fit(&as_rows(&frames), 4).unwrap();
    let b = fit(&as_rows(&frames), 4).unwrap();
    assert_eq!(a.components, b.components);
    assert_eq!(a.scores, b.scores);
    for k in 0..4 {
        let column: Vec<f32> = (0..a.frames).map(|i| a.scores[i * 4 + k]).collect();
        let largest = column
            .iter()
            .cloned()
            .fold(0f32, |best, v| if v.abs() > best.abs() { v } else { best });
        assert!(largest > 0.0, "component {k}");
    }
}

#[test]
fn bad_input_gives_typed_errors() {
    let frame = vec![1u8; 10];
    let other = vec![2u8; 11];
    assert_eq!(fit(&[], 1).unwrap_err(), PcaError::Empty);
    assert_eq!(
        fit(&[&frame, &frame], 0).unwrap_err(),
        PcaError::NoComponents
    );
    assert_eq!(
        fit(&[&[][..], &[][..]], 1).unwrap_err(),
        PcaError::EmptyFrames
    );
    assert_eq!(
        fit(&[&frame, &frame, &other], 1).unwrap_err(),
        PcaError::FrameSize {
            index: 2,
            expected: 10,
            found: 11
        }
    );
    let error = fit(&[&frame, &frame], 2).unwrap_err();
    assert_eq!(
        error,
        PcaError::TooFewFrames {
            frames: 2,
            components: 2
        }
    );
    assert!(
        error.to_string().contains("at most 1 principal components"),
        "{error}"
    );
    assert!(matches!(
        fit(&[&frame, &frame, &frame, &frame], 2).unwrap_err(),
        PcaError::RankDeficient { rank: 0, .. }
    ));
}

#[test]
fn subspace_iteration_finds_the_full_decompositions_strongest_pairs() {
    // Enough frames for the subspace path; 3 planted directions over
    // noise, and 8 components asked (5 of them in the noise).
    let (frames, _) = planted(SUBSPACE_MIN_FRAMES + 100, 700);
    let rows = as_rows(&frames);
    let centred = centre_gram(&crate::gram::gram_u8(&rows), rows.len());
    let n = 8;
    let (values, vectors) = strongest_by_subspace(&centred, n).expect("converges");
    let (exact_values, exact_vectors) = strongest_by_full_decomposition(&centred, n).unwrap();
    for k in 0..n {
        let relative = (values[k] - exact_values[k]).abs() / exact_values[0];
        assert!(
            relative < 1e-7,
            "eigenvalue {k}: {} vs {}",
            values[k],
            exact_values[k]
        );
    }
    // What the components explain is what the full decomposition's explain.
    let (found, exact) = (values.iter().sum::<f64>(), exact_values.iter().sum::<f64>());
    assert!((exact - found) / exact < 1e-8, "{found} vs {exact}");
    // The planted directions stand well apart: the same vectors (up to
    // sign); all vectors are orthonormal.
    for k in 0..3 {
        let dot: f64 = (0..rows.len())
            .map(|i| vectors[(i, k)] * exact_vectors[(i, k)])
            .sum();
        assert!(dot.abs() > 1.0 - 1e-9, "vector {k}: |dot| {}", dot.abs());
    }
    for a in 0..n {
        for b in 0..n {
            let dot: f64 = (0..rows.len())
                .map(|i| vectors[(i, a)] * vectors[(i, b)])
                .sum();
            let expected = if a == b { 1.0 } else { 0.0 };
            assert!((dot - expected).abs() < 1e-9, "({a}, {b}): {dot}");
        }
    }
    // Below the threshold the full decomposition is used.
    let few = as_rows(&frames[..SUBSPACE_MIN_FRAMES - 1]);
    let small = centre_gram(&crate::gram::gram_u8(&few), few.len());
    assert!(strongest_by_subspace(&small, n).is_none());
}
