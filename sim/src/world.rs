//! The physical world of the simulated cell: a table, the paper's wood
//! block, and the robot hand's pushing end-effector, in rapier3d.
//!
//! Coordinates are the robot base frame in mm (x forward, y left, z up,
//! the table top at z = 0); rapier works in metres. The hand carries a
//! pushing cradle, a kinematic body moved in x/y at a fixed height (its
//! orientation never changes: eq. 4 moves the hand in 2D translation only)
//! by whoever commands the robot (the MXT controller simulator); the block
//! is a dynamic box that the cradle pushes, sliding and turning under
//! Coulomb friction.
//!
//! The cradle ([`hand_parts`]) is a flat back plate with two short fingers
//! 2 mm wider apart than the block's 30 mm end, their tips flared outward.
//! Why not a round finger: a block pushed at one point is unstable (any
//! turn moves the contact off the line through its centre of friction and
//! turns it further; over the demonstrations' 70 mm a round pusher turned
//! a 0.1 mm difference into millimetres, differently on every run). The
//! flat plate squares a turned block up against itself, the stable push of
//! the pushing literature; the fingers carry it sideways by their faces,
//! not by friction, so the end-effector may stay slippery, as the paper's
//! was; and the flared tips guide a block met up to 6 mm off-centre into
//! the slot, so wherever the hand arrived, the block ends up centred in
//! front of it and the hand's position says where the block is. (With a
//! bare 50 mm plate the block went to the goal but eq. 3's hand condition
//! failed by the few millimetres the closed loop's approach was off
//! across.) The paper's orientation errors (0 deg in twenty of twenty-two
//! playbacks, Fig. 8) are those of such a push.
//!
use rapier3d::prelude::*;

/// The paper's wood block: 60 x 30 x 30 mm.
pub const BLOCK_SIZE_MM: [f32; 3] = [60.0, 30.0, 30.0];
/// Density of dry pine-like wood.
pub const WOOD_DENSITY_KG_M3: f32 = 550.0;
/// The cradle's back plate: its extent along x, the push direction (its
/// front face is half of it ahead of the hand's position).
pub const HAND_THICKNESS_MM: f32 = 16.0;
/// Inner width of the cradle's slot, across (y): the block's 30 mm end
/// plus 1 mm each side.
pub const HAND_SLOT_MM: f32 = 32.0;
/// Length of the fingers ahead of the back plate, before their flares.
pub const HAND_FINGER_LENGTH_MM: f32 = 0.0;
/// Thickness of each finger, across.
const HAND_FINGER_THICKNESS_MM: f32 = 6.0;
/// Length of each finger tip's flare.
const HAND_FLARE_LENGTH_MM: f32 = 9.0;
/// Angle of the flares from the push direction, outward.
const HAND_FLARE_ANGLE_DEG: f32 = 45.0;
/// The back plate's width across: the slot and both fingers.
pub const HAND_WIDTH_MM: f32 = HAND_SLOT_MM + 2.0 * HAND_FINGER_THICKNESS_MM;
/// Height of the cradle.
pub const HAND_HEIGHT_MM: f32 = 40.0;
/// Height of the cradle's lower face above the table.
pub const HAND_CLEARANCE_MM: f32 = 4.0;
/// Frames per second of the cell (camera and teleop).
pub const FRAME_RATE_HZ: f32 = 30.0;

const MM: f32 = 0.001;
const TABLE_HALF_MM: [f32; 3] = [500.0, 500.0, 10.0];
/// Where the table's centre is, on the robot's x axis.
const TABLE_CENTRE_X_MM: f32 = 300.0;
/// The table top's extent in the robot base frame, x then y (min, max) mm.
pub const TABLE_EXTENT_MM: [[f32; 2]; 2] = [
    [
        TABLE_CENTRE_X_MM - TABLE_HALF_MM[0],
        TABLE_CENTRE_X_MM + TABLE_HALF_MM[0],
    ],
    [-TABLE_HALF_MM[1], TABLE_HALF_MM[1]],
];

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
    /// Coulomb friction between the cradle and the block (low: the
    /// paper's end-effector was slippery; the fingers carry the block
    /// sideways by their faces).
    pub hand_block_friction: f32,
    /// Physics steps per 1/30 s frame.
    pub substeps: u32,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            block_table_friction: 0.35,
            hand_block_friction: 0.15,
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

