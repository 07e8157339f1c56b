//! Synthetic teaching data for benchmarks and tests.
//!
//! This is not the simulator (that is `vtp-sim`, with rigid-body physics
//! and a lit camera): it is a fast, deterministic stand-in with the shape of
//! the paper's data, so the math can be measured on realistic sizes before
//! and without the simulator. Scene, seen from straight above at
//! `width / 320` pixels per mm over a 320 x 240 mm table:
//!
//! - a fixed textured table (smooth waves + per-pixel grain, 60..150);
//! - a bright 60 x 30 mm block (gray 215) with a darker top edge;
//! - the hand: a dark 20 mm disc (gray 35) and the arm, a dark 24 mm band
//!   from the disc to the top edge of the image;
//! - sensor noise of +-2 gray levels, different in every frame.
//!
//! A demonstration: the hand moves (cosine-eased) from its start to a
//! point behind the block, then pushes block and hand together to the goal,
//! then holds still for a few frames. `Movement(t) = hand(t + 1) - hand(t)`
//! in mm, as the recorder stores commanded movements.

use rayon::prelude::*;
use vtp_proto::ImageSize;

/// Table extent in mm (x, y).
pub const TABLE_MM: [f32; 2] = [320.0, 240.0];
/// Block size in mm (the paper's 60 x 30 x 30 mm wood block).
pub const BLOCK_MM: [f32; 2] = [60.0, 30.0];
/// Hand disc radius in mm.
pub const HAND_RADIUS_MM: f32 = 10.0;
/// Frames held still at the goal at the end of each demonstration.
const HOLD_FRAMES: usize = 12;

/// One recorded demonstration.
#[derive(Clone, Debug)]
pub struct SyntheticDemo {
    /// Grey frames, one per step.
    pub frames: Vec<Vec<u8>>,
    /// Commanded movement (dx, dy) in mm at each step.
    pub movements: Vec<[f32; 2]>,
    /// Hand position in mm at each step.
    pub hand_mm: Vec<[f32; 2]>,
    /// Block centre (x, y in mm) and angle (rad) at each step.
    pub block: Vec<[f32; 3]>,
}

/// Where a demonstration starts and ends.
#[derive(Clone, Copy, Debug)]
pub struct DemoPlan {
    /// Block centre at the start, mm.
    pub block_start: [f32; 2],
    /// Block centre at the goal, mm.
    pub goal: [f32; 2],
    /// Hand position at the start, mm.
    pub hand_start: [f32; 2],
    /// Frames in the demonstration.
    pub steps: usize,
}

/// The paper's teaching data shape: two demonstrations from different
/// starts to one goal, 336 + 481 = 817 frames.
pub fn paper_plans() -> [DemoPlan; 2] {
    let goal = [200.0, 170.0];
    [
        DemoPlan {
            block_start: [120.0, 80.0],
            goal,
            hand_start: [60.0, 40.0],
            steps: 336,
        },
        DemoPlan {
            block_start: [230.0, 70.0],
            goal,
            hand_start: [290.0, 30.0],
            steps: 481,
        },
    ]
}

/// Renders the demonstrations of `plans` at `image` size.
pub fn demonstrations(image: ImageSize, plans: &[DemoPlan], seed: u64) -> Vec<SyntheticDemo> {
    let table = Table::new(image, seed);
    let mut frame_counter = 0u64;
    plans
        .iter()
        .map(|plan| {
            let demo = demonstrate(&table, plan, seed.wrapping_add(frame_counter));
            frame_counter += plan.steps as u64;
            demo
        })
        .collect()
}

