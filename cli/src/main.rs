//! `vtp`: view-based teaching/playback for industrial manipulators.
//!
//! This binary only parses arguments and hands them to the libraries; each
//! subcommand lives in its own module.

mod bench;
mod model_cmd;
mod npz;
mod pca_cmd;
mod process;

use clap::{Parser, Subcommand};
use std::path::PathBuf;

/// View-based teaching/playback: teach a robot cell by demonstration, train
/// a PCA + neural-network policy, play it back from the camera at 30 Hz.
#[derive(Parser)]
#[command(name = "vtp", version, about, long_about = None, propagate_version = true)]
#[command(
    after_help = "Start with `vtp bench` to see the policy math at work on generated \
VGA teaching data, or `vtp <COMMAND> --help` for one command."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Principal component analysis of frames (the compression step of
    /// teaching).
    Pca {
        #[command(subcommand)]
        command: PcaCommand,
    },
    /// Measure PCA fit, per-frame playback compute and BPM training on
    /// generated teaching data (817 VGA frames), optionally beside the
    /// Python peers.
    Bench(bench::BenchArgs),
    /// Inspect and export model artifacts.
    Model {
        #[command(subcommand)]
        command: ModelCommand,
    },
}

#[derive(Subcommand)]
enum PcaCommand {
    /// Fit principal components to frames from a .npy file and write them
    /// as .npz (mean, components, eigenvalues, scores; all float32).
    ///
    /// Prints one JSON line with frames, pixels, components, fit_seconds
    /// and peak_rss_bytes.
    Fit {
        /// uint8 array of shape (M, H, W) or (M, D): M frames.
        #[arg(long, value_name = "FRAMES.npy")]
        frames: PathBuf,
        /// Number of principal components N (the paper: 50).
        #[arg(long, value_name = "N", default_value_t = 50)]
        components: usize,
        /// Output .npz: mean (D,), components (N, D), eigenvalues (N,),
        /// scores (M, N).
        #[arg(long, value_name = "PCA.npz")]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum ModelCommand {
    /// Print what a model file holds: image size, N, network, goals,
    /// training metadata and its content hash.
    Show {
        /// A model artifact (.vtpm), e.g. from `vtp bench --save-model`.
        model: PathBuf,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Write a model's arrays to .npz for numpy users.
    Export {
        /// A model artifact (.vtpm).
        model: PathBuf,
        /// Output .npz.
        #[arg(long, value_name = "OUT.npz")]
        npz: PathBuf,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Pca {
            command:
                PcaCommand::Fit {
                    frames,
                    components,
                    out,
                },
        } => pca_cmd::fit(&frames, components, &out),
        Command::Bench(args) => bench::run(&args),
        Command::Model { command } => match command {
            ModelCommand::Show { model, json } => model_cmd::show(&model, json),
            ModelCommand::Export { model, npz } => model_cmd::export(&model, &npz),
        },
    }
}
