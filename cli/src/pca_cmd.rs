//! `vtp pca fit`.

use crate::npz::Npz;
use crate::process;
use anyhow::{Context, Result, bail};
use ndarray::ArrayViewD;
use ndarray_npy::{ViewNpyError, ViewNpyExt};
use std::path::Path;
use std::time::Instant;

pub fn fit(frames_path: &Path, components: usize, out: &Path) -> Result<()> {
    // The whole file, then a view of it: its size is checked against the
    // shape in its header before anything of that size exists, so a header
    // claiming (1e11, 640, 480) is refused instead of allocated.
    let bytes = std::fs::read(frames_path)
        .with_context(|| format!("cannot read {}", frames_path.display()))?;
    let frames = match ArrayViewD::<u8>::view_npy(&bytes) {
        Ok(frames) => frames,
        Err(ViewNpyError::MissingBytes(missing)) => bail!(
            "{}: its header claims {missing} bytes more than the file's {} bytes hold: the file is cut short or its header is wrong",
            frames_path.display(),
            bytes.len()
        ),
        Err(ViewNpyError::LengthOverflow) => bail!(
            "{}: the shape in its header has more elements than any file can hold: its header is wrong",
            frames_path.display()
        ),
        Err(error) => {
            return Err(error).with_context(|| {
                format!(
                    "cannot read {} as a uint8 .npy array of shape (M, H, W) or (M, D)",
                    frames_path.display()
                )
            });
        }
    };
    let shape = frames.shape().to_vec();
    if !(2..=3).contains(&shape.len()) {
        bail!(
            "{} has shape {shape:?}; expected (M, H, W) or (M, D)",
            frames_path.display()
        );
    }
    let frames = frames.as_standard_layout();
    let data = frames.as_slice().context("frames are not contiguous")?;
    let pixels: usize = shape[1..].iter().product();
    let rows: Vec<&[u8]> = if pixels == 0 {
        Vec::new()
    } else {
        data.chunks_exact(pixels).collect()
    };

    let started = Instant::now();
    let fit = vtp_trainer::pca::fit(&rows, components)
        .with_context(|| format!("cannot fit PCA to {}", frames_path.display()))?;
    let fit_seconds = started.elapsed().as_secs_f64();

    let (m, n) = (fit.frames, fit.components_count);
    let mut npz = Npz::create(out)?;
    npz.add("mean", &[pixels], &fit.mean)?;
    npz.add("components", &[n, pixels], &fit.components)?;
    npz.add("eigenvalues", &[n], &fit.eigenvalues)?;
    npz.add("scores", &[m, n], &fit.scores)?;
    npz.finish()?;

    let summary = serde_json::json!({
        "frames": m,
        "pixels": pixels,
        "components": n,
        "fit_seconds": fit_seconds,
        "gram_seconds": fit.timings.gram_s,
        "eigen_seconds": fit.timings.eigen_s,
        "backproject_seconds": fit.timings.backproject_s,
        "explained_variance_ratio": fit.eigenvalues.iter().map(|&v| v as f64).sum::<f64>() / fit.total_variance,
        "peak_rss_bytes": process::peak_rss_bytes(),
        "out": out.display().to_string(),
    });
    println!("{summary}");
    Ok(())
}
