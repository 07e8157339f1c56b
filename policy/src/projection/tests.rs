use super::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_basis(seed: u64, image: ImageSize, n: usize) -> PcaBasis {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let d = image.pixels();
    let scale = 1.0 / (d as f32).sqrt();
    PcaBasis {
        component_count: n as u32,
        mean: (0..d).map(|_| rng.random_range(40.0..200.0)).collect(),
        components: (0..n * d)
            .map(|_| rng.random_range(-2.0..2.0) * scale)
            .collect(),
        eigenvalues: vec![1.0; n],
        total_variance: n as f32,
    }
}

fn random_frame(seed: u64, d: usize) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..d).map(|_| rng.random()).collect()
}

fn reference_scores(basis: &PcaBasis, frame: &[u8]) -> Vec<f64> {
    let d = frame.len();
    (0..basis.component_count as usize)
        .map(|k| {
            basis.components[k * d..(k + 1) * d]
                .iter()
                .zip(frame.iter().zip(&basis.mean))
                .map(|(&c, (&x, &m))| c as f64 * (x as f64 - m as f64))
                .sum()
        })
        .collect()
}

#[test]
fn f32_projection_matches_f64_reference() {
    for (width, height, n) in [(7, 3, 2), (64, 2, 9), (320, 240, 17)] {
        let image = ImageSize { width, height };
        let basis = random_basis(width as u64, image, n);
        let projector = Projector::new(&basis, image, ComponentPrecision::F32).unwrap();
        let frame = random_frame(3, image.pixels());
        let mut scores = vec![0.0; n];
        projector.project(&frame, &mut scores).unwrap();
        for (got, want) in scores.iter().zip(reference_scores(&basis, &frame)) {
            assert!(
                (*got as f64 - want).abs() <= 1e-4 * want.abs().max(1.0),
                "{got} vs {want}"
            );
        }
    }
}

#[test]
fn int8_projection_stays_within_its_bound() {
    for (width, height, n) in [(5, 5, 3), (100, 7, 8), (320, 240, 50)] {
        let image = ImageSize { width, height };
        let basis = random_basis(n as u64, image, n);
        let projector = Projector::new(&basis, image, ComponentPrecision::Int8).unwrap();
        for seed in 0..3 {
            let frame = random_frame(seed, image.pixels());
            let mut scores = vec![0.0; n];
            projector.project(&frame, &mut scores).unwrap();
            let bound = projector.error_bound(&frame);
            let worst = scores
                .iter()
                .zip(reference_scores(&basis, &frame))
                .map(|(&got, want)| (got as f64 - want).abs())
                .fold(0.0, f64::max);
            assert!(bound > 0.0);
            assert!(worst <= bound, "error {worst} above bound {bound}");
            // The bound is a worst case; over many pixels random
            // quantization errors cancel.
            assert!(
                image.pixels() < 10_000 || worst < bound / 10.0,
                "error {worst} unexpectedly near bound {bound}"
            );
        }
    }
}

#[test]
fn the_fast_int8_kernel_vnni_or_avx2_agrees_exactly_with_the_portable_one() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for rows in 1..=GROUP_ROWS {
        // Longer than SPILL_CHUNKS, with extreme values, to exercise the spill.
        let chunks = SPILL_CHUNKS + 37;
        let pixels: Vec<u8> = (0..chunks * CHUNK)
            .map(|i| if i % 3 == 0 { 255 } else { rng.random() })
            .collect();
        let block: Vec<i8> = (0..chunks * CHUNK * rows)
            .map(|i| {
                if i % 5 == 0 {
                    127
                } else {
                    rng.random_range(-127..=127)
                }
            })
            .collect();
        let mut fast = vec![0i64; rows];
        let mut portable = vec![0i64; rows];
        int8_group(rows, &pixels, &block, &mut fast);
        int8_group_portable(rows, &pixels, &block, &mut portable);
        assert_eq!(fast, portable, "{rows} rows");
    }
}

