//! Eq. 3's thresholds read off the demonstrations (the paper's Fig. 4, made
//! automatically for every model).
//!
//! The paper set T_S = 400 and T_P = 1.5 mm by hand from the dE_S-dE_P
//! relation of preliminary pushes. Each demonstration is such a push: on its
//! final approach the hand carries the part to where the demonstration
//! ended, so dE_P (hand to the goal's hand) says how far the part still has
//! to go, and dE_S at that moment is how different the view of a part that
//! far off looks. A cell has both (views and the arm's own position); the
//! part's pose is never used.
//!
//! - T_P is the task's tolerance: the hand must be that near where a
//!   demonstration ended.
//! - T_S is dE_S where the final approach crosses dE_P = T_P, interpolated
//!   between the two frames around the crossing, the smallest over the
//!   demonstrations (the strictest view of "that far off"), and never less
//!   than `floor_factor` times the noise floor (dE_S of the held goal views:
//!   camera noise and flicker), so a part at the goal can pass.
//!
//! Ending at eq. 3's first crossing would end every playback as far from
//! the goal as the thresholds allow; playback instead ends at the view's
//! closest approach inside eq. 3 ([`crate::termination::Settling`]), so
//! the thresholds only have to refuse what is not the goal.

use vtp_proto::{Calibration, CalibrationCurve};

/// What the calibration is asked for.
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrationSettings {
    /// The hand distance from a goal the task must reach, mm (T_P).
    pub tolerance_mm: f32,
    /// Ticks inside eq. 3 without a closer view before playback ends.
    pub settle_ticks: u32,
    /// A frame with the hand this near its goal counts as held there (for
    /// the noise floor), mm.
    pub hold_mm: f32,
    /// T_S is at least this many noise floors.
    pub floor_factor: f32,
    /// A goal view's residual may be this many times the largest residual
    /// of the demonstrations' held goal views (see
    /// [`vtp_proto::GoalResidual`]).
    pub residual_factor: f32,
    /// The final approach's direction is taken from the hand this far from
    /// its goal, mm.
    pub approach_mm: f32,
    /// T_S given explicitly: used instead of the one read off, which then
    /// need not exist (demonstrations that never approach from farther
    /// than the tolerance still calibrate the rest).
    pub score_threshold: Option<f32>,
    /// The tolerance was given explicitly (`--t-p`), not the default.
    pub tolerance_given: bool,
}

impl Default for CalibrationSettings {
    fn default() -> Self {
        CalibrationSettings {
            tolerance_mm: DEFAULT_TOLERANCE_MM,
            settle_ticks: DEFAULT_SETTLE_TICKS,
            hold_mm: 0.05,
            floor_factor: 3.0,
            residual_factor: DEFAULT_RESIDUAL_FACTOR,
            approach_mm: 10.0,
            score_threshold: None,
            tolerance_given: false,
        }
    }
}

/// The task's tolerance by default, mm. Read off the simulated cell's
/// demonstrations it gives T_S of about 280-370 (the paper chose 400 with
/// T_P = 1.5 mm by hand). It is tighter than the part's 2 mm success
/// margin because near the goal the hand, not the part, dominates dE_S:
/// two demonstrations that both put the part within 0.3 mm of the goal
/// differ by dE_S ~400 with their hands 2 mm apart, and at 1.5 mm (T_S
/// ~390) a part pushed 2.8 mm off to the side, the hand at the goal, was
/// taken for done. Playback ends at the closest approach, so a tight T_S
/// costs no accuracy.
pub const DEFAULT_TOLERANCE_MM: f32 = 1.0;
/// How many times the held goal views' residual a goal view may have.
/// Measured on the simulated cell with the demo's models (floors 1.62 to
/// 1.97 gray levels), on views they never saw with the hand where a
/// demonstration ended: the part at the goal 1.06-1.14 times the floor;
/// under darker lamps with either lighting measure 1.7 times; moved 2 mm
/// across 2.7-2.8 times (3.5 with normalization); turned 3 deg 2.2-2.3
/// times, 6 deg 3.0-3.2, 10 deg 3.9-4.0, 13 deg 4.2-4.5. At 2.5 a part
/// placed 1.4 mm off was refused (a false stop in the demo); 3 refuses a
/// part turned 6 deg or more, which dE_S passed (about 200 against T_S
/// about 280 at 13 deg).
pub const DEFAULT_RESIDUAL_FACTOR: f32 = 3.0;

/// Ticks inside eq. 3 without a closer view before playback ends: long
/// enough to see the view stop improving through camera noise (a frame's
/// dE_S changes by tens of gray levels per 0.1 mm near the goal, noise by
/// a few), short enough that a push going on past the goal moves the part
/// only a few tenths of a millimetre more.
pub const DEFAULT_SETTLE_TICKS: u32 = 3;

