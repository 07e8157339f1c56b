//! Playback: the 30 Hz loop that moves the robot from the camera, and its
//! safety monitor.
//!
//! Per tick: frame -> `Policy::step` (the model's preprocessing, factor
//! scores, MLP(FS(t), Movement(t-1)), eq. 3, novelty) -> clamp Movement(t)
//! to the largest taught step -> the driver's target, if it lies in the
//! taught workspace (the demonstrations' hand range plus
//! [`TAUGHT_WORKSPACE_MARGIN_MM`]; the driver adds the RV-1A's reach). The
//! loop stops when eq. 3 holds, on a safety stop (a target outside the
//! taught workspace is one), or at the time limit; on any stop other than
//! eq. 3 the driver is halted (no MOVE after the current controller
//! cycle). A hand that starts outside the taught workspace is refused
//! before anything moves.
//!
//! Conventional teaching/playback (`replay`) sends a recorded episode's
//! movements open loop, for the paper's comparison.

use crate::camera::{CameraError, CameraSource};
use crate::robot::{DriverError, RobotDriver};
use crate::spool::{EpisodeReader, SpoolError};
use crate::teleop::{Teleop, TeleopError};
use serde::Serialize;
use std::time::{Duration, Instant};
use vtp_policy::termination::position_error;
use vtp_policy::{ComponentPrecision, Policy, PolicyError};
use vtp_proto::Model;

mod cause;
mod workspace;
pub use cause::StopCause;
pub use workspace::{TAUGHT_WORKSPACE_MARGIN_MM, TaughtWorkspace, advance_target, clamp_step};

/// How playback runs and when it stops.
#[derive(Clone, Debug)]
pub struct PlaybackConfig {
    /// Component storage of the projection.
    pub precision: ComponentPrecision,
    /// Longest playback, in ticks (30 per second).
    pub max_steps: u64,
    /// Novelty above this stops (default: the model's own level).
    pub novelty_stop: Option<f32>,
    /// Hand feedback farther than this from the command stops, mm.
    pub max_divergence_mm: f32,
    /// No frame within this stops.
    pub frame_timeout: Duration,
    /// A tick's own computation longer than this stops.
    pub max_compute: Duration,
    /// Margin around the demonstrations' hand range, mm: a target outside
    /// it stops playback (default [`TAUGHT_WORKSPACE_MARGIN_MM`]).
    pub workspace_margin_mm: f32,
    /// Allowed step as a multiple of the largest taught step.
    pub step_margin: f32,
    /// The progress watchdog: a playback whose view has not come closer to
    /// a goal view (by `progress_view_fraction`) and whose hand has not
    /// come closer to a goal (by `progress_hand_mm`) for this many ticks
    /// is going nowhere. 60 ticks (2 s): successful playbacks on the
    /// simulated cell went at most ~45 ticks without either.
    pub progress_window: u64,
    /// Relative dE_S improvement that counts as progress.
    pub progress_view_fraction: f32,
    /// Hand approach that counts as progress, mm.
    pub progress_hand_mm: f32,
    /// However the hand moves, a view that has not come closer to a goal
    /// view at all for this many ticks stops playback: 85 ticks keep every
    /// stop within 3 s (90 frames) of the closest approach; successful
    /// playbacks went at most ~75 ticks without a closer view (while the
    /// hand travels to the part).
    pub closest_view_window: u64,
    /// A hand farther than this past every goal, along the direction its
    /// demonstration approached it, is pushing the part past the goal, mm
    /// (the part rides in the hand, so it is about as far past).
    pub overrun_limit_mm: f32,
    /// Once the hand has come within `retreat_within_mm` of a goal, a hand
    /// `retreat_limit_mm` farther from every goal than its closest is
    /// moving away: the part is not where the hand can bring it (on the
    /// simulated cell successful playbacks went back at most 0.1 mm, while
    /// pushes that turned the part went on sideways, the part ahead of the
    /// hand).
    pub retreat_within_mm: f32,
    /// See `retreat_within_mm`, mm.
    pub retreat_limit_mm: f32,
    /// Within `retreat_within_mm` of a goal (and outside T_P), a view
    /// closer to the goal's than this fraction of what the demonstrations
    /// showed with the hand T_P nearer (the part may sit that much ahead
    /// in the hand) means the part is ahead of the hand, not in it (a
    /// turned part pushed by its corner): it will go past the goal.
    /// Successful playbacks on the simulated cell stayed above 0.89; such
    /// pushes fell to 0.4-0.5.
    pub view_ahead_fraction: f32,
}

