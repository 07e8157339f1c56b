//! `vtp`: view-based teaching/playback for industrial manipulators.
//!
//! This binary only parses arguments and hands them to the libraries; each
//! subcommand lives in its own module.

mod bench;
mod cell_args;
mod dashboard_cmd;
mod demo;
mod demos_cmd;
mod doctor_cmd;
mod eval_cmd;
mod fit_cmd;
mod fleet_wait;
mod improve;
mod model_cmd;
mod npz;
mod pca_cmd;
mod pki_cmd;
mod play_cmd;
mod process;
mod progress;
mod registry_cmd;
mod robot_cmd;
mod service_cmd;
mod sim_cmd;
mod teach_cmd;
mod train_cmd;
mod when;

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
    /// The whole loop on simulated cells: teach two demonstrations, stream
    /// them to the trainer, train over Zenoh, play back from the paper's
    /// starts and lamps, print the paper's tables beside ours and write an
    /// HTML report.
    Demo(demo::DemoArgs),
    /// The corrections loop on simulated cells, unattended, through the
    /// fleet's services: two demonstrations with the hand at home, then
    /// per round a random start, a playback, and on a stop a takeover by
    /// the scripted operator that the trainer retrains on by itself; each
    /// new version goes to cell-1 as a canary (released to cell-2 by its
    /// successful playbacks) and is scored from held-out starts. Prints the
    /// learning curve.
    Improve(improve::ImproveArgs),
    /// Principal component analysis of frames (the compression step of
    /// teaching).
    Pca {
        #[command(subcommand)]
        command: PcaCommand,
    },
    /// Measure PCA fit, per-frame playback compute and BPM training on
    /// generated teaching data (817 VGA frames), optionally beside the
    /// Python peers; `vtp bench ingest` measures demonstration streaming.
    Bench(bench::BenchCommand),
    /// Record a demonstration into the cell's spool: camera frames,
    /// commanded movements and robot poses at 30 Hz.
    ///
    /// On the simulated cell (--sim: the scripted operator as the teleop
    /// device, the RV-1A driver over UDP to the controller simulator, the
    /// simulated camera), or on a real cell with --camera and --controller,
    /// driven from the keyboard (arrows/WASD, Space starts and ends the
    /// episode, Esc is the emergency stop) or, with --gamepad, a gamepad
    /// (left stick; A or Start starts and ends the episode; B or Select is
    /// the emergency stop).
    Teach {
        #[command(flatten)]
        place: cell_args::CellArgs,
        /// The task taught (the trainer fits a model per task).
        #[arg(long, default_value = "push")]
        task: String,
        /// Spool directory.
        #[arg(long, default_value = "vtp-data/spool")]
        spool: PathBuf,
        /// Who teaches (kept with the episode).
        #[arg(long = "as", default_value = "operator")]
        operator: String,
        /// Where the scripted operator pushes the block, X,Y (mm).
        #[arg(long, default_value_t = vtp_edge::scenario::goal_argument(false), allow_hyphen_values = true)]
        goal: String,
        /// Seed of the operator's jitter, the camera noise and the cell's
        /// variation.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// On a real cell, teach with the first connected gamepad instead
        /// of the keyboard.
        #[arg(long, conflicts_with = "sim")]
        gamepad: bool,
    },
    /// Play a model back on the cell (or replay a recorded episode open
    /// loop, conventional teaching/playback), with the safety monitor.
    ///
    /// Stops on eq. 3, a safety stop (novelty, divergence, frame timeout,
    /// loop overrun, Ctrl-C) or the time limit; the outcome is kept as
    /// JSON. Either on the simulated cell (--sim) or with a camera and a
    /// controller (--camera, --controller).
    Play {
        #[command(flatten)]
        place: cell_args::CellArgs,
        /// Model to play: a file, or NAME@VERSION fetched from the
        /// registry (--connect).
        #[arg(long, value_name = "FILE|NAME@VERSION", conflicts_with = "replay")]
        model: Option<String>,
        /// Replay this episode's movements open loop instead.
        #[arg(long, value_name = "EPISODE")]
        replay: Option<PathBuf>,
        /// Goal X,Y (mm) to report the positional error against.
        #[arg(long, allow_hyphen_values = true)]
        goal: Option<String>,
        /// Camera noise and cell variation seed.
        #[arg(long, default_value_t = 99)]
        seed: u64,
        /// Component storage: int8 (fast, bounded error) or f32.
        #[arg(long, default_value = "int8")]
        precision: vtp_policy::ComponentPrecision,
        /// Time limit, seconds.
        #[arg(long, default_value_t = 60.0, value_parser = cell_args::parse_time_limit)]
        max_seconds: f32,
        /// Where outcome records are kept.
        #[arg(long, default_value = "vtp-data/outcomes")]
        outcomes: PathBuf,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
        /// How to reach the registry, for --model NAME@VERSION.
        #[command(flatten)]
        bus: service_cmd::BusArgs,
        /// When the playback stops short (watchdog, novelty, Ctrl-C...),
        /// take over from where the arm and the part are and record the
        /// takeover into this spool as a correction of the model: on --sim
        /// the scripted operator drives on to --goal, on a real cell you
        /// do, with the keyboard (or --gamepad). `vtp edge` streams it to
        /// the trainer like any demonstration.
        #[arg(long, value_name = "SPOOL", conflicts_with = "replay")]
        take_over: Option<PathBuf>,
        /// The task a correction teaches.
        #[arg(long, default_value = "push", requires = "take_over")]
        task: String,
        /// Who takes over (kept with the correction).
        #[arg(long = "as", default_value = "operator", requires = "take_over")]
        operator: String,
        /// On a real cell, take over with the first connected gamepad
        /// instead of the keyboard.
        #[arg(long, requires = "take_over", conflicts_with = "sim")]
        gamepad: bool,
        /// Instead of taking over where the playback stopped, retake it:
        /// the hand goes back to where the playback started it (on a real
        /// cell once you press start), the part is put back where it was
        /// (on --sim the simulator does it; on a real cell you do), and
        /// the start is taught again from its beginning, recorded into the
        /// --take-over spool as a retake of the model. Measured the faster
        /// way to cover new starts (`vtp bench coverage --retake-failures`).
        #[arg(long, requires = "take_over")]
        retake: bool,
        /// When eq. 3 ends the playback, look at the part and reject the
        /// end if it is not placed: then it is corrected like a stop (and
        /// reported as not reaching the goal). On --sim the scripted
        /// operator judges it against --goal (2 mm, 3 deg); on a real cell
        /// you answer on the teleop device (gamepad X yes / Y no, keyboard
        /// Y or Enter yes / N no) within 2 min, or the end stands.
        #[arg(long, requires = "take_over")]
        inspect: bool,
    },
    /// Play a model back on fresh simulated cells from chosen block starts
    /// and print, per start, whether eq. 3 ended it and the positional and
    /// orientational error at the goal.
    Eval(eval_cmd::EvalArgs),
    /// Fit a model from spooled episodes at the cell (no server needed),
    /// with the same code the trainer service runs.
    Fit {
        /// Episode directories, SPOOL/CELL/EPISODE (complete ones only).
        #[arg(long, value_name = "PATH", num_args = 1.., required = true)]
        episodes: Vec<PathBuf>,
        /// Output model file (.vtpm), written atomically.
        #[arg(long, value_name = "MODEL")]
        out: PathBuf,
        /// Lighting measure: none, normalize (eq. 5) or diversify (eq. 6).
        #[arg(long, value_enum, default_value = "none")]
        lighting: fit_cmd::Lighting,
        /// Gammas of diversification.
        #[arg(long, value_delimiter = ',', default_value = "0.8,0.9,1.1,1.2")]
        gammas: Vec<f32>,
        /// Number of principal components N.
        #[arg(long, default_value_t = 50)]
        components: usize,
        /// T_S of eq. 3, given explicitly (default: read off the
        /// demonstrations' final approach at the tolerance, the paper's
        /// Fig. 4 made automatically; `vtp model show` prints both).
        #[arg(long = "t-s", value_name = "GRAY_LEVELS", value_parser = positive_f32)]
        t_s: Option<f32>,
        /// T_P of eq. 3 in mm, given explicitly (default: the tolerance).
        #[arg(long = "t-p", value_name = "MM", value_parser = positive_f32)]
        t_p: Option<f32>,
    },
    /// Inspect and export model artifacts.
    Model {
        #[command(subcommand)]
        command: ModelCommand,
    },
    /// Check a cell's pieces before its first demonstration, each finding
    /// with what to fix: the controller (reachable, MXT packet size, alarm,
    /// pose inside reach, round trip; NULL packets only, the arm does not
    /// move), the camera (opens, frame size, grey levels, frame rate), the
    /// clock and the spool's disk. Exits 1 if a check failed.
    ///
    /// Example: vtp doctor --controller 192.168.0.20:10000 --camera 0
    Doctor(doctor_cmd::DoctorArgs),
    /// Drive the robot by hand over MXT real-time external control (the
    /// RV-1A's CR1 controller, or `vtp sim controller`).
    Robot {
        #[command(subcommand)]
        command: RobotCommand,
    },
    /// Run the trainer service: stores the demonstrations cells stream to
    /// it (none is lost across link drops and restarts) and trains models.
    Trainer(service_cmd::TrainerArgs),
    /// Run the edge agent's network side: streams this cell's spool to the
    /// trainer and answers its back-fill queries.
    Edge(service_cmd::EdgeArgs),
    /// List the demonstrations and corrections a trainer holds, newest
    /// first, and whether each incomplete one is still arriving (asked of
    /// the trainer; --data reads its directory instead).
    Demos(demos_cmd::DemosArgs),
    /// Queue a training job on the trainer (PCA + BPM on a cell's
    /// demonstrations); --wait shows its progress and --out fetches the
    /// model.
    Train(train_cmd::TrainArgs),
    /// List the trainer's job queue, or cancel a job.
    Jobs(train_cmd::JobsArgs),
    /// Run the model registry service: versions, signed deployments,
    /// rollouts and rollbacks, history. Prints its public key (hex), which
    /// each edge pins.
    Registry(registry_cmd::RegistryArgs),
    /// The fleet's certificate authority and enrolment: `init` once,
    /// `issue` a bundle (key, certificate, credential) per service, cell and
    /// person, `acl` for the router's access control.
    Pki {
        #[command(subcommand)]
        command: pki_cmd::PkiCommand,
    },
    /// Run the fleet's router: the one place every machine connects to,
    /// over mutual TLS, with access control built from the roster (each
    /// role may use only its own keys). Registry, trainer, edges and the
    /// CLI connect to it with --identity. It re-reads the roster when `vtp
    /// pki issue` or `revoke` changes it and reopens with the new rules
    /// (every link drops for a moment and relinks by itself).
    Router(pki_cmd::RouterArgs),
    /// List the registry's models.
    Models(registry_cmd::FleetArgs),
    /// List the cells the registry has seen, with what they run.
    Cells(registry_cmd::FleetArgs),
    /// Roll a version out to cells (all at once, or --canary first).
    Rollout(registry_cmd::RolloutArgs),
    /// Put a cell (--cell) or a whole rollout (--rollout) back.
    Rollback(registry_cmd::RollbackArgs),
    /// What ran where: every deployment order and what became of it, in
    /// local time; --cell, --since and --until narrow it, --at shows what
    /// ran at one moment.
    History(registry_cmd::HistoryArgs),
    /// Serve a live, read-only web page of the fleet: cells (online,
    /// version, last playback, success per version), rollouts with each
    /// cell's state, the training queue with progress, recent
    /// demonstrations and the history. It updates itself as things happen;
    /// changes stay with the CLI. In a fleet with an authority, give it a
    /// viewer's identity (`vtp pki issue --role viewer --name NAME`).
    ///
    /// Example: vtp dashboard --identity DIR (its bundle), then open
    /// http://127.0.0.1:8080/
    Dashboard(dashboard_cmd::DashboardArgs),
    /// Register a model file (--file) or a trainer job's model (--job) as
    /// the next version of a model.
    Register(registry_cmd::RegisterArgs),
    /// The simulated cell (physics, camera, lamps) that stands in for the
    /// robot, camera and wood block.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
}