/// One box of the cradle, in the hand's frame (x forward, mm), standing
/// the cradle's full height.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HandPart {
    /// Centre, relative to the hand's position.
    pub centre_mm: [f32; 2],
    /// Half extents along the part's own axes.
    pub half_mm: [f32; 2],
    /// Turn of the part's axes from the hand's.
    pub angle_rad: f32,
}

/// The cradle's boxes: back plate, two fingers, two flares. Physics and
/// camera both build the hand from this list.
pub fn hand_parts() -> Vec<HandPart> {
    let plate_front = HAND_THICKNESS_MM / 2.0;
    let finger_tip = plate_front + HAND_FINGER_LENGTH_MM;
    let mut parts = vec![HandPart {
        centre_mm: [0.0, 0.0],
        half_mm: [HAND_THICKNESS_MM / 2.0, HAND_WIDTH_MM / 2.0],
        angle_rad: 0.0,
    }];
    let flare = HAND_FLARE_ANGLE_DEG.to_radians();
    let flare_thickness = HAND_FINGER_THICKNESS_MM / 2.0;
    for side in [1.0f32, -1.0] {
        if HAND_FINGER_LENGTH_MM > 0.0 {
            parts.push(HandPart {
                centre_mm: [
                    plate_front + HAND_FINGER_LENGTH_MM / 2.0,
                    side * (HAND_SLOT_MM + HAND_FINGER_THICKNESS_MM) / 2.0,
                ],
                half_mm: [HAND_FINGER_LENGTH_MM / 2.0, HAND_FINGER_THICKNESS_MM / 2.0],
                angle_rad: 0.0,
            });
        }
        // The flare's inner face continues the finger's from its tip,
        // turned outward.
        let (sin, cos) = flare.sin_cos();
        let start = [finger_tip, side * HAND_SLOT_MM / 2.0];
        let along = [cos, side * sin];
        let outward = [-sin, side * cos];
        parts.push(HandPart {
            centre_mm: [
                start[0]
                    + along[0] * HAND_FLARE_LENGTH_MM / 2.0
                    + outward[0] * flare_thickness / 2.0,
                start[1]
                    + along[1] * HAND_FLARE_LENGTH_MM / 2.0
                    + outward[1] * flare_thickness / 2.0,
            ],
            half_mm: [HAND_FLARE_LENGTH_MM / 2.0, flare_thickness / 2.0],
            angle_rad: side * flare,
        });
    }
    parts
}

/// How far the cradle reaches ahead of the hand's position (the flares'
/// tips), mm.
pub fn hand_reach_mm() -> f32 {
    HAND_THICKNESS_MM / 2.0
        + HAND_FINGER_LENGTH_MM
        + HAND_FLARE_LENGTH_MM * HAND_FLARE_ANGLE_DEG.to_radians().cos()
}

/// Half the cradle's footprint across (to the flares' outer corners), mm.
pub fn hand_half_width_mm() -> f32 {
    let flare = HAND_FLARE_ANGLE_DEG.to_radians();
    (HAND_SLOT_MM / 2.0 + HAND_FLARE_LENGTH_MM * flare.sin() + HAND_FINGER_THICKNESS_MM / 2.0)
        .max(HAND_WIDTH_MM / 2.0)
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
        .translation(Vector::new(
            TABLE_CENTRE_X_MM * MM,
            0.0,
            -TABLE_HALF_MM[2] * MM,
        ))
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
        let hand_shapes = hand_parts()
            .into_iter()
            .map(|part| {
                let placement = Pose::new(
                    Vector::new(part.centre_mm[0] * MM, part.centre_mm[1] * MM, 0.0),
                    Vector::new(0.0, 0.0, part.angle_rad),
                );
                let shape = SharedShape::cuboid(
                    part.half_mm[0] * MM,
                    part.half_mm[1] * MM,
                    HAND_HEIGHT_MM / 2.0 * MM,
                );
                (placement, shape)
            })
            .collect();
        let hand_collider = ColliderBuilder::compound(hand_shapes)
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

    /// A person puts the block down at `block`, at rest, resting flat
    /// (the part put back after a failed playback, for a retake). The
    /// hand is not moved: a person clears it first.
    pub fn put_block(&mut self, block: BlockPose) {
        let half_height = BLOCK_SIZE_MM[2] / 2.0 * MM;
        let body = &mut self.physics.bodies[self.block];
        body.set_position(
            Pose::new(
                Vector::new(block.x_mm * MM, block.y_mm * MM, half_height),
                Vector::new(0.0, 0.0, block.theta_rad),
            ),
            true,
        );
        body.set_linvel(Vector::ZERO, true);
        body.set_angvel(Vector::ZERO, true);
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
