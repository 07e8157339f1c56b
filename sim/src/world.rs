//! The physical world of the simulated cell: a table, the paper's wood
//! block, and the robot hand's pushing end-effector, in rapier3d.
//!
//! Coordinates are the robot base frame in mm (x forward, y left, z up,
//! the table top at z = 0); rapier works in metres. The hand is a
//! kinematic cylinder moved in x/y at a fixed height by whoever commands
//! the robot (the MXT controller simulator); the block is a dynamic box
//! that the hand pushes, sliding and turning under Coulomb friction.
//!
//! A frame (1/30 s) is integrated in `substeps` physics steps with the hand
//! moved linearly across them, so that contact stays stable at pushing
//! speed. Same inputs, same results: rapier is deterministic on one
//! machine and nothing here depends on time or threads.

use rapier3d::prelude::*;

/// The paper's wood block: 60 x 30 x 30 mm.
pub const BLOCK_SIZE_MM: [f32; 3] = [60.0, 30.0, 30.0];
/// Density of dry pine-like wood.
pub const WOOD_DENSITY_KG_M3: f32 = 550.0;
/// The pushing end-effector: a 20 mm cylinder.
pub const HAND_RADIUS_MM: f32 = 10.0;
/// Height of the end-effector cylinder.
pub const HAND_HEIGHT_MM: f32 = 40.0;
/// Height of the hand cylinder's lower face above the table.
pub const HAND_CLEARANCE_MM: f32 = 4.0;
/// Frames per second of the cell (camera and teleop).
pub const FRAME_RATE_HZ: f32 = 30.0;

const MM: f32 = 0.001;
const TABLE_HALF_MM: [f32; 3] = [500.0, 500.0, 10.0];

/// Pose of the block on the table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlockPose {
    /// Centre, mm.
    pub x_mm: f32,
    /// Centre, mm.
    pub y_mm: f32,
    /// Angle of the block's long (60 mm) axis from the robot's x axis, rad.
    pub theta_rad: f32,
}

impl BlockPose {
    /// Distance between the centres of two poses, mm.
    pub fn distance_mm(&self, other: &BlockPose) -> f32 {
        (self.x_mm - other.x_mm).hypot(self.y_mm - other.y_mm)
    }

    /// Smallest angle between two poses' long axes, rad in [0, pi/2]: the
    /// block looks the same turned by half a turn.
    pub fn angle_error_rad(&self, other: &BlockPose) -> f32 {
        let difference = (self.theta_rad - other.theta_rad).rem_euclid(std::f32::consts::PI);
        difference.min(std::f32::consts::PI - difference)
    }
}

/// Physical parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct WorldConfig {
    /// Coulomb friction between block and table.
    pub block_table_friction: f32,
    /// Coulomb friction between hand and block (low: the paper's
    /// end-effector was slippery).
    pub hand_block_friction: f32,
    /// Physics steps per 1/30 s frame.
    pub substeps: u32,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            block_table_friction: 0.35,
            hand_block_friction: 0.08,
            substeps: 8,
        }
    }
}

/// Run-to-run variation of a real cell, seeded: friction coefficients
/// within +-15 % (humidity, dust, wear) and the block placed by hand within
/// +-0.7 mm and +-0.7 degrees of where it was meant to be. Without it a
/// replayed demonstration would land exactly where it did when taught,
/// which no real cell does (the paper: 1.5 mm for conventional playback).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Variation {
    /// Multiplies the block-table friction.
    pub block_table_factor: f32,
    /// Multiplies the hand-block friction.
    pub hand_block_factor: f32,
    /// Added to the block's placement, mm and rad.
    pub placement: [f32; 3],
}

