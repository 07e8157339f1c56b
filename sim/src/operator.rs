//! The scripted operator: drives the hand with a virtual thumbstick the way
//! the paper's operator taught its pushing task (Fig. 5): one smooth,
//! mostly straight push from the start to the goal.
//!
//! It looks at the cell (the block's and hand's true poses, as a person
//! sees them) and moves the stick: if the pusher plate is not yet behind
//! the block, it goes there first (sideways clear of the block, then
//! back); from behind it heads for the middle of the block's back face,
//! and without stopping pushes the block straight at the goal, slowing
//! down smoothly as the goal comes near, then lets go and holds still. The
//! plate carries the block (see `world`), so aiming the hand's motion at
//! the goal aims the block there too. Stick motion is bounded in speed and
//! acceleration, lags like a hand on a stick, and carries seeded jitter.
//!
//! The stick deflection in [-1, 1]^2 times [`OperatorConfig::full_speed_mm`]
//! is `Movement(t)` of eq. 4, the displacement asked for this 1/30 s.

use crate::world::{
    BLOCK_SIZE_MM, BlockPose, HAND_THICKNESS_MM, hand_half_width_mm, hand_reach_mm,
};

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
    /// The operator ends an episode only with the block turned at most
    /// this far from square, degrees (the block is the same under a half
    /// turn); more turned, it gives up instead (the episode is kept
    /// incomplete, never trained on). Unbounded for teaching (the
    /// demonstrations end as they always have); a correction is held to
    /// what a placement is scored by.
    pub accept_turn_deg: f32,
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
            goal_tolerance_mm: 0.15,
            // No looser than the goal tolerance: a demonstration that ends
            // 1.5 mm off leaves conventional replay (which adds the cell's
            // run-to-run variation) over 2 mm from the goal (measured 2.15
            // mm in the cli test), and a looser end did not make the closed
            // loop terminate more often.
            accept_tolerance_mm: 0.7,
            accept_turn_deg: f32::INFINITY,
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
    /// The block is level with the goal but off to one side (where a
    /// playback that stopped short may leave it): going round to that
    /// side and pushing it across with the cradle's side, at its middle.
    SidePush,
    /// The block is past the goal, or turned where the operator will not
    /// end (a correction): going round to its front and pushing it back
    /// short of the goal with the back of the plate, which squares it
    /// against the plate on the way, then pushing it home from behind.
    BackPush,
    /// Goal reached; holding still for the last frames.
    Hold,
    /// Demonstration over (goal reached and held).
    Done,
    /// Gave up: `max_frames` passed, or the block is past the goal (the
    /// plate cannot pull it back).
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
    /// Pushes back from the front so far: a bounded number of tries.
    back_pushes: u32,
    rng: u64,
}

