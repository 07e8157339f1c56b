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

fn main() {
    for theta_deg in [0.0f32, 10.0, 20.0, 45.0, -20.0] {
        run_turned(theta_deg.to_radians(), 50);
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
