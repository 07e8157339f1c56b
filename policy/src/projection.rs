//! Factor scores: the projection of a frame onto the principal components.
//!
//! `FS_k = c_k . (x - mean)` for each of the N component rows `c_k`. This is
//! the playback hot path: at VGA and N = 50 the f32 components are 61 MB, so
//! one frame's projection is bound by memory bandwidth (about 1.1 ms at the
//! ~54 GB/s two threads reach here). Two storages:
//!
//! - [`ComponentPrecision::F32`]: the model's components as they are; the
//!   reference, and the default.
//! - [`ComponentPrecision::Int8`]: each row quantized to i8 with its own
//!   scale (`c ~ scale * q`), 15 MB, which stays in a 32 MB L3 cache. The
//!   frame is u8, so the dot products are exact integer u8 x i8 sums (VNNI
//!   `vpdpbusd`). The only error is the quantization of the components; it
//!   is bounded per frame by [`Projector::error_bound`]:
//!   `|FS_k - FS~_k| <= scale_k / 2 * ||x - mean||_1`, and measured on real
//!   frames by the benchmark.

use crate::cpu;
use rayon::prelude::*;
use vtp_proto::{ImageSize, PcaBasis};

/// Pixels per chunk: one 512-bit register of u8.
pub const CHUNK: usize = 64;
/// Component rows per pass of the int8 kernel: each row keeps one
/// accumulator register, the frame chunk is loaded once per pass.
const GROUP_ROWS: usize = 8;
/// Chunks accumulated in i32 before spilling to i64: a lane adds at most
/// 4 * 255 * 127 per chunk, and 8192 * 129540 < 2^31.
const SPILL_CHUNKS: usize = 8192;
/// Frames smaller than this are projected on one thread: splitting costs
/// more than it saves.
const PARALLEL_MIN_PIXELS: usize = 1 << 16;

/// How the component rows are stored for projection.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ComponentPrecision {
    /// f32, as in the model.
    F32,
    /// i8 with a per-row scale; see the module docs for the error bound.
    Int8,
}

impl std::str::FromStr for ComponentPrecision {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, String> {
        match text {
            "f32" => Ok(ComponentPrecision::F32),
            "int8" => Ok(ComponentPrecision::Int8),
            other => Err(format!("unknown precision {other:?}: use f32 or int8")),
        }
    }
}

/// Why a projector cannot be built or used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProjectionError {
    #[error(
        "PCA basis does not fit a {image} image: {mean} mean values and {components} component values for N = {n}"
    )]
    BasisMismatch {
        image: ImageSize,
        mean: usize,
        components: usize,
        n: usize,
    },
    #[error("frame has {found} pixels, the model expects {expected} ({image})")]
    WrongFrameSize {
        found: usize,
        expected: usize,
        image: ImageSize,
    },
}

enum Storage {
    F32 {
        /// N x D row-major, as in the model.
        rows: Vec<f32>,
    },
    Int8 {
        /// Rows in groups of GROUP_ROWS; inside a group, chunk-major:
        /// `[chunk][row in group][64 pixels]`, zero-padded to whole chunks,
        /// so a pass reads one contiguous stream.
        quantized: Vec<i8>,
        /// Per-row scale: component ~ scale * quantized.
        scales: Vec<f32>,
    },
}

/// Projects frames of one size onto one PCA basis. Cheap to clone: the
/// prepared rows and the mean are shared, so the playbacks of one model
/// prepare (and quantize) them once.
#[derive(Clone)]
pub struct Projector {
    image: ImageSize,
    /// N.
    components: usize,
    /// D rounded up to whole chunks, over CHUNK.
    chunks: usize,
    storage: std::sync::Arc<Storage>,
    /// The mean frame, kept for the per-frame error bound.
    mean: std::sync::Arc<Vec<f32>>,
    /// `row_k . mean` in f64, for the stored (possibly quantized) rows, so
    /// that the hot loop projects the raw frame and subtracts once.
    mean_dot: Vec<f64>,
}

