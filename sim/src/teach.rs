//! Teaching in-process: the scripted operator, the world and (optionally)
//! the camera in one loop, for tests and benchmarks of the simulator
//! itself. The product's teaching path goes through the edge agent, the
//! MXT link and a camera source instead.

use crate::camera::Camera;
use crate::disturbance::Disturbance;
use crate::operator::{OperatorConfig, Phase, ScriptedOperator};
use crate::world::{BlockPose, World, WorldConfig};

/// Where a demonstration starts and where it should end.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Task {
    /// Initial block pose.
    pub block: BlockPose,
    /// Initial hand position, mm.
    pub hand_mm: [f32; 2],
    /// Goal of the block's centre, mm.
    pub goal_mm: [f32; 2],
}

/// A recorded demonstration.
#[derive(Clone, Debug)]
pub struct SimDemonstration {
    /// Camera frames (empty when taught without a camera).
    pub frames: Vec<Vec<u8>>,
    /// Movement(t) the operator commanded after seeing frame t, mm (the
    /// label; the hand moved by this plus any disturbance).
    pub movements: Vec<[f32; 2]>,
    /// Hand position when frame t was taken, mm.
    pub hand_mm: Vec<[f32; 2]>,
    /// Block pose when frame t was taken.
    pub blocks: Vec<BlockPose>,
    /// Block pose after the last step.
    pub final_block: BlockPose,
    /// Whether the operator reached the goal (else it gave up).
    pub reached: bool,
}

/// Runs the operator on a fresh world until it is done or gives up.
/// Frames are numbered from `first_frame` (the camera's noise depends on
/// the frame number).
pub fn demonstrate(
    world_config: &WorldConfig,
    camera: Option<&mut Camera>,
    task: Task,
    operator_config: &OperatorConfig,
    first_frame: u64,
) -> SimDemonstration {
    demonstrate_disturbed(
        world_config,
        camera,
        task,
        operator_config,
        &mut Disturbance::off(),
        first_frame,
    )
}

/// [`demonstrate`] with the executed motion disturbed: the hand moves by
/// the operator's Movement(t) plus `disturbance`'s offset, while the
/// recorded movement stays the operator's.
pub fn demonstrate_disturbed(
    world_config: &WorldConfig,
    mut camera: Option<&mut Camera>,
    task: Task,
    operator_config: &OperatorConfig,
    disturbance: &mut Disturbance,
    first_frame: u64,
) -> SimDemonstration {
    let mut world = World::new(world_config, task.block, task.hand_mm);
    let mut operator = ScriptedOperator::new(operator_config.clone(), task.goal_mm);
    let mut demo = SimDemonstration {
        frames: Vec::new(),
        movements: Vec::new(),
        hand_mm: Vec::new(),
        blocks: Vec::new(),
        final_block: task.block,
        reached: false,
    };
    loop {
        let block = world.block();
        let hand = world.hand_mm();
        let command = operator.decide(block, hand);
        if let Some(camera) = camera.as_deref_mut() {
            demo.frames
                .push(camera.render(&world, first_frame + demo.movements.len() as u64));
        }
        demo.movements.push(command.movement_mm);
        demo.hand_mm.push(hand);
        demo.blocks.push(block);
        let executed = disturbance.apply(command.movement_mm);
        world.step([hand[0] + executed[0], hand[1] + executed[1]]);
        match command.phase {
            Phase::Done => {
                demo.reached = true;
                break;
            }
            Phase::GaveUp => break,
            _ => {}
        }
    }
    demo.final_block = world.block();
    demo
}
