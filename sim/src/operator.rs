//! The scripted operator: drives the hand with a virtual thumbstick the way
//! the paper's operator taught its pushing task (Fig. 5): one smooth,
//! mostly straight push from the start to the goal.
//!
//! It looks at the cell (the block's and hand's true poses, as a person
//! sees them) and moves the stick: it picks the block's face whose normal
//! points most nearly at the goal; if the hand is not yet behind that face,
//! it goes there first (around the block if the block is in the way);
//! from behind it heads in without stopping and presses the face's centre
//! straight along its normal, moving the hand across a little to keep the
//! block on the line through the goal, slowing down smoothly as the goal
//! comes near, and lets go when the block is level with the goal. A block
//! set up facing the goal is so pushed in one smooth push, the same
//! function of the view all the way (see `push_direction` for why);
//! one that is not is pushed in legs along its axes. Stick motion is
//! bounded in speed and acceleration, lags like a hand on a stick, and
//! carries seeded jitter.
//!
//! The stick deflection in [-1, 1]^2 times [`OperatorConfig::full_speed_mm`]
//! is `Movement(t)` of eq. 4, the displacement asked for this 1/30 s.

use crate::world::{BLOCK_SIZE_MM, BlockPose, HAND_RADIUS_MM};

/// How the operator behaves.
#[derive(Clone, Debug, PartialEq)]
pub struct OperatorConfig {
    /// Hand displacement per frame at full stick deflection, mm (45 mm/s).
    pub full_speed_mm: f32,
    /// Largest change of the stick per frame (acceleration bound).
    pub max_stick_change: f32,
    /// Fraction of the way the stick moves towards the intended deflection
    /// each frame (a person's lag).
    pub responsiveness: f32,
    /// Deviation of the stick's jitter.
    pub jitter: f32,
    /// Block-to-goal distance at which the operator is satisfied, mm.
    pub goal_tolerance_mm: f32,
    /// When the final push has run its course (the block is level with
    /// the goal along the push), the operator also accepts a block this
    /// close to the goal, mm; farther off, it comes back from the side.
    pub accept_tolerance_mm: f32,
    /// Frames held still at the end of a demonstration.
    pub hold_frames: u32,
    /// Give up after this many frames.
    pub max_frames: u32,
    /// Seed of the jitter.
    pub seed: u64,
}

impl Default for OperatorConfig {
    fn default() -> Self {
        OperatorConfig {
            full_speed_mm: 1.5,
            max_stick_change: 0.08,
            responsiveness: 0.35,
            jitter: 0.02,
            goal_tolerance_mm: 0.5,
            // No looser than the goal tolerance: a demonstration that ends
            // 1.5 mm off leaves conventional replay (which adds the cell's
            // run-to-run variation) over 2 mm from the goal (measured 2.15
            // mm in the cli test), and a looser end did not make the closed
            // loop terminate more often.
            accept_tolerance_mm: 0.5,
            // A second of holding still: the network sees the goal's view
            // with a zero movement often enough to stop there (with 10
            // frames it crept on in playback).
            hold_frames: 30,
            max_frames: 2400,
            seed: 1,
        }
    }
}

/// What the operator is doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Going to the point behind the block.
    Approach,
    /// Pushing the block to the goal.
    Push,
    /// Goal reached; holding still for the last frames.
    Hold,
    /// Demonstration over (goal reached and held).
    Done,
    /// Gave up: `max_frames` passed.
    GaveUp,
}

/// The operator's decision for one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StickCommand {
    /// Deflection, each axis in [-1, 1] (x forward, y left).
    pub stick: [f32; 2],
    /// `stick * full_speed_mm`: Movement(t) in mm.
    pub movement_mm: [f32; 2],
    /// Phase after this decision.
    pub phase: Phase,
}

/// A scripted operator pushing towards one goal.
pub struct ScriptedOperator {
    config: OperatorConfig,
    goal_mm: [f32; 2],
    phase: Phase,
    stick: [f32; 2],
    frames: u32,
    held: u32,
    /// Push direction of this leg (see `push_direction`).
    final_direction: Option<[f32; 2]>,
    rng: u64,
}

/// Gap the operator keeps between hand and block while getting behind it.
const APPROACH_GAP_MM: f32 = 6.0;
/// Clearance around the block when walking around it.
const DETOUR_CLEARANCE_MM: f32 = 10.0;
/// Within this angle of "behind the block" the operator heads straight in.
const BEHIND_CONE_RAD: f32 = 0.45;
/// Angle walked around the block per target update.
const ORBIT_STEP_RAD: f32 = 0.5;
/// Along the final push, this close to level with the goal counts as
/// done, mm.
const AXIS_DONE_MM: f32 = 0.25;
/// Sideways distance from the push line at which the operator decides
/// it has lost the block, mm.
const LOST_LATERAL_MM: f32 = 15.0;
/// Sideways hand motion per frame that brings the block onto the line
/// through the goal, as a fraction of the block's distance off it.
const LINE_GAIN: f32 = 0.2;
/// Largest sideways motion for that, as a fraction of the push's speed.
const ACROSS_FRACTION: f32 = 0.2;