#[derive(Subcommand)]
enum RobotCommand {
    /// Read the pose with a NULL packet and print it.
    Status {
        /// Controller address, e.g. 192.168.0.20:10000.
        #[arg(long, value_name = "ADDR")]
        controller: String,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Move the hand to a position with the driver's speed and
    /// acceleration limits, then end real-time control. Ctrl-C stops it.
    Move {
        /// Controller address, e.g. 192.168.0.20:10000.
        #[arg(long, value_name = "ADDR")]
        controller: String,
        /// Target X,Y or X,Y,Z in mm, robot base frame (Z defaults to the
        /// current height).
        #[arg(long, value_name = "X,Y[,Z]", allow_hyphen_values = true)]
        to: String,
        /// Speed limit, mm/s.
        #[arg(long, value_name = "MM_S", default_value_t = 50.0)]
        speed: f32,
    },
}

#[derive(Subcommand)]
enum SimCommand {
    /// Render one camera frame of the simulated cell to a PNG, to look at.
    ///
    /// Positions are mm in the robot base frame (x forward, y left); the
    /// block angle is in degrees from the robot's x axis.
    Snapshot {
        /// Block centre and angle: X,Y,THETA (mm, mm, degrees).
        #[arg(long, value_name = "X,Y,THETA", allow_hyphen_values = true)]
        block: String,
        /// Hand (end-effector) position: X,Y (mm).
        #[arg(
            long,
            value_name = "X,Y",
            default_value = "200,-100",
            allow_hyphen_values = true
        )]
        hand: String,
        /// Lamps on: original (all 6), darker (lamp 1), or a list such as
        /// 1,3,5 or 1=0.5,2.
        #[arg(long, default_value = "original")]
        lamps: String,
        /// Seed of the sensor noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output PNG (the name must end in .png).
        #[arg(long, value_name = "FILE.png")]
        out: PathBuf,
    },
    /// Run a simulated CR1 controller: an MXT real-time external control
    /// server on UDP, as the RV-1A's controller would be on port 10000.
    ///
    /// Prints the bound address on stdout (useful with port 0), then status
    /// changes on stderr, until Ctrl-C. A line `reset` on stdin clears an
    /// alarm, as the teach pendant's reset would.
    Controller {
        /// UDP address to listen on.
        #[arg(long, default_value = "127.0.0.1:10000")]
        listen: String,
        /// MOVE targets faster than this trip the overspeed alarm, mm/s.
        #[arg(long, default_value_t = 500.0)]
        max_speed: f32,
        /// Silence after which the servo stops, ms.
        #[arg(long, default_value_t = 200)]
        timeout_ms: u64,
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
    /// training metadata and its content hash; or, for NAME@VERSION, what
    /// the registry holds about that version.
    Show {
        /// A model artifact (.vtpm), e.g. from `vtp bench --save-model`, or
        /// NAME@VERSION in the registry.
        model: String,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        bus: service_cmd::BusArgs,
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
    vtp_bus::raise_receive_threads();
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
        Command::Bench(command) => bench::run_command(&command),
        Command::Teach {
            place,
            task,
            spool,
            operator,
            goal,
            seed,
            gamepad,
        } => teach_cmd::run(&teach_cmd::TeachArgs {
            place: &place,
            task: &task,
            spool: &spool,
            operator: &operator,
            goal: &goal,
            seed,
            gamepad,
        }),
        Command::Play {
            place,
            model,
            replay,
            goal,
            seed,
            precision,
            max_seconds,
            outcomes,
            json,
            bus,
            take_over,
            task,
            operator,
            gamepad,
            retake,
            inspect,
        } => play_cmd::run(&play_cmd::PlayArgs {
            place: &place,
            model: model.as_deref(),
            bus: &bus,
            replay: replay.as_deref(),
            goal: goal.as_deref(),
            seed,
            precision,
            max_seconds,
            outcomes: &outcomes,
            json,
            take_over: take_over.as_deref().map(|spool| play_cmd::TakeOverArgs {
                spool,
                task: &task,
                operator: &operator,
                gamepad,
                retake,
                inspect,
            }),
        }),
        Command::Fit {
            episodes,
            out,
            lighting,
            gammas,
            components,
            t_s,
            t_p,
        } => fit_cmd::fit(&fit_cmd::FitArgs {
            episodes: &episodes,
            out: &out,
            lighting,
            gammas: &gammas,
            components,
            score_threshold: t_s,
            position_threshold_mm: t_p,
        }),
        Command::Model { command } => match command {
            ModelCommand::Show { model, json, bus } => {
                let path = PathBuf::from(&model);
                match model.parse::<vtp_proto::registry::ModelVersion>() {
                    Ok(version) if !path.exists() => {
                        registry_cmd::show_version(&version, &bus, json)
                    }
                    _ => model_cmd::show(&path, json),
                }
            }
            ModelCommand::Export { model, npz } => model_cmd::export(&model, &npz),
        },
        Command::Robot { command } => match command {
            RobotCommand::Status { controller, json } => robot_cmd::status(&controller, json),
            RobotCommand::Move {
                controller,
                to,
                speed,
            } => robot_cmd::move_to(&controller, &to, speed),
        },
        Command::Eval(args) => eval_cmd::run(&args),
        Command::Demo(args) => demo::run(&args),
        Command::Improve(args) => improve::run(&args),
        Command::Trainer(args) => service_cmd::trainer(&args),
        Command::Edge(args) => service_cmd::edge(&args),
        Command::Demos(args) => demos_cmd::demos(&args),
        Command::Train(args) => train_cmd::train(&args),
        Command::Jobs(args) => train_cmd::jobs(&args),
        Command::Registry(args) => registry_cmd::registry(&args),
        Command::Pki { command } => pki_cmd::run(&command),
        Command::Router(args) => pki_cmd::router(&args),
        Command::Models(args) => registry_cmd::models(&args),
        Command::Cells(args) => registry_cmd::cells(&args),
        Command::Rollout(args) => registry_cmd::rollout(&args),
        Command::Rollback(args) => registry_cmd::rollback(&args),
        Command::History(args) => registry_cmd::history(&args),
        Command::Dashboard(args) => dashboard_cmd::dashboard(&args),
        Command::Doctor(args) => doctor_cmd::doctor(&args),
        Command::Register(args) => registry_cmd::register(&args),
        Command::Sim { command } => match command {
            SimCommand::Snapshot {
                block,
                hand,
                lamps,
                seed,
                out,
            } => sim_cmd::snapshot(&block, &hand, &lamps, seed, &out),
            SimCommand::Controller {
                listen,
                max_speed,
                timeout_ms,
            } => sim_cmd::controller(&listen, max_speed, timeout_ms),
        },
    }
}

/// A finite number above zero (thresholds, distances).
fn positive_f32(text: &str) -> Result<f32, String> {
    match text.trim().parse::<f32>() {
        Ok(value) if value.is_finite() && value > 0.0 => Ok(value),
        _ => Err(format!("{text:?} is not a positive number")),
    }
}
