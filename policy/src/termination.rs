//! The termination condition of playback, eq. 2-3, and where it ends
//! playback ([`Settling`]).

use vtp_proto::{Calibration, Termination};

/// Eq. 2: `dE_S`, the RMS difference between current and goal factor scores.
pub fn score_error(scores: &[f32], goal_scores: &[f32]) -> f32 {
    assert_eq!(scores.len(), goal_scores.len(), "score vector lengths");
    if scores.is_empty() {
        return 0.0;
    }
    let sum: f64 = scores
        .iter()
        .zip(goal_scores)
        .map(|(&a, &b)| {
            let difference = a as f64 - b as f64;
            difference * difference
        })
        .sum();
    (sum / scores.len() as f64).sqrt() as f32
}

/// `dE_P`: distance of the hand from its goal position, in mm.
pub fn position_error(hand_mm: [f32; 2], goal_hand_mm: [f32; 2]) -> f32 {
    (hand_mm[0] - goal_hand_mm[0]).hypot(hand_mm[1] - goal_hand_mm[1])
}

/// Both errors and the verdict of eq. 3.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TerminationCheck {
    /// dE_S in gray levels, against the goal reported.
    pub score_error: f32,
    /// dE_P in mm, against the goal reported.
    pub position_error_mm: f32,
    /// Index of that goal: the one that holds, or else the nearest one
    /// (smallest `max(dE_S / T_S, dE_P / T_P)`).
    pub goal: usize,
    /// `dE_S < T_S and dE_P < T_P` for some goal, and the view's goal
    /// residual under its threshold where the model has one.
    pub terminated: bool,
    /// The view's goal residual, measured only where dE_S and dE_P held
    /// (see [`crate::residual`]); `None` elsewhere and for models without
    /// one.
    pub residual: Option<f32>,
}

/// Evaluates eq. 3 for the current view and hand position against every
/// goal of the model.
pub fn check(termination: &Termination, scores: &[f32], hand_mm: [f32; 2]) -> TerminationCheck {
    // Among the goals that hold, the one whose view is nearest (so that
    // where playback ends is judged against one goal, not whichever comes
    // first in the list); if none holds, the nearest by closeness.
    let mut holding: Option<TerminationCheck> = None;
    let mut nearest: Option<(f32, TerminationCheck)> = None;
    for (goal, target) in termination.goals.iter().enumerate() {
        let score_error = score_error(scores, &target.scores);
        let position_error_mm = position_error(hand_mm, target.hand_mm);
        let check = TerminationCheck {
            score_error,
            position_error_mm,
            goal,
            terminated: score_error < termination.score_threshold
                && position_error_mm < termination.position_threshold_mm,
            residual: None,
        };
        if check.terminated {
            if holding.is_none_or(|best| score_error < best.score_error) {
                holding = Some(check);
            }
            continue;
        }
        let closeness = (score_error / termination.score_threshold)
            .max(position_error_mm / termination.position_threshold_mm);
        if nearest.is_none_or(|(best, _)| closeness < best) {
            nearest = Some((closeness, check));
        }
    }
    if let Some(check) = holding {
        return check;
    }
    nearest.map(|(_, check)| check).unwrap_or(TerminationCheck {
        score_error: f32::INFINITY,
        position_error_mm: f32::INFINITY,
        goal: 0,
        terminated: false,
        residual: None,
    })
}

/// Ends playback at the view's closest approach inside eq. 3 rather than
/// at its first crossing: the first tick inside eq. 3 is, by
/// construction, as far from the goal as the thresholds allow (with the
/// paper's T_S = 400 the part stopped about 1.3 mm short, every time).
/// Inside, the best dE_S is tracked; playback ends once `settle_ticks`
/// ticks pass without a view closer by more than the noise floor. Leaving
/// eq. 3 starts over (a view that touched the boundary through noise is
/// not a closest approach). A model without a calibration (format 1 and 2)
/// ends at the first crossing, as it was fitted to.
#[derive(Clone, Debug)]
pub struct Settling {
    /// Ticks without a closer view that end playback (0: first crossing).
    settle_ticks: u32,
    /// A view is closer only by more than this (the calibration's noise
    /// floor): noise alone must not keep postponing the end.
    margin: f32,
    /// Best dE_S since the view entered eq. 3, if it is inside.
    best: Option<f32>,
    /// Ticks since `best` was set.
    since_best: u32,
}

impl Settling {
    /// The rule a model's calibration asks for.
    pub fn new(calibration: Option<&Calibration>) -> Settling {
        Settling {
            settle_ticks: calibration.map_or(0, |c| c.settle_ticks),
            margin: calibration.map_or(0.0, |c| c.noise_floor.max(0.0)),
            best: None,
            since_best: 0,
        }
    }

