//! Diagnostic, not a test: how the simulated block answers simple pushes
//! of the hand (straight at an offset from the face's centre, with a
//! sideways slide), to design the scripted operator's steering on.
//!
//!     cargo run --release -p vtp-sim --example push_response

use vtp_sim::world::{BlockPose, World, WorldConfig};

fn run(offset_mm: f32, slide_mm: f32, frames: u32) {
    let block = BlockPose {
        x_mm: 265.0,
        y_mm: 0.0,
        theta_rad: 0.0,
    };
    // Hand touching the back face (half length 30 + radius 10).
    let mut hand = [265.0 - 40.5, offset_mm];
    let mut world = World::new(&WorldConfig::default(), block, hand);
    for _ in 0..frames {
        hand = [hand[0] + 1.4, hand[1] + slide_mm];
        world.step(hand);
    }
    let end = world.block();
    let hand_now = world.hand_mm();
    println!(
        "offset {offset_mm:+5.1} slide {slide_mm:+.2}: block moved [{:+6.1}, {:+5.2}] mm, turned {:+5.1} deg; hand in block frame lateral {:+5.1}",
        end.x_mm - block.x_mm,
        end.y_mm - block.y_mm,
        end.theta_rad.to_degrees(),
        -(hand_now[0] - end.x_mm) * end.theta_rad.sin()
            + (hand_now[1] - end.y_mm) * end.theta_rad.cos(),
    );
}

/// A centred push along the block's own axis, the block turned `theta`.
fn run_turned(theta: f32, frames: u32) {
    let block = BlockPose {
        x_mm: 265.0,
        y_mm: 0.0,
        theta_rad: theta,
    };
    let (sin, cos) = theta.sin_cos();
    let mut hand = [265.0 - 40.5 * cos, -40.5 * sin];
    let mut world = World::new(&WorldConfig::default(), block, hand);
    for _ in 0..frames {
        hand = [hand[0] + 1.4 * cos, hand[1] + 1.4 * sin];
        world.step(hand);
    }
    let end = world.block();
    let (dx, dy) = (end.x_mm - block.x_mm, end.y_mm - block.y_mm);
    println!(
        "turned {:+5.1} deg, centred push along its axis: moved {:+6.1} mm along, {:+5.2} across, turned {:+5.1} deg more",
        theta.to_degrees(),
        dx * cos + dy * sin,
        -dx * sin + dy * cos,
        (end.theta_rad - theta).to_degrees(),
    );
}

/// As [`run_turned`], but the hand starts `gap_mm` from the face and
/// speeds up over `ramp` frames, as the operator's stick does.
fn run_turned_from(theta: f32, gap_mm: f32, ramp: u32, frames: u32) {
    let block = BlockPose {
        x_mm: 265.0,
        y_mm: 0.0,
        theta_rad: theta,
    };
    let (sin, cos) = theta.sin_cos();
    let back = 40.0 + gap_mm;
    let mut hand = [265.0 - back * cos, -back * sin];
    let mut world = World::new(&WorldConfig::default(), block, hand);
    for frame in 0..frames {
        let speed = 1.4 * ((frame + 1) as f32 / ramp.max(1) as f32).min(1.0);
        hand = [hand[0] + speed * cos, hand[1] + speed * sin];
        world.step(hand);
    }
    let end = world.block();
    let (dx, dy) = (end.x_mm - block.x_mm, end.y_mm - block.y_mm);
    println!(
        "turned {:+5.1} deg, gap {gap_mm} mm, ramp {ramp}: moved {:+6.1} mm along, {:+5.2} across, turned {:+5.1} deg more",
        theta.to_degrees(),
        dx * cos + dy * sin,
        -dx * sin + dy * cos,
        (end.theta_rad - theta).to_degrees(),
    );
}

/// The block resting `idle` frames with the hand still just behind it,
/// then a centred push: does resting change the push?
fn run_after_rest(theta: f32, idle: u32) {
    let block = BlockPose {
        x_mm: 265.0,
        y_mm: 0.0,
        theta_rad: theta,
    };
    let (sin, cos) = theta.sin_cos();
    let mut hand = [265.0 - 40.5 * cos, -40.5 * sin];
    let mut world = World::new(&WorldConfig::default(), block, hand);
    for _ in 0..idle {
        world.step(hand);
    }
    let rested = world.block();
    for _ in 0..50 {
        hand = [hand[0] + 1.4 * cos, hand[1] + 1.4 * sin];
        world.step(hand);
    }
    let end = world.block();
    println!(
        "rest {idle} frames: at rest moved [{:+.3}, {:+.3}] turned {:+.3} deg; after the push turned {:+5.1} deg more",
        rested.x_mm - block.x_mm,
        rested.y_mm - block.y_mm,
        (rested.theta_rad - theta).to_degrees(),
        (end.theta_rad - theta).to_degrees(),
    );
}

fn main() {
    for idle in [0, 5, 18, 40] {
        run_after_rest(19.65f32.to_radians(), idle);
    }
    for (gap, ramp) in [
        (0.5, 1),
        (6.0, 1),
        (10.0, 1),
        (15.0, 1),
        (20.0, 1),
        (25.0, 1),
        (25.3, 1),
        (25.0, 12),
    ] {
        run_turned_from(19.65f32.to_radians(), gap, ramp, 70);
    }
    for theta_deg in [0.0f32, 10.0, 20.0, 45.0, -20.0] {
        run_turned(theta_deg.to_radians(), 50);
    }
    for (gap, ramp) in [(6.0, 1), (25.0, 1)] {
        run_turned_from(0.0, gap, ramp, 70);
    }
    // A steady diagonal push: where the block goes, how it turns.
    for slide in [0.25, 0.5] {
        for frames in [20, 40, 60] {
            run(0.0, slide, frames);
        }
    }
    println!("--");
    for offset in [0.0, 2.0, 5.0, 10.0] {
        run(offset, 0.0, 20);
    }
    for slide in [0.1, 0.3, 0.6] {
        run(0.0, slide, 20);
    }
    for offset in [0.0, 2.0] {
        run(offset, 0.0, 50);
    }
}
