use super::*;
use crate::world::{BlockPose, WorldConfig};

fn world_with(block: BlockPose) -> World {
    World::new(&WorldConfig::default(), block, [200.0, -60.0])
}

const BLOCK: BlockPose = BlockPose {
    x_mm: 300.0,
    y_mm: 0.0,
    theta_rad: 0.3,
};

fn pixel_at(camera: &Camera, frame: &[u8], point: [f32; 3]) -> u8 {
    let ([u, v], _) = camera.project(point).expect("in front of the camera");
    frame[v as usize * WIDTH + u as usize]
}

fn mean(values: &[u8]) -> f64 {
    values.iter().map(|&v| v as f64).sum::<f64>() / values.len() as f64
}

#[test]
fn the_block_appears_where_ground_truth_says() {
    let mut camera = Camera::new(CameraConfig::default(), Lamps::original());
    for block in [
        BLOCK,
        BlockPose {
            x_mm: 250.0,
            y_mm: 60.0,
            theta_rad: -0.5,
        },
    ] {
        let world = world_with(block);
        let frame = camera.render(&world, 0);
        let top = pixel_at(&camera, &frame, [block.x_mm, block.y_mm, 30.0]);
        let table_beside = pixel_at(&camera, &frame, [block.x_mm + 60.0, block.y_mm - 60.0, 0.0]);
        assert!(top > 190, "block top gray {top}");
        assert!(
            (90..160).contains(&table_beside),
            "table gray {table_beside}"
        );
        let hand = pixel_at(&camera, &frame, [200.0, -60.0, 44.0]);
        // The cradle's dark top against the table.
        assert!(hand + 30 < table_beside, "hand gray {hand}");
    }
}

#[test]
fn moving_the_block_moves_its_image() {
    let mut camera = Camera::new(
        CameraConfig {
            noise_gray: 0.0,
            ..CameraConfig::default()
        },
        Lamps::original(),
    );
    let before = camera.render(&world_with(BLOCK), 0);
    let moved = BlockPose {
        x_mm: 301.0,
        ..BLOCK
    };
    let after = camera.render(&world_with(moved), 0);
    // A 1 mm move changes pixels (anti-aliased edges), only near the block.
    let changed: Vec<usize> = (0..before.len())
        .filter(|&i| before[i] != after[i])
        .collect();
    assert!(
        changed.len() > 20,
        "1 mm move changed {} pixels",
        changed.len()
    );
    let ([u, v], _) = camera.project([300.5, 0.0, 15.0]).unwrap();
    for &index in &changed {
        let (x, y) = ((index % WIDTH) as f32, (index / WIDTH) as f32);
        assert!(
            (x - u).hypot(y - v) < 90.0,
            "pixel ({x}, {y}) changed far from the block"
        );
    }
}

#[test]
fn darker_is_darker_and_differently_shaded() {
    let world = world_with(BLOCK);
    let mut camera = Camera::new(CameraConfig::default(), Lamps::original());
    let original = camera.render(&world, 0);
    camera.set_lamps(Lamps::darker());
    let darker = camera.render(&world, 0);
    // Darker, but as mildly as the paper's (see `DAYLIGHT`).
    let dimmed = mean(&darker) / mean(&original);
    assert!(
        (0.8..0.92).contains(&dimmed),
        "{} vs {}",
        mean(&darker),
        mean(&original)
    );
    // Not a global scale: the ratio darker / original differs between
    // surfaces lit from different directions.
    let ratio = |point| {
        pixel_at(&camera, &darker, point) as f64 / pixel_at(&camera, &original, point) as f64
    };
    let table = ratio([300.0, -80.0, 0.0]);
    let block_top = ratio([300.0, 0.0, 30.0]);
    // The block's side facing away from lamp 1 (towards -y, turned by
    // theta): lit by the three lamps on the -y side, not by lamp 1.
    let (sin, cos) = BLOCK.theta_rad.sin_cos();
    let block_side = ratio([300.0 + 14.0 * sin, -14.0 * cos, 15.0]);
    let spread = [table, block_top, block_side];
    let (low, high) = (
        spread.iter().cloned().fold(9.0, f64::min),
        spread.iter().cloned().fold(0.0, f64::max),
    );
    assert!(
        high > 1.04 * low,
        "ratios {spread:?} look like one global scale"
    );
}

#[test]
fn deterministic_with_two_gray_levels_of_noise() {
    let world = world_with(BLOCK);
    let mut a = Camera::new(CameraConfig::default(), Lamps::original());
    let mut b = Camera::new(CameraConfig::default(), Lamps::original());
    assert_eq!(a.render(&world, 5), b.render(&world, 5));
    let first = a.render(&world, 5);
    let second = a.render(&world, 6);
    let differences: Vec<f64> = first
        .iter()
        .zip(&second)
        .map(|(&x, &y)| x as f64 - y as f64)
        .collect();
    let deviation =
        (differences.iter().map(|d| d * d).sum::<f64>() / differences.len() as f64).sqrt();
    // Two independent frames: sqrt(2) x the per-frame deviation of ~1.6.
    let per_frame = deviation / 2f64.sqrt();
    assert!(
        (1.2..2.2).contains(&per_frame),
        "noise deviation {per_frame}"
    );
}

