//! Our PCA against the numpy peer (`pca_peer.py`, found in
//! `VTP_PEER_DIR`) on the same frames: same mean, same components and
//! factor scores up to sign.
//!
//! The peer is not part of the repository and numpy is not needed by the
//! rest of the suite, so the comparison runs only where both are present;
//! where they are not, `build.rs` marks it ignored, and cargo's summary
//! says `1 ignored` with the reason instead of a pass that compared
//! nothing. `VTP_REQUIRE_PEER=1` (for CI) runs it regardless: it then
//! fails saying what is missing.

use ndarray::{Array2, Array3, ArrayD};
use std::process::Command;
use vtp_proto::ImageSize;
use vtp_trainer::synthetic;

#[test]
#[cfg_attr(
    not(vtp_peer),
    ignore = "skipped: no python3 with numpy or no pca_peer.py in VTP_PEER_DIR when this test was built (VTP_REQUIRE_PEER=1 runs it)"
)]
fn factor_scores_match_the_numpy_peer_up_to_sign() {
    let peer = vtp_tests::peer_dir()
        .expect("pca_peer.py not found: set VTP_PEER_DIR to the directory holding it");
    assert!(
        vtp_tests::python_has("numpy"),
        "python3 with numpy not available (pip install numpy)"
    );
    let image = ImageSize {
        width: 160,
        height: 120,
    };
    let demos = synthetic::demonstrations(image, &synthetic::paper_plans(), 4);
    let frames: Vec<&[u8]> = demos
        .iter()
        .flat_map(|d| d.frames.iter().map(Vec::as_slice))
        .collect();
    let (m, d, n) = (frames.len(), image.pixels(), 12);
    let fit = vtp_trainer::pca::fit(&frames, n).unwrap();

    let directory = tempfile::tempdir().unwrap();
    let frames_path = directory.path().join("frames.npy");
    let scores_path = directory.path().join("peer.npz");
    let stacked = Array3::from_shape_vec((m, 120, 160), frames.concat()).unwrap();
    ndarray_npy::write_npy(&frames_path, &stacked).unwrap();
    let output = Command::new("python3")
        .arg(peer.join("pca_peer.py"))
        .args(["--frames", frames_path.to_str().unwrap()])
        .args(["--components", &n.to_string(), "--no-sklearn", "--json"])
        .args(["--scores-out", scores_path.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );

    let mut npz = ndarray_npy::NpzReader::new(std::fs::File::open(&scores_path).unwrap()).unwrap();
    let mean: ArrayD<f32> = npz.by_name("mean").unwrap();
    let components: Array2<f32> = npz.by_name("components").unwrap();
    let scores: Array2<f32> = npz.by_name("scores").unwrap();
    for (ours, theirs) in fit.mean.iter().zip(mean.iter()) {
        assert!((ours - theirs).abs() < 1e-3, "mean {ours} vs {theirs}");
    }
    for k in 0..n {
        let ours_scores: Vec<f64> = (0..m).map(|i| fit.scores[i * n + k] as f64).collect();
        let theirs_scores: Vec<f64> = (0..m).map(|i| scores[(i, k)] as f64).collect();
        let dot: f64 = ours_scores
            .iter()
            .zip(&theirs_scores)
            .map(|(a, b)| a * b)
            .sum();
        let sign = dot.signum();
        let scale = ours_scores.iter().map(|s| s * s).sum::<f64>().sqrt() / (m as f64).sqrt();
        let worst = ours_scores
            .iter()
            .zip(&theirs_scores)
            .map(|(a, b)| (a - sign * b).abs())
            .fold(0.0, f64::max);
        // Within 0.5 % of the component's RMS score (f32 peer arithmetic).
        assert!(
            worst < 5e-3 * scale,
            "component {k}: max score difference {worst}, RMS {scale}"
        );
        let component_dot: f64 = (0..d)
            .map(|p| fit.components[k * d + p] as f64 * components[(k, p)] as f64)
            .sum();
        assert!(
            (component_dot.abs() - 1.0).abs() < 1e-3,
            "component {k}: |<ours, peer>| = {component_dot}"
        );
    }
}
