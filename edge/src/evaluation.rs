//! Evaluation on the simulated cell: play a model (or replay an episode)
//! on a fresh simulated cell from a chosen start and measure where the
//! block ends, against the simulator's ground truth.
//!
//! This is how `vtp eval` and the demo's tables check a model on cases a
//! person chooses. The product's path is unchanged (MXT over UDP, camera
//! frames); ground truth is read only after the playback, to score it.

use crate::playback::{
    PlaybackConfig, PlaybackError, PlaybackOutcome, StopCause, play, play_prepared, replay,
};
use crate::robot::{DriverError, RobotDriver};
use crate::scenario::{STOP_AFTER_CLOSEST_S, SUCCESS_ANGLE_DEG, SUCCESS_POSITION_MM};
use crate::simulated::{DriverClock, SimulatedCell, SimulatedCellConfig, SimulatedCellError};
use crate::spool::{EpisodeReader, EpisodeSummary, Spool};
use crate::takeover::{PlayedModel, offered, rejected, return_to_start, take_over, teach_again};
use crate::teach::{TeachConfig, TeachError};
use crate::teleop::HandsOff;
use serde::Serialize;
use vtp_proto::Model;
use vtp_sim::lamps::Lamps;
use vtp_sim::operator::OperatorConfig;
use vtp_sim::world::BlockPose;

/// Where a playback starts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct StartPose {
    /// The block's pose, robot base frame (x, y mm; theta radians;
    /// serialised as x, y mm and theta degrees).
    #[serde(serialize_with = "pose_as_mm_deg")]
    pub block: BlockPose,
    /// The hand's position, mm.
    pub hand_mm: [f32; 2],
}

fn pose_as_mm_deg<S: serde::Serializer>(pose: &BlockPose, s: S) -> Result<S::Ok, S::Error> {
    [pose.x_mm, pose.y_mm, pose.theta_rad.to_degrees()].serialize(s)
}

/// Where and how the block should end (in the model, a goal is a view
/// and a hand position; this is the part's pose the evaluation scores).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TargetPose {
    /// Where the block should end, mm.
    pub position_mm: [f32; 2],
    /// Its orientation there, radians.
    pub theta_rad: f32,
}

/// How to evaluate.
#[derive(Clone, Debug)]
pub struct EvaluationConfig {
    /// The block's target.
    pub goal: TargetPose,
    /// Lamps during playback.
    pub lamps: Lamps,
    /// Camera noise seed, and the seed of the cell's run-to-run variation.
    pub seed: u64,
    /// Vary the cell with `seed` (friction, exact placement) as a new run
    /// of a real cell would; `false` plays the nominal world.
    pub vary: bool,
    /// The playback loop's settings.
    pub playback: PlaybackConfig,
}

impl EvaluationConfig {
    /// Settings for lockstep simulation ([`PlaybackConfig::lockstep`]).
    pub fn lockstep(goal: TargetPose, lamps: Lamps, seed: u64) -> EvaluationConfig {
        EvaluationConfig {
            goal,
            lamps,
            seed,
            vary: true,
            playback: PlaybackConfig::lockstep(),
        }
    }
}

/// What happened from one start.
#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    pub start: StartPose,
    /// Eq. 3 ended it (the goal reached in the model's judgement).
    pub terminated: bool,
    /// Why it stopped.
    pub cause: StopCause,
    /// Block centre to the goal at the end, mm.
    pub positional_error_mm: f32,
    /// Block orientation against the goal's, degrees (absolute; the block
    /// is the same under a half turn).
    pub orientational_error_deg: f32,
    /// Where the block ended (x, y mm, theta degrees).
    pub block_end: [f32; 3],
    /// How far the block ended past the goal, mm: along the line from its
    /// start to the goal (negative: short of it).
    pub past_goal_mm: f32,
    /// Ticks run.
    pub steps: u64,
    /// Wall-clock seconds (the simulator runs faster than real time).
    pub seconds: f64,
    /// The loop's record (hand path, timing).
    pub outcome: PlaybackOutcome,
}

impl Evaluation {
    /// The part ended within [`SUCCESS_POSITION_MM`] and
    /// [`SUCCESS_ANGLE_DEG`] of the goal.
    pub fn placed(&self) -> bool {
        within_placement(self.positional_error_mm, self.orientational_error_deg)
    }