impl Variation {
    /// The variation of run `seed`.
    pub fn of(seed: u64) -> Variation {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0xd1b5_4a32_d192_ed03;
        let mut uniform = || {
            state ^= state >> 30;
            state = state.wrapping_mul(0xbf58_476d_1ce4_e5b9);
            state ^= state >> 27;
            state = state.wrapping_mul(0x94d0_49bb_1331_11eb);
            state ^= state >> 31;
            (state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        };
        Variation {
            block_table_factor: 1.0 + 0.15 * uniform(),
            hand_block_factor: 1.0 + 0.15 * uniform(),
            placement: [
                0.7 * uniform(),
                0.7 * uniform(),
                0.7f32.to_radians() * uniform(),
            ],
        }
    }

    /// `config` with this run's friction.
    pub fn apply(&self, config: &WorldConfig) -> WorldConfig {
        WorldConfig {
            block_table_friction: config.block_table_friction * self.block_table_factor,
            hand_block_friction: config.hand_block_friction * self.hand_block_factor,
            ..config.clone()
        }
    }

    /// Where the block really lands when placed at `intended`.
    pub fn place(&self, intended: BlockPose) -> BlockPose {
        BlockPose {
            x_mm: intended.x_mm + self.placement[0],
            y_mm: intended.y_mm + self.placement[1],
            theta_rad: intended.theta_rad + self.placement[2],
        }
    }
}

/// Table, block and hand.
pub struct World {
    physics: PhysicsWorld,
    block: RigidBodyHandle,
    hand: RigidBodyHandle,
    /// Where the hand is now (x, y mm).
    hand_mm: [f32; 2],
    substeps: u32,
    /// Frames stepped so far.
    frame: u64,
}

impl World {
    /// A world with the block resting at `block` and the hand at `hand_mm`.
    pub fn new(config: &WorldConfig, block: BlockPose, hand_mm: [f32; 2]) -> World {
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::new(0.0, 0.0, -9.81);
        physics.integration_parameters.dt = 1.0 / (FRAME_RATE_HZ * config.substeps.max(1) as f32);
        // Objects are centimetres, not metres: scale rapier's tolerances
        // (slop 0.5 mm, prediction distance 2 mm).
        physics.integration_parameters.length_unit = 0.1;
        // Per-contact Coulomb friction. rapier's default "simplified" model
        // adds a twist constraint that suppresses rotation in the contact
        // plane: a block pushed off-centre would then never turn.
        physics.integration_parameters.friction_model = FrictionModel::Coulomb;

        // Friction combines by the product of the two coefficients, so each
        // pair gets exactly the coefficient configured for it.
        let table = ColliderBuilder::cuboid(
            TABLE_HALF_MM[0] * MM,
            TABLE_HALF_MM[1] * MM,
            TABLE_HALF_MM[2] * MM,
        )
        .translation(Vector::new(0.3, 0.0, -TABLE_HALF_MM[2] * MM))
        .friction(config.block_table_friction)
        .friction_combine_rule(CoefficientCombineRule::Multiply);
        physics.insert(RigidBodyBuilder::fixed(), table);

        let half = BLOCK_SIZE_MM.map(|size| size / 2.0 * MM);
        let block_body = RigidBodyBuilder::dynamic()
            .translation(Vector::new(block.x_mm * MM, block.y_mm * MM, half[2]))
            .rotation(Vector::new(0.0, 0.0, block.theta_rad))
            .can_sleep(false);
        let block_collider = ColliderBuilder::cuboid(half[0], half[1], half[2])
            .density(WOOD_DENSITY_KG_M3)
            .friction(1.0)
            .friction_combine_rule(CoefficientCombineRule::Multiply);
        let (block, _) = physics.insert(block_body, block_collider);

        let hand_body = RigidBodyBuilder::kinematic_position_based().translation(Vector::new(
            hand_mm[0] * MM,
            hand_mm[1] * MM,
            Self::hand_centre_z(),
        ));
        // rapier's cylinder stands along y; turn it to stand along z.
        let hand_collider =
            ColliderBuilder::cylinder(HAND_HEIGHT_MM / 2.0 * MM, HAND_RADIUS_MM * MM)
                .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
                .friction(config.hand_block_friction)
                .friction_combine_rule(CoefficientCombineRule::Multiply);
        let (hand, _) = physics.insert(hand_body, hand_collider);

        World {
            physics,
            block,
            hand,
            hand_mm,
            substeps: config.substeps.max(1),
            frame: 0,
        }
    }

    fn hand_centre_z() -> f32 {
        (HAND_CLEARANCE_MM + HAND_HEIGHT_MM / 2.0) * MM
    }

    /// Advances one frame (1/30 s), moving the hand in a straight line to
    /// `hand_target_mm`.
    pub fn step(&mut self, hand_target_mm: [f32; 2]) {
        let start = self.hand_mm;
        for substep in 1..=self.substeps {
            let fraction = substep as f32 / self.substeps as f32;
            let x = start[0] + (hand_target_mm[0] - start[0]) * fraction;
            let y = start[1] + (hand_target_mm[1] - start[1]) * fraction;
            self.physics.bodies[self.hand].set_next_kinematic_translation(Vector::new(
                x * MM,
                y * MM,
                Self::hand_centre_z(),
            ));
            self.physics.step();
        }
        self.hand_mm = hand_target_mm;
        self.frame += 1;
    }

    /// Ground truth: where the block is (the paper's evaluation camera).
    pub fn block(&self) -> BlockPose {
        let body = &self.physics.bodies[self.block];
        let centre = body.translation();
        let long_axis = *body.rotation() * Vector::X;
        BlockPose {
            x_mm: centre.x / MM,
            y_mm: centre.y / MM,
            theta_rad: long_axis.y.atan2(long_axis.x),
        }
    }

    /// Height of the block's centre above the table, mm (15 when resting
    /// flat; more if it tipped).
    pub fn block_height_mm(&self) -> f32 {
        self.physics.bodies[self.block].translation().z / MM
    }

    /// Where the hand is (x, y mm).
    pub fn hand_mm(&self) -> [f32; 2] {
        self.hand_mm
    }

    /// Frames stepped since creation.
    pub fn frame(&self) -> u64 {
        self.frame
    }

    /// The block's full pose for rendering: centre (mm) and rotation.
    pub fn block_transform(&self) -> ([f32; 3], [[f32; 3]; 3]) {
        let body = &self.physics.bodies[self.block];
        let centre = body.translation();
        let rotation = *body.rotation();
        let axes = [Vector::X, Vector::Y, Vector::Z].map(|axis| {
            let turned = rotation * axis;
            [turned.x, turned.y, turned.z]
        });
        ([centre.x / MM, centre.y / MM, centre.z / MM], axes)
    }
}

#[cfg(test)]
mod tests;
