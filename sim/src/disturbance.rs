//! Seeded disturbances of the executed motion while teaching (DART:
//! Laskey et al., "DART: Noise Injection for Robust Imitation Learning",
//! 2017).
//!
//! Two demonstrations show the network only the taught paths; in closed
//! loop its own small errors take the hand and block off them, into views
//! it has never seen, and the errors compound. A disturbance added to the
//! movement actually executed while an operator teaches (who sees the
//! cell and corrects) makes the demonstrations visit views beside the
//! path, each recorded with the operator's corrective Movement(t) as its
//! label. The training set is still (view, Movement(t - 1)) -> Movement(t)
//! of the paper; only the demonstrations show recovery as well.
//!
//! The disturbance is an AR(1) Gaussian offset per axis, added to the
//! operator's movement before it is sent to the robot, never to the
//! recorded label. It is off by default.

/// How the executed motion is disturbed.
#[derive(Clone, Debug, PartialEq)]
pub struct DisturbanceConfig {
    /// Stationary deviation of the offset added to each executed
    /// movement, per axis, mm (0: off).
    pub deviation_mm: f32,
    /// Correlation of consecutive offsets, in [0, 1): 0 draws each step
    /// anew (DART's independent noise); near 1 the offset wanders slowly,
    /// like a drift.
    pub correlation: f32,
    /// Whether the offset scales with the intended movement's length
    /// (signal-dependent noise, like a person's motor noise): then
    /// `deviation_mm` is per mm of intended movement, and the slow final
    /// push near the goal is hardly disturbed.
    pub proportional: bool,
    /// Seed of the offsets.
    pub seed: u64,
}

impl Default for DisturbanceConfig {
    fn default() -> Self {
        DisturbanceConfig {
            deviation_mm: 0.0,
            correlation: 0.0,
            proportional: false,
            seed: 1,
        }
    }
}

impl DisturbanceConfig {
    /// Whether it disturbs anything.
    pub fn is_on(&self) -> bool {
        self.deviation_mm > 0.0
    }
}

/// The offsets of one demonstration.
#[derive(Clone, Debug)]
pub struct Disturbance {
    config: DisturbanceConfig,
    offset: [f32; 2],
    rng: u64,
}

impl Disturbance {
    /// Offsets drawn from `config`.
    pub fn new(config: DisturbanceConfig) -> Disturbance {
        let rng = (config.seed ^ 0xd15e_a5ed).wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        Disturbance {
            config,
            offset: [0.0, 0.0],
            rng,
        }
    }

    /// No disturbance.
    pub fn off() -> Disturbance {
        Disturbance::new(DisturbanceConfig::default())
    }

    /// The offset to add to this step's executed movement, given the
    /// operator's intended one, mm. Zero while the operator holds the
    /// hand still (before the start, at the goal): a disturbance there
    /// would only knock a finished block off the goal, and nothing would
    /// be corrected.
    pub fn next(&mut self, intended_mm: [f32; 2]) -> [f32; 2] {
        if !self.config.is_on() {
            return [0.0, 0.0];
        }
        let c = self.config.correlation.clamp(0.0, 0.999);
        let innovation = (1.0 - c * c).sqrt() * self.config.deviation_mm;
        for axis in 0..2 {
            let draw = self.gaussian();
            self.offset[axis] = c * self.offset[axis] + innovation * draw;
        }
        if intended_mm == [0.0, 0.0] {
            return [0.0, 0.0];
        }
        if self.config.proportional {
            let length = intended_mm[0].hypot(intended_mm[1]);
            return self.offset.map(|o| o * length);
        }
        self.offset
    }

    /// The executed movement: `intended_mm` plus [`Disturbance::next`].
    pub fn apply(&mut self, intended_mm: [f32; 2]) -> [f32; 2] {
        let offset = self.next(intended_mm);
        [intended_mm[0] + offset[0], intended_mm[1] + offset[1]]
    }

