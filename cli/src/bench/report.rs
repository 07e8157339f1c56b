//! What `vtp bench` measured, as one typed report: printed as tables or
//! serialised as the `--json` object.

use serde::Serialize;
use std::collections::BTreeMap;

/// The machine the figures were measured on.
#[derive(Serialize)]
pub struct Machine {
    /// The SIMD kernels the CPU offered (`vtp_policy::cpu::describe`).
    pub cpu_kernels: String,
    pub threads: usize,
    /// The reduced run of the tests (small frames, few steps).
    pub quick: bool,
}

/// The generated teaching data everything was measured on.
#[derive(Serialize)]
pub struct Data {
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    /// Frames of each demonstration.
    pub demonstrations: Vec<usize>,
    pub generator: &'static str,
    pub seed: u64,
    pub render_seconds: f64,
}

/// `Policy::step` times of one component storage, ms.
#[derive(Serialize)]
pub struct StepTiming {
    pub median_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub steps: usize,
    /// Steps on which eq. 3 held on the scores and the hand, so the goal
    /// residual was measured too (the slow ones, if any are).
    pub residual_steps: usize,
    /// Their median, ms (NaN when there were none).
    pub residual_median_ms: f64,
    /// Whether the policy kept two cores for its steps after timing both
    /// ways on its first steps (`None`: still timing).
    pub two_cores: Option<bool>,
}

impl StepTiming {
    /// How the steps ran, for the table.
    fn cores(&self) -> &'static str {
        match self.two_cores {
            Some(true) => "2 cores",
            Some(false) => "1 core",
            None => "cores untimed",
        }
    }
}

/// Both storages' step times.
#[derive(Serialize)]
pub struct Playback {
    /// Back to back: the headline figures.
    pub int8: StepTiming,
    /// Each step after 1/30 s of idle, as the loop calls it.
    pub int8_paced: StepTiming,
    pub f32: StepTiming,
}

/// Largest effect of int8 component storage over all frames.
#[derive(Serialize)]
pub struct Int8Error {
    /// On the factor scores, measured ...
    pub max_score_error: f64,
    /// ... and as `Projector::error_bound` proves it.
    pub max_score_error_bound: f64,
    /// The scores' own size, for scale.
    pub score_rms: f64,
    /// Against eq. 3's T_S: how much of the threshold int8 can move.
    pub max_score_error_over_t_s: f64,
    /// On the commanded movement.
    pub max_movement_difference_mm: f64,
}

/// Per-frame cost of the simulated cell.
#[derive(Serialize)]
pub struct SimTiming {
    pub frames: usize,
    pub render_ms_median: f64,
    pub render_ms_p99: f64,
    pub physics_ms_median: f64,
    pub physics_ms_p99: f64,
    pub physics_substeps: u32,
}

/// The BPM settings the model was fitted with.
#[derive(Serialize)]
pub struct BpmSettings {
    pub hidden: u32,
    pub learning_rate: f32,
    pub momentum: f32,
    pub batch_size: u32,
    pub relative_tolerance: f32,
    pub patience: u32,
}

/// The real-time edge loop on the simulated cell (`--loop-seconds`).
#[derive(Serialize)]
pub struct LoopTiming {
    pub seconds: f64,
    /// The model's step ran each tick (not for a model of another frame
    /// size, as in `--quick`).
    pub with_policy_step: bool,
    /// The MXT cycle thread ran at real-time priority (`SCHED_FIFO`; it
    /// needs root or `CAP_SYS_NICE`).
    pub cycle_thread_real_time: bool,
    pub ticks: u64,
    pub loop_period_error_ms_p99: f64,
    pub loop_period_error_ms_max: f64,
    pub loop_compute_ms_median: f64,
    pub loop_compute_ms_p99: f64,
    pub controller_cycles: u64,
    pub missed_controller_cycles: u64,
    pub max_cycle_lateness_ms: f64,
    pub lost_replies: u64,
    pub estop_latency_ms_median: f64,
    pub estop_latency_ms_max: f64,
    pub controller_cycle_ms: f64,
}

