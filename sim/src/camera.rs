//! The simulated camera: an uncalibrated oblique pinhole camera over the
//! table, lit by six ceiling lamps, 640 x 480 grey u8 at 30 Hz.
//!
//! Image formation, per frame:
//! 1. radiance of the table (procedural wood texture x Lambertian
//!    irradiance of the lamps + diffuse daylight), cached per lamp
//!    setting because the camera and table never move;
//! 2. the block, the hand and the arm as flat-shaded Lambertian polygons,
//!    drawn far to near with 1-pixel anti-aliased edges (so that sub-pixel
//!    motion changes the image);
//! 3. a fixed exposure (no auto-gain: darker light gives a darker image),
//!    optional lamp flicker, sensor noise of about 2 gray levels, u8.
//!
//! Lamps are point sources 1.6 m above the table; irradiance falls off as
//! `cos / d^2`, so switching lamps changes the direction of the light and
//! the shading of each face, not just a global scale. The product knows
//! nothing of this geometry: the view-based method needs no calibration.

use crate::lamps::{LAMP_POSITIONS_MM, Lamps};
use crate::world::{BLOCK_SIZE_MM, HAND_CLEARANCE_MM, HAND_HEIGHT_MM, World, hand_parts};
use std::sync::Arc;

/// Image width in pixels.
pub const WIDTH: usize = 640;
/// Image height in pixels.
pub const HEIGHT: usize = 480;

/// Radiance to gray level: fixed, chosen so the table under all six lamps
/// sits near gray 120 and the block's top near 210.
const EXPOSURE: f32 = 54.0;
/// Irradiance on an upward face with no lamp on: daylight and the room's
/// other light, diffuse from above (a face turned sideways gets half).
/// The six lamps add about 0.8 on the table, so with only lamp 1 on the
/// image is about 13 % darker. The paper's darker condition was that mild
/// in the image: its diversification, with gammas of 0.8 to 1.2 only,
/// covered it (Table I), and 13 % darker is about a gamma of 1.2 at
/// mid-gray. (With a dark room, 0.22 here, lamp 1 alone left a third of
/// the light, far outside what those gammas fabricate: the diversified
/// model stopped for novelty at its first step, and the normalized one's
/// view never came within T_S of the goal's.)
const DAYLIGHT: f32 = 4.5;

/// Where the camera is and what it sees.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraConfig {
    /// Optical centre, mm, robot base frame.
    pub position_mm: [f32; 3],
    /// Point on the table the camera looks at, mm.
    pub look_at_mm: [f32; 3],
    /// Focal length in pixels.
    pub focal_px: f32,
    /// Standard deviation of the sensor noise, gray levels.
    pub noise_gray: f32,
    /// Relative amplitude of 100 Hz lamp flicker as sampled at 30 Hz
    /// (0: off).
    pub flicker: f32,
    /// Seed of the sensor noise.
    pub seed: u64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            position_mm: [560.0, -250.0, 420.0],
            look_at_mm: [295.0, 15.0, 0.0],
            focal_px: 980.0,
            noise_gray: 1.6,
            flicker: 0.0,
            seed: 1,
        }
    }
}

/// A flat-shaded convex polygon in the world.
struct Face {
    vertices: Vec<[f32; 3]>,
    albedo: f32,
}

/// Renders frames of a world.
pub struct Camera {
    config: CameraConfig,
    /// Camera axes in world coordinates: right, down, forward.
    axes: [[f32; 3]; 3],
    lamps: Lamps,
    /// Table radiance per pixel under `lamps` (before exposure); shared by
    /// every camera of the process with the same view and lamps.
    background: Arc<Vec<f32>>,
    /// Scratch radiance image of the frame being drawn.
    radiance: Vec<f32>,
    /// Scratch sensor noise of the frame being exposed.
    noise: Vec<f32>,
}

impl Camera {
    /// A camera under these lamps.
    pub fn new(config: CameraConfig, lamps: Lamps) -> Camera {
        let forward = normalize(sub(config.look_at_mm, config.position_mm));
        let right = normalize(cross(forward, [0.0, 0.0, 1.0]));
        let down = cross(forward, right);
        let mut camera = Camera {
            config,
            axes: [right, down, forward],
            lamps,
            background: Arc::new(Vec::new()),
            radiance: vec![0.0; WIDTH * HEIGHT],
            noise: vec![0.0; WIDTH * HEIGHT],
        };
        camera.background = camera.light_table();
        camera
    }