impl Default for PlaybackConfig {
    fn default() -> Self {
        PlaybackConfig {
            precision: ComponentPrecision::Int8,
            max_steps: 30 * 60,
            novelty_stop: None,
            max_divergence_mm: 5.0,
            frame_timeout: Duration::from_millis(100),
            max_compute: Duration::from_millis(20),
            workspace_margin_mm: TAUGHT_WORKSPACE_MARGIN_MM,
            step_margin: 1.2,
            progress_window: 60,
            progress_view_fraction: 0.02,
            progress_hand_mm: 0.5,
            closest_view_window: 85,
            overrun_limit_mm: 3.0,
            retreat_within_mm: 30.0,
            retreat_limit_mm: 1.5,
            view_ahead_fraction: 0.75,
        }
    }
}

impl PlaybackConfig {
    /// The settings for a simulated cell in lockstep: its controller waits
    /// for the driver and its camera for the controller, so a slow tick or
    /// a late frame on a busy machine is not a robot's overrun or a dead
    /// camera. Those two limits are raised to 5 s (a hung loop still
    /// stops; a loaded machine held a lockstep frame off for over 1 s);
    /// every other rule is the real cell's.
    pub fn lockstep() -> PlaybackConfig {
        PlaybackConfig {
            max_compute: LOCKSTEP_LIMIT,
            frame_timeout: LOCKSTEP_LIMIT,
            ..PlaybackConfig::default()
        }
    }
}

/// Loop-overrun and frame-timeout limits in lockstep simulation.
const LOCKSTEP_LIMIT: Duration = Duration::from_secs(5);

/// The loop's rate.
pub const TICKS_PER_SECOND: f64 = 30.0;

/// A goal as the watchdog sees it: where a demonstration's hand ended and
/// the direction it arrived from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GoalApproach {
    /// The goal's hand position, mm.
    pub hand_mm: [f32; 2],
    /// Unit direction of the final approach ((0, 0): unknown, no overrun
    /// rule for this goal).
    pub direction: [f32; 2],
}

impl GoalApproach {
    /// The model's goals with their calibrated approach directions (none
    /// for a model without a calibration: no overrun rule).
    pub fn of(model: &Model) -> Vec<GoalApproach> {
        let Some(calibration) = &model.calibration else {
            return Vec::new();
        };
        model
            .termination
            .goals
            .iter()
            .zip(&calibration.approach_directions)
            .map(|(goal, direction)| GoalApproach {
                hand_mm: goal.hand_mm,
                direction: *direction,
            })
            .collect()
    }
}

/// What one tick saw, for the safety monitor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickObservation {
    /// Time spent waiting for the frame.
    pub frame_wait: Duration,
    /// Time spent computing this tick (after the frame arrived).
    pub compute: Duration,
    /// Novelty of the view.
    pub novelty: f32,
    /// Hand feedback minus command, mm.
    pub divergence_mm: f32,
    /// The operator's stop.
    pub operator_stop: bool,
    /// Ticks so far, this one included.
    pub steps: u64,
    /// dE_S to the nearest goal view (NaN in open-loop replay: no
    /// watchdog there).
    pub score_error: f32,
    /// dE_P to that goal, mm.
    pub position_error_mm: f32,
    /// Hand feedback, mm.
    pub hand_mm: [f32; 2],
}

/// What the demonstrations' views looked like on their final approach:
/// the smallest dE_S of any demonstration at each hand distance from its
/// goal, in [`VIEW_CORRIDOR_BIN_MM`] bins up to [`VIEW_CORRIDOR_MM`].
#[derive(Clone, Debug, PartialEq)]
pub struct ViewCorridor {
    /// Smallest taught dE_S per bin (infinite where no frame fell).
    expected: Vec<f32>,
}

/// Width of a bin of [`ViewCorridor`], mm.
pub const VIEW_CORRIDOR_BIN_MM: f32 = 0.5;
/// The corridor's reach from the goal, mm (the final approach, where the
/// part rides in the hand).
pub const VIEW_CORRIDOR_MM: f32 = 40.0;