/// One demonstration as calibration sees it: per captured frame, dE_S
/// against its goal view and the hand position.
#[derive(Clone, Debug)]
pub struct DemonstrationErrors<'a> {
    /// dE_S of each frame against the demonstration's goal view.
    pub score_errors: &'a [f32],
    /// Hand position at each frame, mm; the last one is the goal's.
    pub hand_mm: &'a [[f32; 2]],
}

/// Thresholds and the data they were read from.
#[derive(Clone, Debug, PartialEq)]
pub struct Calibrated {
    /// T_S.
    pub score_threshold: f32,
    /// T_P, mm.
    pub position_threshold_mm: f32,
    /// What is stored in the model (approach directions per
    /// demonstration, in demonstration order).
    pub calibration: Calibration,
}

/// Why the demonstrations cannot calibrate eq. 3.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error("no demonstrations to calibrate eq. 3 from")]
    NoDemonstrations,
    #[error("demonstration {demonstration}: {scores} view errors for {hands} hand positions")]
    Lengths {
        demonstration: usize,
        scores: usize,
        hands: usize,
    },
    #[error(
        "no demonstration approaches its goal from farther than the {tolerance_mm} mm tolerance, so T_S cannot be read off; give T_S and T_P explicitly (--t-s, --t-p)"
    )]
    NoApproach { tolerance_mm: f32 },
    #[error("the tolerance must be a positive number of mm, not {0}")]
    Tolerance(f32),
}

