use super::kernel::BatchScratch;
use super::*;
use rand::Rng;
use vtp_policy::mlp::{Mlp, sigmoid};

fn quiet(_: &EpochReport) -> ControlFlow<()> {
    ControlFlow::Continue(())
}

/// y = (sin(pi x1 / 2) cos(pi x2 / 2), x1 x2) on [-1, 1]^2.
fn smooth(x: [f32; 2]) -> [f32; 2] {
    use std::f32::consts::FRAC_PI_2;
    [
        (FRAC_PI_2 * x[0]).sin() * (FRAC_PI_2 * x[1]).cos(),
        x[0] * x[1],
    ]
}

fn grid(points: usize, offset: f32) -> TrainingSet {
    let mut inputs = Vec::new();
    let mut targets = Vec::new();
    for a in 0..points {
        for b in 0..points {
            let x = [
                -1.0 + 2.0 * (a as f32 + offset) / (points - 1) as f32,
                -1.0 + 2.0 * (b as f32 + offset) / (points - 1) as f32,
            ];
            inputs.extend_from_slice(&x);
            targets.extend_from_slice(&smooth(x));
        }
    }
    TrainingSet {
        input_width: 2,
        target_width: 2,
        inputs,
        targets,
        shared_scale_columns: 0,
    }
}

#[test]
fn gradient_matches_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut weights = Weights::initial(3, 4, 2, &mut rng);
    weights
        .hidden_bias
        .iter_mut()
        .for_each(|b| *b = rng.random_range(-0.5..0.5));
    weights.output_bias = vec![0.3, -0.2];
    let inputs: Vec<f32> = (0..15).map(|_| rng.random_range(-1.0..1.0)).collect();
    let targets: Vec<f32> = (0..10).map(|_| rng.random_range(-1.0..1.0)).collect();
    let set = TrainingSet {
        input_width: 3,
        target_width: 2,
        inputs,
        targets,
        shared_scale_columns: 0,
    };
    // E = 1/2 sum |f(x) - y|^2 over the set, in f64 via f32 passes.
    let loss = |w: &Weights| mean_squared_error(w, &set) as f64 * (set.len() * 2) as f64 / 2.0;
    let samples: Vec<usize> = (0..set.len()).collect();
    let mut packed_gradient = Packed::zeros(3, 4, 2);
    // Two samples side by side: 5 samples and 3 input rows leave a
    // remainder of each (the bits test below compares with one at a time).
    kernel::batch::<2, 4>(
        &Packed::from_weights(&weights),
        &set,
        &samples,
        &mut BatchScratch::default(),
        Some(&mut packed_gradient),
    );
    let mut gradient = packed_gradient.to_weights();
    let analytic: Vec<f32> = gradient
        .slices_mut()
        .into_iter()
        .flat_map(|v| v.clone())
        .collect();
    let mut index = 0;
    for part in 0..4 {
        let length = weights.clone().slices_mut()[part].len();
        for element in 0..length {
            let h = 1e-2f32;
            let mut plus = weights.clone();
            plus.slices_mut()[part][element] += h;
            let mut minus = weights.clone();
            minus.slices_mut()[part][element] -= h;
            let numeric = (loss(&plus) - loss(&minus)) / (2.0 * h as f64);
            let exact = analytic[index] as f64;
            assert!(
                (numeric - exact).abs() < 2e-3 + 2e-2 * exact.abs(),
                "part {part} element {element}: numeric {numeric} vs analytic {exact}"
            );
            index += 1;
        }
    }
    assert_eq!(index, analytic.len());
}

