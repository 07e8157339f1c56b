//! Times BPM's epochs alone on a problem of the benchmark's shape (7353
//! samples of 52 inputs and 2 targets, 50 hidden units, batch 32): a
//! profiling aid for the kernel, not a benchmark to quote (`vtp bench`
//! is). `EPOCHS` (default 100) fixed epochs, best of `RUNS` (default 5),
//! `SAMPLES` (default 7353; a 12-demonstration retrain has about 20000).

use rand::{Rng, SeedableRng};
use std::ops::ControlFlow;
use vtp_proto::BpmParams;
use vtp_trainer::bpm::{TrainingSet, train};

fn main() {
    let number = |name: &str, default: u32| {
        std::env::var(name)
            .ok()
            .and_then(|value| value.parse().ok())
            .unwrap_or(default)
    };
    let (epochs, runs) = (number("EPOCHS", 100), number("RUNS", 5));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let samples = number("SAMPLES", 7353) as usize;
    let inputs: Vec<f32> = (0..samples * 52)
        .map(|_| rng.random_range(-2.0..2.0))
        .collect();
    let targets: Vec<f32> = inputs
        .chunks_exact(52)
        .flat_map(|row| {
            [
                (row[0] * 0.3 + row[1] * 0.2).tanh(),
                (row[2] - row[3]) * 0.1,
            ]
        })
        .collect();
    let set = TrainingSet {
        input_width: 52,
        target_width: 2,
        inputs,
        targets,
        shared_scale_columns: 50,
    };
    let params = BpmParams {
        max_epochs: epochs,
        relative_tolerance: 0.0,
        patience: u32::MAX,
        ..BpmParams::default()
    };
    let mut best = f64::INFINITY;
    let mut residual = 0.0;
    for _ in 0..runs {
        let outcome = train(&set, &params, &mut |_| ControlFlow::Continue(())).expect("trains");
        best = best.min(outcome.seconds);
        residual = outcome.final_residual;
    }
    println!(
        "{epochs} epochs of {samples} samples: best {:.3} s, {:.3} ms per epoch, {:.0} ns per sample, residual {residual:.6e}",
        best,
        best * 1e3 / epochs as f64,
        best * 1e9 / (epochs as f64 * samples as f64)
    );
}
