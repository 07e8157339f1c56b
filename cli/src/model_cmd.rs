//! `vtp model show` and `vtp model export`.

use crate::npz::Npz;
use anyhow::{Context, Result};
use std::path::Path;
use vtp_proto::{ContentHash, Model};

/// Reads and strictly decodes a model file.
pub fn load(path: &Path) -> Result<(Model, ContentHash, usize)> {
    let (model, hash, size, _) = read(path)?;
    Ok((model, hash, size))
}

/// [`load`], with the format version its header names (read once: a
/// model is tens of MB).
fn read(path: &Path) -> Result<(Model, ContentHash, usize, Option<u16>)> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let model = Model::decode(&bytes)
        .with_context(|| format!("{} is not a usable vtp model", path.display()))?;
    Ok((
        model,
        ContentHash::of(&bytes),
        bytes.len(),
        vtp_proto::format_of(&bytes),
    ))
}

/// A model named as a file or, when the text is NAME@VERSION and no such
/// file exists, as a version in the registry (fetched through `bus`, its
/// hash checked).
pub fn load_file_or_version(
    model: &str,
    bus: &crate::service_cmd::BusArgs,
) -> Result<(Model, ContentHash, usize)> {
    match registered_version(model) {
        Some(version) => {
            let bytes = crate::registry_cmd::fetch_artifact(&version, bus)?;
            let model = Model::decode(&bytes)
                .with_context(|| format!("{version} is not a usable vtp model"))?;
            Ok((model, ContentHash::of(&bytes), bytes.len()))
        }
        None => load(Path::new(model)),
    }
}

/// The registered version `model` names, when it is `NAME@VERSION` and no
/// file of that name exists (then it is a file).
pub fn registered_version(model: &str) -> Option<vtp_proto::registry::ModelVersion> {
    model.parse().ok().filter(|_| !Path::new(model).exists())
}

pub fn show(path: &Path, json: bool) -> Result<()> {
    let (model, hash, size, format) = read(path)?;
    let t = &model.training;
    let net = &model.network;
    if json {
        let summary = serde_json::json!({
            "path": path.display().to_string(),
            "hash": hash.to_string(),
            "bytes": size,
            "image": {"width": model.image.width, "height": model.image.height},
            "format": format,
            "preprocessing": model.preprocessing,
            "components": model.component_count(),
            "explained_variance_ratio": model.pca.eigenvalues.iter().sum::<f32>() / model.pca.total_variance.max(f32::MIN_POSITIVE),
            "network": [net.inputs, net.hidden, net.outputs],
            "calibration": model.calibration.as_ref().map(|c| serde_json::json!({
                "tolerance_mm": c.tolerance_mm,
                "noise_floor": c.noise_floor,
                "explicit": c.explicit,
                "settle_ticks": c.settle_ticks,
                "approach_directions": c.approach_directions,
                "curves": c.curves.iter().map(|curve| serde_json::json!({
                    "score_errors": curve.score_errors,
                    "position_errors_mm": curve.position_errors_mm,
                })).collect::<Vec<_>>(),
            })),
            "goal_residual": model.goal_residual.as_ref().map(|g| serde_json::json!({
                "floor": g.floor,
                "threshold": g.threshold,
            })),
            "score_threshold": model.termination.score_threshold,
            "position_threshold_mm": model.termination.position_threshold_mm,
            "goals_hand_mm": model.termination.goals.iter().map(|g| g.hand_mm).collect::<Vec<_>>(),
            "novelty_samples": model.novelty.sample_count,
            "novelty_stop_threshold": model.novelty.stop_threshold,
            "training": {
                "frames": t.frames,
                "training_images": t.training_images,
                "demonstrations": t.demonstrations,
                "lighting": t.lighting,
                "epochs": t.epochs,
                "final_residual": t.final_residual,
                "stop_reason": t.stop_reason,
                "pca_seconds": t.pca_seconds,
                "bpm_seconds": t.bpm_seconds,
                "trainer_version": t.trainer_version,
            },
        });
        println!("{summary}");
        return Ok(());
    }
    let explained: f32 = model.pca.eigenvalues.iter().sum();
    println!("model        {}", path.display());
    println!("hash         {hash} ({size} bytes)");
    let current = vtp_proto::model::MODEL_FORMAT_VERSION;
    match format {
        Some(format @ (1 | 2)) => println!(
            "format       {format}: no checksum of its own and no calibrated eq. 3 (ends at the first crossing); retrain for format {current}"
        ),
        Some(3) => println!(
            "format       3 (checksummed): no goal-residual check; retrain for format {current}"
        ),
        Some(4) => println!(
            "format       4 (checksummed): f32 components, twice the size of format {current} to send and store; retraining makes it smaller"
        ),
        Some(format) => println!("format       {format} (checksummed, half-float components)"),
        None => {}
    }
    println!(
        "image        {} grey, preprocessing: {}",
        model.image, model.preprocessing
    );
    println!(
        "PCA          N = {}, explaining {:.1} % of the training views' variance",
        model.component_count(),
        100.0 * explained / model.pca.total_variance.max(f32::MIN_POSITIVE)
    );
    println!(
        "network      {}-{}-{} (sigmoid hidden, linear output)",
        net.inputs, net.hidden, net.outputs
    );
    println!(
        "termination  T_S = {:.0}, T_P = {:.2} mm, {} goal(s) at {} mm",
        model.termination.score_threshold,
        model.termination.position_threshold_mm,
        model.termination.goals.len(),
        model
            .termination
            .goals
            .iter()
            .map(|g| format!("({:.1}, {:.1})", g.hand_mm[0], g.hand_mm[1]))
            .collect::<Vec<_>>()
            .join(", ")
    );
    match &model.calibration {
        Some(c) => println!(
            "             {} from {} demonstration(s) (tolerance {:.2} mm, noise floor {:.1}); playback ends {} ticks after the view's closest approach inside eq. 3",
            if c.explicit {
                "given explicitly; calibration data"
            } else {
                "read off the final approach"
            },
            c.curves.len(),
            c.tolerance_mm,
            c.noise_floor,
            c.settle_ticks
        ),
        None => println!(
            "             not calibrated (an older model): playback ends at eq. 3's first crossing"
        ),
    }
    match &model.goal_residual {
        Some(g) => println!(
            "             and only on a view the components explain as well as a goal's: residual under {:.2} gray levels (held goal views: {:.2})",
            g.threshold, g.floor
        ),
        None => println!(
            "             no goal-residual check (a model before format 4): a part at the goal but turned can end playback"
        ),
    }
    println!(
        "novelty      {} reference views, stop above {}",
        model.novelty.sample_count, model.novelty.stop_threshold
    );
    println!(
        "training     {} frames from {} demonstration(s), {} training images, lighting: {}",
        t.frames, t.demonstrations, t.training_images, t.lighting
    );
    println!(
        "             BPM {} epochs ({}), residual {:.3e}; PCA {:.2} s, BPM {:.2} s; vtp {}",
        t.epochs, t.stop_reason, t.final_residual, t.pca_seconds, t.bpm_seconds, t.trainer_version
    );
    Ok(())
}