impl ScriptedOperator {
    /// An operator who will push the block to `goal_mm`.
    pub fn new(config: OperatorConfig, goal_mm: [f32; 2]) -> ScriptedOperator {
        let rng = config.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        ScriptedOperator {
            config,
            goal_mm,
            phase: Phase::Approach,
            stick: [0.0, 0.0],
            frames: 0,
            held: 0,
            final_direction: None,
            rng,
        }
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Frames decided so far.
    pub fn frames(&self) -> u32 {
        self.frames
    }

    /// Decides this frame's stick deflection from what the operator sees.
    pub fn decide(&mut self, block: BlockPose, hand_mm: [f32; 2]) -> StickCommand {
        self.frames += 1;
        let to_goal = sub(self.goal_mm, [block.x_mm, block.y_mm]);
        let remaining = length(to_goal);
        if matches!(self.phase, Phase::Approach | Phase::Push)
            && remaining <= self.config.goal_tolerance_mm
        {
            self.phase = Phase::Hold;
        }
        if self.frames > self.config.max_frames && self.phase != Phase::Done {
            self.phase = Phase::GaveUp;
        }
        let wanted_velocity = match self.phase {
            Phase::Approach => self.approach(block, hand_mm, to_goal, remaining),
            Phase::Push => self.push(block, hand_mm, to_goal, remaining),
            Phase::Hold => {
                self.held += 1;
                if self.held >= self.config.hold_frames {
                    self.phase = Phase::Done;
                }
                [0.0, 0.0]
            }
            Phase::Done | Phase::GaveUp => [0.0, 0.0],
        };
        let stopping = matches!(self.phase, Phase::Hold | Phase::Done | Phase::GaveUp);
        let mut intended = scale(wanted_velocity, 1.0 / self.config.full_speed_mm);
        let magnitude = length(intended);
        if magnitude > 1.0 {
            intended = scale(intended, 1.0 / magnitude);
        }
        for axis in 0..2 {
            if stopping {
                // Letting go of the stick: it springs back to centre.
                self.stick[axis] = 0.0;
                continue;
            }
            let jitter = self.config.jitter * self.gaussian();
            let step = (intended[axis] - self.stick[axis]) * self.config.responsiveness + jitter;
            let step = step.clamp(-self.config.max_stick_change, self.config.max_stick_change);
            self.stick[axis] = (self.stick[axis] + step).clamp(-1.0, 1.0);
        }
        StickCommand {
            stick: self.stick,
            movement_mm: scale(self.stick, self.config.full_speed_mm),
            phase: self.phase,
        }
    }

    fn approach(
        &mut self,
        block: BlockPose,
        hand: [f32; 2],
        to_goal: [f32; 2],
        remaining: f32,
    ) -> [f32; 2] {
        let direction = self.push_direction(block, to_goal);
        let centre = [block.x_mm, block.y_mm];
        let behind = sub(
            centre,
            scale(
                direction,
                Self::contact_distance(block, direction) + APPROACH_GAP_MM,
            ),
        );
        // Go around the block on a circle that clears it, then come in
        // from behind, as a person steers clear of what they must not bump.
        let orbit = 0.5 * length([BLOCK_SIZE_MM[0], BLOCK_SIZE_MM[1]])
            + HAND_RADIUS_MM
            + DETOUR_CLEARANCE_MM;
        let relative = sub(hand, centre);
        let distance = length(relative).max(1e-6);
        let hand_angle = relative[1].atan2(relative[0]);
        let behind_angle = (-direction[1]).atan2(-direction[0]);
        let turn = wrap_angle(behind_angle - hand_angle);
        let target = if turn.abs() < BEHIND_CONE_RAD {
            // Behind the block already: head in along the push line
            // without stopping first.
            let offset = sub(behind, hand);
            let along = dot(offset, direction);
            let lateral = length(sub(offset, scale(direction, along)));
            // (Margins inside the push's own "lost" rule, so that the push
            // does not hand straight back.)
            if length(offset) < 1.0
                || (along > 1.0 - APPROACH_GAP_MM && lateral < LOST_LATERAL_MM - 3.0)
            {
                self.phase = Phase::Push;
                return self.push(block, hand, to_goal, remaining);
            }
            behind
        } else if distance < orbit - 3.0 {
            add(centre, scale(relative, orbit / distance))
        } else {
            let angle = hand_angle + turn.signum() * turn.abs().min(ORBIT_STEP_RAD);
            add(centre, [orbit * angle.cos(), orbit * angle.sin()])
        };
        let to_target = sub(target, hand);
        let speed = self
            .config
            .full_speed_mm
            .min(0.12 * length(to_target) + 0.25);
        scale(to_target, speed / length(to_target).max(1e-6))
    }

    /// Direction to push the block: along the block's axis that best
    /// points at the goal, chosen when the approach begins and kept until
    /// the next one. A slippery pusher moves a block along a face's normal,
    /// and pressing the face's centre straight along it is the one push
    /// that neither turns the block nor lets it slide off sideways (in the
    /// simulator a centred push of 70 mm ends 0.1 mm off its line). Aiming
    /// through the block's centre at the goal instead, as this operator
    /// once did, slides the hand across the face, which drags the block
    /// sideways and turns it; the operator then chased it, and nearly every
    /// demonstration ended in a go-around that a network averages into a
    /// stall. A block that starts off the line to the goal is pushed in
    /// legs along its axes (the next leg after a go-around).
    fn push_direction(&mut self, block: BlockPose, to_goal: [f32; 2]) -> [f32; 2] {
        *self.final_direction.get_or_insert_with(|| {
            let (sin, cos) = block.theta_rad.sin_cos();
            [[cos, sin], [-cos, -sin], [-sin, cos], [sin, -cos]]
                .into_iter()
                .max_by(|a, b| dot(*a, to_goal).total_cmp(&dot(*b, to_goal)))
                .expect("four axes")
        })
    }

    fn push(
        &mut self,
        block: BlockPose,
        hand: [f32; 2],
        to_goal: [f32; 2],
        remaining: f32,
    ) -> [f32; 2] {
        let direction = self.push_direction(block, to_goal);
        let centre = [block.x_mm, block.y_mm];
        let along_to_go = dot(to_goal, direction);
        if self.final_direction.is_some() && along_to_go < AXIS_DONE_MM {
            if remaining <= self.config.accept_tolerance_mm {
                // The final push has run its course: let go of the stick.
                self.phase = Phase::Hold;
                return [0.0, 0.0];
            }
            // Too far off across the push: come back from the side that
            // fixes it.
            self.phase = Phase::Approach;
            self.final_direction = None;
            return self.approach(block, hand, to_goal, remaining);
        }
        if along_to_go < -self.config.goal_tolerance_mm {
            // Past the goal: come back from the other side.
            self.phase = Phase::Approach;
            self.final_direction = None;
            return self.approach(block, hand, to_goal, remaining);
        }
        // Press the face's centre along the push direction.
        let contact = sub(
            centre,
            scale(direction, Self::contact_distance(block, direction)),
        );
        let offset = sub(contact, hand);
        let behind_by = dot(offset, direction);
        let lateral = sub(offset, scale(direction, behind_by));
        if length(lateral) > LOST_LATERAL_MM {
            // Lost the block (it slid or turned away): get behind it again.
            self.phase = Phase::Approach;
            return self.approach(block, hand, to_goal, remaining);
        }
        // Close the gap to the block and push on, but never faster than
        // lets the block stop at the goal: hand travel left is the gap plus
        // the block's way to go.
        let travel_left = behind_by.max(0.0) + along_to_go.max(0.0);
        let speed = self.config.full_speed_mm.min(0.04 * travel_left + 0.04);
        // Once pressing, never chase the face sideways: a block sliding
        // on the table goes sideways with the hand that pushes it (the
        // contact hardly slips), so a hand that follows the block across
        // drags it further. (The approach has already put the hand behind
        // the face's centre. Centring it again on the way in, with the
        // stick's acceleration bounded as a vector rather than per axis,
        // measured worse in closed loop: 1 of 12 demonstration-start
        // playbacks within 2 mm on varied cells, against 6 of 12 without;
        // `sim_playback` with ALIGNED and VARY.) Instead the operator moves
        // the hand across, a little, to bring the block onto the line
        // through the goal.
        let off_line = sub(to_goal, scale(direction, along_to_go));
        let mut across = scale(off_line, LINE_GAIN);
        let cap = ACROSS_FRACTION * speed;
        if length(across) > cap {
            across = scale(across, cap / length(across));
        }
        add(scale(direction, speed), across)
    }

    /// Distance from the block's centre to its boundary along `direction`
    /// (unit), plus the hand's radius: where the hand's centre touches.
    fn contact_distance(block: BlockPose, direction: [f32; 2]) -> f32 {
        let (sin, cos) = block.theta_rad.sin_cos();
        let along_long = (direction[0] * cos + direction[1] * sin).abs().max(1e-6);
        let along_short = (-direction[0] * sin + direction[1] * cos).abs().max(1e-6);
        let half = [BLOCK_SIZE_MM[0] / 2.0, BLOCK_SIZE_MM[1] / 2.0];
        // The ray leaves through a face; the hand's rim touches that face
        // when its centre is radius / cos(incidence) beyond the crossing.
        let (crossing, incidence_cos) = if half[0] / along_long < half[1] / along_short {
            (half[0] / along_long, along_long)
        } else {
            (half[1] / along_short, along_short)
        };
        crossing + HAND_RADIUS_MM / incidence_cos.max(0.5)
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

fn add(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] + b[0], a[1] + b[1]]
}
fn sub(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
fn scale(a: [f32; 2], s: f32) -> [f32; 2] {
    [a[0] * s, a[1] * s]
}
fn dot(a: [f32; 2], b: [f32; 2]) -> f32 {
    a[0] * b[0] + a[1] * b[1]
}
fn wrap_angle(angle: f32) -> f32 {
    (angle + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI
}
fn length(a: [f32; 2]) -> f32 {
    a[0].hypot(a[1])
}

#[cfg(test)]
mod tests;
