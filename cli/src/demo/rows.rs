//! The rows of the demo's tables: which experiment each playback belongs
//! to ([`RowKind`], what the targets, the report and the figures select
//! by) and what it measured ([`EvaluationSummary`]).

use serde::Serialize;
use vtp_edge::evaluation::Evaluation;
use vtp_edge::playback::StopCause;
use vtp_proto::LightingMeasure;
use vtp_proto::ids::CellId;
use vtp_sim::lamps::Lamps;

/// A job's lighting measure, as the tables name it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Lighting {
    None,
    Normalization,
    Diversification,
}

impl Lighting {
    pub fn of(measure: &LightingMeasure) -> Lighting {
        match measure {
            LightingMeasure::None => Lighting::None,
            LightingMeasure::Normalize => Lighting::Normalization,
            LightingMeasure::Diversify { .. } => Lighting::Diversification,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Lighting::None => "none",
            Lighting::Normalization => "normalization",
            Lighting::Diversification => "diversification",
        }
    }
}

/// The lamps of a playback: the paper's two conditions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LampsName {
    Original,
    Darker,
}

impl LampsName {
    pub fn as_str(self) -> &'static str {
        match self {
            LampsName::Original => "original",
            LampsName::Darker => "darker",
        }
    }

    pub fn lamps(self) -> Lamps {
        match self {
            LampsName::Original => Lamps::original(),
            LampsName::Darker => Lamps::darker(),
        }
    }
}

/// A start of the tables that has a name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NamedStart {
    /// Demonstration `0` or `1`'s own start.
    Demonstration(usize),
    /// Halfway between them.
    Midpoint,
}

impl NamedStart {
    fn label(self) -> String {
        match self {
            NamedStart::Demonstration(index) => format!("demonstration {} start", index + 1),
            NamedStart::Midpoint => "midpoint".into(),
        }
    }
}

/// Which experiment a row of the tables belongs to: what the targets, the
/// report and the figures select rows by.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RowKind {
    /// The two-demonstration model (closed loop) from a named start
    /// (Fig. 6, 7).
    Played(NamedStart),
    /// Conventional teaching/playback: demonstration `demonstration`'s
    /// movements replayed open loop from a named start.
    Replayed {
        from: NamedStart,
        demonstration: usize,
    },
    /// A start of the Fig. 8 grid, inside the demonstrations' range or not.
    Spread { inside: bool },
    /// A start of the trust spread, the hand at home or behind the block.
    Trust { hand_at_home: bool },
    /// Demonstration 1's model under a lighting measure (Table I).
    Lighting(Lighting),
    /// The fleet story's playback of `version` on `cell`.
    FleetStory { cell: CellId, version: String },
}

impl RowKind {
    /// A playback of a model (everything but the open-loop replays).
    pub fn is_closed_loop(&self) -> bool {
        !matches!(self, RowKind::Replayed { .. })
    }

    /// The model of both demonstrations from one of their starts.
    pub fn is_from_a_demonstrations_start(&self) -> bool {
        matches!(self, RowKind::Played(NamedStart::Demonstration(_)))
    }

    fn label(&self) -> String {
        match self {
            RowKind::Played(from) => format!("{}, vtp", from.label()),
            RowKind::Replayed {
                from,
                demonstration,
            } => format!(
                "{}, conventional (replay of demonstration {})",
                from.label(),
                demonstration + 1
            ),
            RowKind::Spread { inside: true } => "inside".into(),
            RowKind::Spread { inside: false } => "outside".into(),
            RowKind::Trust { hand_at_home: true } => "trust, hand at home".into(),
            RowKind::Trust {
                hand_at_home: false,
            } => "trust, hand behind the block".into(),
            RowKind::Lighting(measure) => measure.as_str().into(),
            RowKind::FleetStory { cell, version } => {
                format!("{cell}, {version} from its demonstration's start")
            }
        }
    }

    /// Whether the start lies inside the demonstrations' range, where the
    /// experiment says.
    fn inside(&self) -> Option<bool> {
        match self {
            RowKind::Played(_) | RowKind::Replayed { .. } | RowKind::FleetStory { .. } => {
                Some(true)
            }
            RowKind::Spread { inside } => Some(*inside),
            RowKind::Trust { .. } | RowKind::Lighting(_) => None,
        }
    }
}

/// One playback of the tables.
#[derive(Serialize)]
pub struct Row {
    #[serde(skip)]
    pub kind: RowKind,
    /// The kind in words, for people and the summary.
    pub label: String,
    pub lamps: LampsName,
    pub inside: Option<bool>,
    #[serde(flatten)]
    pub result: EvaluationSummary,
}