pub fn export(path: &Path, out: &Path) -> Result<()> {
    let (model, hash, _) = load(path)?;
    let d = model.image.pixels();
    let n = model.component_count();
    let net = &model.network;
    let (inputs, hidden, outputs) = (
        net.inputs as usize,
        net.hidden as usize,
        net.outputs as usize,
    );
    let goals = &model.termination.goals;
    let goal_scores: Vec<f32> = goals
        .iter()
        .flat_map(|g| g.scores.iter().copied())
        .collect();
    let goal_hands: Vec<f32> = goals.iter().flat_map(|g| g.hand_mm).collect();
    let mut npz = Npz::create(out)?;
    npz.add(
        "image_shape",
        &[2],
        &[model.image.height, model.image.width],
    )?;
    npz.add("mean", &[d], &model.pca.mean)?;
    npz.add("components", &[n, d], &model.pca.components)?;
    npz.add("eigenvalues", &[n], &model.pca.eigenvalues)?;
    npz.add("hidden_weights", &[hidden, inputs], &net.hidden_weights)?;
    npz.add("hidden_bias", &[hidden], &net.hidden_bias)?;
    npz.add("output_weights", &[outputs, hidden], &net.output_weights)?;
    npz.add("output_bias", &[outputs], &net.output_bias)?;
    npz.add("input_mean", &[inputs], &net.input_mean)?;
    npz.add("input_scale", &[inputs], &net.input_scale)?;
    npz.add("output_mean", &[outputs], &net.output_mean)?;
    npz.add("output_scale", &[outputs], &net.output_scale)?;
    npz.add("goal_scores", &[goals.len(), n], &goal_scores)?;
    npz.add("goal_hand_mm", &[goals.len(), 2], &goal_hands)?;
    npz.add(
        "thresholds",
        &[2],
        &[
            model.termination.score_threshold,
            model.termination.position_threshold_mm,
        ],
    )?;
    npz.add(
        "novelty_samples",
        &[model.novelty.sample_count as usize, n],
        &model.novelty.samples,
    )?;
    npz.add("novelty_spread", &[1], &[model.novelty.spread])?;
    npz.finish()?;
    eprintln!("wrote {} (model {hash})", out.display());
    Ok(())
}
