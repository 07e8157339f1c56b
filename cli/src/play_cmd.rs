//! `vtp play`: play a model back (or replay an episode) on the cell.

use crate::model_cmd;
use crate::sim_cmd::numbers;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};
use vtp_edge::camera::CameraSource;
use vtp_edge::camera::opencv::OpenCvCamera;
use vtp_edge::playback::{PlaybackConfig, play, replay};
use vtp_edge::robot::{DriverConfig, RobotDriver};
use vtp_edge::simulated::SimulatedCell;
use vtp_edge::spool::{EpisodeReader, Spool};
use vtp_edge::takeover::{self, PlayedModel};
use vtp_edge::teach::TeachConfig;
use vtp_edge::teleop::{Teleop, TeleopInput};
use vtp_policy::ComponentPrecision;
use vtp_sim::operator::OperatorConfig;

pub struct PlayArgs<'a> {
    pub place: &'a crate::cell_args::CellArgs,
    /// A model file, or NAME@VERSION in the registry.
    pub model: Option<&'a str>,
    /// How to reach the registry.
    pub bus: &'a crate::service_cmd::BusArgs,
    pub replay: Option<&'a Path>,
    pub goal: Option<&'a str>,
    pub seed: u64,
    pub precision: ComponentPrecision,
    pub max_seconds: f32,
    pub outcomes: &'a Path,
    pub json: bool,
    /// Take over a playback that stops short and record a correction.
    pub take_over: Option<TakeOverArgs<'a>>,
}

/// Where and as what a takeover is recorded.
pub struct TakeOverArgs<'a> {
    /// The spool the correction goes to (streamed by `vtp edge` like any
    /// demonstration).
    pub spool: &'a Path,
    /// The task the correction teaches.
    pub task: &'a str,
    /// Who takes over.
    pub operator: &'a str,
    /// A gamepad instead of the keyboard on a real cell.
    pub gamepad: bool,
    /// Retake instead: the hand back to where the playback started it,
    /// the part put back, and the start taught again from its beginning.
    pub retake: bool,
    /// Look at the part when eq. 3 ends the playback, and correct the
    /// playback if it is not placed.
    pub inspect: bool,
}

/// Where a playback started: what a retake puts back.
struct PlaybackStart {
    /// The hand, as the driver commanded it, mm.
    hand_mm: [f32; 3],
    /// The block, on the simulated cell (on a real cell a person knows).
    block: Option<vtp_sim::world::BlockPose>,
}

/// Ctrl-C as the operator's stop button during playback.
struct CtrlCStop(std::sync::Arc<std::sync::atomic::AtomicBool>);

impl Teleop for CtrlCStop {
    fn name(&self) -> &str {
        "Ctrl-C"
    }
    fn poll(&mut self) -> Result<TeleopInput, vtp_edge::teleop::TeleopError> {
        Ok(TeleopInput {
            emergency_stop: self.0.load(std::sync::atomic::Ordering::SeqCst),
            ..TeleopInput::default()
        })
    }
}