/// Per-thread partial sums of one projection.
#[derive(Clone, Debug, Default)]
pub struct Partial {
    integer: Vec<i64>,
    float: Vec<f64>,
}

impl Partial {
    /// Back to zero, keeping the allocation (the playback hot path).
    pub fn clear(&mut self) {
        self.integer.iter_mut().for_each(|sum| *sum = 0);
        self.float.iter_mut().for_each(|sum| *sum = 0.0);
    }

    /// Whether these sums are sized for `components` rows.
    pub fn fits(&self, components: usize) -> bool {
        self.integer.len() == components && self.float.len() == components
    }
}

impl Projector {
    /// Prepares the basis in the requested storage.
    pub fn new(
        basis: &PcaBasis,
        image: ImageSize,
        precision: ComponentPrecision,
    ) -> Result<Projector, ProjectionError> {
        Projector::of_rows(
            &basis.components,
            &basis.mean,
            basis.component_count as usize,
            image,
            precision,
        )
    }

    /// [`new`](Self::new) from the basis's parts: `n` rows of `components`
    /// (row-major) and the `mean`, what a trainer holds before it has a
    /// model.
    pub fn of_rows(
        components: &[f32],
        mean: &[f32],
        n: usize,
        image: ImageSize,
        precision: ComponentPrecision,
    ) -> Result<Projector, ProjectionError> {
        let pixels = image.pixels();
        if mean.len() != pixels || components.len() != n * pixels || n == 0 {
            return Err(ProjectionError::BasisMismatch {
                image,
                mean: mean.len(),
                components: components.len(),
                n,
            });
        }
        let chunks = pixels.div_ceil(CHUNK);
        let rows = |k: usize| &components[k * pixels..(k + 1) * pixels];
        let (storage, mean_dot) = match precision {
            ComponentPrecision::F32 => {
                let mean_dot = (0..n).map(|k| dot_f64(rows(k), mean)).collect();
                (
                    Storage::F32 {
                        rows: components.to_vec(),
                    },
                    mean_dot,
                )
            }
            ComponentPrecision::Int8 => {
                // Groups are independent blocks of `quantized`: quantized
                // in parallel (a cell's health check and every playback
                // start pay this for 50 x 307,200 values).
                let mut quantized = vec![0i8; n * chunks * CHUNK];
                let per_group: Vec<Vec<(f32, f64)>> = quantized
                    .par_chunks_mut(GROUP_ROWS * chunks * CHUNK)
                    .enumerate()
                    .map(|(group, block)| {
                        let group_start = group * GROUP_ROWS;
                        let group_rows = GROUP_ROWS.min(n - group_start);
                        (0..group_rows)
                            .map(|row_in_group| {
                                let row = rows(group_start + row_in_group);
                                quantize_row(row, mean, row_in_group, group_rows, block)
                            })
                            .collect()
                    })
                    .collect();
                let (scales, mean_dot) = per_group.into_iter().flatten().unzip();
                (Storage::Int8 { quantized, scales }, mean_dot)
            }
        };
        Ok(Projector {
            image,
            components: n,
            chunks,
            storage: std::sync::Arc::new(storage),
            mean: std::sync::Arc::new(mean.to_vec()),
            mean_dot,
        })
    }

    /// N.
    pub fn component_count(&self) -> usize {
        self.components
    }

    /// Frame size this projector takes.
    pub fn image(&self) -> ImageSize {
        self.image
    }

    /// The storage in use.
    pub fn precision(&self) -> ComponentPrecision {
        match *self.storage {
            Storage::F32 { .. } => ComponentPrecision::F32,
            Storage::Int8 { .. } => ComponentPrecision::Int8,
        }
    }

    /// Zeroed partial sums for [`accumulate`](Self::accumulate).
    pub fn partial(&self) -> Partial {
        Partial {
            integer: vec![0; self.components],
            float: vec![0.0; self.components],
        }
    }

    /// Chunk index splitting the frame in two halves for two threads.
    pub fn split_chunk(&self) -> usize {
        if self.image.pixels() < PARALLEL_MIN_PIXELS {
            self.chunks
        } else {
            self.chunks / 2
        }
    }