/// Reads T_S and T_P off the demonstrations (see the module docs).
pub fn calibrate(
    demonstrations: &[DemonstrationErrors<'_>],
    settings: &CalibrationSettings,
) -> Result<Calibrated, CalibrationError> {
    if !(settings.tolerance_mm.is_finite() && settings.tolerance_mm > 0.0) {
        return Err(CalibrationError::Tolerance(settings.tolerance_mm));
    }
    if demonstrations.is_empty() {
        return Err(CalibrationError::NoDemonstrations);
    }
    let mut curves = Vec::with_capacity(demonstrations.len());
    let mut approach_directions = Vec::with_capacity(demonstrations.len());
    let mut crossings = Vec::new();
    let mut noise_floor = 0f32;
    for (index, demo) in demonstrations.iter().enumerate() {
        if demo.score_errors.len() != demo.hand_mm.len() || demo.hand_mm.is_empty() {
            return Err(CalibrationError::Lengths {
                demonstration: index,
                scores: demo.score_errors.len(),
                hands: demo.hand_mm.len(),
            });
        }
        let goal = *demo.hand_mm.last().expect("checked non-empty");
        let distances: Vec<f32> = demo
            .hand_mm
            .iter()
            .map(|hand| crate::termination::position_error(*hand, goal))
            .collect();
        // The goal frame itself is 0 by construction; the others held at
        // the goal show the noise.
        let last = distances.len() - 1;
        for step in 0..last {
            if distances[step] <= settings.hold_mm {
                noise_floor = noise_floor.max(demo.score_errors[step]);
            }
        }
        if let Some(value) = crossing(demo.score_errors, &distances, settings.tolerance_mm) {
            crossings.push(value);
        }
        approach_directions.push(approach_direction(
            demo.hand_mm,
            &distances,
            settings.approach_mm,
        ));
        curves.push(CalibrationCurve {
            score_errors: demo.score_errors.to_vec(),
            position_errors_mm: distances,
        });
    }
    let score_threshold = match settings.score_threshold {
        Some(given) => given,
        None => {
            let read_off = crossings.iter().copied().fold(f32::INFINITY, f32::min);
            if !read_off.is_finite() {
                return Err(CalibrationError::NoApproach {
                    tolerance_mm: settings.tolerance_mm,
                });
            }
            read_off.max(settings.floor_factor * noise_floor)
        }
    };
    Ok(Calibrated {
        score_threshold,
        position_threshold_mm: settings.tolerance_mm,
        calibration: Calibration {
            tolerance_mm: settings.tolerance_mm,
            noise_floor,
            explicit: settings.score_threshold.is_some() || settings.tolerance_given,
            settle_ticks: settings.settle_ticks,
            approach_directions,
            curves,
        },
    })
}

/// dE_S where the final approach crosses `tolerance` (the last step from
/// at least `tolerance` to below it), interpolated linearly in dE_P.
fn crossing(score_errors: &[f32], distances: &[f32], tolerance: f32) -> Option<f32> {
    let step = (1..distances.len())
        .rev()
        .find(|&step| distances[step - 1] >= tolerance && distances[step] < tolerance)?;
    let (far, near) = (distances[step - 1], distances[step]);
    let fraction = if far > near {
        (far - tolerance) / (far - near)
    } else {
        0.0
    };
    Some(score_errors[step - 1] + fraction * (score_errors[step] - score_errors[step - 1]))
}

/// Unit direction from the hand's last position at least `from_mm` from
/// the goal to the goal (from the first position if it never was that
/// far); (0, 0) if the hand never moved.
fn approach_direction(hand_mm: &[[f32; 2]], distances: &[f32], from_mm: f32) -> [f32; 2] {
    let goal = hand_mm[hand_mm.len() - 1];
    let start = (0..distances.len())
        .rev()
        .find(|&step| distances[step] >= from_mm)
        .unwrap_or(0);
    let (dx, dy) = (goal[0] - hand_mm[start][0], goal[1] - hand_mm[start][1]);
    let length = dx.hypot(dy);
    if length > 1e-3 {
        [dx / length, dy / length]
    } else {
        [0.0, 0.0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A push along x from 20 mm to the goal at x = 100 in 0.5 mm steps,
    /// then held for 10 frames; dE_S = 300 per mm, plus `noise` on held
    /// frames.
    fn push(slope: f32, noise: f32) -> (Vec<f32>, Vec<[f32; 2]>) {
        let mut scores = Vec::new();
        let mut hands = Vec::new();
        let mut x = 80.0f32;
        while x < 100.0 {
            hands.push([x, 5.0]);
            scores.push(slope * (100.0 - x));
            x += 0.5;
        }
        for held in 0..10 {
            hands.push([100.0, 5.0]);
            scores.push(if held == 9 { 0.0 } else { noise });
        }
        (scores, hands)
    }

    fn calibrate_one(
        scores: &[f32],
        hands: &[[f32; 2]],
        settings: &CalibrationSettings,
    ) -> Result<Calibrated, CalibrationError> {
        calibrate(
            &[DemonstrationErrors {
                score_errors: scores,
                hand_mm: hands,
            }],
            settings,
        )
    }

    #[test]
    fn thresholds_are_read_off_the_approach_at_the_tolerance() {
        let (scores, hands) = push(300.0, 4.0);
        let (steep_scores, steep_hands) = push(500.0, 2.0);
        let calibrated = calibrate(
            &[
                DemonstrationErrors {
                    score_errors: &scores,
                    hand_mm: &hands,
                },
                DemonstrationErrors {
                    score_errors: &steep_scores,
                    hand_mm: &steep_hands,
                },
            ],
            &CalibrationSettings::default(),
        )
        .unwrap();
        // 1 mm on the 300/mm push is 300; the steeper one gives 500; the
        // smaller is kept. The floor is the noisier demonstration's 4.
        assert!((calibrated.score_threshold - 300.0).abs() < 1e-3);
        assert_eq!(calibrated.position_threshold_mm, 1.0);
        assert_eq!(calibrated.calibration.noise_floor, 4.0);
        assert_eq!(calibrated.calibration.approach_directions[0], [1.0, 0.0]);
        assert_eq!(calibrated.calibration.curves.len(), 2);
        assert_eq!(calibrated.calibration.curves[0].position_errors_mm[0], 20.0);
    }

    #[test]
    fn interpolates_between_the_frames_around_the_crossing() {
        // dE_P 3 -> 0 mm in one step, dE_S 900 -> 0: at 1 mm, 300.
        let scores = [900.0, 0.0, 0.0];
        let hands = [[97.0, 0.0], [100.0, 0.0], [100.0, 0.0]];
        let calibrated = calibrate_one(&scores, &hands, &CalibrationSettings::default()).unwrap();
        assert!((calibrated.score_threshold - 300.0).abs() < 1e-3);
        assert!(!calibrated.calibration.explicit);
    }

    #[test]
    fn the_noise_floor_bounds_t_s_from_below() {
        let (scores, hands) = push(200.0, 250.0);
        let calibrated = calibrate_one(&scores, &hands, &CalibrationSettings::default()).unwrap();
        assert_eq!(calibrated.score_threshold, 750.0);
    }

    #[test]
    fn a_demonstration_that_never_approaches_cannot_calibrate() {
        let scores = [10.0, 5.0, 0.0];
        let hands = [[99.5, 0.0], [99.8, 0.0], [100.0, 0.0]];
        let error = calibrate_one(&scores, &hands, &CalibrationSettings::default()).unwrap_err();
        assert!(matches!(error, CalibrationError::NoApproach { .. }));
        assert!(error.to_string().contains("--t-s"), "{error}");
        // With T_S given, the rest is still calibrated, and says so.
        let given = calibrate_one(
            &scores,
            &hands,
            &CalibrationSettings {
                score_threshold: Some(350.0),
                ..CalibrationSettings::default()
            },
        )
        .unwrap();
        assert_eq!(given.score_threshold, 350.0);
        assert_eq!(given.position_threshold_mm, 1.0);
        assert!(given.calibration.explicit);
        assert_eq!(given.calibration.curves[0].position_errors_mm[0], 0.5);
        assert_eq!(
            calibrate(&[], &CalibrationSettings::default()),
            Err(CalibrationError::NoDemonstrations)
        );
    }
}