/// Everything `vtp bench` measured.
#[derive(Serialize)]
pub struct BenchReport {
    pub machine: Machine,
    pub data: Data,
    pub pca_fit_seconds: f64,
    pub pca_fit_seconds_runs: Vec<f64>,
    pub pca_gram_seconds: f64,
    pub pca_eigen_seconds: f64,
    pub pca_backproject_seconds: f64,
    pub pca_peak_rss_bytes: u64,
    /// What the peak covers: the PCA fits only where the kernel let the
    /// peak be reset, else the whole process.
    pub pca_peak_rss_covers: &'static str,
    pub components: usize,
    /// The int8 step's median and p99 (the headline figures).
    pub frame_compute_ms_median: f64,
    pub frame_compute_ms_p99: f64,
    pub frame_compute_path: &'static str,
    pub playback: Playback,
    pub int8_error: Int8Error,
    pub bpm_seconds: f64,
    pub bpm_seconds_runs: Vec<f64>,
    pub bpm_final_residual: f32,
    pub bpm_epochs: u32,
    pub bpm_stop_reason: String,
    pub sim_render_ms_median: f64,
    pub sim_render_ms_p99: f64,
    pub sim_physics_ms_median: f64,
    pub simulator: SimTiming,
    pub bpm_params: BpmSettings,
    /// The Python peers' own figures, as they printed them, or why they
    /// were skipped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peer: Option<serde_json::Value>,
    /// Peer time over vtp time, by figure (none where a peer did not
    /// measure it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ratios: Option<BTreeMap<String, Option<f64>>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub edge_loop: Option<LoopTiming>,
    /// Each target in words, and whether it was met.
    pub targets: BTreeMap<String, bool>,
}