    /// The lamps now on.
    pub fn lamps(&self) -> &Lamps {
        &self.lamps
    }

    /// Switches lamps (recomputes the cached table).
    pub fn set_lamps(&mut self, lamps: Lamps) {
        if lamps != self.lamps {
            self.lamps = lamps;
            self.background = self.light_table();
        }
    }

    /// Pixel coordinates and depth of a world point (None behind the camera).
    pub fn project(&self, point_mm: [f32; 3]) -> Option<([f32; 2], f32)> {
        let relative = sub(point_mm, self.config.position_mm);
        let depth = dot(relative, self.axes[2]);
        if depth <= 1.0 {
            return None;
        }
        let u = WIDTH as f32 / 2.0 + self.config.focal_px * dot(relative, self.axes[0]) / depth;
        let v = HEIGHT as f32 / 2.0 + self.config.focal_px * dot(relative, self.axes[1]) / depth;
        Some(([u, v], depth))
    }

    /// Irradiance at a point with this surface normal.
    fn irradiance(&self, point: [f32; 3], normal: [f32; 3]) -> f32 {
        let mut total = DAYLIGHT * (0.5 + 0.5 * normal[2]);
        for (lamp, intensity) in LAMP_POSITIONS_MM.iter().zip(self.lamps.intensities()) {
            if intensity <= 0.0 {
                continue;
            }
            let to_lamp = sub(*lamp, point);
            let distance_squared = dot(to_lamp, to_lamp);
            let cosine = dot(normal, to_lamp) / distance_squared.sqrt();
            if cosine > 0.0 {
                // Normalised so one lamp straight above at 1.6 m gives 1/6.
                total += intensity * cosine * (1600.0 * 1600.0) / distance_squared / 6.0;
            }
        }
        total
    }

    /// The table's radiance under the lamps, from the process's cache: a
    /// playback, a teaching run and every held-out start each start a new
    /// simulated cell, and working the table out again was a twentieth of
    /// their time. Keyed by the exact bits of what it depends on.
    fn light_table(&self) -> Arc<Vec<f32>> {
        static TABLES: std::sync::Mutex<Vec<(TableKey, Arc<Vec<f32>>)>> =
            std::sync::Mutex::new(Vec::new());
        let key = TableKey::of(&self.config, &self.lamps);
        let mut tables = TABLES.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((_, table)) = tables.iter().find(|(known, _)| *known == key) {
            return Arc::clone(table);
        }
        let table = Arc::new(self.compute_light_table());
        if tables.len() >= LIGHT_TABLES_KEPT {
            tables.remove(0);
        }
        tables.push((key, Arc::clone(&table)));
        table
    }

    fn compute_light_table(&self) -> Vec<f32> {
        let mut background = vec![0.0; WIDTH * HEIGHT];
        for y in 0..HEIGHT {
            for x in 0..WIDTH {
                let ray = self.ray(x as f32 + 0.5, y as f32 + 0.5);
                let value = if ray[2] < -1e-6 {
                    let t = -self.config.position_mm[2] / ray[2];
                    let point = add(self.config.position_mm, scale(ray, t));
                    table_albedo(point[0], point[1]) * self.irradiance(point, [0.0, 0.0, 1.0])
                } else {
                    0.02
                };
                background[y * WIDTH + x] = value;
            }
        }
        background
    }

    fn ray(&self, u: f32, v: f32) -> [f32; 3] {
        let [right, down, forward] = self.axes;
        let focal = self.config.focal_px;
        normalize(add(
            forward,
            add(
                scale(right, (u - WIDTH as f32 / 2.0) / focal),
                scale(down, (v - HEIGHT as f32 / 2.0) / focal),
            ),
        ))
    }

