//! Why a playback stopped, in a stable serialised form and in words.

use super::{TICKS_PER_SECOND, TaughtWorkspace};
use serde::Serialize;

/// Why playback stopped. Serialised with its kind in snake case under
/// `"kind"` and its numbers beside it (a stable form for JSON readers);
/// `Display` says it in words for people.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum StopCause {
    /// Eq. 3 held: the goal is reached.
    Terminated,
    /// The view is unlike anything taught (novelty above the level).
    Novelty { novelty: f32, limit: f32 },
    /// The hand does not follow the command (collision, slip).
    Divergence { divergence_mm: f32, limit_mm: f32 },
    /// No frame in time.
    FrameTimeout { waited_ms: f64, limit_ms: f64 },
    /// A tick's computation took too long.
    LoopOverrun { compute_ms: f64, limit_ms: f64 },
    /// The operator pressed stop or emergency stop.
    Operator,
    /// The watchdog: neither the view nor the hand came closer to a goal
    /// for `seconds`; the closest view was `closest_score_error` (dE_S) at
    /// `closest_step`.
    NoProgress {
        seconds: f32,
        closest_score_error: f32,
        closest_step: u64,
    },
    /// The hand went `past_mm` past every goal along its demonstration's
    /// approach: the part is being pushed past the goal.
    Overrun { past_mm: f32, limit_mm: f32 },
    /// The hand, after coming within `closest_mm` of a goal, is
    /// `retreated_mm` farther from every goal.
    Retreat { retreated_mm: f32, closest_mm: f32 },
    /// With the hand `hand_mm` from the goal the view was `fraction` of
    /// the demonstrations' dE_S there: the part is ahead of the hand.
    PartAhead { fraction: f32, hand_mm: f32 },
    /// The next target lay outside the workspace the demonstrations
    /// covered (plus the margin); the hand was held where it was.
    OutsideTaughtWorkspace {
        target_mm: [f32; 2],
        workspace: TaughtWorkspace,
    },
    /// The time limit passed.
    TimeLimit { steps: u64 },
    /// A replayed episode ended.
    ReplayEnded,
}

impl StopCause {
    /// Whether the robot was halted for it (everything but reaching the
    /// goal or the end of a replay).
    pub fn is_safety_stop(&self) -> bool {
        !matches!(self, StopCause::Terminated | StopCause::ReplayEnded)
    }

    /// A short name of the kind, without numbers, for tallies.
    pub fn name(&self) -> &'static str {
        match self {
            StopCause::Terminated => "reached the goal",
            StopCause::Novelty { .. } => "novelty stop",
            StopCause::Divergence { .. } => "divergence stop",
            StopCause::FrameTimeout { .. } => "camera timeout",
            StopCause::LoopOverrun { .. } => "loop overrun",
            StopCause::Operator => "operator stop",
            StopCause::NoProgress { .. } => "no progress",
            StopCause::Overrun { .. } => "overrun",
            StopCause::Retreat { .. } => "moving away",
            StopCause::PartAhead { .. } => "part ahead of the hand",
            StopCause::OutsideTaughtWorkspace { .. } => "outside the taught workspace",
            StopCause::TimeLimit { .. } => "time limit",
            StopCause::ReplayEnded => "replay ended",
        }
    }
}

impl std::fmt::Display for StopCause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopCause::Terminated => write!(f, "reached the goal (eq. 3 held)"),
            StopCause::Novelty { novelty, limit } => write!(
                f,
                "the view is unlike anything taught (novelty {novelty:.3}, limit {limit:.3})"
            ),
            StopCause::Divergence {
                divergence_mm,
                limit_mm,
            } => write!(
                f,
                "the hand does not follow the command ({divergence_mm:.1} mm off, limit {limit_mm:.1} mm): a collision or a slip"
            ),
            StopCause::FrameTimeout {
                waited_ms,
                limit_ms,
            } => write!(
                f,
                "no camera frame for {waited_ms:.0} ms (limit {limit_ms:.0} ms)"
            ),
            StopCause::LoopOverrun {
                compute_ms,
                limit_ms,
            } => write!(
                f,
                "a control tick took {compute_ms:.1} ms (limit {limit_ms:.1} ms)"
            ),
            StopCause::Operator => write!(f, "stopped by the operator"),
            StopCause::NoProgress {
                seconds,
                closest_score_error,
                closest_step,
            } => write!(
                f,
                "no progress towards the goal for {seconds:.1} s (closest view dE_S {closest_score_error:.0} at step {closest_step})"
            ),
            StopCause::Overrun { past_mm, limit_mm } => write!(
                f,
                "the hand went {past_mm:.1} mm past the goal (limit {limit_mm:.1} mm): the part is being pushed past it"
            ),
            StopCause::Retreat {
                retreated_mm,
                closest_mm,
            } => write!(
                f,
                "the hand is moving away from the goal ({retreated_mm:.1} mm farther than its closest, {closest_mm:.1} mm): the part is not where it can be pushed to the goal"
            ),
            StopCause::PartAhead { fraction, hand_mm } => write!(
                f,
                "the view is nearer the goal than the hand is ({:.0} % of the demonstrations' dE_S with the hand {hand_mm:.1} mm from the goal, less T_P): the part is ahead of the hand, not in it",
                fraction * 100.0
            ),
            StopCause::OutsideTaughtWorkspace {
                target_mm,
                workspace,
            } => write!(
                f,
                "the next target ({:.1}, {:.1}) mm lies outside the taught workspace ({workspace}); the hand was held",
                target_mm[0], target_mm[1]
            ),
            StopCause::TimeLimit { steps } => write!(
                f,
                "time limit: {steps} steps ({:.0} s) without reaching the goal",
                *steps as f64 / TICKS_PER_SECOND
            ),
            StopCause::ReplayEnded => write!(f, "the recorded episode ended"),
        }
    }
}