impl BenchReport {
    /// The report as tables on the terminal.
    pub fn print(&self) {
        let data = &self.data;
        println!(
            "vtp bench: {} frames {}x{} ({} kernels), {} threads",
            data.frames, data.width, data.height, self.machine.cpu_kernels, self.machine.threads
        );
        println!();
        println!("{:<44} {:>12} {:>12}", "figure", "vtp", "target");
        println!(
            "{:<44} {:>10.3} s {:>10} s",
            format!("PCA fit, N = {}", self.components),
            self.pca_fit_seconds,
            format!("<= {:.2}", super::PCA_TARGET_S)
        );
        println!(
            "{:<44} {:>10.3} s",
            "  of which Gram / eigen / back-projection", self.pca_gram_seconds
        );
        println!(
            "{:<44} {:>10.3} s / {:.3} s",
            "", self.pca_eigen_seconds, self.pca_backproject_seconds
        );
        println!(
            "{:<44} {:>9.0} MB {:>9} MB",
            "PCA peak RSS (frames included)",
            self.pca_peak_rss_bytes as f64 / 1e6,
            format!("<= {:.0}", super::PCA_PEAK_TARGET_BYTES as f64 / 1e6)
        );
        println!(
            "{:<44} {:>9.3} ms {:>9} ms",
            format!(
                "playback step, median (int8, {})",
                self.playback.int8.cores()
            ),
            self.frame_compute_ms_median,
            format!("<= {:.1}", super::FRAME_MEDIAN_TARGET_MS)
        );
        println!(
            "{:<44} {:>9.3} ms {:>9} ms",
            "playback step, p99 (int8)",
            self.frame_compute_ms_p99,
            format!("<= {:.1}", super::FRAME_P99_TARGET_MS)
        );
        let paced = &self.playback.int8_paced;
        println!(
            "{:<44} {:>9.3} ms",
            format!("  paced at 30 Hz, median / p99 ({})", paced.cores()),
            paced.median_ms
        );
        println!("{:<44} {:>9.3} ms", "", paced.p99_ms);
        println!(
            "{:<44} {:>9.3} ms",
            "playback step, median / p99 (f32)", self.playback.f32.median_ms
        );
        println!("{:<44} {:>9.3} ms", "", self.playback.f32.p99_ms);
        let int8 = &self.playback.int8;
        if int8.residual_steps > 0 {
            println!(
                "{:<44} {:>9.3} ms",
                format!(
                    "  steps that measured the goal residual ({} of {})",
                    int8.residual_steps, int8.steps
                ),
                int8.residual_median_ms
            );
        } else {
            println!(
                "  no step measured the goal residual (eq. 3 held on none, or the model has none)"
            );
        }
        println!(
            "{:<44} {:>10.3} s {:>10} s",
            format!("BPM, {} epochs ({})", self.bpm_epochs, self.bpm_stop_reason),
            self.bpm_seconds,
            format!("<= {:.1}", super::BPM_TARGET_S)
        );
        println!(
            "{:<44} {:>12.2e}",
            "BPM final residual (standardised MSE)", self.bpm_final_residual
        );
        println!(
            "{:<44} {:>9.3} ms {:>9} ms",
            "sim camera frame, median (1 thread)",
            self.sim_render_ms_median,
            format!("<= {:.1}", super::RENDER_TARGET_MS)
        );
        println!(
            "{:<44} {:>9.3} ms",
            "sim physics step (1/30 s), median", self.sim_physics_ms_median
        );
        if let Some(timing) = &self.edge_loop {
            println!(
                "{:<44} {:>9.3} ms {:>9} ms",
                format!(
                    "edge loop period error p99 ({:.0} s real time)",
                    timing.seconds
                ),
                timing.loop_period_error_ms_p99,
                "<= 1.0"
            );
            println!(
                "{:<44} {:>12} {:>12}",
                "missed controller cycles", timing.missed_controller_cycles, "0"
            );
            println!(
                "{:<44} {:>12}",
                "  MXT cycle thread at real-time priority",
                if timing.cycle_thread_real_time {
                    "yes"
                } else {
                    "no"
                }
            );
            println!(
                "{:<44} {:>9.3} ms {:>8} {:.1} ms",
                "worst controller cycle lateness",
                timing.max_cycle_lateness_ms,
                "<",
                timing.controller_cycle_ms / 2.0
            );
            println!(
                "{:<44} {:>9.3} ms {:>9.1} ms",
                "e-stop latency, worst of 20",
                timing.estop_latency_ms_max,
                timing.controller_cycle_ms
            );
        }
        let error = &self.int8_error;
        println!();
        println!(
            "int8 components: max factor-score error {:.3} (bound {:.1}; {:.1} % of T_S; score RMS {:.0}), max movement change {:.2e} mm",
            error.max_score_error,
            error.max_score_error_bound,
            error.max_score_error_over_t_s * 100.0,
            error.score_rms,
            error.max_movement_difference_mm,
        );
        if let Some(ratios) = &self.ratios {
            println!();
            println!("beside the Python peers, same machine, same run (peer time / vtp time):");
            for (name, value) in ratios {
                match value {
                    Some(ratio) => println!("  {name:<42} {ratio:>8.1}x"),
                    None => println!("  {name:<42} {:>8}", "n/a"),
                }
            }
            if let Some(peer) = &self.peer {
                for line in peer_lines(peer) {
                    println!("  {line}");
                }
            }
        } else if let Some(skipped) = self
            .peer
            .as_ref()
            .and_then(|peer| peer.get("skipped"))
            .and_then(serde_json::Value::as_str)
        {
            println!();
            println!("peers skipped: {skipped}");
        }
        println!();
        for (name, met) in &self.targets {
            println!("  [{}] {name}", if *met { "met" } else { "MISSED" });
        }
    }
}

/// The peers' own figures, in words (the JSON has them all).
fn peer_lines(peer: &serde_json::Value) -> Vec<String> {
    let number = |value: &serde_json::Value, key: &str| value.get(key).and_then(|v| v.as_f64());
    let mut lines = Vec::new();
    if let Some(pca) = peer.get("pca") {
        if let Some(seconds) = number(pca, "gram_pca_s") {
            lines.push(format!("numpy Gram PCA: {seconds:.3} s"));
        }
        if let Some(seconds) = number(pca, "sklearn_randomized_s") {
            lines.push(format!("scikit-learn randomized PCA: {seconds:.3} s"));
        }
        if let Some(ms) = number(pca, "project_ms_median") {
            lines.push(format!("numpy projection of a frame, median: {ms:.3} ms"));
        }
    }
    for run in peer
        .get("bpm")
        .and_then(|bpm| bpm.as_array())
        .into_iter()
        .flatten()
    {
        if let (Some(batch), Some(epochs), Some(seconds)) = (
            number(run, "batch"),
            number(run, "epochs"),
            number(run, "seconds"),
        ) {
            let mse = number(run, "mse").map_or(String::new(), |mse| format!(", MSE {mse:.2e}"));
            lines.push(format!(
                "scikit-learn BPM, batch {batch:.0}: {epochs:.0} epochs in {seconds:.2} s{mse}"
            ));
        }
    }
    lines
}