    /// Renders frame number `frame` of the world into `out` (640 x 480).
    pub fn render_into(&mut self, world: &World, frame: u64, out: &mut [u8]) {
        assert_eq!(out.len(), WIDTH * HEIGHT, "frame buffer size");
        self.radiance.copy_from_slice(&self.background);
        let mut faces = scene_faces(world);
        // Painter's algorithm: far faces first. The convex objects do not
        // interpenetrate, so face-centroid depth orders them correctly.
        let mut drawable: Vec<(f32, Vec<[f32; 2]>, f32)> = Vec::with_capacity(faces.len());
        for face in faces.drain(..) {
            let normal = face_normal(&face.vertices);
            let centroid = centroid(&face.vertices);
            // Back faces look away from the camera.
            if dot(normal, sub(self.config.position_mm, centroid)) <= 0.0 {
                continue;
            }
            let projected: Option<Vec<([f32; 2], f32)>> = face
                .vertices
                .iter()
                .map(|&vertex| self.project(vertex))
                .collect();
            let Some(projected) = projected else { continue };
            let depth =
                projected.iter().map(|(_, depth)| depth).sum::<f32>() / projected.len() as f32;
            let shade = face.albedo * self.irradiance(centroid, normal);
            drawable.push((
                depth,
                projected.into_iter().map(|(pixel, _)| pixel).collect(),
                shade,
            ));
        }
        drawable.sort_by(|a, b| b.0.total_cmp(&a.0));
        for (_, polygon, shade) in &drawable {
            fill_polygon(&mut self.radiance, polygon, *shade);
        }
        let flicker = if self.config.flicker > 0.0 {
            // 100 Hz mains flicker seen at 30 Hz: a slow, regular beat.
            let phase = 2.0 * std::f32::consts::PI * 100.0 * frame as f32 / 30.0;
            1.0 + self.config.flicker * phase.sin()
        } else {
            1.0
        };
        let gain = EXPOSURE * flicker;
        // Triangular noise on [-a, a] has deviation a / sqrt(6).
        let amplitude = self.config.noise_gray * 6f32.sqrt();
        expose(
            &self.radiance,
            gain,
            amplitude,
            Noise::new(self.config.seed, frame),
            &mut self.noise,
            out,
        );
    }

    /// Renders a new frame.
    pub fn render(&mut self, world: &World, frame: u64) -> Vec<u8> {
        let mut out = vec![0; WIDTH * HEIGHT];
        self.render_into(world, frame, &mut out);
        out
    }
}

/// Wood-like table texture, albedo about 0.34..0.50: two octaves of
/// value noise (stains, 40 and 12 mm) and fine grain along x.
fn table_albedo(x: f32, y: f32) -> f32 {
    let stains = value_noise(x / 40.0, y / 40.0) * 0.6 + value_noise(x / 12.0, y / 12.0) * 0.4;
    let grain = (y * 0.9 + 3.0 * value_noise(x / 60.0, y / 8.0)).sin();
    0.42 + 0.06 * (stains - 0.5) + 0.012 * grain
}