impl ViewCorridor {
    /// From a model's calibration curves (`None` without a calibration).
    pub fn of(model: &Model) -> Option<ViewCorridor> {
        Some(ViewCorridor::from_curves(
            &model.calibration.as_ref()?.curves,
        ))
    }

    /// From the demonstrations' (dE_S, dE_P) curves.
    pub fn from_curves(curves: &[vtp_proto::CalibrationCurve]) -> ViewCorridor {
        let bins = (VIEW_CORRIDOR_MM / VIEW_CORRIDOR_BIN_MM) as usize + 1;
        let mut expected = vec![f32::INFINITY; bins];
        for curve in curves {
            // The final approach: after the last frame outside the reach.
            let start = curve
                .position_errors_mm
                .iter()
                .rposition(|&distance| distance >= VIEW_CORRIDOR_MM)
                .unwrap_or(0);
            let points: Vec<(f32, f32)> = curve.position_errors_mm[start..]
                .iter()
                .copied()
                .zip(curve.score_errors[start..].iter().copied())
                .collect();
            // Linear between consecutive frames, so no bin is skipped by a
            // fast frame.
            for pair in points.windows(2) {
                let ((d0, s0), (d1, s1)) = (pair[0], pair[1]);
                let (low, high) = (d0.min(d1), d0.max(d1));
                let first = (low / VIEW_CORRIDOR_BIN_MM).ceil() as usize;
                let last = ((high / VIEW_CORRIDOR_BIN_MM).floor() as usize).min(bins - 1);
                for bin in first..=last {
                    let distance = bin as f32 * VIEW_CORRIDOR_BIN_MM;
                    let t = if high > low {
                        (distance - d0) / (d1 - d0)
                    } else {
                        0.0
                    };
                    let value = s0 + t.clamp(0.0, 1.0) * (s1 - s0);
                    expected[bin] = expected[bin].min(value);
                }
            }
        }
        ViewCorridor { expected }
    }

    /// The smallest taught dE_S at `hand_mm` from the goal, if taught.
    pub fn expected(&self, hand_mm: f32) -> Option<f32> {
        if !(0.0..VIEW_CORRIDOR_MM).contains(&hand_mm) {
            return None;
        }
        let at = hand_mm / VIEW_CORRIDOR_BIN_MM;
        let (low, high) = (at.floor() as usize, at.ceil() as usize);
        let (a, b) = (*self.expected.get(low)?, *self.expected.get(high)?);
        let value = a + (at - low as f32) * (b - a);
        value.is_finite().then_some(value)
    }
}

/// The safety rules over what each tick saw: pure (no clock, no I/O), with
/// the watchdog's memory of the closest approach so far.
#[derive(Clone, Debug)]
pub struct SafetyMonitor {
    config: PlaybackConfig,
    novelty_limit: f32,
    /// The goals for the overrun rule.
    goals: Vec<GoalApproach>,
    /// Closest view so far (smallest dE_S) and its step.
    closest_view: (f32, u64),
    /// dE_S and dE_P of the last progress, and its step.
    last_progress: (f32, f32, u64),
    /// The hand's closest distance to any goal so far, mm.
    closest_hand_mm: f32,
    /// The taught views of the final approach (none: no part-ahead rule).
    corridor: Option<ViewCorridor>,
    /// T_P: inside it eq. 3 judges, not the corridor.
    position_threshold_mm: f32,
}

impl SafetyMonitor {
    /// Rules of `config`, novelty level from the config or the model, the
    /// overrun rule against `goals`.
    pub fn new(
        config: &PlaybackConfig,
        model_novelty_stop: f32,
        goals: Vec<GoalApproach>,
    ) -> SafetyMonitor {
        SafetyMonitor {
            novelty_limit: config.novelty_stop.unwrap_or(model_novelty_stop),
            config: config.clone(),
            goals,
            closest_view: (f32::INFINITY, 0),
            last_progress: (f32::INFINITY, f32::INFINITY, 0),
            closest_hand_mm: f32::INFINITY,
            corridor: None,
            position_threshold_mm: 0.0,
        }
    }

    /// Adds the part-ahead rule: `corridor` outside `position_threshold_mm`.
    pub fn with_corridor(mut self, corridor: ViewCorridor, position_threshold_mm: f32) -> Self {
        self.corridor = Some(corridor);
        self.position_threshold_mm = position_threshold_mm;
        self
    }

