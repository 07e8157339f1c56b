//! The paper's pushing task as the simulated cell stages it: where the
//! block should end. The rest of the scenario (the demonstrations' starts,
//! the spreads, the targets) is the product's and lives in
//! `vtp_edge::scenario`; the goal is here because the simulator's own
//! operator, tests and examples steer to it too.

/// Where the paper's pushing task puts the block's centre, mm (robot base
/// frame); its orientation there is 0 (square to the x axis).
pub const GOAL_MM: [f32; 2] = [335.0, 15.0];