    /// Eq. 3 said "done" and the part was not placed: the worst outcome a
    /// cell can have (the operator is told the part is where it is not).
    pub fn false_success(&self) -> bool {
        self.terminated && !self.placed()
    }

    /// A stop (not eq. 3) of a playback that had placed the part.
    pub fn false_stop(&self) -> bool {
        !self.terminated && self.outcome.cause.is_safety_stop() && self.placed()
    }

    /// Seconds from the closest view to a goal view to the end.
    pub fn after_closest_s(&self) -> f64 {
        self.outcome.steps.saturating_sub(self.outcome.closest_step) as f64
            / crate::playback::TICKS_PER_SECOND
    }

    /// A playback eq. 3 did not end, stopped within
    /// [`STOP_AFTER_CLOSEST_S`] of its closest view (never by the time
    /// limit).
    pub fn stopped_promptly(&self) -> bool {
        !matches!(self.cause, StopCause::TimeLimit { .. })
            && self.after_closest_s() <= STOP_AFTER_CLOSEST_S
    }
}

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvaluationError {
    #[error(transparent)]
    Cell(#[from] SimulatedCellError),
    #[error(transparent)]
    Driver(#[from] DriverError),
    #[error(transparent)]
    Playback(#[from] PlaybackError),
    #[error("the takeover: {0}")]
    Takeover(#[from] TeachError),
}

fn fresh_cell(
    start: &StartPose,
    config: &EvaluationConfig,
) -> Result<(SimulatedCell, RobotDriver), EvaluationError> {
    Ok(SimulatedCell::start_with_driver(
        &SimulatedCellConfig {
            lamps: config.lamps,
            variation: config.vary.then_some(config.seed),
            ..SimulatedCellConfig::nominal(start.block, start.hand_mm, config.seed)
        },
        DriverClock::Lockstep,
    )?)
}

/// Whether a part `positional_mm` and `orientational_deg` from its goal
/// counts as placed: within [`SUCCESS_POSITION_MM`] and
/// [`SUCCESS_ANGLE_DEG`].
fn within_placement(positional_mm: f32, orientational_deg: f32) -> bool {
    positional_mm <= SUCCESS_POSITION_MM && orientational_deg <= SUCCESS_ANGLE_DEG
}

/// What an operator looking at the part sees wrong with `block` against
/// `goal`, in words; `None` when it is placed. Why an inspecting operator
/// rejects a playback eq. 3 ended.
pub fn misplacement(block: &BlockPose, goal: &TargetPose) -> Option<String> {
    let (positional_mm, orientational_deg) = block_error(block, goal);
    (!within_placement(positional_mm, orientational_deg)).then(|| {
        format!("the part is {positional_mm:.1} mm and {orientational_deg:.1} deg from the goal")
    })
}

/// How far `block` is from `goal`: mm, and degrees (absolute; the block
/// is the same under a half turn).
fn block_error(block: &BlockPose, goal: &TargetPose) -> (f32, f32) {
    let turn = (block.theta_rad - goal.theta_rad).to_degrees();
    let turn = (turn + 90.0).rem_euclid(180.0) - 90.0;
    (
        (block.x_mm - goal.position_mm[0]).hypot(block.y_mm - goal.position_mm[1]),
        turn.abs(),
    )
}

fn score(
    start: StartPose,
    cell: &SimulatedCell,
    goal: &TargetPose,
    outcome: PlaybackOutcome,
) -> Evaluation {
    let block = cell.ground_truth().block;
    let (positional_error_mm, orientational_error_deg) = block_error(&block, goal);
    let line = [
        goal.position_mm[0] - start.block.x_mm,
        goal.position_mm[1] - start.block.y_mm,
    ];
    let length = line[0].hypot(line[1]).max(1e-6);
    let past_goal_mm = ((block.x_mm - goal.position_mm[0]) * line[0]
        + (block.y_mm - goal.position_mm[1]) * line[1])
        / length;
    Evaluation {
        start,
        past_goal_mm,
        terminated: outcome.cause == StopCause::Terminated,
        cause: outcome.cause.clone(),
        positional_error_mm,
        orientational_error_deg,
        block_end: [block.x_mm, block.y_mm, block.theta_rad.to_degrees()],
        steps: outcome.steps,
        seconds: outcome.seconds,
        outcome,
    }
}

/// Plays `model` from `start` on a fresh simulated cell.
pub fn evaluate_model(
    model: &Model,
    start: StartPose,
    config: &EvaluationConfig,
) -> Result<Evaluation, EvaluationError> {
    evaluate_prepared(model, None, start, config)
}

/// [`evaluate_model`] with the policy from `prepared` ([`play_prepared`]).
fn evaluate_prepared(
    model: &Model,
    prepared: Option<&vtp_policy::Policy>,
    start: StartPose,
    config: &EvaluationConfig,
) -> Result<Evaluation, EvaluationError> {
    let (cell, driver) = fresh_cell(&start, config)?;
    let outcome = play_prepared(
        &config.playback,
        model,
        prepared,
        &mut cell.camera(),
        &driver,
        None,
    );
    let stopped = driver.stop();
    let outcome = outcome?;
    // After a safety stop the driver reports the halt; that is the outcome.
    if !outcome.cause.is_safety_stop() {
        stopped?;
    }
    Ok(score(start, &cell, &config.goal, outcome))
}

/// Playbacks [`evaluate_all`] runs at once, at most: one per core (each
/// lockstep playback keeps one core busy with rendering and the step).
pub fn parallel_evaluations() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// One playback of [`evaluate_all`]: when it started (Unix ms), and how it
/// went.
pub type TimedEvaluation = (u64, Result<Evaluation, EvaluationError>);

/// Plays `model` from each start with its settings, [`parallel_evaluations`]
/// at a time. The results come in the order of `runs`, each as
/// [`evaluate_model`] gives it, with when it started (Unix ms, distinct
/// across the runs of one call, so each can name its playback in a
/// report). Every playback has its own simulated cell, and lockstep
/// playback depends on its seed alone, so running them side by side
/// changes no result. `done` is called as each one ends.
pub fn evaluate_all(
    model: &Model,
    runs: &[(StartPose, EvaluationConfig)],
    done: &(dyn Fn() + Sync),
) -> Vec<TimedEvaluation> {
    // Prepared once for all the runs (a run at another precision prepares
    // its own); a model that cannot be prepared fails in each run as alone.
    let prepared = runs
        .first()
        .and_then(|(_, config)| vtp_policy::Policy::new(model, config.playback.precision).ok());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let last_start = std::sync::Mutex::new(0u64);
    let results: Vec<std::sync::Mutex<Option<TimedEvaluation>>> =
        runs.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..parallel_evaluations().min(runs.len()) {
            scope.spawn(|| {
                loop {
                    let index = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some((start, config)) = runs.get(index) else {
                        break;
                    };
                    let started_unix_ms = {
                        let mut last = last_start.lock().unwrap_or_else(|p| p.into_inner());
                        *last = vtp_auth::now_unix_ms().max(*last + 1);
                        *last
                    };
                    let result = evaluate_prepared(model, prepared.as_ref(), *start, config);
                    *results[index].lock().unwrap_or_else(|p| p.into_inner()) =
                        Some((started_unix_ms, result));
                    done();
                }
            });
        }
    });
    results
        .into_iter()
        .map(|slot| {
            slot.into_inner()
                .unwrap_or_else(|p| p.into_inner())
                .expect("every run was played")
        })
        .collect()
}

/// How a playback that stopped short is corrected.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub enum CorrectBy {
    /// The operator takes over from where the hand and the part are and
    /// drives on to the goal (a [`vtp_proto::episode::EpisodeKind::Correction`]).
    #[default]
    TakingOver,
    /// The hand goes back to the playback's start, the part is put back,
    /// and the operator teaches that start again from its beginning (a
    /// [`vtp_proto::episode::EpisodeKind::Retake`]).
    Retaking,
}

impl CorrectBy {
    /// `takeover` or `retake`, as the command line and reports name it.
    pub fn name(self) -> &'static str {
        match self {
            CorrectBy::TakingOver => "takeover",
            CorrectBy::Retaking => "retake",
        }
    }
}