    /// The monitor for playing `model`: its novelty level, goals and view
    /// corridor.
    pub fn for_model(config: &PlaybackConfig, model: &Model) -> SafetyMonitor {
        let monitor = SafetyMonitor::new(
            config,
            model.novelty.stop_threshold,
            GoalApproach::of(model),
        );
        match ViewCorridor::of(model) {
            Some(corridor) => {
                monitor.with_corridor(corridor, model.termination.position_threshold_mm)
            }
            None => monitor,
        }
    }

    /// The closest view so far: (dE_S, step).
    pub fn closest_view(&self) -> (f32, u64) {
        self.closest_view
    }

    /// How far the hand is past every goal along its approach, mm (None
    /// without goals that know their approach).
    pub fn past_goals_mm(&self, hand_mm: [f32; 2]) -> Option<f32> {
        self.goals
            .iter()
            .filter(|goal| goal.direction != [0.0, 0.0])
            .map(|goal| {
                (hand_mm[0] - goal.hand_mm[0]) * goal.direction[0]
                    + (hand_mm[1] - goal.hand_mm[1]) * goal.direction[1]
            })
            .reduce(f32::min)
    }

    /// The watchdog's verdict on this tick (after updating its memory).
    fn watchdog(&mut self, tick: &TickObservation) -> Option<StopCause> {
        let config = &self.config;
        if !tick.score_error.is_finite() {
            return None;
        }
        if tick.score_error < self.closest_view.0 {
            self.closest_view = (tick.score_error, tick.steps);
        }
        let (view, hand, _) = self.last_progress;
        if tick.score_error < view * (1.0 - config.progress_view_fraction)
            || tick.position_error_mm < hand - config.progress_hand_mm
        {
            self.last_progress = (
                tick.score_error.min(view),
                tick.position_error_mm.min(hand),
                tick.steps,
            );
        }
        let since_progress = tick.steps - self.last_progress.2;
        let since_closest = tick.steps - self.closest_view.1;
        if since_progress >= config.progress_window || since_closest >= config.closest_view_window {
            return Some(StopCause::NoProgress {
                seconds: (since_progress.min(since_closest) as f64 / TICKS_PER_SECOND) as f32,
                closest_score_error: self.closest_view.0,
                closest_step: self.closest_view.1,
            });
        }
        if let Some(past_mm) = self.past_goals_mm(tick.hand_mm)
            && past_mm > config.overrun_limit_mm
        {
            return Some(StopCause::Overrun {
                past_mm,
                limit_mm: config.overrun_limit_mm,
            });
        }
        // Against every goal's hand (not the reported goal's, which can
        // switch between goals a few mm apart).
        let hand_distance = self
            .goals
            .iter()
            .map(|goal| position_error(tick.hand_mm, goal.hand_mm))
            .fold(f32::INFINITY, f32::min);
        if let Some(corridor) = &self.corridor
            && hand_distance > self.position_threshold_mm
            && hand_distance < config.retreat_within_mm
            && let Some(expected) = corridor.expected(hand_distance - self.position_threshold_mm)
            && tick.score_error < config.view_ahead_fraction * expected
        {
            return Some(StopCause::PartAhead {
                fraction: tick.score_error / expected,
                hand_mm: hand_distance,
            });
        }
        if hand_distance.is_finite() {
            self.closest_hand_mm = self.closest_hand_mm.min(hand_distance);
            let retreated_mm = hand_distance - self.closest_hand_mm;
            if self.closest_hand_mm < config.retreat_within_mm
                && retreated_mm > config.retreat_limit_mm
            {
                return Some(StopCause::Retreat {
                    retreated_mm,
                    closest_mm: self.closest_hand_mm,
                });
            }
        }
        None
    }

