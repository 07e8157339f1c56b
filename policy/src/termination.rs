//! The termination condition of playback, eq. 2-3.

use vtp_proto::Termination;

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
    /// `dE_S < T_S and dE_P < T_P` for some goal.
    pub terminated: bool,
}

/// Evaluates eq. 3 for the current view and hand position against every
/// goal of the model.
pub fn check(termination: &Termination, scores: &[f32], hand_mm: [f32; 2]) -> TerminationCheck {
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
        };
        if check.terminated {
            return check;
        }
        let closeness = (score_error / termination.score_threshold)
            .max(position_error_mm / termination.position_threshold_mm);
        if nearest.is_none_or(|(best, _)| closeness < best) {
            nearest = Some((closeness, check));
        }
    }
    nearest.map(|(_, check)| check).unwrap_or(TerminationCheck {
        score_error: f32::INFINITY,
        position_error_mm: f32::INFINITY,
        goal: 0,
        terminated: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use vtp_proto::Goal;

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
