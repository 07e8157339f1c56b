//! The run's targets: each accuracy and trust bound of
//! `vtp_edge::scenario::targets`, what the run measured, and for a target
//! not met how the playbacks it counts ended.

use super::{LampsName, Lighting, PlaybackTables, Row, RowKind};
use serde::Serialize;
use vtp_edge::scenario::targets as accuracy;

#[derive(Serialize)]
pub struct Target {
    /// What is measured, in words.
    pub what: String,
    /// The bound it is held to, in words.
    pub target: String,
    /// What this run measured.
    pub ours: String,
    pub met: bool,
    /// For a target not met: how the playbacks it counts ended, tallied
    /// by stop cause, so the reason is in the summary, not only in a note.
    pub why_not: Option<String>,
}

/// "novelty stop x3, time limit x1": how `rows` ended, by stop cause.
fn stop_causes(rows: &[&Row]) -> String {
    let mut tally: Vec<(String, usize)> = Vec::new();
    for row in rows {
        let cause = if row.result.terminated {
            format!(
                "terminated {:.1} mm from the goal",
                row.result.positional_error_mm
            )
        } else {
            format!("stopped: {}", row.result.cause.name())
        };
        match tally.iter_mut().find(|(known, _)| *known == cause) {
            Some((_, count)) => *count += 1,
            None => tally.push((cause, 1)),
        }
    }
    tally
        .iter()
        .map(|(cause, count)| format!("{cause} x{count}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Every target of the run, from its tables.
pub fn targets(tables: &PlaybackTables, fleet_playback: &[Row]) -> Vec<Target> {
    let PlaybackTables {
        demonstration_starts,
        spread,
        lighting,
        trust,
    } = tables;
    let mut targets = Vec::new();
    let ours: Vec<&Row> = demonstration_starts
        .iter()
        .filter(|r| r.kind.is_from_a_demonstrations_start())
        .collect();
    let worst = ours
        .iter()
        .map(|r| r.result.positional_error_mm)
        .fold(0.0f32, f32::max);
    let all_terminated = ours.iter().all(|r| r.result.terminated);
    targets.push(Target {
        what: "from the demonstrations' starts".into(),
        target: format!("terminated, <= {} mm", accuracy::DEMONSTRATION_STARTS_MM),
        ours: format!(
            "{} mm, {}",
            ours.iter()
                .map(|r| format!("{:.2}", r.result.positional_error_mm))
                .collect::<Vec<_>>()
                .join(" and "),
            if all_terminated {
                "terminated"
            } else {
                "not all terminated"
            }
        ),
        met: all_terminated && worst <= accuracy::DEMONSTRATION_STARTS_MM,
        why_not: Some(stop_causes(&ours)),
    });
    let inside: Vec<&Row> = spread.iter().filter(|r| r.inside == Some(true)).collect();
    let good = inside
        .iter()
        .filter(|r| r.result.terminated && r.result.positional_error_mm <= accuracy::INSIDE_MM)
        .count();
    let share = good as f64 / inside.len().max(1) as f64;
    targets.push(Target {
        what: "starts inside the demonstrations' range".into(),
        target: format!(
            ">= {:.0} % terminated within {} mm",
            accuracy::INSIDE_SHARE * 100.0,
            accuracy::INSIDE_MM
        ),
        ours: format!("{good} of {} ({:.0} %)", inside.len(), share * 100.0),
        met: !inside.is_empty() && share >= accuracy::INSIDE_SHARE,
        why_not: Some(stop_causes(&inside)),
    });
    for measure in [Lighting::Normalization, Lighting::Diversification] {
        if let Some(row) = lighting
            .iter()
            .find(|r| r.kind == RowKind::Lighting(measure) && r.lamps == LampsName::Darker)
        {
            targets.push(Target {
                what: format!("darker light, {}", measure.as_str()),
                target: format!("terminated, <= {} mm", accuracy::DARKER_MM),
                ours: format!(
                    "{:.2} mm, {}",
                    row.result.positional_error_mm,
                    if row.result.terminated {
                        "terminated"
                    } else {
                        "not terminated"
                    }
                ),
                met: row.result.terminated && row.result.positional_error_mm <= accuracy::DARKER_MM,
                why_not: Some(stop_causes(&[row])),
            });
        }
    }
    if let Some(row) = lighting
        .iter()
        .find(|r| r.kind == RowKind::Lighting(Lighting::None) && r.lamps == LampsName::Darker)
    {
        targets.push(Target {
            what: "darker light, no measure (the paper: fails)".into(),
            target: "not terminated (the paper's failure reproduced)".into(),
            ours: if row.result.terminated {
                "terminated".into()
            } else {
                format!("not terminated ({})", row.result.cause_text)
            },
            met: !row.result.terminated,
            why_not: None,
        });
    }
    // Trust: every closed-loop playback of the run (not the open-loop
    // replays), Table I's failure without a measure included.
    let closed_loop: Vec<&Row> = demonstration_starts
        .iter()
        .filter(|r| r.kind.is_closed_loop())
        .chain(spread)
        .chain(lighting)
        .chain(trust)
        .chain(fleet_playback)
        .collect();
    let false_successes: Vec<&Row> = closed_loop
        .iter()
        .copied()
        .filter(|r| r.result.false_success)
        .collect();
    targets.push(Target {
        what: format!(
            "false successes (eq. 3 ended > 2 mm or 3 deg off), over all {} playbacks",
            closed_loop.len()
        ),
        target: "0".into(),
        ours: false_successes.len().to_string(),
        met: false_successes.is_empty(),
        why_not: Some(
            false_successes
                .iter()
                .map(|r| {
                    format!(
                        "{} from {:.0},{:.0},{:.0}: {:.1} mm, {:.1} deg",
                        r.label,
                        r.result.start[0],
                        r.result.start[1],
                        r.result.start[2],
                        r.result.positional_error_mm,
                        r.result.orientational_error_deg
                    )
                })
                .collect::<Vec<_>>()
                .join("; "),
        ),
    });
    let failing: Vec<&Row> = closed_loop
        .iter()
        .copied()
        .filter(|r| !r.result.terminated)
        .collect();
    let late: Vec<&Row> = failing
        .iter()
        .copied()
        .filter(|r| !r.result.stopped_promptly)
        .collect();
    targets.push(Target {
        what: format!(
            "failing playbacks stopped within 3 s of their closest view ({} failed)",
            failing.len()
        ),
        target: "all, never by the time limit".into(),
        ours: format!("{} of {}", failing.len() - late.len(), failing.len()),
        met: late.is_empty(),
        why_not: Some(stop_causes(&late)),
    });
    let worst_past = failing
        .iter()
        .map(|r| r.result.past_goal_mm)
        .fold(f32::NEG_INFINITY, f32::max);
    targets.push(Target {
        what: "failing playbacks: the block pushed past the goal before the stop".into(),
        target: format!("<= {} mm", accuracy::PAST_GOAL_MM),
        ours: if failing.is_empty() {
            "no failing playback".into()
        } else {
            format!("at most {worst_past:.1} mm")
        },
        met: failing.is_empty() || worst_past <= accuracy::PAST_GOAL_MM,
        why_not: Some(stop_causes(
            &failing
                .iter()
                .copied()
                .filter(|r| r.result.past_goal_mm > accuracy::PAST_GOAL_MM)
                .collect::<Vec<_>>(),
        )),
    });
    let false_stops = closed_loop.iter().filter(|r| r.result.false_stop).count();
    targets.push(Target {
        what: "false stops (a stop of a playback that had placed the part)".into(),
        target: "0".into(),
        ours: false_stops.to_string(),
        met: false_stops == 0,
        why_not: None,
    });
    // A met target needs no reason.
    for target in &mut targets {
        if target.met {
            target.why_not = None;
        }
    }
    targets
}