    /// The first rule this tick breaks, if any.
    pub fn check(&mut self, tick: &TickObservation) -> Option<StopCause> {
        let watchdog = self.watchdog(tick);
        let config = &self.config;
        if tick.operator_stop {
            return Some(StopCause::Operator);
        }
        if tick.frame_wait > config.frame_timeout {
            return Some(StopCause::FrameTimeout {
                waited_ms: tick.frame_wait.as_secs_f64() * 1e3,
                limit_ms: config.frame_timeout.as_secs_f64() * 1e3,
            });
        }
        if tick.novelty > self.novelty_limit {
            return Some(StopCause::Novelty {
                novelty: tick.novelty,
                limit: self.novelty_limit,
            });
        }
        if tick.divergence_mm > config.max_divergence_mm {
            return Some(StopCause::Divergence {
                divergence_mm: tick.divergence_mm,
                limit_mm: config.max_divergence_mm,
            });
        }
        if tick.compute > config.max_compute {
            return Some(StopCause::LoopOverrun {
                compute_ms: tick.compute.as_secs_f64() * 1e3,
                limit_ms: config.max_compute.as_secs_f64() * 1e3,
            });
        }
        if watchdog.is_some() {
            return watchdog;
        }
        if tick.steps >= config.max_steps {
            return Some(StopCause::TimeLimit { steps: tick.steps });
        }
        None
    }
}

/// What a playback did (kept on disk as JSON).
#[derive(Clone, Debug, Serialize)]
pub struct PlaybackOutcome {
    /// Why it stopped.
    pub cause: StopCause,
    /// Ticks run.
    pub steps: u64,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// dE_S at the last tick (gray levels); NaN for a replay.
    pub final_score_error: f32,
    /// dE_P at the last tick (mm); NaN for a replay.
    pub final_position_error_mm: f32,
    /// The closest view to a goal view (smallest dE_S; NaN for a replay).
    pub closest_score_error: f32,
    /// The tick of that closest view (1-based, like `steps`).
    pub closest_step: u64,
    /// Views that eq. 3's scores and hand passed but the goal residual
    /// refused: a part at the goal turned or out of place looks like the
    /// goal to the factor scores. Why a playback that came close did not
    /// end.
    pub refused_goal_views: RefusedGoalViews,
    /// Hand feedback per tick (x, y mm).
    pub hand_path_mm: Vec<[f32; 2]>,
    /// Per-tick computation time, ms: median.
    pub compute_ms_median: f64,
    /// Per-tick computation time, ms: 99th percentile.
    pub compute_ms_p99: f64,
    /// Per-tick computation time, ms: largest.
    pub compute_ms_max: f64,
    /// Ticks per [`COMPUTE_HISTOGRAM_BIN_MS`]-wide bin of computation
    /// time, from 0 ms; the last bin also counts every longer tick.
    pub compute_ms_histogram: Vec<u32>,
}

/// Ticks where dE_S and dE_P held but the view's goal residual was over
/// its threshold.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RefusedGoalViews {
    /// How many.
    pub ticks: u64,
    /// The largest residual among them (gray levels, RMS; 0 for none).
    pub largest_residual: f32,
    /// The model's threshold they were over (0 for none).
    pub threshold: f32,
}

impl RefusedGoalViews {
    fn observe(&mut self, check: &vtp_policy::termination::TerminationCheck, threshold: f32) {
        if let Some(residual) = check.residual
            && !check.terminated
        {
            self.ticks += 1;
            self.largest_residual = self.largest_residual.max(residual);
            self.threshold = threshold;
        }
    }
}

impl std::fmt::Display for RefusedGoalViews {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.ticks == 0 {
            return Ok(());
        }
        write!(
            f,
            "{} view{} passed dE_S and dE_P but not the goal residual (up to {:.1} against {:.1}: \
             the part there is turned or out of place)",
            self.ticks,
            if self.ticks == 1 { "" } else { "s" },
            self.largest_residual,
            self.threshold
        )
    }
}

/// Width of a bin of [`PlaybackOutcome::compute_ms_histogram`], ms.
pub const COMPUTE_HISTOGRAM_BIN_MS: f64 = 0.05;
/// Bins of the histogram: 0 to 5 ms, then everything longer.
pub const COMPUTE_HISTOGRAM_BINS: usize = 101;

fn histogram(sorted_ms: &[f64]) -> Vec<u32> {
    let mut bins = vec![0u32; COMPUTE_HISTOGRAM_BINS];
    for &ms in sorted_ms {
        let bin = ((ms / COMPUTE_HISTOGRAM_BIN_MS) as usize).min(COMPUTE_HISTOGRAM_BINS - 1);
        bins[bin] += 1;
    }
    bins
}