fn demonstrate(table: &Table, plan: &DemoPlan, noise_seed: u64) -> SyntheticDemo {
    let steps = plan.steps.max(HOLD_FRAMES + 4);
    let travel = [
        plan.goal[0] - plan.block_start[0],
        plan.goal[1] - plan.block_start[1],
    ];
    let distance = travel[0].hypot(travel[1]).max(1e-3);
    let direction = [travel[0] / distance, travel[1] / distance];
    let behind = BLOCK_MM[0] / 2.0 + HAND_RADIUS_MM;
    let contact = [
        plan.block_start[0] - direction[0] * behind,
        plan.block_start[1] - direction[1] * behind,
    ];
    let angle = direction[1].atan2(direction[0]);
    let moving = steps - HOLD_FRAMES;
    let approach = moving * 2 / 5;
    let mut hand = Vec::with_capacity(steps + 1);
    let mut block = Vec::with_capacity(steps);
    for step in 0..=steps {
        let (h, b) = if step <= approach {
            let s = ease(step as f32 / approach as f32);
            (lerp(plan.hand_start, contact, s), plan.block_start)
        } else if step <= moving {
            let s = ease((step - approach) as f32 / (moving - approach) as f32);
            let offset = [travel[0] * s, travel[1] * s];
            (
                [contact[0] + offset[0], contact[1] + offset[1]],
                [
                    plan.block_start[0] + offset[0],
                    plan.block_start[1] + offset[1],
                ],
            )
        } else {
            ([contact[0] + travel[0], contact[1] + travel[1]], plan.goal)
        };
        hand.push(h);
        block.push([b[0], b[1], angle]);
    }
    let movements: Vec<[f32; 2]> = hand
        .windows(2)
        .take(steps)
        .map(|pair| [pair[1][0] - pair[0][0], pair[1][1] - pair[0][1]])
        .collect();
    hand.truncate(steps);
    block.truncate(steps);
    let frames = (0..steps)
        .into_par_iter()
        .map(|step| {
            table.render(
                hand[step],
                block[step],
                noise_seed.wrapping_add(step as u64),
            )
        })
        .collect();
    SyntheticDemo {
        frames,
        movements,
        hand_mm: hand,
        block,
    }
}

fn ease(s: f32) -> f32 {
    0.5 - 0.5 * (std::f32::consts::PI * s.clamp(0.0, 1.0)).cos()
}

fn lerp(a: [f32; 2], b: [f32; 2], s: f32) -> [f32; 2] {
    [a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s]
}

/// A 64-bit mix (SplitMix64's finaliser) for per-pixel grain and noise.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The static background and the scale of a scene.
struct Table {
    image: ImageSize,
    pixels_per_mm: f32,
    background: Vec<u8>,
}

impl Table {
    fn new(image: ImageSize, seed: u64) -> Table {
        let (width, height) = (image.width as usize, image.height as usize);
        let pixels_per_mm = image.width as f32 / TABLE_MM[0];
        let mut background = vec![0u8; width * height];
        for (index, value) in background.iter_mut().enumerate() {
            let (x, y) = ((index % width) as f32, (index / width) as f32);
            let (xm, ym) = (x / pixels_per_mm, y / pixels_per_mm);
            let waves = 18.0 * (xm * 0.045).sin() * (ym * 0.06).cos()
                + 10.0 * (xm * 0.011 + ym * 0.017).sin();
            let grain = (mix(seed ^ (index as u64).wrapping_mul(0x9e37_79b9)) % 17) as f32 - 8.0;
            *value = (105.0 + waves + grain).clamp(60.0, 150.0) as u8;
        }
        Table {
            image,
            pixels_per_mm,
            background,
        }
    }