/// How the simulator's operator corrects a playback that stopped short.
#[derive(Clone, Debug)]
pub struct TakeoverConfig {
    /// The teaching loop's settings (cell, task, operator's name...); the
    /// episode's kind is set to the correction.
    pub teach: TeachConfig,
    /// The scripted operator who drives on, looking at the true current
    /// state of the cell.
    pub operator: OperatorConfig,
    /// The model played, as the correction names it.
    pub played: PlayedModel,
    /// Taking over where it stopped, or teaching its start again.
    pub by: CorrectBy,
    /// The operator also looks at every playback eq. 3 ended and rejects
    /// one that left the part off (beyond the placement tolerance), as a
    /// person at the cell with the part in view would; a rejected playback
    /// is corrected like a stopped one. Without it only safety stops are.
    pub inspect: bool,
}

/// A playback and, if it stopped short, the takeover that corrected it.
#[derive(Clone, Debug)]
pub struct CorrectedEvaluation {
    /// The playback, scored where it stopped (before the takeover).
    pub evaluation: Evaluation,
    /// The takeover, when the playback stopped short and the operator
    /// ended it as a correction.
    pub correction: Option<Correction>,
    /// Why the takeover was given up, when the operator stopped it instead
    /// (an emergency stop) or could not finish it (out of reach, too many
    /// steps): the episode is kept incomplete, so it never trains.
    pub abandoned: Option<String>,
}

