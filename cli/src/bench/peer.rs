//! Running the Python peers (`vtp bench --peer DIR`: a directory holding
//! `pca_peer.py` and `bpm_peer.py`, not part of this repository) on the
//! benchmark's own data.

use anyhow::{Context, Result, bail};
use ndarray::{ArrayView2, ArrayView3};
use ndarray_npy::NpzWriter;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use vtp_proto::ImageSize;
use vtp_trainer::bpm::TrainingSet;

/// What the peers reported.
pub struct PeerResult {
    /// pca_peer.py's JSON (gram_pca_s, project_ms_median, ...).
    pca: Value,
    /// bpm_peer.py's runs: (batch size, seconds, epochs, loss), or why not.
    bpm: Result<Vec<(usize, f64, u64, f64)>, String>,
}

fn python(directory: &Path, script: &str, arguments: &[&str]) -> Result<String> {
    let path = directory.join(script);
    if !path.exists() {
        bail!("{} not found", path.display());
    }
    let output = Command::new("python3")
        .arg(&path)
        .args(arguments)
        // As the peers' docs ask: let OpenBLAS pick its own kernels.
        .env_remove("OPENBLAS_CORETYPE")
        .env_remove("OPENBLAS_L2_SIZE")
        .output()
        .context("cannot run python3")?;
    if !output.status.success() {
        bail!(
            "{script} failed: {}",
            String::from_utf8_lossy(&output.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    Ok(String::from_utf8_lossy(&output.stdout).into_owned())
}

pub fn run(
    directory: &Path,
    frames: &[u8],
    m: usize,
    image: ImageSize,
    standardised: &TrainingSet,
    sklearn: bool,
) -> Result<PeerResult> {
    let probe = Command::new("python3")
        .args(["-c", "import numpy"])
        .output();
    if !probe.is_ok_and(|output| output.status.success()) {
        bail!(
            "python3 with numpy is needed for the peers: pip install numpy scikit-learn threadpoolctl"
        );
    }
    let scratch = tempfile::tempdir().context("cannot create a temporary directory")?;
    let frames_path = scratch.path().join("frames.npy");
    let view = ArrayView3::from_shape((m, image.height as usize, image.width as usize), frames)?;
    ndarray_npy::write_npy(&frames_path, &view).context("cannot write frames.npy for the peer")?;
    let frames_arg = frames_path.to_string_lossy().into_owned();
    let mut arguments = vec!["--frames", frames_arg.as_str(), "--json"];
    if !sklearn {
        arguments.push("--no-sklearn");
    }
    let pca: Value = serde_json::from_str(python(directory, "pca_peer.py", &arguments)?.trim())
        .context("pca_peer.py printed no JSON")?;

    let xy_path = scratch.path().join("xy.npz");
    let bpm = (|| -> Result<Vec<(usize, f64, u64, f64)>> {
        let rows = standardised.len();
        let to_f64 = |values: &[f32]| values.iter().map(|&v| v as f64).collect::<Vec<f64>>();
        let inputs = to_f64(&standardised.inputs);
        let targets = to_f64(&standardised.targets);
        let mut npz = NpzWriter::new(std::fs::File::create(&xy_path)?);
        npz.add_array(
            "X",
            &ArrayView2::from_shape((rows, standardised.input_width), &inputs)?,
        )?;
        npz.add_array(
            "Y",
            &ArrayView2::from_shape((rows, standardised.target_width), &targets)?,
        )?;
        npz.finish()?;
        let text = python(
            directory,
            "bpm_peer.py",
            &["--xy", &xy_path.to_string_lossy()],
        )?;
        // "batch 817: 3.40 s, 3812 epochs, loss 1.23e-03"
        let runs: Vec<_> = text
            .lines()
            .filter_map(|line| {
                let rest = line.strip_prefix("batch ")?;
                let (batch, rest) = rest.split_once(": ")?;
                let mut parts = rest.split(", ");
                let seconds = parts.next()?.strip_suffix(" s")?.parse().ok()?;
                let epochs = parts.next()?.strip_suffix(" epochs")?.parse().ok()?;
                let loss = parts.next()?.strip_prefix("loss ")?.parse().ok()?;
                Some((batch.parse().ok()?, seconds, epochs, loss))
            })
            .collect();
        if runs.is_empty() {
            bail!("bpm_peer.py printed no timings: {text}");
        }
        Ok(runs)
    })()
    .map_err(|error| format!("{error:#}"));
    Ok(PeerResult { pca, bpm })
}

impl PeerResult {
    /// Peer time over vtp time for each figure both measure.
    pub fn ratios(&self, pca_s: f64, frame_ms: f64, bpm_s: f64) -> BTreeMap<String, Option<f64>> {
        let over = |peer: Option<f64>, ours: f64| peer.map(|p| p / ours);
        let mut ratios = BTreeMap::from([
            (
                "pca_speedup_vs_numpy_gram".to_owned(),
                over(self.pca["gram_pca_s"].as_f64(), pca_s),
            ),
            (
                "pca_speedup_vs_sklearn_randomized".to_owned(),
                over(self.pca["sklearn_randomized_s"].as_f64(), pca_s),
            ),
            (
                "step_speedup_vs_numpy_projection_only".to_owned(),
                over(self.pca["project_ms_median"].as_f64(), frame_ms),
            ),
        ]);
        if let Ok(runs) = &self.bpm {
            for &(batch, seconds, _, _) in runs {
                ratios.insert(
                    format!("bpm_speedup_vs_sklearn_batch_{batch}"),
                    Some(seconds / bpm_s),
                );
            }
        }
        ratios
    }

    pub fn to_json(&self) -> Value {
        let bpm = match &self.bpm {
            Ok(runs) => json!(
                runs.iter()
                    .map(|&(batch, seconds, epochs, loss)| json!({
                        "batch": batch,
                        "seconds": seconds,
                        "epochs": epochs,
                        // sklearn's loss is half the mean squared error.
                        "mse": 2.0 * loss,
                    }))
                    .collect::<Vec<_>>()
            ),
            Err(error) => json!({ "skipped": error }),
        };
        json!({ "pca": self.pca, "bpm": bpm })
    }
}