pub fn run(args: &PlayArgs<'_>) -> Result<()> {
    let cell_id: vtp_proto::ids::CellId = args.place.cell.parse()?;
    let goal = args
        .goal
        .map(|goal| numbers::<2>(goal, "--goal"))
        .transpose()?;
    let model = args
        .model
        .map(|model| model_cmd::load_file_or_version(model, args.bus))
        .transpose()?;
    // Read (and refuse) the episode before anything moves.
    let episode = args
        .replay
        .map(|path| {
            EpisodeReader::open_complete(path)
                .with_context(|| format!("cannot replay episode {}", path.display()))
        })
        .transpose()?;
    let image = model
        .as_ref()
        .map_or(vtp_proto::ImageSize::VGA, |(m, ..)| m.image);
    // The simulated cell, or a camera and a controller.
    let (simulated, driver, mut camera): (
        Option<SimulatedCell>,
        RobotDriver,
        Box<dyn CameraSource>,
    ) = if args.place.sim {
        let (cell, driver) = args.place.simulated(args.seed)?;
        let camera = Box::new(cell.camera());
        (Some(cell), driver, camera)
    } else {
        let (Some(source), Some(controller)) = (
            args.place.camera.as_deref(),
            args.place.controller.as_deref(),
        ) else {
            bail!("give --sim, or both --camera SOURCE and --controller ADDR");
        };
        let camera = OpenCvCamera::open(source, image, args.place.resize)
            .with_context(|| format!("cannot open camera {source}"))?;
        let driver = RobotDriver::connect(controller, DriverConfig::default())
            .with_context(|| format!("cannot take control of the robot at {controller}"))?;
        (None, driver, Box::new(camera))
    };
    let pressed = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = std::sync::Arc::clone(&pressed);
    ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst))
        .context("cannot install the Ctrl-C handler")?;
    let mut stop_button = CtrlCStop(pressed);
    let base = if args.place.sim && !args.place.real_time {
        PlaybackConfig::lockstep()
    } else {
        PlaybackConfig::default()
    };
    let config = PlaybackConfig {
        precision: args.precision,
        max_steps: (args.max_seconds * 30.0).max(1.0) as u64,
        ..base
    };
    let started_unix_ms = vtp_auth::now_unix_ms();
    let playback_start = PlaybackStart {
        hand_mm: driver.status().commanded_mm,
        block: simulated.as_ref().map(|cell| cell.ground_truth().block),
    };
    let outcome = match (&model, &episode) {
        (Some((model, hash, _)), None) => {
            eprintln!("playing model {hash}");
            play(
                &config,
                model,
                camera.as_mut(),
                &driver,
                Some(&mut stop_button),
            )?
        }
        (None, Some(episode)) => replay(&config, episode, camera.as_mut(), &driver)?,
        _ => bail!("give exactly one of --model FILE or --replay EPISODE"),
    };
    let correction = match (&args.take_over, &model) {
        (Some(take_over), Some((_, hash, _))) => {
            let played = PlayedModel {
                version: args.model.and_then(model_cmd::registered_version),
                artifact: *hash,
                started_unix_ms,
            };
            let offer = match takeover::offered(&played, &outcome) {
                Some(offer) => Some(offer),
                None if take_over.inspect && !outcome.cause.is_safety_stop() => inspection(
                    take_over,
                    simulated.as_ref(),
                    goal,
                    camera.as_mut(),
                    &driver,
                )?
                .and_then(|why| takeover::rejected(&played, &outcome, &why)),
                None => None,
            };
            offer.map(|offer| {
                correct(
                    args,
                    take_over,
                    offer,
                    &playback_start,
                    goal,
                    CellParts {
                        simulated: simulated.as_ref(),
                        camera: camera.as_mut(),
                        driver: &driver,
                    },
                )
            })
        }
        _ => None,
    };
    let stopped = driver.stop();
    let truth = simulated.as_ref().map(|cell| cell.ground_truth());
    let error_mm = truth
        .zip(goal)
        .map(|(truth, goal)| (truth.block.x_mm - goal[0]).hypot(truth.block.y_mm - goal[1]));
    // A registered version's playback counts in its field results when
    // the cell itself reports it (signed with its key).
    let reported = args
        .model
        .and_then(model_cmd::registered_version)
        .map(|version| {
            let summary = vtp_edge::deploy::PlaybackSummary {
                started_unix_ms,
                outcome: &outcome,
                true_error_mm: error_mm,
                corrected: matches!(correction, Some(Ok(_))),
            };
            report_playback(
                args.bus,
                &vtp_edge::deploy::playback_report(&cell_id, &version, summary),
                &args.outcomes.join(cell_id.as_str()),
            )
        });
    let record = serde_json::json!({
        "reported": reported.as_ref().map(|r| match r {
            Ok(effect) => serde_json::json!({ "recorded": effect }),
            Err(why) => serde_json::json!({ "not_reported": why }),
        }),
        "cell": cell_id.as_str(),
        "model": args.model,
        "replay": args.replay.map(|p| p.display().to_string()),
        "camera": args.place.camera,
        "controller": args.place.controller,
        "outcome": outcome,
        "ground_truth": truth.map(|truth| serde_json::json!({
            "block_mm": [truth.block.x_mm, truth.block.y_mm],
            "block_deg": truth.block.theta_rad.to_degrees(),
            "hand_mm": truth.hand_mm,
            "goal_mm": goal,
            "positional_error_mm": error_mm,
        })),
        "driver_stopped_cleanly": stopped.is_ok(),
        "correction": correction.as_ref().map(|taken| match taken {
            Ok(summary) => serde_json::json!({
                "kind": match args.take_over.as_ref().is_some_and(|t| t.retake) {
                    true => "retake",
                    false => "correction",
                },
                "episode": summary.episode,
                "steps": summary.steps,
                "path": summary.path.display().to_string(),
            }),
            Err(error) => serde_json::json!({"error": format!("{error:#}")}),
        }),
    });
    let directory: PathBuf = args.outcomes.join(cell_id.as_str());
    std::fs::create_dir_all(&directory)
        .with_context(|| format!("cannot create {}", directory.display()))?;
    let stamp = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    let path = directory.join(format!("playback-{stamp}.json"));
    vtp_files::write_atomically(
        &path,
        serde_json::to_string_pretty(&record)?.as_bytes(),
        vtp_files::Access::Shared,
    )?;
    if args.json {
        println!("{record}");
    } else {
        println!(
            "{} after {} steps ({:.2} s); dE_S {:.0}, dE_P {:.2} mm",
            outcome.cause,
            outcome.steps,
            outcome.seconds,
            outcome.final_score_error,
            outcome.final_position_error_mm
        );
        if outcome.refused_goal_views.ticks > 0 {
            println!("eq. 3: {}", outcome.refused_goal_views);
        }
        if let Some(truth) = truth {
            println!(
                "block at {:.2}, {:.2} mm ({:.1} deg){}",
                truth.block.x_mm,
                truth.block.y_mm,
                truth.block.theta_rad.to_degrees(),
                error_mm.map_or(String::new(), |e| format!(", {e:.2} mm from the goal"))
            );
        }
        println!(
            "loop compute per tick: median {:.3} ms, p99 {:.3} ms, max {:.3} ms; outcome kept in {}",
            outcome.compute_ms_median,
            outcome.compute_ms_p99,
            outcome.compute_ms_max,
            path.display()
        );
    }
    match &reported {
        Some(Ok(effect)) if !args.json => println!("reported to the registry: {effect}"),
        Some(Err(why)) => eprintln!("not reported to the registry: {why}"),
        _ => {}
    }
    match &correction {
        Some(Ok(summary)) if !args.json => println!(
            "correction recorded: episode {} of {}, {} steps, in {} (stream it with `vtp edge`)",
            summary.episode,
            summary.cell,
            summary.steps,
            summary.path.display()
        ),
        Some(Err(error)) if !args.json => println!("no correction recorded: {error:#}"),
        _ => {}
    }
    stopped.context("the robot stopped with an error")?;
    Ok(())
}