    /// Checks a frame's size.
    pub fn check(&self, frame: &[u8]) -> Result<(), ProjectionError> {
        let expected = self.image.pixels();
        if frame.len() != expected {
            return Err(ProjectionError::WrongFrameSize {
                found: frame.len(),
                expected,
                image: self.image,
            });
        }
        Ok(())
    }

    /// Adds `rows . pixels` for the chunks starting at `first_chunk`;
    /// `pixels` are the frame's pixels from `first_chunk * CHUNK` on (the
    /// last chunk may be partial).
    pub fn accumulate(&self, first_chunk: usize, pixels: &[u8], partial: &mut Partial) {
        let whole_chunks = pixels.len() / CHUNK;
        let tail = pixels.len() % CHUNK;
        self.accumulate_whole(first_chunk, &pixels[..whole_chunks * CHUNK], partial);
        if tail > 0 {
            let mut padded = [0u8; CHUNK];
            padded[..tail].copy_from_slice(&pixels[whole_chunks * CHUNK..]);
            self.accumulate_whole(first_chunk + whole_chunks, &padded, partial);
        }
    }

    fn accumulate_whole(&self, first_chunk: usize, pixels: &[u8], partial: &mut Partial) {
        let chunk_count = pixels.len() / CHUNK;
        match &*self.storage {
            Storage::F32 { rows } => {
                let pixel_count = self.image.pixels();
                let start = first_chunk * CHUNK;
                // Padding of the final partial chunk lies beyond the rows.
                let end = (start + pixels.len()).min(pixel_count);
                let used = &pixels[..end - start];
                for k in 0..self.components {
                    let row = &rows[k * pixel_count + start..k * pixel_count + end];
                    partial.float[k] += dot_u8_f32(row, used);
                }
            }
            Storage::Int8 { quantized, .. } => {
                let mut group_start = 0;
                while group_start < self.components {
                    let (_, group_rows) = group_of(group_start, self.components);
                    let base = group_start * self.chunks * CHUNK + first_chunk * group_rows * CHUNK;
                    let block = &quantized[base..base + chunk_count * group_rows * CHUNK];
                    let sums = &mut partial.integer[group_start..group_start + group_rows];
                    int8_group(group_rows, pixels, block, sums);
                    group_start += group_rows;
                }
            }
        }
    }

    /// Turns the summed partials into factor scores.
    pub fn finish(&self, partials: &[&Partial], scores: &mut [f32]) {
        assert_eq!(scores.len(), self.components, "score buffer length");
        for (k, score) in scores.iter_mut().enumerate() {
            *score = match &*self.storage {
                Storage::F32 { .. } => {
                    let sum: f64 = partials.iter().map(|partial| partial.float[k]).sum();
                    (sum - self.mean_dot[k]) as f32
                }
                Storage::Int8 { scales, .. } => {
                    let sum: i64 = partials.iter().map(|partial| partial.integer[k]).sum();
                    ((sum as f64 - self.mean_dot[k]) * scales[k] as f64) as f32
                }
            };
        }
    }

    /// The mean frame the scores are taken from.
    pub fn mean(&self) -> &[f32] {
        &self.mean
    }

    /// For int8 storage, each row's exact integer sum with the frame less
    /// its dot with the mean, `t_k = q_k . x - q_k . mean` (the score
    /// before its scale), into `centred`; `false` (and `centred` left
    /// alone) for f32 storage. What the goal residual is measured from:
    /// exact, so a trainer and a cell get the same bits.
    pub fn centred_sums(&self, partials: &[&Partial], centred: &mut [f64]) -> bool {
        let Storage::Int8 { .. } = &*self.storage else {
            return false;
        };
        assert_eq!(centred.len(), self.components, "centred sums length");
        for (k, value) in centred.iter_mut().enumerate() {
            let sum: i64 = partials.iter().map(|partial| partial.integer[k]).sum();
            *value = sum as f64 - self.mean_dot[k];
        }
        true
    }