    /// Whether this tick's check ends playback at the goal.
    pub fn reached(&mut self, check: &TerminationCheck) -> bool {
        if self.settle_ticks == 0 {
            return check.terminated;
        }
        if !check.terminated {
            self.best = None;
            return false;
        }
        match self.best {
            Some(best) if check.score_error >= best - self.margin => {
                self.since_best += 1;
                self.since_best >= self.settle_ticks
            }
            _ => {
                self.best = Some(check.score_error);
                self.since_best = 0;
                false
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vtp_proto::Goal;

    fn settling(ticks: u32, floor: f32) -> Settling {
        Settling::new(Some(&Calibration {
            tolerance_mm: 2.0,
            noise_floor: floor,
            explicit: false,
            settle_ticks: ticks,
            approach_directions: vec![[1.0, 0.0]],
            curves: Vec::new(),
        }))
    }

    fn inside(score_error: f32) -> TerminationCheck {
        TerminationCheck {
            score_error,
            position_error_mm: 0.5,
            goal: 0,
            terminated: true,
            residual: None,
        }
    }

    #[test]
    fn settling_ends_at_the_closest_approach_not_the_first_crossing() {
        let mut rule = settling(3, 2.0);
        // Approaching: every view closer, so no end while it improves.
        for score in [390.0, 300.0, 200.0, 120.0, 90.0] {
            assert!(!rule.reached(&inside(score)));
        }
        // Past the closest approach (and noise within the floor): the end
        // comes on the third tick without a closer view.
        assert!(!rule.reached(&inside(91.0)));
        assert!(!rule.reached(&inside(88.5)));
        assert!(rule.reached(&inside(120.0)));
    }

    #[test]
    fn leaving_eq_3_starts_over_and_old_models_end_at_the_first_crossing() {
        let mut rule = settling(2, 0.0);
        assert!(!rule.reached(&inside(300.0)));
        assert!(!rule.reached(&inside(310.0)));
        let outside = TerminationCheck {
            terminated: false,
            ..inside(500.0)
        };
        assert!(!rule.reached(&outside));
        assert!(!rule.reached(&inside(320.0)));
        assert!(!rule.reached(&inside(330.0)));
        assert!(rule.reached(&inside(330.0)));

        let mut first_crossing = Settling::new(None);
        assert!(!first_crossing.reached(&outside));
        assert!(first_crossing.reached(&inside(399.0)));
    }

    fn goal() -> Termination {
        Termination {
            score_threshold: 400.0,
            position_threshold_mm: 1.5,
            goals: vec![Goal {
                scores: vec![1000.0, -500.0, 0.0, 0.0],
                hand_mm: [300.0, 20.0],
            }],
        }
    }

    #[test]
    fn rms_error_of_known_vectors() {
        // Differences 600, 0, 0, 0 -> sqrt(600^2 / 4) = 300.
        assert_eq!(
            score_error(&[400.0, -500.0, 0.0, 0.0], &goal().goals[0].scores),
            300.0
        );
        assert_eq!(position_error([303.0, 24.0], [300.0, 20.0]), 5.0);
    }

    #[test]
    fn both_conditions_must_hold() {
        let t = goal();
        let near_view = [700.0, -500.0, 0.0, 0.0]; // dE_S = 150
        let far_view = [-700.0, -500.0, 0.0, 0.0]; // dE_S = 850
        assert!(check(&t, &near_view, [300.5, 20.5]).terminated);
        assert!(!check(&t, &near_view, [302.0, 20.0]).terminated);
        assert!(!check(&t, &far_view, [300.0, 20.0]).terminated);
        // Strict inequalities, as in eq. 3.
        let at_threshold = [200.0, -500.0, 0.0, 0.0]; // dE_S = 400
        assert!(!check(&t, &at_threshold, [300.0, 20.0]).terminated);
        assert!(!check(&t, &near_view, [301.5, 20.0]).terminated);
    }

    #[test]
    fn any_goal_terminates_and_the_nearest_is_reported() {
        let mut t = goal();
        t.goals.push(Goal {
            scores: vec![0.0, 0.0, 0.0, 0.0],
            hand_mm: [250.0, 20.0],
        });
        let at_second = check(&t, &[10.0, 0.0, 0.0, 0.0], [250.5, 20.0]);
        assert!(at_second.terminated);
        assert_eq!(at_second.goal, 1);
        // Near the first goal's view but between both hand positions.
        let between = check(&t, &[1000.0, -500.0, 0.0, 0.0], [275.0, 20.0]);
        assert!(!between.terminated);
        assert_eq!(between.position_error_mm, 25.0);
        let near_first = check(&t, &[1000.0, -500.0, 0.0, 0.0], [298.0, 20.0]);
        assert_eq!((near_first.goal, near_first.terminated), (0, false));
    }
}