#[test]
fn learns_a_smooth_function() {
    let set = grid(21, 0.0);
    let params = BpmParams {
        hidden: 20,
        learning_rate: 0.05,
        batch_size: 16,
        max_epochs: 3000,
        relative_tolerance: 0.002,
        patience: 50,
        ..BpmParams::default()
    };
    let outcome = train(&set, &params, &mut quiet).unwrap();
    let mlp = Mlp::new(&outcome.network).unwrap();
    // Held-out points between the training grid's.
    let test = grid(20, 0.5);
    let mut squared = 0f64;
    for sample in 0..test.len() {
        let mut out = [0f32; 2];
        mlp.forward(&test.inputs[sample * 2..sample * 2 + 2], &mut out);
        for o in 0..2 {
            squared += ((out[o] - test.targets[sample * 2 + o]) as f64).powi(2);
        }
    }
    let rms = (squared / (test.len() * 2) as f64).sqrt();
    // Targets span [-1, 1]: a 3 % RMS error means the function is learned.
    assert!(
        rms < 0.03,
        "held-out RMS error {rms} after {} epochs",
        outcome.epochs
    );
    assert_eq!(outcome.residual_history.len() as u32, outcome.epochs);
}

#[test]
fn momentum_speeds_up_descent() {
    let set = grid(15, 0.0);
    let run = |learning_rate, momentum| {
        let params = BpmParams {
            hidden: 20,
            learning_rate,
            momentum,
            batch_size: 32,
            max_epochs: 150,
            relative_tolerance: 0.0,
            patience: 1000,
            ..BpmParams::default()
        };
        train(&set, &params, &mut quiet).unwrap().final_residual
    };
    let plain = run(0.01, 0.0);
    let with_momentum = run(0.01, 0.9);
    let plain_tenfold_step = run(0.1, 0.0);
    // Momentum 0.9 lengthens the effective step tenfold: a much lower
    // residual than without it, and about what plain descent reaches with
    // a tenfold learning rate.
    assert!(
        with_momentum < 0.75 * plain,
        "momentum 0.9: {with_momentum}, momentum 0: {plain}"
    );
    let ratio = with_momentum / plain_tenfold_step;
    assert!(
        (0.5..2.0).contains(&ratio),
        "momentum 0.9 at lr 0.01: {with_momentum}; plain at lr 0.1: {plain_tenfold_step}"
    );
}

#[test]
fn deterministic_under_a_seed_and_cancellable() {
    let set = grid(9, 0.0);
    let params = BpmParams {
        hidden: 8,
        max_epochs: 20,
        ..BpmParams::default()
    };
    let a = train(&set, &params, &mut quiet).unwrap();
    let b = train(&set, &params, &mut quiet).unwrap();
    assert_eq!(a.network, b.network);
    let c = train(
        &set,
        &BpmParams {
            seed: 2,
            ..params.clone()
        },
        &mut quiet,
    )
    .unwrap();
    assert_ne!(a.network, c.network);
    let mut seen = 0;
    let cancelled = train(&set, &params, &mut |report| {
        seen = report.epoch;
        if report.epoch == 3 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })
    .unwrap();
    assert_eq!(
        (cancelled.epochs, seen, cancelled.stop_reason),
        (3, 3, StopReason::Cancelled)
    );
}

#[test]
fn time_budget_and_epoch_limit_stop_training() {
    let set = grid(9, 0.0);
    let quick = |params: BpmParams| train(&set, &params, &mut quiet).unwrap();
    let budget = quick(BpmParams {
        time_budget_s: 1e-9,
        hidden: 8,
        ..BpmParams::default()
    });
    assert_eq!(
        (budget.epochs, budget.stop_reason),
        (1, StopReason::TimeBudget)
    );
    let limit = quick(BpmParams {
        max_epochs: 7,
        relative_tolerance: 0.0,
        hidden: 8,
        ..BpmParams::default()
    });
    assert_eq!(
        (limit.epochs, limit.stop_reason),
        (7, StopReason::EpochLimit)
    );
}