    /// For int8 storage, the quantized rows' Gram matrix `q_j . q_k`:
    /// exact integers (as f64), N x N row-major, the lower triangle
    /// (diagonal included) filled and the upper left zero. `None` for f32
    /// storage. Tile by tile of [`GRAM_TILE_CHUNKS`] chunks: every row's
    /// tile widened to i16 (N x 2 KB, in the second-level cache), then
    /// every pair's dot in i32 lanes; two threads take half the tiles
    /// each. A cell pays this at each model's health check.
    pub fn quantized_gram(&self) -> Option<Vec<f64>> {
        #[cfg(target_arch = "x86_64")]
        let vector = cpu::has_avx2_fma();
        #[cfg(not(target_arch = "x86_64"))]
        let vector = false;
        self.quantized_gram_with(vector)
    }

    /// [`Projector::quantized_gram`] on the AVX2 kernel (`vector`, only
    /// where AVX2 was detected) or the portable one: the same integers.
    fn quantized_gram_with(&self, vector: bool) -> Option<Vec<f64>> {
        let Storage::Int8 { quantized, .. } = &*self.storage else {
            return None;
        };
        let n = self.components;
        let tile_pixels = GRAM_TILE_CHUNKS * CHUNK;
        let part = |chunk_range: std::ops::Range<usize>| {
            let mut gram = vec![0i64; n * n];
            let mut tile = vec![0i16; n * tile_pixels];
            let mut first = chunk_range.start;
            while first < chunk_range.end {
                let last = (first + GRAM_TILE_CHUNKS).min(chunk_range.end);
                let width = (last - first) * CHUNK;
                for (k, row_tile) in tile.chunks_exact_mut(tile_pixels).enumerate() {
                    let (group_start, group_rows) = group_of(k, n);
                    for (chunk, widened) in (first..last).zip(row_tile.chunks_exact_mut(CHUNK)) {
                        let start = group_start * self.chunks * CHUNK
                            + (chunk * group_rows + (k - group_start)) * CHUNK;
                        for (wide, &narrow) in
                            widened.iter_mut().zip(&quantized[start..start + CHUNK])
                        {
                            *wide = i16::from(narrow);
                        }
                    }
                }
                let rows = TileRows {
                    tile: &tile,
                    stride: tile_pixels,
                    width,
                };
                tile_gram(&rows, n, &mut gram, vector);
                first = last;
            }
            gram
        };
        let half = self.chunks / 2;
        let (head, tail) = rayon::join(|| part(0..half), || part(half..self.chunks));
        Some(
            head.iter()
                .zip(&tail)
                .map(|(h, t)| (h + t) as f64)
                .collect(),
        )
    }

    /// Factor scores of a frame, on two threads for large frames.
    pub fn project(&self, frame: &[u8], scores: &mut [f32]) -> Result<(), ProjectionError> {
        self.check(frame)?;
        let mut first = self.partial();
        let mut second = self.partial();
        self.accumulate_frame(frame, &mut first, &mut second);
        self.finish(&[&first, &second], scores);
        Ok(())
    }

    /// A whole frame's sums (of this projector's size, not checked) into
    /// `first` and `second`, cleared first: the two halves on two threads
    /// for large frames, all in `first` otherwise.
    pub fn accumulate_frame(&self, frame: &[u8], first: &mut Partial, second: &mut Partial) {
        first.clear();
        second.clear();
        let split = self.split_chunk();
        let (head, tail) = frame.split_at((split * CHUNK).min(frame.len()));
        if tail.is_empty() {
            self.accumulate(0, head, first);
        } else {
            rayon::join(
                || self.accumulate(0, head, first),
                || self.accumulate(split, tail, second),
            );
        }
    }