/// A takeover or a retake recorded as a correction.
#[derive(Clone, Debug)]
pub struct Correction {
    /// The correction episode in the spool (a correction or a retake).
    pub episode: EpisodeSummary,
    /// How it was recorded: `correction` (a takeover) or `retake`, as the
    /// episode's kind names it.
    pub kind: &'static str,
    /// Block centre to the goal once the operator ended it, mm.
    pub positional_error_mm: f32,
    /// Block orientation against the goal's then, degrees.
    pub orientational_error_deg: f32,
    /// When the operator ended it, ms since the Unix epoch: taken as the
    /// takeover returns, before the simulated cell is torn down, so a
    /// latency measured from it (the uploader streams the episode
    /// meanwhile) does not count that work.
    pub ended_unix_ms: u64,
}

impl Correction {
    /// The operator placed the part (the correction shows a success).
    pub fn placed(&self) -> bool {
        within_placement(self.positional_error_mm, self.orientational_error_deg)
    }
}

/// The scripted operator `operator` as it takes over a playback: it ends
/// a correction only with the part placed as a placement is scored,
/// square too (a correction that leaves it turned would teach the turn);
/// teaching, and a retake, keep teaching's own acceptance.
pub fn correcting_operator(operator: OperatorConfig) -> OperatorConfig {
    OperatorConfig {
        accept_turn_deg: SUCCESS_ANGLE_DEG,
        ..operator
    }
}