#[test]
fn bad_input_is_refused() {
    let set = grid(3, 0.0);
    let params = BpmParams::default();
    let empty = TrainingSet {
        input_width: 2,
        target_width: 2,
        inputs: vec![],
        targets: vec![],
        shared_scale_columns: 0,
    };
    assert_eq!(
        train(&empty, &params, &mut quiet).unwrap_err(),
        BpmError::Empty
    );
    let mut short = set.clone();
    short.targets.truncate(4);
    assert!(matches!(
        train(&short, &params, &mut quiet),
        Err(BpmError::Shape(_))
    ));
    let mut nan = set.clone();
    nan.inputs[0] = f32::NAN;
    assert!(matches!(
        train(&nan, &params, &mut quiet),
        Err(BpmError::Shape(_))
    ));
    for bad in [
        BpmParams {
            momentum: 1.0,
            ..params.clone()
        },
        BpmParams {
            learning_rate: 0.0,
            ..params.clone()
        },
        BpmParams {
            batch_size: 0,
            ..params.clone()
        },
    ] {
        assert!(matches!(
            train(&set, &bad, &mut quiet),
            Err(BpmError::Params(_))
        ));
    }
    let diverging = BpmParams {
        learning_rate: 1e6,
        max_epochs: 50,
        ..params
    };
    assert!(matches!(
        train(&set, &diverging, &mut quiet),
        Err(BpmError::Diverged { .. })
    ));
}

#[test]
fn shared_columns_get_one_pooled_deviation() {
    // Columns 0 and 1 shared (deviations 1 and 3: pooled variance 5),
    // column 2 its own (deviation 2).
    let set = TrainingSet {
        input_width: 3,
        target_width: 1,
        inputs: vec![1.0, 3.0, 2.0, -1.0, -3.0, -2.0],
        targets: vec![0.0, 1.0],
        shared_scale_columns: 2,
    };
    let standardised = standardise_set(&set);
    let pooled = 1.0 / 5f32.sqrt();
    assert!((standardised.input_scale[0] - pooled).abs() < 1e-6);
    assert!((standardised.input_scale[1] - pooled).abs() < 1e-6);
    assert!((standardised.input_scale[2] - 0.5).abs() < 1e-6);
    assert_eq!(standardised.input_mean, vec![0.0, 0.0, 0.0]);
    // Without sharing, each column its own.
    let own = standardise_set(&TrainingSet {
        shared_scale_columns: 0,
        ..set
    });
    assert!((own.input_scale[0] - 1.0).abs() < 1e-6);
    assert!((own.input_scale[1] - 1.0 / 3.0).abs() < 1e-6);
}

/// `set` with every input row `x` replaced by `B x + d`.
fn transformed(set: &TrainingSet, b: [[f32; 2]; 2], d: [f32; 2]) -> TrainingSet {
    let mut moved = set.clone();
    for row in moved.inputs.chunks_exact_mut(2) {
        let x = [row[0], row[1]];
        for k in 0..2 {
            row[k] = b[k][0] * x[0] + b[k][1] * x[1] + d[k];
        }
    }
    moved
}