    /// Upper bound of `|FS_k(stored rows) - FS_k(exact rows)|` over k for
    /// this frame: 0 for f32 storage, `max_k scale_k / 2 * ||x - mean||_1`
    /// for int8.
    pub fn error_bound(&self, frame: &[u8]) -> f64 {
        match &*self.storage {
            Storage::F32 { .. } => 0.0,
            Storage::Int8 { scales, .. } => {
                let distance: f64 = frame
                    .iter()
                    .zip(self.mean.iter())
                    .map(|(&pixel, &mean)| (pixel as f64 - mean as f64).abs())
                    .sum();
                let largest = scales.iter().fold(0f32, |max, &scale| max.max(scale));
                largest as f64 / 2.0 * distance
            }
        }
    }
}

/// Quantizes one component row into its place in its group's block;
/// returns its scale and `row . mean` of the quantized row.
///
/// Written chunk by chunk so that the compiler vectorizes it: one pixel at
/// a time, with the block index worked out per pixel and one chain of f64
/// additions, it was the largest cost of a cell's health check. Compiled
/// for AVX2 where there is one (baseline x86-64 gives it four lanes and
/// shuffles to convert; it was still the largest cost of a rollout's
/// health checks): the same IEEE operations in the same order, so the
/// same bits either way.
fn quantize_row(
    row: &[f32],
    mean: &[f32],
    row_in_group: usize,
    group_rows: usize,
    block: &mut [i8],
) -> (f32, f64) {
    #[cfg(target_arch = "x86_64")]
    if cpu::has_avx2_fma() {
        // SAFETY: AVX2 was detected (FMA too; nothing here fuses).
        return unsafe { quantize_row_avx2(row, mean, row_in_group, group_rows, block) };
    }
    quantize_row_body(row, mean, row_in_group, group_rows, block)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn quantize_row_avx2(
    row: &[f32],
    mean: &[f32],
    row_in_group: usize,
    group_rows: usize,
    block: &mut [i8],
) -> (f32, f64) {
    quantize_row_body(row, mean, row_in_group, group_rows, block)
}

#[inline(always)]
fn quantize_row_body(
    row: &[f32],
    mean: &[f32],
    row_in_group: usize,
    group_rows: usize,
    block: &mut [i8],
) -> (f32, f64) {
    // Whole groups of lanes first and the rest after: a partial group in
    // the loop made the compiler keep the lanes in memory (masked stores
    // and reloads every step, most of the cost).
    let magnitude_max = |max: f32, value: f32| {
        // Not f32::max: its NaN rule keeps this from vectorizing (a NaN
        // weight is refused when the model decodes).
        let magnitude = value.abs();
        if magnitude > max { magnitude } else { max }
    };
    let mut maxima = [0f32; DOT_LANES];
    let mut whole = row.chunks_exact(DOT_LANES);
    for values in &mut whole {
        for (max, &value) in maxima.iter_mut().zip(values) {
            *max = magnitude_max(*max, value);
        }
    }
    let largest = whole.remainder().iter().fold(
        maxima.iter().fold(0f32, |max, &value| max.max(value)),
        |max, &value| magnitude_max(max, value),
    );
    let scale = if largest > 0.0 { largest / 127.0 } else { 1.0 };
    // Independent running sums, so each addition need not wait for the
    // one before: pixel i adds to lane i % DOT_LANES, in pixel order.
    let mut sums = [0f64; DOT_LANES];
    for (chunk, (values, means)) in row.chunks(CHUNK).zip(mean.chunks(CHUNK)).enumerate() {
        let start = (chunk * group_rows + row_in_group) * CHUNK;
        let out = &mut block[start..start + values.len()];
        for (q, &value) in out.iter_mut().zip(values) {
            *q = round_half_away(value / scale).clamp(-127, 127) as i8;
        }
        let mut qs = out.chunks_exact(DOT_LANES);
        let mut ms = means.chunks_exact(DOT_LANES);
        for (q, m) in (&mut qs).zip(&mut ms) {
            for lane in 0..DOT_LANES {
                sums[lane] += q[lane] as f64 * m[lane] as f64;
            }
        }
        for ((sum, &q), &m) in sums.iter_mut().zip(qs.remainder()).zip(ms.remainder()) {
            *sum += q as f64 * m as f64;
        }
    }
    (scale, sums.iter().sum())
}

/// Running sums in [`quantize_row`]'s dot product (a multiple of the
/// vector width in f64 lanes).
const DOT_LANES: usize = 8;

/// `x.round() as i32` for |x| < 2^23, without the libm call baseline
/// x86-64 makes of `round` (quantizing a 61 MB basis called it 15 million
/// times). Exact: `x - trunc(x)` has no rounding error in that range.
fn round_half_away(x: f32) -> i32 {
    let truncated = x as i32;
    let fraction = x - truncated as f32;
    // Branch-free, so that it vectorizes.
    truncated + i32::from(fraction >= 0.5) - i32::from(fraction <= -0.5)
}

/// First row and size of the group that row `k` belongs to.
fn group_of(k: usize, n: usize) -> (usize, usize) {
    let start = k / GROUP_ROWS * GROUP_ROWS;
    (start, GROUP_ROWS.min(n - start))
}

/// Chunks per tile of [`Projector::quantized_gram`]: 1024 pixels, so a
/// pair's dot is at most 1024 * 127^2, well inside i32.
const GRAM_TILE_CHUNKS: usize = 16;

/// One tile of every quantized row, widened to i16: row `k` is
/// `tile[k * stride..][..width]`.
struct TileRows<'a> {
    tile: &'a [i16],
    stride: usize,
    width: usize,
}