#[test]
fn flicker_changes_brightness_between_frames() {
    let world = world_with(BLOCK);
    let mut camera = Camera::new(
        CameraConfig {
            flicker: 0.1,
            ..CameraConfig::default()
        },
        Lamps::original(),
    );
    let means: Vec<f64> = (0..6)
        .map(|frame| mean(&camera.render(&world, frame)))
        .collect();
    let (low, high) = (
        means.iter().cloned().fold(999.0, f64::min),
        means.iter().cloned().fold(0.0, f64::max),
    );
    assert!(high - low > 5.0, "{means:?}");
}

/// The exposure loop gives what one pixel at a time with `f32::round`
/// gave (the frames every recorded episode and test was made with), on
/// radiances around every rounding edge, out of range and NaN, with and
/// without noise, and on a length that is not a multiple of four.
#[test]
fn exposure_is_the_per_pixel_rounding_bit_for_bit() {
    let mut radiance: Vec<f32> = (0..4003)
        .map(|i| match i % 7 {
            0 => (i % 300) as f32 / 1.37 - 20.0,
            1 => (i % 256) as f32 + 0.5,
            2 => (i % 256) as f32 + 0.49999997,
            3 => -(i as f32) * 0.25,
            4 => 1e9,
            5 => f32::NAN,
            _ => (i as f32).sqrt() * 9.0,
        })
        .collect();
    radiance.extend([254.5, 255.49, 0.5, -0.5, 0.49999997]);
    for (gain, amplitude) in [(1.0, 0.0), (0.93, 2.0 * 6f32.sqrt()), (1.7, 40.0)] {
        let mut reference = Noise::new(7, 3);
        let expected: Vec<u8> = radiance
            .iter()
            .map(|&r| {
                (r * gain + amplitude * reference.triangular())
                    .round()
                    .clamp(0.0, 255.0) as u8
            })
            .collect();
        let mut out = vec![0u8; radiance.len()];
        let mut scratch = vec![0f32; radiance.len()];
        expose(
            &radiance,
            gain,
            amplitude,
            Noise::new(7, 3),
            &mut scratch,
            &mut out,
        );
        assert_eq!(out, expected, "gain {gain}, amplitude {amplitude}");
    }
}

/// The polygon fill over each row's covered span shades every pixel as the
/// fill over the whole bounding box did, bit for bit: turned boxes of all
/// sizes, edges close to level and upright, partly off the image.
#[test]
fn a_polygon_fill_over_its_spans_is_the_bounding_box_fill() {
    fn bounding_box_fill(image: &mut [f32], polygon: &[[f32; 2]], shade: f32) {
        let Some(edges) = polygon_edges(polygon) else {
            return;
        };
        for y in 0..HEIGHT {
            let py = y as f32 + 0.5;
            for x in 0..WIDTH {
                let px = x as f32 + 0.5;
                let distance = edges
                    .iter()
                    .fold(f32::MAX, |d, e| d.min(e[0] * px + e[1] * py + e[2]));
                let coverage = (distance + 0.5).clamp(0.0, 1.0);
                if coverage > 0.0 {
                    let value = &mut image[y * WIDTH + x];
                    *value += (shade - *value) * coverage;
                }
            }
        }
    }
    let mut noise = Noise::new(3, 1);
    let mut uniform = |low: f32, high: f32| low + (high - low) * (noise.triangular() + 1.0) / 2.0;
    let angles = [
        0.0f32,
        1e-4,
        -1e-3,
        0.01,
        0.3,
        1.0,
        std::f32::consts::FRAC_PI_2 - 1e-4,
    ];
    for case in 0..60 {
        let angle = angles[case % angles.len()]
            + if case >= angles.len() {
                uniform(-3.2, 3.2)
            } else {
                0.0
            };
        let (sin, cos) = angle.sin_cos();
        let centre = [uniform(-50.0, 690.0), uniform(-50.0, 530.0)];
        let half = [uniform(0.3, 300.0), uniform(0.3, 80.0)];
        let polygon: Vec<[f32; 2]> = [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]
            .iter()
            .map(|[u, v]| {
                let (x, y) = (u * half[0], v * half[1]);
                [centre[0] + x * cos - y * sin, centre[1] + x * sin + y * cos]
            })
            .collect();
        let background: Vec<f32> = (0..WIDTH * HEIGHT)
            .map(|i| (i % 251) as f32 * 0.7)
            .collect();
        let (mut spans, mut whole) = (background.clone(), background);
        fill_polygon(&mut spans, &polygon, 180.0);
        bounding_box_fill(&mut whole, &polygon, 180.0);
        let differing = spans
            .iter()
            .zip(&whole)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(differing, 0, "case {case}: {polygon:?}");
    }
}
