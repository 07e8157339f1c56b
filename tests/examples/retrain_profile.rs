//! Where a retrain's fit goes, without the fleet around it: fits spooled
//! episodes 1..K-1, then 1..K as the trainer would after one more
//! demonstration (the Gram blocks kept from the first fit, BPM started from
//! its model), and prints each fit's parts.
//!
//! ```sh
//! cargo run --release -p vtp-tests --example retrain_profile -- SPOOL/CELL/*
//! ```
//!
//! (`vtp bench retrain` keeps its spool in `DATA/spool-cell-1/cell-1`.)

use std::ops::ControlFlow;
use std::path::Path;
use std::sync::{Arc, Mutex};
use vtp_edge::spool::EpisodeReader;
use vtp_trainer::fit::{Demonstration, FitConfig, FitOutcome, KeptGram, Reuse, fit_model_reusing};
use vtp_trainer::gram_cache::GramCache;

fn main() {
    if let Err(error) = run() {
        eprintln!("retrain_profile: {error}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let paths: Vec<String> = std::env::args().skip(1).collect();
    if paths.len() < 2 {
        return Err("give at least two complete episode directories (SPOOL/CELL/EPISODE)".into());
    }
    let mut image = None;
    let mut steps = Vec::new();
    for path in &paths {
        let reader = EpisodeReader::open_complete(Path::new(path))?;
        image.get_or_insert(reader.start.image);
        steps.push(reader.all_steps()?);
    }
    let image = image.expect("at least two episodes");
    let demonstrations: Vec<Demonstration<'_>> =
        steps.iter().map(|s| Demonstration::from_steps(s)).collect();
    let identities: Vec<Option<Arc<str>>> = paths
        .iter()
        .map(|path| Some(Arc::from(path.as_str())))
        .collect();
    let cache = Mutex::new(GramCache::new());
    let config = FitConfig::default();
    let mut earlier: Option<FitOutcome> = None;
    for count in [paths.len() - 1, paths.len()] {
        let started = std::time::Instant::now();
        let reuse = Reuse {
            gram: Some(KeptGram {
                cache: &cache,
                identities: &identities[..count],
            }),
            warm_start: earlier.as_ref().map(|outcome| &outcome.model),
        };
        let outcome =
            fit_model_reusing(image, &demonstrations[..count], &config, reuse, &mut |_| {
                ControlFlow::Continue(())
            })?;
        let pca = outcome.pca_timings;
        let gram = outcome.gram_reuse;
        println!(
            "{count} episodes, {} frames: {:.2} s in all; PCA {:.2} s (Gram {:.2} s with {:.0} % of its products kept, eigen {:.2} s, back-projection {:.2} s); BPM {:.2} s, {} epochs from {}, residual {:.3e}",
            outcome.model.training.frames,
            started.elapsed().as_secs_f64(),
            pca.total_s,
            pca.gram_s,
            100.0 * gram.reused_products as f64
                / (gram.reused_products + gram.computed_products).max(1) as f64,
            pca.eigen_s,
            pca.backproject_s,
            outcome.bpm.seconds,
            outcome.bpm.epochs,
            if outcome.warm_started {
                "the first fit's network"
            } else {
                "random weights"
            },
            outcome.bpm.final_residual
        );
        earlier = Some(outcome);
    }
    Ok(())
}