impl TileRows<'_> {
    fn row(&self, k: usize) -> &[i16] {
        &self.tile[k * self.stride..k * self.stride + self.width]
    }
}

/// Adds the tile's products `row_j . row_k`, `k <= j`, to `gram`, on the
/// AVX2 kernel with `vector` (only where AVX2 was detected).
fn tile_gram(rows: &TileRows<'_>, n: usize, gram: &mut [i64], vector: bool) {
    #[cfg(target_arch = "x86_64")]
    if vector {
        // SAFETY: AVX2 was detected (the caller's `vector`).
        unsafe { tile_gram_avx2(rows, n, gram) };
        return;
    }
    let _ = vector;
    tile_gram_portable(rows, n, gram);
}

/// [`tile_gram`] one pair at a time.
fn tile_gram_portable(rows: &TileRows<'_>, n: usize, gram: &mut [i64]) {
    for j in 0..n {
        for k in 0..=j {
            gram[j * n + k] += i64::from(dot_i16(rows.row(j), rows.row(k)));
        }
    }
}

/// [`tile_gram_portable`] with AVX2, four products at a time: row `j` is
/// loaded once for four rows `k`, sixteen values a step, into four i32
/// lane sums (a lane takes 2 products of at most 127 * 127 per step, at
/// most 2.1e6 over the tile's 1024 values). One pair at a time, compiled
/// for baseline x86-64, this was 4-5 % of a retrain's whole profile (every
/// health check and every calibration pays it).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn tile_gram_avx2(rows: &TileRows<'_>, n: usize, gram: &mut [i64]) {
    use std::arch::x86_64::*;
    let width = rows.width;
    assert!(width.is_multiple_of(16));
    for j in 0..n {
        let row_j = rows.row(j);
        let mut k = 0;
        while k + 4 <= j + 1 {
            let others: [&[i16]; 4] = std::array::from_fn(|r| rows.row(k + r));
            let mut sums = [_mm256_setzero_si256(); 4];
            let mut offset = 0;
            while offset < width {
                // SAFETY: offset + 16 <= width for every row (width is a
                // multiple of 16 and each row holds width values).
                unsafe {
                    let a = _mm256_loadu_si256(row_j.as_ptr().add(offset).cast());
                    for (sum, other) in sums.iter_mut().zip(&others) {
                        let b = _mm256_loadu_si256(other.as_ptr().add(offset).cast());
                        *sum = _mm256_add_epi32(*sum, _mm256_madd_epi16(a, b));
                    }
                }
                offset += 16;
            }
            for (r, sum) in sums.into_iter().enumerate() {
                let mut parts = [0i32; 8];
                // SAFETY: 8 i32 fit the 32-byte store.
                unsafe { _mm256_storeu_si256(parts.as_mut_ptr().cast(), sum) };
                gram[j * n + k + r] += parts.iter().map(|&part| i64::from(part)).sum::<i64>();
            }
            k += 4;
        }
        for k in k..=j {
            gram[j * n + k] += i64::from(dot_i16(row_j, rows.row(k)));
        }
    }
}