    fn render(&self, hand: [f32; 2], block: [f32; 3], noise_seed: u64) -> Vec<u8> {
        let width = self.image.width as usize;
        let height = self.image.height as usize;
        let scale = self.pixels_per_mm;
        let mut frame = self.background.clone();
        // Block: rotated rectangle, bright with a darker leading edge.
        let (sin, cos) = block[2].sin_cos();
        let (half_length, half_width) = (BLOCK_MM[0] / 2.0, BLOCK_MM[1] / 2.0);
        let reach = half_length.hypot(half_width) * scale;
        let (cx, cy) = (block[0] * scale, block[1] * scale);
        for_box(width, height, cx, cy, reach, reach, |x, y, pixel| {
            let (dx, dy) = ((x - cx) / scale, (y - cy) / scale);
            let along = dx * cos + dy * sin;
            let across = -dx * sin + dy * cos;
            if along.abs() <= half_length && across.abs() <= half_width {
                frame[pixel] = if along > half_length - 4.0 { 185 } else { 215 };
            }
        });
        // Arm: a band from the hand straight to the top edge.
        let (hx, hy) = (hand[0] * scale, hand[1] * scale);
        let arm_half = 12.0 * scale;
        for_box(
            width,
            height,
            hx,
            hy / 2.0,
            arm_half,
            hy / 2.0 + 1.0,
            |x, y, pixel| {
                if (x - hx).abs() <= arm_half && y <= hy {
                    frame[pixel] = 55;
                }
            },
        );
        let radius = HAND_RADIUS_MM * scale;
        for_box(width, height, hx, hy, radius, radius, |x, y, pixel| {
            if (x - hx).hypot(y - hy) <= radius {
                frame[pixel] = 35;
            }
        });
        for (index, value) in frame.iter_mut().enumerate() {
            let noise =
                (mix(noise_seed.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ index as u64) % 5) as i16 - 2;
            *value = (*value as i16 + noise).clamp(0, 255) as u8;
        }
        frame
    }
}

/// Calls `visit(x, y, index)` for pixel centres in the box around (cx, cy).
fn for_box(
    width: usize,
    height: usize,
    cx: f32,
    cy: f32,
    half_x: f32,
    half_y: f32,
    mut visit: impl FnMut(f32, f32, usize),
) {
    let x0 = (cx - half_x).floor().max(0.0) as usize;
    let x1 = ((cx + half_x).ceil().max(0.0) as usize).min(width);
    let y0 = (cy - half_y).floor().max(0.0) as usize;
    let y1 = ((cy + half_y).ceil().max(0.0) as usize).min(height);
    for y in y0..y1 {
        for x in x0..x1 {
            visit(x as f32 + 0.5, y as f32 + 0.5, y * width + x);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_shaped_and_deterministic() {
        let image = ImageSize {
            width: 160,
            height: 120,
        };
        let demos = demonstrations(image, &paper_plans(), 3);
        assert_eq!(
            demos.iter().map(|d| d.frames.len()).collect::<Vec<_>>(),
            [336, 481]
        );
        let again = demonstrations(image, &paper_plans(), 3);
        assert_eq!(demos[1].frames, again[1].frames);
        for demo in &demos {
            assert_eq!(demo.movements.len(), demo.frames.len());
            // The block ends at the goal, the hand stops moving.
            let last = demo.block.last().unwrap();
            assert!((last[0] - 200.0).abs() < 1e-3 && (last[1] - 170.0).abs() < 1e-3);
            assert_eq!(*demo.movements.last().unwrap(), [0.0, 0.0]);
            // Movements integrate to the hand path.
            let mut hand = demo.hand_mm[0];
            for (step, movement) in demo
                .movements
                .iter()
                .enumerate()
                .take(demo.frames.len() - 1)
            {
                hand = [hand[0] + movement[0], hand[1] + movement[1]];
                let recorded = demo.hand_mm[step + 1];
                assert!(
                    (hand[0] - recorded[0]).abs() < 1e-2 && (hand[1] - recorded[1]).abs() < 1e-2
                );
            }
        }
        // Consecutive frames differ (noise, motion); the scene is visible.
        assert_ne!(demos[0].frames[0], demos[0].frames[1]);
        let frame = &demos[0].frames[0];
        assert!(frame.iter().any(|&v| v > 200) && frame.iter().any(|&v| v < 45));
    }
}
