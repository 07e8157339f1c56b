//! The scenario every evaluation of the pushing task shares: the goal, the
//! demonstrations' starts, the spreads of starts around them, what counts
//! as a success and the paper's own figures to put ours beside.
//!
//! `vtp demo`, `vtp eval`, the benchmarks and the tests read these from
//! here, so a change of the task is one change. The method behind the
//! numbers is in `docs/METHOD.md`.

use crate::evaluation::{EvaluationConfig, StartPose, TargetPose};
use vtp_sim::lamps::Lamps;
use vtp_sim::world::BlockPose;

pub use vtp_sim::scenario::GOAL_MM;

/// The block's target pose: [`GOAL_MM`], square to the x axis.
pub const GOAL: TargetPose = TargetPose {
    position_mm: GOAL_MM,
    theta_rad: 0.0,
};

/// [`GOAL_MM`] as a command line writes it ("X,Y", or "X,Y,THETA" with
/// the orientation in degrees), for the commands' defaults.
pub fn goal_argument(with_theta: bool) -> String {
    let [x, y] = GOAL_MM;
    if with_theta {
        format!("{x},{y},{}", GOAL.theta_rad.to_degrees())
    } else {
        format!("{x},{y}")
    }
}

/// A placement counts as a success within this distance of the goal, mm.
pub const SUCCESS_POSITION_MM: f32 = 2.0;
/// ... and within this turn of the goal's orientation, degrees.
pub const SUCCESS_ANGLE_DEG: f32 = 3.0;
/// A failing playback must be stopped within this long of its closest
/// view to a goal view, s.
pub const STOP_AFTER_CLOSEST_S: f64 = 3.0;

/// The RV-1A's home pose in the simulated cell: where a real cell's hand
/// waits between parts, mm.
pub const HOME_HAND_MM: [f32; 2] = [200.0, 10.0];

const fn start(x_mm: f32, y_mm: f32, hand_mm: [f32; 2]) -> StartPose {
    StartPose {
        block: BlockPose {
            x_mm,
            y_mm,
            theta_rad: 0.0,
        },
        hand_mm,
    }
}

/// The two demonstrations' starts (the paper's Fig. 5): the block square,
/// 50 mm apart across the goal line, the hand behind it.
pub const DEMONSTRATION_STARTS: [StartPose; 2] = [
    start(265.0, -10.0, [200.0, -30.0]),
    start(265.0, 40.0, [200.0, 50.0]),
];

/// Halfway between the demonstrations' starts (the paper's Fig. 7), the
/// hand at home.
pub const DEMONSTRATIONS_MIDPOINT: StartPose = start(265.0, 15.0, HOME_HAND_MM);

/// Where the demonstrations put the hand for a block at (x, y) mm: 65 mm
/// behind it, on the goal line's far side, 20 mm across at y = -10 and
/// 10 mm at y = 40 (in between, in proportion).
pub fn demonstration_hand(x_mm: f32, y_mm: f32) -> [f32; 2] {
    let across = ((y_mm + 10.0) / 50.0).clamp(0.0, 1.0);
    [x_mm - 65.0, y_mm - 20.0 + 30.0 * across]
}

/// A block at (x, y) mm lies inside the demonstrations' range: y between
/// their starts, x within 7 mm of theirs.
pub fn inside_demonstrations(x_mm: f32, y_mm: f32) -> bool {
    (-10.0..=40.0).contains(&y_mm) && (258.0..=272.0).contains(&x_mm)
}

/// Starts for the paper's Fig. 8: a grid over and around the
/// demonstrations' range, each with whether it lies inside
/// ([`inside_demonstrations`]); `quick` is the reduced grid of the tests.
pub fn spread_starts(quick: bool) -> Vec<(StartPose, bool)> {
    let (xs, ys): (Vec<f32>, Vec<f32>) = if quick {
        (vec![265.0], vec![0.0, 30.0, 60.0])
    } else {
        (
            vec![255.0, 265.0, 275.0],
            vec![-25.0, -5.0, 5.0, 15.0, 25.0, 35.0, 55.0],
        )
    };
    let mut starts = Vec::new();
    for &x in &xs {
        for &y in &ys {
            starts.push((
                start(x, y, demonstration_hand(x, y)),
                inside_demonstrations(x, y),
            ));
        }
    }
    starts
}

/// How many starts the trust spread has in a full run and in a quick one,
/// and its seed.
pub const TRUST_STARTS: usize = 40;
pub const TRUST_STARTS_QUICK: usize = 4;
pub const TRUST_SEED: u64 = 13;

/// A block placed uniformly at random where the part may be put: x
/// 255-275 mm, y -20-50 mm, turned up to +-10 deg.
fn placed_at_random(rng: &mut impl rand::Rng) -> BlockPose {
    BlockPose {
        x_mm: rng.random_range(255.0..275.0),
        y_mm: rng.random_range(-20.0..50.0),
        theta_rad: rng.random_range(-10.0f32..10.0).to_radians(),
    }
}

/// The spread the trust targets are measured on (seeded, so every run
/// plays the same): blocks placed at random (x 255-275 mm, y -20-50 mm,
/// turned up to +-10 deg); every other start with the hand at
/// [`HOME_HAND_MM`], the others at [`demonstration_hand`].
pub fn trust_starts(seed: u64, count: usize) -> Vec<StartPose> {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|index| {
            let block = placed_at_random(&mut rng);
            let hand_mm = if index % 2 == 1 {
                HOME_HAND_MM
            } else {
                demonstration_hand(block.x_mm, block.y_mm)
            };
            StartPose { block, hand_mm }
        })
        .collect()
}