/// Two widened row tiles dotted.
#[inline(always)]
fn dot_i16(a: &[i16], b: &[i16]) -> i32 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| i32::from(x) * i32::from(y))
        .sum()
}

fn dot_f64(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
}

/// `row . pixels` with f32 lanes, summed in f64.
fn dot_u8_f32(row: &[f32], pixels: &[u8]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if cpu::has_avx2_fma() {
        // SAFETY: AVX2 and FMA were detected.
        return unsafe { dot_u8_f32_fma(row, pixels) };
    }
    dot_u8_f32_body::<false>(row, pixels)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_u8_f32_fma(row: &[f32], pixels: &[u8]) -> f64 {
    dot_u8_f32_body::<true>(row, pixels)
}

#[inline(always)]
fn dot_u8_f32_body<const FUSED: bool>(row: &[f32], pixels: &[u8]) -> f64 {
    const LANES: usize = 32;
    let mut lanes = [0f32; LANES];
    let mut total = 0f64;
    // Spill to f64 every 4096 pixels so f32 lanes never sum long runs.
    for (row_block, pixel_block) in row.chunks(4096).zip(pixels.chunks(4096)) {
        let mut row_chunks = row_block.chunks_exact(LANES);
        let mut pixel_chunks = pixel_block.chunks_exact(LANES);
        for (r, p) in (&mut row_chunks).zip(&mut pixel_chunks) {
            for lane in 0..LANES {
                lanes[lane] = if FUSED {
                    r[lane].mul_add(p[lane] as f32, lanes[lane])
                } else {
                    lanes[lane] + r[lane] * p[lane] as f32
                };
            }
        }
        for (&r, &p) in row_chunks.remainder().iter().zip(pixel_chunks.remainder()) {
            total += r as f64 * p as f64;
        }
        total += lanes.iter().map(|&lane| lane as f64).sum::<f64>();
        lanes = [0f32; LANES];
    }
    total
}

/// Adds `row . chunk` for each row of one group over whole chunks.
fn int8_group(rows: usize, pixels: &[u8], block: &[i8], sums: &mut [i64]) {
    debug_assert_eq!(block.len(), pixels.len() * rows);
    // One monomorphised kernel per group size (the lanes live in
    // registers).
    #[cfg(target_arch = "x86_64")]
    macro_rules! dispatch {
        ($kernel:ident: $($g:literal)*) => {
            match rows {
                // SAFETY: the caller checked the kernel's CPU features;
                // lengths checked above.
                $($g => unsafe { $kernel::<$g>(pixels, block, sums) },)*
                _ => unreachable!("group of {rows} rows"),
            }
        };
    }
    #[cfg(target_arch = "x86_64")]
    if cpu::has_avx512_vnni() {
        dispatch!(int8_group_vnni: 1 2 3 4 5 6 7 8);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if cpu::has_avx2_fma() {
        dispatch!(int8_group_avx2: 1 2 3 4 5 6 7 8);
        return;
    }
    int8_group_portable(rows, pixels, block, sums);
}

/// Chunks the AVX2 kernel adds into its i32 lanes before widening them: a
/// lane takes 8 products of at most 255 * 128 per chunk, so 4096 chunks
/// stay below 2^31.
#[cfg(target_arch = "x86_64")]
const AVX2_SPILL_CHUNKS: usize = 4096;

/// The int8 projection without VNNI (AVX2 machines): pixels widened to
/// i16, weights sign-extended, `vpmaddwd` into i32 lanes. Exact, like the
/// portable loop, at 16 products per instruction.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn int8_group_avx2<const G: usize>(pixels: &[u8], block: &[i8], sums: &mut [i64]) {
    use std::arch::x86_64::*;
    assert!(
        sums.len() == G && block.len() == pixels.len() * G && pixels.len().is_multiple_of(CHUNK)
    );
    let chunk_count = pixels.len() / CHUNK;
    let mut done = 0;
    while done < chunk_count {
        let run = AVX2_SPILL_CHUNKS.min(chunk_count - done);
        let mut lanes = [_mm256_setzero_si256(); G];
        for chunk in done..done + run {
            // SAFETY: chunk < chunk_count and step * 16 + 16 <= CHUNK, so
            // every read is in bounds (asserted lengths above).
            unsafe {
                let base = pixels.as_ptr().add(chunk * CHUNK);
                let rows = block.as_ptr().add(chunk * G * CHUNK);
                for step in 0..CHUNK / 16 {
                    let x = _mm256_cvtepu8_epi16(_mm_loadu_si128(base.add(step * 16).cast()));
                    for (row, lane) in lanes.iter_mut().enumerate() {
                        let weights = _mm256_cvtepi8_epi16(_mm_loadu_si128(
                            rows.add(row * CHUNK + step * 16).cast(),
                        ));
                        *lane = _mm256_add_epi32(*lane, _mm256_madd_epi16(x, weights));
                    }
                }
            }
        }
        for (sum, lane) in sums.iter_mut().zip(lanes) {
            let mut parts = [0i32; 8];
            // SAFETY: 8 i32 fit the 32-byte store.
            unsafe { _mm256_storeu_si256(parts.as_mut_ptr().cast(), lane) };
            *sum += parts.iter().map(|&part| part as i64).sum::<i64>();
        }
        done += run;
    }
}

fn int8_group_portable(rows: usize, pixels: &[u8], block: &[i8], sums: &mut [i64]) {
    for (chunk_index, chunk) in pixels.chunks_exact(CHUNK).enumerate() {
        for (row, sum) in sums.iter_mut().enumerate() {
            let start = (chunk_index * rows + row) * CHUNK;
            let weights = &block[start..start + CHUNK];
            let dot: i32 = chunk
                .iter()
                .zip(weights)
                .map(|(&pixel, &weight)| pixel as i32 * weight as i32)
                .sum();
            *sum += dot as i64;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn int8_group_vnni<const G: usize>(pixels: &[u8], block: &[i8], sums: &mut [i64]) {
    use std::arch::x86_64::*;
    assert!(
        sums.len() == G && block.len() == pixels.len() * G && pixels.len().is_multiple_of(CHUNK)
    );
    let chunk_count = pixels.len() / CHUNK;
    let mut done = 0;
    while done < chunk_count {
        let run = SPILL_CHUNKS.min(chunk_count - done);
        let mut lanes = [_mm512_setzero_si512(); G];
        for chunk in done..done + run {
            // SAFETY: chunk < chunk_count, so both reads are in bounds
            // (asserted lengths above).
            unsafe {
                let x = _mm512_loadu_si512(pixels.as_ptr().add(chunk * CHUNK).cast());
                let rows = block.as_ptr().add(chunk * G * CHUNK);
                for (row, lane) in lanes.iter_mut().enumerate() {
                    let weights = _mm512_loadu_si512(rows.add(row * CHUNK).cast());
                    *lane = _mm512_dpbusd_epi32(*lane, x, weights);
                }
            }
        }
        for (sum, lane) in sums.iter_mut().zip(lanes) {
            *sum += reduce_i32_lanes_to_i64(lane);
        }
        done += run;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn reduce_i32_lanes_to_i64(lanes: std::arch::x86_64::__m512i) -> i64 {
    use std::arch::x86_64::*;
    // Widen before adding: 16 lanes near 2^31 would overflow an i32 sum.
    let low = _mm512_cvtepi32_epi64(_mm512_castsi512_si256(lanes));
    let high = _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(lanes));
    _mm512_reduce_add_epi64(_mm512_add_epi64(low, high))
}

#[cfg(test)]
mod tests;
