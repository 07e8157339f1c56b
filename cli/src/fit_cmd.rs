//! `vtp fit`: a model from spooled episodes, at the cell, with the library
//! code the trainer service runs.

use crate::progress::Bars;
use anyhow::{Context, Result, bail};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use vtp_edge::spool::EpisodeReader;
use vtp_proto::{ContentHash, LightingMeasure};
use vtp_trainer::fit::{Demonstration, FitConfig, fit_model};

/// Lighting measure as the command line names it.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum Lighting {
    /// Frames as captured.
    None,
    /// Gray-level normalization (eq. 5), in teaching and playback.
    Normalize,
    /// Gray-level diversification (eq. 6) with --gammas.
    Diversify,
}

pub struct FitArgs<'a> {
    pub episodes: &'a [PathBuf],
    pub out: &'a Path,
    pub lighting: Lighting,
    pub gammas: &'a [f32],
    pub components: usize,
    /// Explicit T_S (else calibrated).
    pub score_threshold: Option<f32>,
    /// Explicit T_P, mm (else the calibration's tolerance).
    pub position_threshold_mm: Option<f32>,
}

pub fn fit(args: &FitArgs<'_>) -> Result<()> {
    if args.episodes.is_empty() {
        bail!("give at least one episode directory (SPOOL/CELL/EPISODE)");
    }
    // One demonstration given twice would count twice in the fit.
    let mut seen = std::collections::HashMap::new();
    for path in args.episodes {
        let same = std::fs::canonicalize(path).unwrap_or_else(|_| path.clone());
        if let Some(first) = seen.insert(same, path) {
            bail!(
                "episode {} is given twice (also as {}): each demonstration counts once; leave one out",
                path.display(),
                first.display()
            );
        }
    }
    let mut loaded = Vec::new();
    let mut image = None;
    for path in args.episodes {
        let reader = EpisodeReader::open_complete(path)
            .with_context(|| format!("cannot fit from episode {}", path.display()))?;
        match image {
            None => image = Some(reader.start.image),
            Some(size) if size != reader.start.image => bail!(
                "episode {} has {} frames, the others {size}",
                path.display(),
                reader.start.image
            ),
            Some(_) => {}
        }
        loaded.push(reader.all_steps()?);
    }
    let image = image.expect("at least one episode");
    let demonstrations: Vec<Demonstration<'_>> = loaded
        .iter()
        .map(|steps| Demonstration::from_steps(steps))
        .collect();
    let lighting = match args.lighting {
        Lighting::None => LightingMeasure::None,
        Lighting::Normalize => LightingMeasure::Normalize,
        Lighting::Diversify => LightingMeasure::Diversify {
            gammas: args.gammas.to_vec(),
        },
    };
    let config = FitConfig {
        components: args.components,
        score_threshold: args.score_threshold,
        position_threshold_mm: args.position_threshold_mm,
        lighting,
        ..FitConfig::default()
    };
    let bar = Bars::new(false).bar("fitting", config.bpm.max_epochs as u64);
    bar.set_message("principal components");
    let outcome = fit_model(image, &demonstrations, &config, &mut |report| {
        bar.set_position(report.epoch as u64);
        bar.set_message(format!(
            "training the network, epoch {}, residual {:.2e}",
            report.epoch, report.residual
        ));
        ControlFlow::Continue(())
    })
    .context("fitting failed")?;
    bar.finish_with_message(format!(
        "{} epochs ({})",
        outcome.model.training.epochs, outcome.model.training.stop_reason
    ));
    let bytes = outcome.model.encode();
    vtp_files::write_atomically(args.out, &bytes, vtp_files::Access::Shared)?;
    let training = &outcome.model.training;
    println!(
        "wrote {} ({} bytes, hash {})",
        args.out.display(),
        bytes.len(),
        ContentHash::of(&bytes)
    );
    println!(
        "{} frames from {} episodes, {} training images; PCA {:.2} s (Gram {:.2} s, eigen {:.2} s, back-projection {:.2} s), BPM {} epochs ({}) {:.2} s, residual {:.2e}",
        training.frames,
        training.demonstrations,
        training.training_images,
        training.pca_seconds,
        outcome.pca_timings.gram_s,
        outcome.pca_timings.eigen_s,
        outcome.pca_timings.backproject_s,
        training.epochs,
        training.stop_reason,
        training.bpm_seconds,
        training.final_residual
    );
    Ok(())
}