/// Sends a cell's playback report to the registry, signed with the cell's
/// own identity (the registry counts a cell's reports for itself only);
/// what the registry did with it, or why it was not sent.
///
/// The report goes through the cell's outbox in `OUTCOMES/CELL/outbox` first
/// (the agent's durable outbox, `vtp_edge::deploy::outbox`): kept there
/// until the registry records it, so a registry that is down, restarting
/// or out of reach loses nothing; the next `vtp play` as this cell sends
/// what is left, oldest first, before its own. The registry records a
/// playback once per cell and start time, however often it is sent.
fn report_playback(
    bus: &crate::service_cmd::BusArgs,
    report: &vtp_proto::registry::PlaybackReport,
    outcomes: &std::path::Path,
) -> std::result::Result<String, String> {
    use vtp_edge::deploy::outbox::{CellReport, Outbox, send_pending};
    let identity = bus.load_identity().map_err(|e| format!("{e:#}"))?;
    match &identity {
        Some(identity)
            if identity.role() == vtp_proto::auth::Role::Cell
                && identity.name() == report.cell.as_str() => {}
        _ => {
            return Err(format!(
                "the field results count a cell's own reports: play with {}'s --identity (a cell's bundle, `vtp pki issue --role cell --name {}`) for it to count; the outcome is kept on disk",
                report.cell, report.cell
            ));
        }
    }
    let (mut outbox, damaged) = Outbox::open(outcomes).map_err(|e| e.to_string())?;
    for warning in damaged {
        eprintln!("{warning}");
    }
    let earlier = outbox.len();
    let (dropped, written) = outbox.push(CellReport::Playback(report.clone()));
    if let Some(dropped) = dropped {
        eprintln!("the outbox was full: {dropped} was dropped to make room");
    }
    written.map_err(|e| format!("{e}; the outcome is kept on disk"))?;
    let delivered = crate::registry_cmd::with_client(bus, async |registry| {
        Ok(send_pending(&mut outbox, registry).await?)
    });
    let waiting = outbox.len();
    let kept = outcomes.join("outbox");
    match delivered {
        Err(error) => Err(format!(
            "{error:#}; the report waits in {} and goes with the next `vtp play` as {}",
            kept.display(),
            report.cell
        )),
        Ok(delivery) => {
            for refusal in &delivery.refused {
                eprintln!("the registry refused {refusal}");
            }
            match delivery.stopped {
                Some(why) => Err(format!(
                    "{why}; {} waiting in {}, sent with the next `vtp play` as {}",
                    if waiting == 1 {
                        "this report is".to_owned()
                    } else {
                        format!("{waiting} reports are")
                    },
                    kept.display(),
                    report.cell
                )),
                None => {
                    let effect = delivery.last_effect.unwrap_or_else(|| "recorded".into());
                    Ok(match delivery.sent.saturating_sub(1).min(earlier) {
                        0 => effect,
                        1 => format!("{effect}, with 1 earlier report that had waited"),
                        n => format!("{effect}, with {n} earlier reports that had waited"),
                    })
                }
            }
        }
    }
}