/// Plays `model` from `start` on a fresh simulated cell; if a safety rule
/// stopped it (not eq. 3), the scripted operator takes over from where
/// the hand and the block are and drives on to the goal, recorded into
/// `spool` as a correction of that playback (or, retaking, the hand goes
/// back to the start, the simulator puts the block back where the
/// playback found it, and the operator teaches the start again). With
/// [`TakeoverConfig::inspect`] a playback eq. 3 ended with the part off is
/// rejected by the operator and corrected the same way. A playback eq. 3 ended is
/// not taken over, even a false success: the cell cannot tell, and that
/// is what the trust rules are for (unless the operator inspects). A takeover the operator gives up
/// (its emergency stop, or its frame limit where the part lies past the
/// arm's reach) or cannot finish (too many steps) is [`CorrectedEvaluation::abandoned`], not an error.
pub fn evaluate_and_correct(
    model: &Model,
    start: StartPose,
    config: &EvaluationConfig,
    takeover: &TakeoverConfig,
    spool: &Spool,
) -> Result<CorrectedEvaluation, EvaluationError> {
    let (cell, driver) = fresh_cell(&start, config)?;
    let played = play(&config.playback, model, &mut cell.camera(), &driver, None);
    let played = match played {
        Ok(outcome) => outcome,
        Err(error) => {
            let _ = driver.stop();
            return Err(error.into());
        }
    };
    let mut offer = offered(&takeover.played, &played);
    let evaluation = score(start, &cell, &config.goal, played);
    if takeover.inspect
        && offer.is_none()
        && let Some(why) = misplacement(&cell.ground_truth().block, &config.goal)
    {
        offer = rejected(&takeover.played, &evaluation.outcome, &why);
    }
    let Some(offer) = offer else {
        driver.stop()?;
        return Ok(CorrectedEvaluation {
            evaluation,
            correction: None,
            abandoned: None,
        });
    };
    let taught = match takeover.by {
        CorrectBy::TakingOver => {
            let mut operator = cell.scripted_operator(
                correcting_operator(takeover.operator.clone()),
                config.goal.position_mm,
            );
            take_over(
                &takeover.teach,
                offer,
                &mut cell.camera(),
                &mut operator,
                &driver,
                spool,
            )
        }
        CorrectBy::Retaking => retake(start, config, takeover, offer, &cell, &driver, spool),
    };
    let ended_unix_ms = vtp_auth::now_unix_ms();
    let stopped = driver.stop();
    let episode = match taught {
        Ok(episode) => episode,
        // The operator gave the takeover up, or could not finish it (the
        // part lies where the hand cannot get behind it: teaching holds
        // the hand at the edge of the reach, and the operator gives up or
        // the episode runs out of steps). The playback's score stands, the episode stays
        // incomplete (it never trains), and the halted arm is the driver's
        // stop, not an error of it.
        Err(
            error @ (TeachError::EmergencyStop { .. }
            | TeachError::TooLong { .. }
            | TeachError::NotReturned { .. }
            | TeachError::Robot(DriverError::OutOfReach { .. })),
        ) => {
            return Ok(CorrectedEvaluation {
                evaluation,
                correction: None,
                abandoned: Some(error.to_string()),
            });
        }
        Err(error) => return Err(error.into()),
    };
    stopped?;
    let (positional_error_mm, orientational_error_deg) =
        block_error(&cell.ground_truth().block, &config.goal);
    Ok(CorrectedEvaluation {
        evaluation,
        correction: Some(Correction {
            episode,
            kind: match takeover.by {
                CorrectBy::TakingOver => "correction",
                CorrectBy::Retaking => "retake",
            },
            positional_error_mm,
            orientational_error_deg,
            ended_unix_ms,
        }),
        abandoned: None,
    })
}

/// The simulated cell's retake: the hand back at the playback's start
/// (the scripted operator stands clear meanwhile), the block put back
/// where the playback found it, and a fresh scripted operator teaching
/// from there as it teaches any demonstration (with teaching's
/// acceptance: measured on the learning curve, a retake taught like a
/// demonstration did better than one ended only with the part square).
fn retake(
    start: StartPose,
    config: &EvaluationConfig,
    takeover: &TakeoverConfig,
    offer: vtp_proto::episode::Takeover,
    cell: &SimulatedCell,
    driver: &RobotDriver,
    spool: &Spool,
) -> Result<EpisodeSummary, TeachError> {
    let start_mm = [
        start.hand_mm[0],
        start.hand_mm[1],
        driver.status().commanded_mm[2],
    ];
    return_to_start(start_mm, &mut cell.camera(), &mut HandsOff, driver, None)?;
    cell.put_block(start.block);
    let mut operator = cell.scripted_operator(takeover.operator.clone(), config.goal.position_mm);
    teach_again(
        &takeover.teach,
        offer,
        &mut cell.camera(),
        &mut operator,
        driver,
        spool,
    )
}

/// Replays a recorded episode's movements open loop (conventional
/// teaching/playback) from `start` on a fresh simulated cell.
pub fn evaluate_replay(
    episode: &EpisodeReader,
    start: StartPose,
    config: &EvaluationConfig,
) -> Result<Evaluation, EvaluationError> {
    let (cell, driver) = fresh_cell(&start, config)?;
    let outcome = replay(&config.playback, episode, &mut cell.camera(), &driver);
    let stopped = driver.stop();
    let outcome = outcome?;
    if !outcome.cause.is_safety_stop() {
        stopped?;
    }
    Ok(score(start, &cell, &config.goal, outcome))
}