/// Starts as a real cell has them (seeded): the hand at its home pose,
/// the part wherever it was put (x 255-275 mm, y -20-50 mm, turned up to
/// +-10 deg). The improvement loop and the coverage benchmark draw their
/// rounds' and their held-out starts from here, with different seeds.
pub fn home_starts(seed: u64, count: usize) -> Vec<StartPose> {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| StartPose {
            block: placed_at_random(&mut rng),
            hand_mm: HOME_HAND_MM,
        })
        .collect()
}

/// The held-out starts of a run whose training starts are
/// `home_starts(seed, ..)`: the same distribution under a seed those never
/// use, so nothing scored on them was trained on them.
pub fn held_out_starts(seed: u64, count: usize) -> Vec<StartPose> {
    home_starts(seed.wrapping_add(HELD_OUT_SEED_OFFSET), count)
}

/// What the held-out starts' seed adds to the run's.
const HELD_OUT_SEED_OFFSET: u64 = 1_000_003;

/// How the `index`th held-out start is played: lockstep, the original
/// lamps, and camera noise and cell variation seeded by the index alone,
/// the same for every model scored (the points compare models, not runs
/// of the cell).
pub fn held_out_playback(index: usize) -> EvaluationConfig {
    EvaluationConfig::lockstep(
        GOAL,
        Lamps::original(),
        HELD_OUT_PLAYBACK_SEED + index as u64,
    )
}

/// The first held-out playback's seed.
const HELD_OUT_PLAYBACK_SEED: u64 = 500;

/// The first two demonstrations of an improvement run: the block square,
/// 50 mm apart across the goal line as in Fig. 5, but the hand at home
/// (where a real cell starts), so what the model lacks is what the
/// corrections must teach.
pub const HOME_DEMONSTRATION_STARTS: [StartPose; 2] = [
    start(265.0, -10.0, HOME_HAND_MM),
    start(265.0, 40.0, HOME_HAND_MM),
];

/// The accuracy the product is held to on this task.
pub mod targets {
    /// From the demonstrations' own starts: terminated within this, mm.
    pub const DEMONSTRATION_STARTS_MM: f32 = 1.0;
    /// From starts inside their range: this share terminated within
    /// [`INSIDE_MM`].
    pub const INSIDE_SHARE: f64 = 0.95;
    pub const INSIDE_MM: f32 = 2.0;
    /// In darker light with a lighting measure: terminated within this, mm.
    pub const DARKER_MM: f32 = 1.0;
    /// A failing playback pushes the block at most this far past the goal
    /// before its stop, mm.
    pub const PAST_GOAL_MM: f32 = 5.0;
}

/// The paper's figures for the same experiments ("View-based
/// teaching/playback for industrial manipulators"), printed beside ours.
pub mod paper {
    /// Positional error from demonstration 1's and 2's starts, mm (Fig. 6).
    pub const ERROR_DEMONSTRATION_STARTS_MM: [f32; 2] = [0.5, 1.8];
    /// Conventional teaching/playback (open-loop replay), mm.
    pub const CONVENTIONAL_MM: f32 = 1.5;
    /// Darker light, demonstration 1 only (Table I), mm; without a measure
    /// the playback did not terminate.
    pub const NORMALIZE_DARKER_MM: f32 = 1.4;
    pub const DIVERSIFY_DARKER_MM: f32 = 1.0;
    /// The offline computation on a 2009 Core 2 Quad, s.
    pub const PCA_SECONDS: f64 = 163.0;
    pub const BPM_SECONDS: f64 = 73.0;
    /// Eq. 3's thresholds, chosen by hand from Fig. 4.
    pub const T_S: f32 = 400.0;
    pub const T_P_MM: f32 = 1.5;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_goal_argument_reads_back_as_the_goal() {
        assert_eq!(goal_argument(false), "335,15");
        assert_eq!(goal_argument(true), "335,15,0");
    }

    #[test]
    fn the_demonstrations_starts_lie_inside_their_range_and_the_spread_reaches_outside() {
        for start in DEMONSTRATION_STARTS {
            assert!(inside_demonstrations(start.block.x_mm, start.block.y_mm));
            assert_eq!(
                demonstration_hand(start.block.x_mm, start.block.y_mm),
                start.hand_mm
            );
        }
        let spread = spread_starts(false);
        assert_eq!(spread.len(), 21);
        assert_eq!(spread.iter().filter(|(_, inside)| *inside).count(), 5);
        let quick = spread_starts(true);
        assert_eq!(
            quick.iter().map(|(_, inside)| *inside).collect::<Vec<_>>(),
            [true, true, false]
        );
    }

    #[test]
    fn home_starts_are_seeded_in_the_placement_region_with_the_hand_at_home() {
        let starts = home_starts(5, 200);
        assert_eq!(
            starts,
            home_starts(5, 200),
            "the same seed, the same starts"
        );
        assert_ne!(starts[..10], home_starts(6, 10)[..], "another seed, others");
        for start in &starts {
            assert_eq!(start.hand_mm, HOME_HAND_MM);
            assert!((255.0..275.0).contains(&start.block.x_mm));
            assert!((-20.0..50.0).contains(&start.block.y_mm));
            assert!(start.block.theta_rad.to_degrees().abs() <= 10.0);
        }
        // The turns spread over the whole range, both ways.
        let turns: Vec<f32> = starts
            .iter()
            .map(|s| s.block.theta_rad.to_degrees())
            .collect();
        assert!(turns.iter().any(|&t| t > 8.0) && turns.iter().any(|&t| t < -8.0));
    }
}