/// The cell a correction is recorded on.
struct CellParts<'a> {
    /// The simulated cell, for its scripted operator and the simulator's
    /// hands; `None` on a real cell.
    simulated: Option<&'a SimulatedCell>,
    camera: &'a mut dyn CameraSource,
    driver: &'a RobotDriver,
}

/// The correction of a playback that stopped short. A takeover: on the
/// simulated cell the scripted operator drives on to `goal` from the true
/// current state; on a real cell the operator does, with the keyboard or
/// a gamepad. A retake (`--retake`): the hand goes back to where the
/// playback started it, the part is put back where the playback found it
/// (by the simulator, or by the operator, prompted), and the start is
/// taught again from its beginning; on a real cell the arm moves back
/// only once the operator presses start.
fn correct(
    args: &PlayArgs<'_>,
    take_over: &TakeOverArgs<'_>,
    offer: vtp_proto::episode::Takeover,
    start: &PlaybackStart,
    goal: Option<[f32; 2]>,
    cell: CellParts<'_>,
) -> Result<vtp_edge::spool::EpisodeSummary> {
    let spool = Spool::open(take_over.spool)?;
    let operator = OperatorConfig {
        seed: args.seed,
        ..OperatorConfig::default()
    };
    let mut teach =
        TeachConfig::scripted(args.place.cell.parse()?, take_over.task.parse()?, &operator);
    teach.operator = take_over.operator.to_owned();
    let CellParts {
        simulated,
        camera,
        driver,
    } = cell;
    if take_over.retake {
        eprintln!(
            "{}: retaking it, the hand back to where the playback started",
            offer.stop_reason
        );
    } else {
        eprintln!("{}: taking over from where the arm is", offer.stop_reason);
    }
    let taught = match simulated {
        Some(cell) => {
            let what = if take_over.retake {
                "retake"
            } else {
                "takeover"
            };
            let goal =
                goal.with_context(|| format!("a {what} on the simulated cell needs --goal X,Y"))?;
            teach.lockstep = !args.place.real_time;
            // It looks at the cell only from its first tick on, after the
            // block is back for a retake; a retake is taught as teaching
            // is, a takeover ends only with the part square.
            let operator = if take_over.retake {
                operator
            } else {
                vtp_edge::evaluation::correcting_operator(operator)
            };
            let mut scripted = cell.scripted_operator(operator, goal);
            if take_over.retake {
                let mut standing_clear = vtp_edge::teleop::HandsOff;
                takeover::return_to_start(
                    start.hand_mm,
                    camera,
                    &mut standing_clear,
                    driver,
                    None,
                )?;
                if let Some(block) = start.block {
                    cell.put_block(block);
                }
                takeover::teach_again(&teach, offer, camera, &mut scripted, driver, &spool)
            } else {
                takeover::take_over(&teach, offer, camera, &mut scripted, driver, &spool)
            }
        }
        None => {
            let mut teleop = crate::teach_cmd::hardware_teleop(take_over.gamepad)?;
            teach.scaling = vtp_edge::teleop::StickScaling::default();
            teach.lockstep = false;
            // A person needs time to decide and to drive the part home.
            teach.max_wait_ticks = 30 * 120;
            teach.max_steps = 30 * 600;
            if take_over.retake {
                eprint!(
                    "keep clear of the arm and press start to send the hand back to where the \
                     playback started (the emergency stop halts it)\r\n"
                );
                takeover::return_to_start(
                    start.hand_mm,
                    camera,
                    teleop.as_mut(),
                    driver,
                    Some(teach.max_wait_ticks),
                )?;
                eprint!(
                    "put the part back where it was when the playback started, then start the \
                     demonstration; end it at the goal\r\n"
                );
                takeover::teach_again(&teach, offer, camera, teleop.as_mut(), driver, &spool)
            } else {
                eprint!("start the takeover when ready; end it at the goal\r\n");
                takeover::take_over(&teach, offer, camera, teleop.as_mut(), driver, &spool)
            }
        }
    };
    Ok(taught?)
}