#[test]
fn a_carried_over_network_computes_the_same_function_in_the_new_inputs() {
    let params = BpmParams {
        hidden: 8,
        max_epochs: 40,
        ..BpmParams::default()
    };
    let earlier_set = grid(9, 0.0);
    let earlier = train(&earlier_set, &params, &mut quiet).unwrap().network;
    // The new set: more samples (other scaling of inputs and targets), in
    // inputs rotated, stretched and moved: x_new = B x + d, so
    // x = A x_new + c with A = B^-1, c = -A d.
    let (b, d) = ([[0.0, 2.0], [-0.5, 0.0]], [3.0, -1.0]);
    let a = [[0.0, -2.0], [0.5, 0.0]];
    let c = [
        -(a[0][0] * d[0] + a[0][1] * d[1]),
        -(a[1][0] * d[0] + a[1][1] * d[1]),
    ];
    let mut bigger = grid(9, 0.0);
    let extra = grid(5, 0.3);
    bigger.inputs.extend(extra.inputs.iter().map(|v| v * 1.5));
    bigger
        .targets
        .extend(extra.targets.iter().map(|v| v * 3.0 + 1.0));
    let new_set = transformed(&bigger, b, d);
    let standardised = standardise_set(&new_set);
    let map = [a[0][0], a[0][1], a[1][0], a[1][1]];
    let warm = WarmStart {
        network: &earlier,
        input_map: &map,
        input_offset: &c,
    };
    let weights = carried_over(
        &warm,
        8,
        2,
        (&standardised.input_mean, &standardised.input_scale),
        (&standardised.target_mean, &standardised.target_scale),
    )
    .unwrap();
    let carried = to_network(
        &weights,
        standardised.input_mean.clone(),
        standardised.input_scale.clone(),
        standardised.target_mean.clone(),
        standardised.target_scale.iter().map(|s| 1.0 / s).collect(),
    );
    let (before, after) = (Mlp::new(&earlier).unwrap(), Mlp::new(&carried).unwrap());
    for (old_input, new_input) in bigger
        .inputs
        .chunks_exact(2)
        .zip(new_set.inputs.chunks_exact(2))
    {
        let (mut expected, mut found) = ([0f32; 2], [0f32; 2]);
        before.forward(old_input, &mut expected);
        after.forward(new_input, &mut found);
        for k in 0..2 {
            assert!(
                (expected[k] - found[k]).abs() < 1e-4 * (1.0 + expected[k].abs()),
                "{old_input:?}: {expected:?} before, {found:?} carried over"
            );
        }
    }
    // A shape that does not fit is refused, not guessed at, and training
    // starts from random weights instead: the same as without a start.
    let short = WarmStart {
        input_map: &map[..3],
        ..warm
    };
    let error = carried_over(
        &short,
        8,
        2,
        (&standardised.input_mean, &standardised.input_scale),
        (&standardised.target_mean, &standardised.target_scale),
    )
    .unwrap_err();
    assert!(error.to_string().contains("input map"), "{error}");
    let refused = train_from(&new_set, &params, Some(short), &mut quiet).unwrap();
    let fresh = train(&new_set, &params, &mut quiet).unwrap();
    assert!(!refused.warm_started && !fresh.warm_started);
    assert_eq!(refused.network, fresh.network);
}

#[test]
fn a_warm_start_from_the_solution_needs_far_fewer_epochs() {
    let params = BpmParams {
        hidden: 8,
        ..BpmParams::default()
    };
    let set = grid(9, 0.0);
    let cold = train(&set, &params, &mut quiet).unwrap();
    let identity = [1.0, 0.0, 0.0, 1.0];
    let warm = WarmStart {
        network: &cold.network,
        input_map: &identity,
        input_offset: &[0.0, 0.0],
    };
    let again = train_from(&set, &params, Some(warm), &mut quiet).unwrap();
    assert!(again.warm_started);
    assert_eq!(again.stop_reason, StopReason::Converged);
    assert!(
        again.epochs < cold.epochs / 4,
        "{} epochs warm, {} cold",
        again.epochs,
        cold.epochs
    );
    assert!(
        again.final_residual <= cold.final_residual * 1.05,
        "residual {} warm, {} cold",
        again.final_residual,
        cold.final_residual
    );
}

/// How [`few_epochs`] runs its epochs.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Path {
    /// The portable code, one thread.
    Portable,
    /// The portable code, two samples side by side in blocks of 3 lane
    /// groups.
    PortablePairs,
    /// AVX2's kernel where the CPU has it (whatever wider one it has too).
    Avx2,
    /// The widest vector unit, one thread.
    Vector,
    /// The vector unit, each batch's second half offered to a helper.
    TwoThreads,
}

/// A descent of a few epochs on a 52-input problem like the paper's.
fn few_epochs(hidden: usize, path: Path) -> (Packed, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let inputs: Vec<f32> = (0..200 * 52).map(|_| rng.random_range(-2.0..2.0)).collect();
    let targets: Vec<f32> = inputs
        .chunks_exact(52)
        .flat_map(|row| {
            [
                (row[0] * row[1]).tanh(),
                row[2..6].iter().sum::<f32>() / 4.0,
            ]
        })
        .collect();
    let set = TrainingSet {
        input_width: 52,
        target_width: 2,
        inputs,
        targets,
        shared_scale_columns: 0,
    };
    let params = BpmParams {
        hidden: hidden as u32,
        ..BpmParams::default()
    };
    let mut descent = Descent::new(
        &Weights::initial(52, hidden, 2, &mut rng),
        path == Path::TwoThreads,
    );
    let mut order: Vec<usize> = (0..set.len()).collect();
    let mut total = 0.0;
    for _ in 0..3 {
        order.shuffle(&mut rng);
        total = match path {
            Path::Portable => descent.epoch_body::<1, 8>(&set, &order, &params, false),
            Path::PortablePairs => descent.epoch_body::<2, 3>(&set, &order, &params, false),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the caller checked for AVX2 and FMA.
            Path::Avx2 => unsafe { descent.epoch_avx2(&set, &order, &params, false) },
            #[cfg(not(target_arch = "x86_64"))]
            Path::Avx2 => unreachable!("AVX2 is x86-64's"),
            Path::Vector => descent.epoch_vector(&set, &order, &params, false),
            Path::TwoThreads => descent.epoch_vector(&set, &order, &params, true),
        };
    }
    (descent.weights, total)
}