    /// Standard normal from xorshift64*: sum of four uniforms, centred.
    fn gaussian(&mut self) -> f32 {
        let mut sum = 0.0;
        for _ in 0..4 {
            self.rng ^= self.rng >> 12;
            self.rng ^= self.rng << 25;
            self.rng ^= self.rng >> 27;
            let value = self.rng.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 40;
            sum += value as f32 / (1u64 << 24) as f32;
        }
        (sum - 2.0) * 3f32.sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_by_default_and_zero_while_holding() {
        let mut off = Disturbance::new(DisturbanceConfig::default());
        assert_eq!(off.apply([0.4, -0.2]), [0.4, -0.2]);
        let mut on = Disturbance::new(DisturbanceConfig {
            deviation_mm: 0.3,
            ..DisturbanceConfig::default()
        });
        assert_eq!(on.next([0.0, 0.0]), [0.0, 0.0]);
        assert_ne!(on.next([0.1, 0.0]), [0.0, 0.0]);
    }

    #[test]
    fn a_disturbed_demonstration_records_the_operators_own_movements() {
        use crate::operator::OperatorConfig;
        use crate::teach::{Task, demonstrate, demonstrate_disturbed};
        use crate::world::{BlockPose, WorldConfig};
        let task = Task {
            block: BlockPose {
                x_mm: 265.0,
                y_mm: -10.0,
                theta_rad: 0.0,
            },
            hand_mm: [200.0, -30.0],
            goal_mm: crate::scenario::GOAL_MM,
        };
        let operator = OperatorConfig::default();
        let world = WorldConfig::default();
        let clean = demonstrate(&world, None, task, &operator, 0);
        let config = DisturbanceConfig {
            deviation_mm: 0.2,
            correlation: 0.9,
            ..DisturbanceConfig::default()
        };
        let disturbed = demonstrate_disturbed(
            &world,
            None,
            task,
            &operator,
            &mut Disturbance::new(config.clone()),
            0,
        );
        assert!(disturbed.reached, "the operator still reaches the goal");
        // The hand moved by the recorded movement plus the disturbance's
        // offset, not by the recorded movement alone.
        let mut offsets = Disturbance::new(config);
        let mut disturbed_steps = 0;
        for t in 0..disturbed.movements.len() - 1 {
            let recorded = disturbed.movements[t];
            let offset = offsets.next(recorded);
            let moved = [
                disturbed.hand_mm[t + 1][0] - disturbed.hand_mm[t][0],
                disturbed.hand_mm[t + 1][1] - disturbed.hand_mm[t][1],
            ];
            let gap = (moved[0] - recorded[0]).hypot(moved[1] - recorded[1]);
            if offset != [0.0, 0.0] && gap > 0.02 {
                disturbed_steps += 1;
            }
        }
        assert!(
            disturbed_steps > disturbed.movements.len() / 2,
            "{disturbed_steps} of {} steps disturbed",
            disturbed.movements.len()
        );
        // The operator saw the disturbed cell and reacted: its movements
        // are not the clean demonstration's.
        assert_ne!(clean.movements, disturbed.movements);
    }

    #[test]
    fn seeded_with_the_configured_deviation_and_correlation() {
        let config = DisturbanceConfig {
            deviation_mm: 0.5,
            correlation: 0.8,
            proportional: false,
            seed: 7,
        };
        let draw = |config: &DisturbanceConfig| {
            let mut d = Disturbance::new(config.clone());
            (0..20_000).map(|_| d.next([1.0, 0.0])).collect::<Vec<_>>()
        };
        let offsets = draw(&config);
        assert_eq!(offsets, draw(&config), "same seed, same offsets");
        assert_ne!(
            offsets,
            draw(&DisturbanceConfig {
                seed: 8,
                ..config.clone()
            })
        );
        for axis in 0..2 {
            let values: Vec<f64> = offsets.iter().map(|o| o[axis] as f64).collect();
            let n = values.len() as f64;
            let mean = values.iter().sum::<f64>() / n;
            let variance = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            let lag1 = values
                .windows(2)
                .map(|w| (w[0] - mean) * (w[1] - mean))
                .sum::<f64>()
                / (n - 1.0)
                / variance;
            assert!(mean.abs() < 0.05, "mean {mean}");
            assert!(
                (variance.sqrt() - 0.5).abs() < 0.03,
                "deviation {}",
                variance.sqrt()
            );
            assert!((lag1 - 0.8).abs() < 0.03, "correlation {lag1}");
        }
    }
}