/// Smooth noise in [0, 1] over a unit lattice of hashed values.
fn value_noise(x: f32, y: f32) -> f32 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let smooth = |t: f32| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (smooth(fx), smooth(fy));
    let lattice = |i: f32, j: f32| {
        let mut h = (i as i64 as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
            ^ (j as i64 as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
        h ^= h >> 29;
        h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
        h ^= h >> 32;
        (h & 0xffff) as f32 / 65535.0
    };
    let top = lattice(x0, y0) + (lattice(x0 + 1.0, y0) - lattice(x0, y0)) * sx;
    let bottom = lattice(x0, y0 + 1.0) + (lattice(x0 + 1.0, y0 + 1.0) - lattice(x0, y0 + 1.0)) * sx;
    top + (bottom - top) * sy
}

/// The block, the hand and the arm as faces.
fn scene_faces(world: &World) -> Vec<Face> {
    let mut faces = Vec::with_capacity(6 * 8);
    let (centre, axes) = world.block_transform();
    let half = BLOCK_SIZE_MM.map(|size| size / 2.0);
    push_box(&mut faces, centre, axes, half, 0.78);

    let [hx, hy] = world.hand_mm();
    let top = HAND_CLEARANCE_MM + HAND_HEIGHT_MM;
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    // The pushing cradle.
    for part in hand_parts() {
        let (sin, cos) = part.angle_rad.sin_cos();
        push_box(
            &mut faces,
            [
                hx + part.centre_mm[0],
                hy + part.centre_mm[1],
                HAND_CLEARANCE_MM + HAND_HEIGHT_MM / 2.0,
            ],
            [[cos, sin, 0.0], [-sin, cos, 0.0], [0.0, 0.0, 1.0]],
            [part.half_mm[0], part.half_mm[1], HAND_HEIGHT_MM / 2.0],
            0.18,
        );
    }

    // Wrist: a 50 mm flange box above the end-effector.
    push_box(
        &mut faces,
        [hx, hy, top + 20.0],
        identity,
        [22.0, 22.0, 20.0],
        0.62,
    );
    // Forearm: from the wrist up and back towards the robot's base.
    let wrist = [hx, hy, top + 40.0];
    let elbow = [hx * 0.55, hy * 0.55, 330.0];
    let along = normalize(sub(elbow, wrist));
    // Right-handed (along x side = up), so the box's faces wind outward.
    let side = normalize(cross([0.0, 0.0, 1.0], along));
    let up = cross(along, side);
    let length = norm(sub(elbow, wrist));
    let middle = scale(add(wrist, elbow), 0.5);
    push_box(
        &mut faces,
        middle,
        [along, side, up],
        [length / 2.0, 26.0, 26.0],
        0.7,
    );
    faces
}

/// Six faces of a box (centre, unit axes, half extents), outward-wound.
fn push_box(
    faces: &mut Vec<Face>,
    centre: [f32; 3],
    axes: [[f32; 3]; 3],
    half: [f32; 3],
    albedo: f32,
) {
    let corner = |sx: f32, sy: f32, sz: f32| {
        add(
            centre,
            add(
                scale(axes[0], sx * half[0]),
                add(scale(axes[1], sy * half[1]), scale(axes[2], sz * half[2])),
            ),
        )
    };
    let quads: [[(f32, f32, f32); 4]; 6] = [
        [(1., -1., -1.), (1., 1., -1.), (1., 1., 1.), (1., -1., 1.)],
        [
            (-1., 1., -1.),
            (-1., -1., -1.),
            (-1., -1., 1.),
            (-1., 1., 1.),
        ],
        [(1., 1., -1.), (-1., 1., -1.), (-1., 1., 1.), (1., 1., 1.)],
        [
            (-1., -1., -1.),
            (1., -1., -1.),
            (1., -1., 1.),
            (-1., -1., 1.),
        ],
        [(-1., -1., 1.), (1., -1., 1.), (1., 1., 1.), (-1., 1., 1.)],
        [
            (-1., 1., -1.),
            (1., 1., -1.),
            (1., -1., -1.),
            (-1., -1., -1.),
        ],
    ];
    for quad in quads {
        faces.push(Face {
            vertices: quad.iter().map(|&(x, y, z)| corner(x, y, z)).collect(),
            albedo,
        });
    }
}

/// Fills a convex polygon (pixel coordinates, either winding) with
/// anti-aliased edges: coverage is the clamped signed distance of the pixel
/// centre to the nearest edge, plus one half.
fn fill_polygon(image: &mut [f32], polygon: &[[f32; 2]], shade: f32) {
    let Some(edges) = polygon_edges(polygon) else {
        return;
    };
    let (mut min_x, mut min_y, mut max_x, mut max_y) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    for p in polygon {
        min_x = min_x.min(p[0]);
        min_y = min_y.min(p[1]);
        max_x = max_x.max(p[0]);
        max_y = max_y.max(p[1]);
    }
    let x0 = (min_x - 1.0).floor().max(0.0) as usize;
    let y0 = (min_y - 1.0).floor().max(0.0) as usize;
    let x1 = ((max_x + 1.0).ceil().max(0.0) as usize).min(WIDTH);
    let y1 = ((max_y + 1.0).ceil().max(0.0) as usize).min(HEIGHT);
    for y in y0..y1 {
        let py = y as f32 + 0.5;
        let Some((from, to)) = covered_span(&edges, py, x0, x1) else {
            continue;
        };
        let row = &mut image[y * WIDTH..(y + 1) * WIDTH];
        for (x, value) in row.iter_mut().enumerate().take(to).skip(from) {
            let px = x as f32 + 0.5;
            let mut distance = f32::MAX;
            for edge in &edges {
                distance = distance.min(edge[0] * px + edge[1] * py + edge[2]);
            }
            let coverage = (distance + 0.5).clamp(0.0, 1.0);
            if coverage > 0.0 {
                *value += (shade - *value) * coverage;
            }
        }
    }
}

/// A convex polygon's edge lines as `(a, b, c)` with `a x + b y + c` the
/// distance from the edge, positive inside; `None` for fewer than three
/// corners or no area.
fn polygon_edges(polygon: &[[f32; 2]]) -> Option<Vec<[f32; 3]>> {
    let count = polygon.len();
    if count < 3 {
        return None;
    }
    let signed_area: f32 = (0..count)
        .map(|i| {
            let (a, b) = (polygon[i], polygon[(i + 1) % count]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum();
    if signed_area.abs() < 1e-3 {
        return None;
    }
    let orientation = signed_area.signum();
    Some(
        (0..count)
            .filter_map(|i| {
                let (p, q) = (polygon[i], polygon[(i + 1) % count]);
                let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
                let length = dx.hypot(dy);
                if length < 1e-6 {
                    return None;
                }
                let (a, b) = (-dy * orientation / length, dx * orientation / length);
                Some([a, b, -(a * p[0] + b * p[1])])
            })
            .collect(),
    )
}

/// Light tables a process keeps (1.2 MB each; the oldest goes first): the
/// demo and the benchmarks use a few lamp settings.
const LIGHT_TABLES_KEPT: usize = 8;

/// What the table's radiance depends on, as exact bits: the camera's view
/// and the lamps' intensities.
#[derive(PartialEq)]
struct TableKey(Vec<u32>);

impl TableKey {
    fn of(config: &CameraConfig, lamps: &Lamps) -> TableKey {
        let view = config
            .position_mm
            .into_iter()
            .chain(config.look_at_mm)
            .chain([config.focal_px]);
        TableKey(view.chain(lamps.intensities()).map(f32::to_bits).collect())
    }
}

/// The pixels of a row (centres at `py`) that a convex polygon's edges
/// may cover, within `x0..x1`: where every edge's distance exceeds -0.5,
/// widened by a pixel each side so that rounding never leaves out a pixel
/// the per-pixel test would shade (that test still decides each pixel, so
/// the frame is the same as over the whole bounding box; a long, turned
/// forearm's box is mostly outside it). `None`: none on this row.
/// Distance slack of [`covered_span`]: far above the rounding of an edge's
/// distance, far below a pixel.
const SPAN_SLACK: f32 = 0.01;

fn covered_span(edges: &[[f32; 3]], py: f32, x0: usize, x1: usize) -> Option<(usize, usize)> {
    let (mut lower, mut upper) = (x0 as f32, x1 as f32);
    for &[a, b, c] in edges {
        // a px + b py + c > -0.5, solved for px, with room in distance
        // for the rounding of the terms (each below about 1e-4).
        let rest = -0.5 - SPAN_SLACK - b * py - c;
        if a > 1e-6 {
            lower = lower.max(rest / a);
        } else if a < -1e-6 {
            upper = upper.min(rest / a);
        } else if rest >= 0.5 {
            // Parallel to the row and (with a margin) outside it.
            return None;
        }
    }
    // Pixel x's centre is x + 0.5.
    let from = ((lower - 0.5).floor() - 1.0).max(x0 as f32) as usize;
    let to = ((upper - 0.5).ceil() + 2.0).min(x1 as f32).max(from as f32) as usize;
    (from < to).then_some((from, to))
}

/// Grey levels from radiance: `round(radiance * gain + amplitude * n)`
/// clamped to 0..=255, with `n` the frame's triangular noise, pixel after
/// pixel, as [`Noise::triangular`] hands it out. The noise goes to
/// `scratch` first, four pixels per draw of the generator, each from a
/// table of the 511 values `(a - b) / 255` can take (the same bits as the
/// division); then the pixels in one loop the compiler vectorises (with
/// AVX2 where the processor has it; the same operations, so the same
/// bits). `f32::round` per pixel, a libm call on baseline x86-64, was a
/// quarter of the camera's cost.
fn expose(
    radiance: &[f32],
    gain: f32,
    amplitude: f32,
    mut noise: Noise,
    scratch: &mut [f32],
    out: &mut [u8],
) {
    debug_assert_eq!(noise.spare_left, 0, "a fresh generator");
    let differences: [f32; 511] = std::array::from_fn(|i| (i as f32 - 255.0) / 255.0);
    let scratch = &mut scratch[..out.len()];
    let whole = out.len() / 4 * 4;
    let (quads, rest) = scratch.split_at_mut(whole);
    for values in quads.chunks_exact_mut(4) {
        let mut bytes = noise.draw();
        for value in values {
            let (a, b) = ((bytes & 0xff) as usize, ((bytes >> 8) & 0xff) as usize);
            bytes >>= 16;
            *value = differences[a + 255 - b];
        }
    }
    for value in rest {
        *value = noise.triangular();
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor has AVX2 (checked just above).
        unsafe { grey_levels_avx2(radiance, scratch, gain, amplitude, out) };
        return;
    }
    grey_levels(radiance, scratch, gain, amplitude, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn grey_levels_avx2(radiance: &[f32], noise: &[f32], gain: f32, amplitude: f32, out: &mut [u8]) {
    grey_levels(radiance, noise, gain, amplitude, out);
}

#[inline(always)]
fn grey_levels(radiance: &[f32], noise: &[f32], gain: f32, amplitude: f32, out: &mut [u8]) {
    for ((pixel, &radiance), &noise) in out.iter_mut().zip(radiance).zip(noise) {
        *pixel = grey_level(radiance * gain + amplitude * noise);
    }
}

/// `value.round().clamp(0.0, 255.0) as u8` (NaN: 0), without the libm
/// call: on 0..=255 truncation is exact, and so is the fraction it leaves.
#[inline(always)]
fn grey_level(value: f32) -> u8 {
    let clamped = value.clamp(0.0, 255.0);
    let whole = clamped as i32;
    (whole + i32::from(clamped - whole as f32 >= 0.5)) as u8
}

/// Per-frame sensor noise: xorshift64* seeded by (seed, frame).
struct Noise {
    state: u64,
    spare: u64,
    spare_left: u32,
}

impl Noise {
    fn new(seed: u64, frame: u64) -> Noise {
        let mut state = seed ^ frame.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0x2545_f491_4f6c_dd1d;
        if state == 0 {
            state = 1;
        }
        Noise {
            state,
            spare: 0,
            spare_left: 0,
        }
    }

    /// The generator's next 64 bits (xorshift64*): four pairs of bytes.
    fn draw(&mut self) -> u64 {
        self.state ^= self.state >> 12;
        self.state ^= self.state << 25;
        self.state ^= self.state >> 27;
        self.state.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// Triangular on [-1, 1]: the difference of two uniform bytes.
    fn triangular(&mut self) -> f32 {
        if self.spare_left == 0 {
            self.spare = self.draw();
            self.spare_left = 4;
        }
        let a = (self.spare & 0xff) as f32;
        let b = ((self.spare >> 8) & 0xff) as f32;
        self.spare >>= 16;
        self.spare_left -= 1;
        (a - b) / 255.0
    }
}

fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: [f32; 3]) -> f32 {
    dot(a, a).sqrt()
}
fn normalize(a: [f32; 3]) -> [f32; 3] {
    scale(a, 1.0 / norm(a))
}
fn centroid(points: &[[f32; 3]]) -> [f32; 3] {
    let sum = points.iter().fold([0.0; 3], |acc, &p| add(acc, p));
    scale(sum, 1.0 / points.len() as f32)
}
/// Outward normal of a polygon wound counter-clockwise seen from outside.
fn face_normal(points: &[[f32; 3]]) -> [f32; 3] {
    normalize(cross(sub(points[1], points[0]), sub(points[2], points[0])))
}

#[cfg(test)]
mod tests;