#[test]
fn parallel_split_equals_single_pass() {
    let image = ImageSize {
        width: 640,
        height: 480,
    };
    let basis = random_basis(5, image, 10);
    for precision in [ComponentPrecision::F32, ComponentPrecision::Int8] {
        let projector = Projector::new(&basis, image, precision).unwrap();
        let frame = random_frame(8, image.pixels());
        let mut split = vec![0.0; 10];
        projector.project(&frame, &mut split).unwrap();
        let mut whole = projector.partial();
        projector.accumulate(0, &frame, &mut whole);
        let mut single = vec![0.0; 10];
        projector.finish(&[&whole], &mut single);
        for (a, b) in split.iter().zip(&single) {
            assert!(
                (a - b).abs() <= 1e-3 * b.abs().max(1.0),
                "{precision:?}: {a} vs {b}"
            );
        }
    }
}

#[test]
fn wrong_sizes_are_typed_errors() {
    let image = ImageSize {
        width: 8,
        height: 8,
    };
    let basis = random_basis(1, image, 2);
    let projector = Projector::new(&basis, image, ComponentPrecision::Int8).unwrap();
    let mut scores = vec![0.0; 2];
    let error = projector.project(&[0; 63], &mut scores).unwrap_err();
    assert_eq!(
        error,
        ProjectionError::WrongFrameSize {
            found: 63,
            expected: 64,
            image
        }
    );
    assert!(error.to_string().contains("8x8"));
    let other = ImageSize {
        width: 9,
        height: 8,
    };
    assert!(matches!(
        Projector::new(&basis, other, ComponentPrecision::F32),
        Err(ProjectionError::BasisMismatch { .. })
    ));
}

#[test]
fn quantization_rounds_like_round() {
    let cases = [
        0.0f32,
        0.49999997,
        0.5,
        0.50000006,
        1.5,
        2.5,
        -0.5,
        -0.49999997,
        -1.5,
        -2.4999998,
        126.5,
        -126.50001,
        127.0,
        3.1e-8,
        -7.75,
    ];
    for x in cases {
        assert_eq!(round_half_away(x), x.round() as i32, "{x}");
    }
    // A sweep over the range quantization uses.
    let mut x = -128.0f32;
    while x <= 128.0 {
        assert_eq!(round_half_away(x), x.round() as i32, "{x}");
        x += 0.003_906_25 * 1.37;
    }
}

#[test]
fn quantization_gives_the_same_bits_with_and_without_avx2() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let pixels = 3 * CHUNK + 17;
    // Values on and beside the half-way points of the quantization steps
    // too (the largest is 127 steps of 1).
    let row: Vec<f32> = (0..pixels)
        .map(|i| match i % 4 {
            0 => (i % 255) as f32 / 2.0 - 63.5,
            1 => 127.0,
            _ => rng.random_range(-127.0..127.0),
        })
        .collect();
    let mean: Vec<f32> = (0..pixels).map(|_| rng.random_range(0.0..255.0)).collect();
    let padded = pixels.div_ceil(CHUNK) * CHUNK;
    let (mut dispatched, mut baseline) = (vec![0i8; padded * 2], vec![0i8; padded * 2]);
    let fast = quantize_row(&row, &mean, 1, 2, &mut dispatched);
    let portable = quantize_row_body(&row, &mean, 1, 2, &mut baseline);
    assert_eq!(fast.0.to_bits(), portable.0.to_bits());
    assert_eq!(fast.1.to_bits(), portable.1.to_bits());
    assert_eq!(dispatched, baseline);
}

#[test]
fn the_quantized_rows_gram_is_the_same_on_avx2_and_portably() {
    if !cpu::has_avx2_fma() {
        eprintln!("SKIPPED: no AVX2 on this CPU; the portable kernel is the one in use");
        return;
    }
    // 13 components: three whole blocks of four and a rest; an image whose
    // chunk count leaves a partial last tile on each thread.
    let image = ImageSize {
        width: 160,
        height: 123,
    };
    for n in [1, 4, 13] {
        let basis = random_basis(29, image, n);
        let projector = Projector::new(&basis, image, ComponentPrecision::Int8).unwrap();
        let vector = projector.quantized_gram_with(true).unwrap();
        let portable = projector.quantized_gram_with(false).unwrap();
        assert_eq!(vector, portable, "{n} components");
        assert!(vector[0] > 0.0, "a row's own product is positive");
    }
}