/// The operator's look at the part once eq. 3 ended a playback: what is
/// wrong with it, or `None` if it is placed. On the simulated cell the
/// scripted operator compares the block with `goal`, square (placed as
/// the evaluation scores it: within 2 mm and 3 deg); on a real cell the
/// operator answers on the teleop device (a gamepad's X / Y, the
/// keyboard's Y or Enter / N), and no answer within 2 min leaves the
/// playback as eq. 3 ended it.
fn inspection(
    take_over: &TakeOverArgs<'_>,
    simulated: Option<&SimulatedCell>,
    goal: Option<[f32; 2]>,
    camera: &mut dyn CameraSource,
    driver: &RobotDriver,
) -> Result<Option<String>> {
    use takeover::Verdict;
    if let Some(cell) = simulated {
        let Some(goal) = goal else {
            return Ok(None);
        };
        let goal = vtp_edge::evaluation::TargetPose {
            position_mm: goal,
            theta_rad: 0.0,
        };
        return Ok(vtp_edge::evaluation::misplacement(
            &cell.ground_truth().block,
            &goal,
        ));
    }
    let mut teleop = crate::teach_cmd::hardware_teleop(take_over.gamepad)?;
    let (yes, no) = if take_over.gamepad {
        ("X (square)", "Y (triangle)")
    } else {
        ("Y or Enter", "N")
    };
    eprint!(
        "eq. 3 ended the playback: is the part where it should be? {yes}: yes, {no}: no, it is \
         to be corrected (waiting up to {} s)\r\n",
        takeover::VERDICT_WAIT_TICKS / 30
    );
    Ok(
        match takeover::ask_operator(camera, teleop.as_mut(), takeover::VERDICT_WAIT_TICKS)? {
            Verdict::NotPlaced => Some("the operator saw the part out of place".to_owned()),
            Verdict::Placed => None,
            Verdict::EmergencyStop => {
                driver.halt();
                eprint!("emergency stop: the arm is halted and nothing is corrected\r\n");
                None
            }
            Verdict::NoAnswer { ticks } => {
                eprint!(
                    "no answer in {} s: the playback stands as eq. 3 ended it\r\n",
                    ticks / 30
                );
                None
            }
        },
    )
}