impl Row {
    pub fn new(kind: RowKind, lamps: LampsName, evaluation: &Evaluation) -> Row {
        Row {
            label: kind.label(),
            inside: kind.inside(),
            kind,
            lamps,
            result: evaluation.into(),
        }
    }
}

/// What one playback measured, for the summary and the report.
#[derive(Clone, Serialize)]
pub struct EvaluationSummary {
    pub start: [f32; 3],
    /// Where the hand started, mm.
    pub hand_start_mm: [f32; 2],
    pub terminated: bool,
    /// Why it stopped, in its stable serialised form (`kind` + numbers).
    pub cause: StopCause,
    /// The same in words.
    pub cause_text: String,
    /// Eq. 3 ended it with the part more than 2 mm or 3 deg off.
    pub false_success: bool,
    /// A stop of a playback that had placed the part.
    pub false_stop: bool,
    /// Not ended by eq. 3, and stopped within 3 s of its closest view.
    pub stopped_promptly: bool,
    /// Seconds from the closest view to a goal view to the end.
    pub seconds_after_closest: f64,
    /// How far the block ended past the goal, mm.
    pub past_goal_mm: f32,
    pub positional_error_mm: f32,
    pub orientational_error_deg: f32,
    pub steps: u64,
    pub hand_path_mm: Vec<[f32; 2]>,
    pub compute_ms_median: f64,
    pub compute_ms_p99: f64,
    /// See `PlaybackOutcome::compute_ms_histogram`.
    pub compute_ms_histogram: Vec<u32>,
}

impl From<&Evaluation> for EvaluationSummary {
    fn from(e: &Evaluation) -> Self {
        EvaluationSummary {
            start: [
                e.start.block.x_mm,
                e.start.block.y_mm,
                e.start.block.theta_rad.to_degrees(),
            ],
            hand_start_mm: e.start.hand_mm,
            terminated: e.terminated,
            cause: e.cause.clone(),
            cause_text: match e.outcome.refused_goal_views.ticks {
                0 => e.cause.to_string(),
                _ => format!("{}; {}", e.cause, e.outcome.refused_goal_views),
            },
            false_success: e.false_success(),
            false_stop: e.false_stop(),
            stopped_promptly: e.stopped_promptly(),
            seconds_after_closest: e.after_closest_s(),
            past_goal_mm: e.past_goal_mm,
            positional_error_mm: e.positional_error_mm,
            orientational_error_deg: e.orientational_error_deg,
            steps: e.steps,
            hand_path_mm: e.outcome.hand_path_mm.clone(),
            compute_ms_median: e.outcome.compute_ms_median,
            compute_ms_p99: e.outcome.compute_ms_p99,
            compute_ms_histogram: e.outcome.compute_ms_histogram.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The labels are the summary's stable names of the rows (`--json`
    /// readers and the report match them); the kinds decide everything
    /// else.
    #[test]
    fn each_kind_has_its_label_and_its_place_in_the_counts() {
        let cell: CellId = "cell-2".parse().unwrap();
        let cases = [
            (
                RowKind::Played(NamedStart::Demonstration(0)),
                "demonstration 1 start, vtp",
                Some(true),
            ),
            (
                RowKind::Replayed {
                    from: NamedStart::Midpoint,
                    demonstration: 0,
                },
                "midpoint, conventional (replay of demonstration 1)",
                Some(true),
            ),
            (RowKind::Spread { inside: false }, "outside", Some(false)),
            (
                RowKind::Trust { hand_at_home: true },
                "trust, hand at home",
                None,
            ),
            (
                RowKind::Lighting(Lighting::Diversification),
                "diversification",
                None,
            ),
            (
                RowKind::FleetStory {
                    cell,
                    version: "push@2".into(),
                },
                "cell-2, push@2 from its demonstration's start",
                Some(true),
            ),
        ];
        for (kind, label, inside) in cases {
            assert_eq!(kind.label(), label);
            assert_eq!(kind.inside(), inside, "{label}");
            assert_eq!(
                kind.is_closed_loop(),
                !matches!(kind, RowKind::Replayed { .. }),
                "{label}"
            );
        }
        assert!(RowKind::Played(NamedStart::Demonstration(1)).is_from_a_demonstrations_start());
        assert!(!RowKind::Played(NamedStart::Midpoint).is_from_a_demonstrations_start());
    }
}
