//! The simulator's scripted operator as a teleop device (the `sim`
//! feature).

use super::{Teleop, TeleopError, TeleopInput};
use vtp_sim::operator::{OperatorConfig, Phase, ScriptedOperator};
use vtp_sim::world::BlockPose;

/// The simulator's scripted operator as a teleop device. It looks at the
/// simulated cell through `observe` (block pose and hand position, as a
/// person at the cell sees them) and moves its virtual stick.
pub struct ScriptedTeleop<Observe> {
    operator: ScriptedOperator,
    observe: Observe,
    started: bool,
    stopped: bool,
}

impl<Observe: FnMut() -> (BlockPose, [f32; 2]) + Send> ScriptedTeleop<Observe> {
    /// An operator who will push the block to `goal_mm`.
    pub fn new(config: OperatorConfig, goal_mm: [f32; 2], observe: Observe) -> Self {
        ScriptedTeleop {
            operator: ScriptedOperator::new(config, goal_mm),
            observe,
            started: false,
            stopped: false,
        }
    }
}

impl<Observe: FnMut() -> (BlockPose, [f32; 2]) + Send> Teleop for ScriptedTeleop<Observe> {
    fn name(&self) -> &str {
        "scripted operator"
    }

    fn poll(&mut self) -> Result<TeleopInput, TeleopError> {
        if self.stopped {
            return Ok(TeleopInput::default());
        }
        let (block, hand) = (self.observe)();
        let command = self.operator.decide(block, hand);
        let start_episode = !self.started;
        self.started = true;
        // An operator who gave up has not shown the task: the episode is
        // stopped and kept as incomplete (never trained on), not ended.
        let stop_episode = command.phase == Phase::Done;
        let gave_up = command.phase == Phase::GaveUp;
        self.stopped = stop_episode || gave_up;
        Ok(TeleopInput {
            stick: command.stick,
            start_episode,
            stop_episode,
            emergency_stop: gave_up,
            ..TeleopInput::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::teleop::StickScaling;
    use std::sync::{Arc, Mutex};
    use vtp_sim::teach::{Task, demonstrate};
    use vtp_sim::world::{World, WorldConfig};

    #[test]
    fn the_scripted_operator_teaches_through_the_teleop_interface() {
        let task = Task {
            block: BlockPose {
                x_mm: 265.0,
                y_mm: -10.0,
                theta_rad: 0.0,
            },
            hand_mm: [200.0, -30.0],
            goal_mm: vtp_sim::scenario::GOAL_MM,
        };
        let config = OperatorConfig::default();
        let world = Arc::new(Mutex::new(World::new(
            &WorldConfig::default(),
            task.block,
            task.hand_mm,
        )));
        let view = Arc::clone(&world);
        let mut teleop = ScriptedTeleop::new(config.clone(), task.goal_mm, move || {
            let world = view.lock().unwrap();
            (world.block(), world.hand_mm())
        });
        let scaling = StickScaling {
            full_speed_mm: config.full_speed_mm,
            deadzone: 0.0,
        };
        let mut movements = Vec::new();
        let mut first = true;
        loop {
            let input = teleop.poll().unwrap();
            assert_eq!(input.start_episode, first, "start only on the first tick");
            first = false;
            let movement = scaling.movement(input.stick);
            movements.push(movement);
            let mut world = world.lock().unwrap();
            let hand = world.hand_mm();
            world.step([hand[0] + movement[0], hand[1] + movement[1]]);
            if input.stop_episode {
                break;
            }
            assert!(movements.len() < 3000, "never stopped");
        }
        // The same operator driven directly: the same movements.
        let direct = demonstrate(&WorldConfig::default(), None, task, &config, 0);
        assert!(direct.reached);
        assert_eq!(movements.len(), direct.movements.len());
        for (through, direct) in movements.iter().zip(&direct.movements) {
            for axis in 0..2 {
                assert!((through[axis] - direct[axis]).abs() < 1e-5);
            }
        }
        assert_eq!(
            teleop.poll().unwrap(),
            TeleopInput::default(),
            "silent after the episode"
        );
    }
}