/// Why playback could not run (as opposed to a stop it decided).
#[derive(Debug, thiserror::Error)]
pub enum PlaybackError {
    #[error("the model cannot be played: {0}")]
    Model(#[from] PolicyError),
    #[error("the model is for {model} frames, the camera gives {camera}")]
    ImageSize {
        model: vtp_proto::ImageSize,
        camera: vtp_proto::ImageSize,
    },
    #[error(
        "the hand starts at ({:.1}, {:.1}) mm, outside the taught workspace ({workspace}): refused before moving",
        hand_mm[0], hand_mm[1]
    )]
    StartOutsideTaughtWorkspace {
        hand_mm: [f32; 2],
        workspace: TaughtWorkspace,
    },
    #[error("camera: {0}")]
    Camera(#[from] CameraError),
    #[error("robot: {0}")]
    Robot(#[from] DriverError),
    #[error("teleop: {0}")]
    Teleop(#[from] TeleopError),
    #[error(transparent)]
    Spool(#[from] SpoolError),
}

/// The `fraction` quantile of ascending `sorted` values (nearest rank);
/// 0 for no values, so a report of nothing is not a panic. The one
/// percentile of the workspace: playback outcomes and the benchmarks.
pub fn percentile(sorted: &[f64], fraction: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let index = ((sorted.len() as f64 * fraction).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[index]
}

struct Timing(Vec<f64>);

impl Timing {
    fn outcome(
        mut self,
        cause: StopCause,
        started: Instant,
        errors: (f32, f32),
        closest: (f32, u64),
        hand_path_mm: Vec<[f32; 2]>,
        refused_goal_views: RefusedGoalViews,
    ) -> PlaybackOutcome {
        self.0.sort_by(f64::total_cmp);
        PlaybackOutcome {
            cause,
            steps: hand_path_mm.len() as u64,
            seconds: started.elapsed().as_secs_f64(),
            final_score_error: errors.0,
            final_position_error_mm: errors.1,
            closest_score_error: if closest.0.is_finite() {
                closest.0
            } else {
                f32::NAN
            },
            closest_step: closest.1,
            refused_goal_views,
            compute_ms_median: percentile(&self.0, 0.5),
            compute_ms_p99: percentile(&self.0, 0.99),
            compute_ms_max: self.0.last().copied().unwrap_or(0.0),
            compute_ms_histogram: histogram(&self.0),
            hand_path_mm,
        }
    }
}

/// Plays `model` back until eq. 3, a safety stop or the time limit.
pub fn play(
    config: &PlaybackConfig,
    model: &Model,
    camera: &mut dyn CameraSource,
    robot: &RobotDriver,
    teleop: Option<&mut dyn Teleop>,
) -> Result<PlaybackOutcome, PlaybackError> {
    play_prepared(config, model, None, camera, robot, teleop)
}

/// [`play`], with the policy taken from `prepared` (a policy of the same
/// model, [`Policy::for_next_playback`]) when it projects at the
/// configured precision: one model played many times prepares its
/// components once.
pub fn play_prepared(
    config: &PlaybackConfig,
    model: &Model,
    prepared: Option<&Policy>,
    camera: &mut dyn CameraSource,
    robot: &RobotDriver,
    mut teleop: Option<&mut dyn Teleop>,
) -> Result<PlaybackOutcome, PlaybackError> {
    if camera.image() != model.image {
        return Err(PlaybackError::ImageSize {
            model: model.image,
            camera: camera.image(),
        });
    }
    let mut target = robot.status().commanded_mm;
    let workspace = TaughtWorkspace::of(&model.envelope, config.workspace_margin_mm);
    if !workspace.contains([target[0], target[1]]) {
        return Err(PlaybackError::StartOutsideTaughtWorkspace {
            hand_mm: [target[0], target[1]],
            workspace,
        });
    }
    let mut policy = match prepared {
        Some(prepared) if prepared.projector().precision() == config.precision => {
            prepared.for_next_playback(model)
        }
        _ => Policy::new(model, config.precision)?,
    };
    let mut monitor = SafetyMonitor::for_model(config, model);
    let mut frame = vec![0u8; model.image.pixels()];
    let mut previous = [0f32; 2];
    let mut path = Vec::new();
    let mut refused = RefusedGoalViews::default();
    let residual_threshold = model
        .goal_residual
        .as_ref()
        .map_or(0.0, |residual| residual.threshold);
    let mut timing = Timing(Vec::new());
    let started = Instant::now();
    loop {
        let waiting = Instant::now();
        // No frame, no decision: hold the arm before reporting why.
        camera.capture(&mut frame).inspect_err(|_| robot.halt())?;
        let computing = Instant::now();
        let frame_wait = computing - waiting;
        let status = robot.status();
        let hand = [status.feedback.x, status.feedback.y];
        path.push(hand);
        let step = policy
            .step(&frame, previous, hand)
            .inspect_err(|_| robot.halt())?;
        let errors = (
            step.termination.score_error,
            step.termination.position_error_mm,
        );
        refused.observe(&step.termination, residual_threshold);
        if step.reached_goal {
            let closest = monitor.closest_view();
            let closest = if errors.0 < closest.0 {
                (errors.0, path.len() as u64)
            } else {
                closest
            };
            return Ok(timing.outcome(
                StopCause::Terminated,
                started,
                errors,
                closest,
                path,
                refused,
            ));
        }
        let operator_stop = match teleop.as_deref_mut() {
            Some(device) => {
                let input = device.poll()?;
                input.emergency_stop || input.stop_episode
            }
            None => false,
        };
        let divergence_mm = (status.feedback.x - status.commanded_mm[0])
            .hypot(status.feedback.y - status.commanded_mm[1]);
        let compute = computing.elapsed();
        timing.0.push(compute.as_secs_f64() * 1e3);
        let tick = TickObservation {
            frame_wait,
            compute,
            novelty: step.novelty,
            divergence_mm,
            operator_stop,
            steps: path.len() as u64,
            score_error: errors.0,
            position_error_mm: errors.1,
            hand_mm: hand,
        };
        if let Some(cause) = monitor.check(&tick) {
            robot.halt();
            let closest = monitor.closest_view();
            return Ok(timing.outcome(cause, started, errors, closest, path, refused));
        }
        let movement = clamp_step(config, &model.envelope, step.movement);
        if let Err(cause) = advance_target(&workspace, &mut target, movement) {
            robot.halt();
            let closest = monitor.closest_view();
            return Ok(timing.outcome(cause, started, errors, closest, path, refused));
        }
        robot.set_target(target)?;
        previous = movement;
    }
}

/// Conventional teaching/playback: the episode's movements, open loop,
/// one per frame.
pub fn replay(
    config: &PlaybackConfig,
    episode: &EpisodeReader,
    camera: &mut dyn CameraSource,
    robot: &RobotDriver,
) -> Result<PlaybackOutcome, PlaybackError> {
    let mut frame = vec![0u8; camera.image().pixels()];
    let mut target = robot.status().commanded_mm;
    let mut path = Vec::new();
    let mut timing = Timing(Vec::new());
    // Open loop: no view to judge, so no novelty level and no watchdog.
    let mut monitor = SafetyMonitor::new(config, f32::INFINITY, Vec::new());
    let started = Instant::now();
    for sequence in 0..episode.steps() {
        let waiting = Instant::now();
        camera.capture(&mut frame).inspect_err(|_| robot.halt())?;
        let computing = Instant::now();
        let status = robot.status();
        path.push([status.feedback.x, status.feedback.y]);
        let movement = episode.step(sequence)?.movement_mm;
        target[0] += movement[0];
        target[1] += movement[1];
        robot.set_target(target)?;
        let compute = computing.elapsed();
        timing.0.push(compute.as_secs_f64() * 1e3);
        let divergence_mm = (status.feedback.x - status.commanded_mm[0])
            .hypot(status.feedback.y - status.commanded_mm[1]);
        let tick = TickObservation {
            frame_wait: computing - waiting,
            compute,
            novelty: 0.0,
            divergence_mm,
            operator_stop: false,
            steps: path.len() as u64,
            score_error: f32::NAN,
            position_error_mm: f32::NAN,
            hand_mm: [status.feedback.x, status.feedback.y],
        };
        let none = (f32::NAN, f32::NAN);
        if let Some(cause) = monitor.check(&tick) {
            robot.halt();
            return Ok(timing.outcome(
                cause,
                started,
                none,
                (f32::NAN, 0),
                path,
                RefusedGoalViews::default(),
            ));
        }
    }
    Ok(timing.outcome(
        StopCause::ReplayEnded,
        started,
        (f32::NAN, f32::NAN),
        (f32::NAN, 0),
        path,
        RefusedGoalViews::default(),
    ))
}

#[cfg(test)]
pub(crate) mod tests;