/// Gap the operator leaves between the cradle's tips and the block when it
/// arrives behind the block, before pushing in.
const APPROACH_GAP_MM: f32 = 3.0;
/// Clearance past the block's side when going round it.
const DETOUR_CLEARANCE_MM: f32 = 10.0;
/// Along the push, the block this close to level with the goal counts as
/// done, mm.
const AXIS_DONE_MM: f32 = 0.1;
/// A block level with the goal but off to one side is pushed across from
/// that side (the takeover of a playback that stopped short) if it is no
/// farther past the goal along the push than this, mm: it then ends
/// within this (and the acceptance) of the goal, inside the 2 mm a
/// placement is scored by.
const SLIDE_PAST_MM: f32 = 1.2;
/// How far out beside the block the hand goes round it for a side or back
/// push, mm.
const SIDE_LANE_MM: f32 = 8.0;
/// How far inside the turned block's bounding box the hand may be while
/// pushing it across (it touches the corner, not the box), mm.
const SIDE_CONTACT_MM: f32 = 5.0;
/// A push back from the front leaves the block this far short of the
/// goal, mm: room for the push home to square it against the plate again.
const BACK_SHORT_MM: f32 = 12.0;
/// Pushes back from the front the operator tries before giving up.
const MAX_BACK_PUSHES: u32 = 2;
/// The hand this far off the block's centre line (across) has missed it:
/// the block is outside the cradle's flares.
const LOST_LATERAL_MM: f32 = 8.0;
/// A gap this much wider than the approach leaves, between the back plate
/// and the block while pushing, means the block got away (it slid on, or
/// the hand went astray): get behind it again.
const LOST_GAP_MM: f32 = 8.0;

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
            back_pushes: 0,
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
        if self.frames == 1 && self.phase == Phase::Approach && Self::in_the_cradle(block, hand_mm)
        {
            // Taking over from a playback that was pushing: the block is
            // already in the cradle, so push on. Going round it (what the
            // approach does from anywhere else near the block) would drag
            // it sideways and turn it. From a teaching start the hand is
            // never there, so demonstrations are unchanged.
            self.phase = Phase::Push;
        }
        if self.frames > self.config.max_frames && self.phase != Phase::Done {
            self.phase = Phase::GaveUp;
        }
        let wanted_velocity = match self.phase {
            Phase::Approach => self.approach(block, hand_mm, to_goal, remaining),
            Phase::Push => self.push(block, hand_mm, to_goal, remaining),
            Phase::SidePush => self.side_push(block, hand_mm, to_goal, remaining),
            Phase::BackPush => self.back_push(block, hand_mm),
            Phase::Hold => {
                self.held += 1;
                if self.held >= self.config.hold_frames {
                    self.phase = Phase::Done;
                }
                [0.0, 0.0]
            }
            Phase::Done | Phase::GaveUp => [0.0, 0.0],
        };
        if self.phase == Phase::Hold && Self::turn_deg(block) > self.config.accept_turn_deg {
            // In place but turned: not a placement this operator accepts.
            // Push it back from the front (which squares it), then home.
            self.held = 0;
            self.start_back_push(block, hand_mm);
        }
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
            // A hand trembles less holding the stick nearly still than
            // at full deflection.
            let jitter = self.config.jitter * (0.25 + 0.75 * magnitude.min(1.0)) * self.gaussian();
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
        let [half_along, half_across] = Self::half_extents(block);
        let back = block.x_mm - half_along;
        let behind = [back - hand_reach_mm() - APPROACH_GAP_MM, block.y_mm];
        let across = hand[1] - block.y_mm;
        let target = if hand[0] <= back - hand_reach_mm() - 1.0 {
            // Behind the block: head for the back face's middle, and once
            // there push in without stopping.
            let offset = sub(behind, hand);
            if offset[0].abs() < 1.0 && offset[1].abs() < 1.0 {
                self.phase = Phase::Push;
                return self.push(block, hand, to_goal, remaining);
            }
            behind
        } else if across.abs() >= half_across + hand_half_width_mm() + 3.0 {
            // Beside the block: back off along x past its back face.
            [behind[0] - DETOUR_CLEARANCE_MM, hand[1]]
        } else {
            // In front of or over the block: out to the nearer side first.
            let side = if across >= 0.0 { 1.0 } else { -1.0 };
            [
                hand[0],
                block.y_mm + side * (half_across + hand_half_width_mm() + DETOUR_CLEARANCE_MM),
            ]
        };
        self.head_for(target, hand)
    }

    fn push(
        &mut self,
        block: BlockPose,
        hand: [f32; 2],
        to_goal: [f32; 2],
        remaining: f32,
    ) -> [f32; 2] {
        if to_goal[0] < AXIS_DONE_MM {
            if remaining <= self.config.accept_tolerance_mm {
                self.phase = Phase::Hold;
                return [0.0, 0.0];
            }
            // Level with the goal but off to one side (where a playback
            // that stopped short may leave it): push it across from the
            // side. Farther past the goal along the push, the plate cannot
            // pull it back: this push has run its course.
            if -to_goal[0] <= SLIDE_PAST_MM {
                self.phase = Phase::SidePush;
                return self.side_push(block, hand, to_goal, remaining);
            }
            return self.start_back_push(block, hand);
        }
        let [half_along, _] = Self::half_extents(block);
        let gap = block.x_mm - half_along - (hand[0] + HAND_THICKNESS_MM / 2.0);
        let approach_gap = hand_reach_mm() - HAND_THICKNESS_MM / 2.0 + APPROACH_GAP_MM;
        if gap > approach_gap + LOST_GAP_MM || (hand[1] - block.y_mm).abs() > LOST_LATERAL_MM {
            self.phase = Phase::Approach;
            return self.approach(block, hand, to_goal, remaining);
        }
        // Close the gap and push on, but never faster than lets the block
        // stop at the goal: hand travel left is the gap plus the block's
        // way to go.
        let travel_left = gap.max(0.0) + remaining;
        let speed = self.config.full_speed_mm.min(0.04 * travel_left + 0.04);
        // Until the block is in the slot, straight in, steering onto its
        // centre line; then straight at the goal (the block goes where the
        // cradle goes).
        let direction = if gap > 0.5 {
            let across = (block.y_mm - hand[1]).clamp(-1.0, 1.0) * 0.1;
            scale([1.0, across], 1.0 / length([1.0, across]))
        } else {
            scale(to_goal, 1.0 / remaining.max(1e-6))
        };
        scale(direction, speed)
    }

    /// The block is level with the goal but `to_goal[1]` off across: from
    /// behind it, back off until the cradle clears its back face, go out
    /// to the side it must be pushed from, along that side to where the
    /// cradle's flare meets its middle, then push straight across (through
    /// its middle, so it slides without turning) until it is level with
    /// the goal across too.
    fn side_push(
        &mut self,
        block: BlockPose,
        hand: [f32; 2],
        to_goal: [f32; 2],
        remaining: f32,
    ) -> [f32; 2] {
        let across = to_goal[1];
        if across.abs() <= self.config.accept_tolerance_mm / 2.0 {
            // Pushed across: as near as the plate can bring it.
            self.phase = if remaining <= SLIDE_PAST_MM + self.config.accept_tolerance_mm {
                Phase::Hold
            } else {
                Phase::GaveUp
            };
            return [0.0, 0.0];
        }
        // The hand works from the side away from where the block must go.
        let side = -across.signum();
        let [half_along, half_across] = Self::half_extents(block);
        let face = half_across + hand_half_width_mm();
        let off_centre = (hand[1] - block.y_mm) * side;
        // The flare's outer corner is the cradle's widest point: put it at
        // the block's middle along x.
        let working_x = block.x_mm - (hand_reach_mm() - HAND_THICKNESS_MM / 4.0);
        let lane_y = block.y_mm + side * (face + SIDE_LANE_MM);
        // `face` is where the turned block's corner reaches: in contact the
        // hand may be a few mm inside it.
        let target = if off_centre < face - SIDE_CONTACT_MM {
            // Not out at the side yet: first clear the block's back face.
            let clear_x = block.x_mm - half_along - hand_reach_mm() - SIDE_LANE_MM;
            if hand[0] > clear_x + 1.0 {
                [clear_x, hand[1]]
            } else {
                [hand[0], lane_y]
            }
        } else if (hand[0] - working_x).abs() > 1.0 {
            [working_x, lane_y]
        } else {
            // Beside its middle: push across, slowing as the block nears
            // the goal's line, holding x.
            let gap = (off_centre - face).max(0.0);
            let speed = self
                .config
                .full_speed_mm
                .min(0.12 * gap + 0.04 * across.abs() + 0.04);
            let hold_x = (0.2 * (working_x - hand[0])).clamp(-speed, speed);
            return [hold_x, -side * speed];
        };
        self.head_for(target, hand)
    }

    /// Begins a push back from the front, or gives up after
    /// [`MAX_BACK_PUSHES`].
    fn start_back_push(&mut self, block: BlockPose, hand: [f32; 2]) -> [f32; 2] {
        if self.back_pushes >= MAX_BACK_PUSHES {
            self.phase = Phase::GaveUp;
            return [0.0, 0.0];
        }
        self.back_pushes += 1;
        self.phase = Phase::BackPush;
        self.back_push(block, hand)
    }

    /// Round the block to its front (out to the side, along it, in), then
    /// back along x with the back of the plate until the block is
    /// [`BACK_SHORT_MM`] short of the goal; then the push home from behind
    /// begins again (the approach goes round the block).
    fn back_push(&mut self, block: BlockPose, hand: [f32; 2]) -> [f32; 2] {
        let [half_along, half_across] = Self::half_extents(block);
        let short = self.goal_mm[0] - BACK_SHORT_MM;
        if block.x_mm <= short {
            self.phase = Phase::Approach;
            return [0.0, 0.0];
        }
        let front = block.x_mm + half_along;
        // Where the plate's back face meets the block's front face.
        let pushing_x = front + HAND_THICKNESS_MM / 2.0;
        let in_front = hand[0] - HAND_THICKNESS_MM / 2.0 >= front - 1.0;
        let across = hand[1] - block.y_mm;
        let lane = half_across + hand_half_width_mm() + SIDE_LANE_MM;
        let target = if !in_front {
            if across.abs() < lane - 1.0 {
                // Behind or beside it: out to the nearer side first.
                let side = if across >= 0.0 { 1.0 } else { -1.0 };
                if hand[0] + hand_reach_mm() > block.x_mm - half_along - 2.0
                    && across.abs() < half_across + hand_half_width_mm() + 1.0
                {
                    // The cradle is round the block: back off first.
                    [
                        block.x_mm - half_along - hand_reach_mm() - SIDE_LANE_MM,
                        hand[1],
                    ]
                } else {
                    [hand[0], block.y_mm + side * lane]
                }
            } else {
                // Out at the side: along it, past the front.
                [pushing_x + SIDE_LANE_MM, hand[1]]
            }
        } else if across.abs() > 1.0 {
            // In front: onto its centre line, clear of its face.
            [pushing_x + SIDE_LANE_MM, block.y_mm]
        } else {
            // Back along x, slowly near contact.
            let gap = (hand[0] - pushing_x).max(0.0);
            let speed = self.config.full_speed_mm.min(0.12 * gap + 0.3);
            let steer = (-0.1 * across).clamp(-speed, speed);
            return [-speed, steer];
        };
        self.head_for(target, hand)
    }

    /// The hand's velocity towards `target`, mm per frame: full speed far
    /// off, slowing as it arrives (how every move round the block goes).
    fn head_for(&self, target: [f32; 2], hand: [f32; 2]) -> [f32; 2] {
        let to_target = sub(target, hand);
        let speed = self
            .config
            .full_speed_mm
            .min(0.12 * length(to_target) + 0.25);
        scale(to_target, speed / length(to_target).max(1e-6))
    }

    /// The hand is behind the block, no farther than the approach leaves
    /// it and no deeper than the cradle, and on its centre line: where a
    /// push goes on from.
    fn in_the_cradle(block: BlockPose, hand: [f32; 2]) -> bool {
        let [half_along, _] = Self::half_extents(block);
        let gap = block.x_mm - half_along - (hand[0] + HAND_THICKNESS_MM / 2.0);
        let approach_gap = hand_reach_mm() - HAND_THICKNESS_MM / 2.0 + APPROACH_GAP_MM;
        (-hand_reach_mm()..=approach_gap).contains(&gap)
            && (hand[1] - block.y_mm).abs() <= LOST_LATERAL_MM
    }

    /// How far the block is turned from square, degrees, in [0, 90] (the
    /// block is the same under a half turn).
    fn turn_deg(block: BlockPose) -> f32 {
        let turn = block.theta_rad.to_degrees();
        ((turn + 90.0).rem_euclid(180.0) - 90.0).abs()
    }

    /// Half the block's extent along x and across (y), mm: how far its
    /// back face is behind its centre, and how far its sides reach.
    fn half_extents(block: BlockPose) -> [f32; 2] {
        let (sin, cos) = block.theta_rad.sin_cos();
        let [long, short] = [BLOCK_SIZE_MM[0] / 2.0, BLOCK_SIZE_MM[1] / 2.0];
        [
            long * cos.abs() + short * sin.abs(),
            long * sin.abs() + short * cos.abs(),
        ]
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

fn sub(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
fn scale(a: [f32; 2], s: f32) -> [f32; 2] {
    [a[0] * s, a[1] * s]
}
fn length(a: [f32; 2]) -> f32 {
    a[0].hypot(a[1])
}

#[cfg(test)]
mod tests;