#[test]
fn the_vector_and_two_thread_paths_give_the_portable_paths_bits() {
    // 50 hidden units pad to 7 lane groups, 8 fill one, 70 take a whole
    // block of 8 and a partial one.
    for hidden in [8, 50, 70] {
        let (portable, portable_error) = few_epochs(hidden, Path::Portable);
        let mut paths = vec![Path::PortablePairs, Path::Vector, Path::TwoThreads];
        if vtp_policy::cpu::has_avx2_fma() {
            paths.push(Path::Avx2);
        }
        for path in paths {
            let (other, other_error) = few_epochs(hidden, path);
            assert_eq!(
                other_error.to_bits(),
                portable_error.to_bits(),
                "{hidden} hidden units, {path:?}"
            );
            assert_eq!(other, portable, "{hidden} hidden units, {path:?}");
        }
        let padding = &portable.hidden_bias.as_flattened()[hidden..];
        assert!(padding.iter().all(|&b| b == 0.0), "padding stays zero");
        let weights = portable.to_weights();
        assert_eq!(Packed::from_weights(&weights), portable);
    }
}

#[test]
fn the_lane_sigmoid_is_libms_to_a_few_units_in_the_last_place() {
    let mut worst = 0f32;
    let mut z = -100.0f32;
    while z < 100.0 {
        let mut lanes: kernel::Lane = std::array::from_fn(|lane| z + lane as f32 * 1e-3);
        let expected = lanes.map(sigmoid);
        kernel::sigmoid_lanes(&mut lanes);
        for (found, expected) in lanes.iter().zip(expected) {
            // Relative to the value, and absolute near 0 where f32's steps
            // are finer than anything BPM can resolve.
            let error = (found - expected).abs() / expected.max(1e-30);
            let allowed = if expected < 1e-30 {
                f32::INFINITY
            } else {
                4.0 * f32::EPSILON
            };
            assert!(error <= allowed, "sigmoid({z}): {found} against {expected}");
            worst = worst.max(error);
        }
        z += 0.0137;
    }
    assert!(worst > 0.0, "the comparison ran");
    let mut special = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        0.0,
        -0.0,
        1e30,
        -1e30,
        89.0,
    ];
    kernel::sigmoid_lanes(&mut special);
    assert!(
        special[0].is_nan(),
        "NaN passes through, so divergence is seen"
    );
    assert_eq!(
        [special[1], special[3], special[4], special[5]],
        [1.0, 0.5, 0.5, 1.0]
    );
    // e^x is held at f32's normal range: 0 to within 1e-37.
    assert!((0.0..1e-37).contains(&special[2]) && (0.0..1e-37).contains(&special[6]));
}

#[test]
fn an_epochs_copy_holds_the_rows_in_the_shuffled_order() {
    let set = TrainingSet {
        input_width: 2,
        target_width: 1,
        inputs: vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5],
        targets: vec![10.0, 11.0, 12.0],
        shared_scale_columns: 0,
    };
    let mut copy = set.clone();
    gather(&set, &[2, 0, 1], &mut copy);
    assert_eq!(copy.inputs, vec![2.0, 2.5, 0.0, 0.5, 1.0, 1.5]);
    assert_eq!(copy.targets, vec![12.0, 10.0, 11.0]);
}
