//! Gray-level normalization (eq. 5) and diversification (eq. 6).
//!
//! Both are per-pixel maps of a u8 gray level to a u8 gray level, so both
//! are 256-entry look-up tables: building one costs 256 `powf`, applying it
//! is one table read per pixel (a byte-permute on AVX-512 VBMI, byte
//! shuffles of the table's 16 rows on AVX2).
//!
//! Gray levels are u8 on both sides: eq. 5 and 6 work on I in [0, 1];
//! we read I = v / 255 and write round(255 * I').

/// Minimum, maximum and (lower) median gray level of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GrayStats {
    /// Darkest pixel.
    pub min: u8,
    /// Brightest pixel.
    pub max: u8,
    /// Lower median: the value at sorted index (n - 1) / 2.
    pub median: u8,
}

/// Counts of each gray level in a frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Histogram(pub [u32; 256]);

impl Histogram {
    /// Counts the gray levels of `pixels`.
    pub fn of(pixels: &[u8]) -> Histogram {
        // Four interleaved tables: consecutive equal pixels (common in a
        // flat background) would otherwise serialise on one counter.
        let mut tables = [[0u32; 256]; 4];
        let mut quads = pixels.chunks_exact(4);
        for quad in &mut quads {
            tables[0][quad[0] as usize] += 1;
            tables[1][quad[1] as usize] += 1;
            tables[2][quad[2] as usize] += 1;
            tables[3][quad[3] as usize] += 1;
        }
        for &pixel in quads.remainder() {
            tables[0][pixel as usize] += 1;
        }
        let mut counts = [0u32; 256];
        for (level, count) in counts.iter_mut().enumerate() {
            *count = tables[0][level] + tables[1][level] + tables[2][level] + tables[3][level];
        }
        Histogram(counts)
    }

    /// Adds another histogram's counts (frames split across threads).
    pub fn merge(&mut self, other: &Histogram) {
        for (count, more) in self.0.iter_mut().zip(other.0.iter()) {
            *count += more;
        }
    }

    /// Min, max and lower median; `None` for an empty histogram.
    pub fn stats(&self) -> Option<GrayStats> {
        let total: u64 = self.0.iter().map(|&count| count as u64).sum();
        if total == 0 {
            return None;
        }
        let min = self.0.iter().position(|&count| count > 0)? as u8;
        let max = self.0.iter().rposition(|&count| count > 0)? as u8;
        let median_index = (total - 1) / 2;
        let mut seen = 0u64;
        let mut median = max;
        for (level, &count) in self.0.iter().enumerate() {
            seen += count as u64;
            if seen > median_index {
                median = level as u8;
                break;
            }
        }
        Some(GrayStats { min, max, median })
    }
}

/// Why a look-up table cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LightingError {
    #[error("gamma {0} is not a finite positive number")]
    InvalidGamma(f32),
}

/// A gray-level map u8 -> u8.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GrayLut(pub [u8; 256]);

impl GrayLut {
    /// The map that changes nothing.
    pub fn identity() -> GrayLut {
        GrayLut(std::array::from_fn(|level| level as u8))
    }

    /// Eq. 6: `I' = I^gamma`. Gamma 1 is exactly the identity.
    pub fn gamma(gamma: f32) -> Result<GrayLut, LightingError> {
        if !(gamma.is_finite() && gamma > 0.0) {
            return Err(LightingError::InvalidGamma(gamma));
        }
        let gamma = gamma as f64;
        Ok(GrayLut(std::array::from_fn(|level| {
            to_level((level as f64 / 255.0).powf(gamma))
        })))
    }

    /// Eq. 5 for a frame with these statistics.
    ///
    /// `I' = ((I - min) / (max - min))^gamma`, gamma chosen so that the
    /// median maps to 0.5 (gray level 128). Degenerate frames, never NaN:
    /// - flat (min == max): every level maps to 128;
    /// - median at min or max: the median's relative position is clamped to
    ///   half a gray level inside (min, max) before gamma is solved, so
    ///   gamma stays finite and the map monotone.
    pub fn normalization(stats: GrayStats) -> GrayLut {
        if stats.max == stats.min {
            return GrayLut([128; 256]);
        }
        let range = (stats.max - stats.min) as f64;
        let half_level = 0.5 / range;
        let median_position =
            ((stats.median - stats.min) as f64 / range).clamp(half_level, 1.0 - half_level);
        let gamma = normalization_gamma(median_position);
        GrayLut(std::array::from_fn(|level| {
            let position = ((level as f64 - stats.min as f64) / range).clamp(0.0, 1.0);
            to_level(position.powf(gamma))
        }))
    }

    /// Mapped value of one level.
    pub fn get(&self, level: u8) -> u8 {
        self.0[level as usize]
    }

    /// `dst[i] = self(src[i])`. Panics if the lengths differ.
    pub fn apply(&self, src: &[u8], dst: &mut [u8]) {
        assert_eq!(src.len(), dst.len(), "LUT source and destination differ");
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::has_avx512_vbmi() {
            // SAFETY: the features the function needs were detected.
            unsafe { apply_vbmi(&self.0, src, dst) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::has_avx2_fma() {
            // SAFETY: AVX2 was detected (with FMA, which this leaves unused).
            unsafe { apply_avx2(&self.0, src, dst) };
            return;
        }
        apply_portable(&self.0, src, dst);
    }

    /// The mapped copy of a frame.
    pub fn applied(&self, src: &[u8]) -> Vec<u8> {
        let mut dst = vec![0; src.len()];
        self.apply(src, &mut dst);
        dst
    }
}

/// Gamma with `position^gamma = 0.5`, for a median at `position` in (0, 1).
pub fn normalization_gamma(position: f64) -> f64 {
    0.5f64.ln() / position.ln()
}

/// Eq. 5 on one frame: statistics, table, application.
pub fn normalize(frame: &[u8]) -> Vec<u8> {
    match Histogram::of(frame).stats() {
        Some(stats) => GrayLut::normalization(stats).applied(frame),
        None => Vec::new(),
    }
}

/// Eq. 6 for each gamma: the fabricated copies of one frame, in order.
pub fn diversify(frame: &[u8], gammas: &[f32]) -> Result<Vec<Vec<u8>>, LightingError> {
    gammas
        .iter()
        .map(|&gamma| Ok(GrayLut::gamma(gamma)?.applied(frame)))
        .collect()
}

fn to_level(intensity: f64) -> u8 {
    (intensity * 255.0).round().clamp(0.0, 255.0) as u8
}

pub(crate) fn apply_portable(table: &[u8; 256], src: &[u8], dst: &mut [u8]) {
    for (out, &level) in dst.iter_mut().zip(src) {
        *out = table[level as usize];
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vbmi")]
unsafe fn apply_vbmi(table: &[u8; 256], src: &[u8], dst: &mut [u8]) {
    use std::arch::x86_64::*;
    // SAFETY (whole body): every load and store stays inside `table`,
    // `src[..full]` and `dst[..full]`, 64 bytes at a time.
    unsafe {
        let quarter = |offset: usize| _mm512_loadu_si512(table.as_ptr().add(offset).cast());
        let (t0, t1, t2, t3) = (quarter(0), quarter(64), quarter(128), quarter(192));
        let full = src.len() / 64 * 64;
        let mut offset = 0;
        while offset < full {
            let index = _mm512_loadu_si512(src.as_ptr().add(offset).cast());
            // vpermi2b picks from 128 bytes by the low 7 bits; bit 7 chooses
            // which half of the table.
            let low = _mm512_permutex2var_epi8(t0, index, t1);
            let high = _mm512_permutex2var_epi8(t2, index, t3);
            let upper_half = _mm512_movepi8_mask(index);
            let mapped = _mm512_mask_blend_epi8(upper_half, low, high);
            _mm512_storeu_si512(dst.as_mut_ptr().add(offset).cast(), mapped);
            offset += 64;
        }
        apply_portable(table, &src[full..], &mut dst[full..]);
    }
}

/// The table without VBMI: a byte shuffle reads 16 entries, so each of the
/// 16 rows of the table (one high nibble) is shuffled by the low nibbles
/// and kept where the high nibble is that row's. About twice as fast as a
/// table read per pixel, which is bound by loads (the playback step
/// applies it to every frame of a normalized model).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn apply_avx2(table: &[u8; 256], src: &[u8], dst: &mut [u8]) {
    use std::arch::x86_64::*;
    // SAFETY (whole body): every load and store stays inside `table`,
    // `src[..full]` and `dst[..full]`, 32 bytes at a time.
    unsafe {
        let rows: [__m256i; 16] = std::array::from_fn(|high| {
            _mm256_broadcastsi128_si256(_mm_loadu_si128(table.as_ptr().add(16 * high).cast()))
        });
        let nibble = _mm256_set1_epi8(0x0f);
        let full = src.len() / 32 * 32;
        let mut offset = 0;
        while offset < full {
            let levels = _mm256_loadu_si256(src.as_ptr().add(offset).cast());
            let low = _mm256_and_si256(levels, nibble);
            let high = _mm256_and_si256(_mm256_srli_epi16::<4>(levels), nibble);
            let mut mapped = _mm256_setzero_si256();
            for (row_index, row) in rows.iter().enumerate() {
                let here = _mm256_cmpeq_epi8(high, _mm256_set1_epi8(row_index as i8));
                let looked_up = _mm256_shuffle_epi8(*row, low);
                mapped = _mm256_or_si256(mapped, _mm256_and_si256(here, looked_up));
            }
            _mm256_storeu_si256(dst.as_mut_ptr().add(offset).cast(), mapped);
            offset += 32;
        }
        apply_portable(table, &src[full..], &mut dst[full..]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_frame(seed: u64, len: usize, low: u8, high: u8) -> Vec<u8> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..len).map(|_| rng.random_range(low..=high)).collect()
    }

    #[test]
    fn stats_match_sorting() {
        for (seed, len) in [(1, 1), (2, 2), (3, 999), (4, 640 * 480)] {
            let frame = random_frame(seed, len, 20, 230);
            let mut sorted = frame.clone();
            sorted.sort_unstable();
            let stats = Histogram::of(&frame).stats().unwrap();
            assert_eq!(stats.min, sorted[0]);
            assert_eq!(stats.max, sorted[len - 1]);
            assert_eq!(stats.median, sorted[(len - 1) / 2]);
        }
        assert_eq!(Histogram::of(&[]).stats(), None);
    }

    #[test]
    fn normalization_maps_the_median_to_half_within_one_level() {
        for seed in 0..20 {
            let low = (seed * 7 % 90) as u8;
            let high = 150 + (seed * 13 % 100) as u8;
            let frame = random_frame(seed, 10_000, low, high);
            let stats = Histogram::of(&frame).stats().unwrap();
            let lut = GrayLut::normalization(stats);
            let mapped_median = lut.get(stats.median) as f64;
            assert!(
                (mapped_median - 127.5).abs() <= 1.0,
                "{stats:?} -> {mapped_median}"
            );
            assert_eq!(lut.get(stats.min), 0);
            assert_eq!(lut.get(stats.max), 255);
            assert!(
                lut.0.windows(2).all(|pair| pair[0] <= pair[1]),
                "not monotone"
            );
        }
    }

    #[test]
    fn normalization_undoes_a_lighting_change() {
        // A darker, lower-contrast copy of a frame normalizes to nearly the
        // same frame as the original: the point of eq. 5.
        let frame = random_frame(9, 50_000, 30, 220);
        let darker: Vec<u8> = frame
            .iter()
            .map(|&v| (10.0 + 255.0 * (v as f64 / 255.0).powf(1.3) * 0.6).round() as u8)
            .collect();
        let a = normalize(&frame);
        let b = normalize(&darker);
        let mean_abs_diff: f64 = a
            .iter()
            .zip(&b)
            .map(|(&x, &y)| (x as f64 - y as f64).abs())
            .sum::<f64>()
            / a.len() as f64;
        let raw_diff: f64 = frame
            .iter()
            .zip(&darker)
            .map(|(&x, &y)| (x as f64 - y as f64).abs())
            .sum::<f64>()
            / a.len() as f64;
        assert!(
            mean_abs_diff < 6.0,
            "normalized frames differ by {mean_abs_diff}"
        );
        assert!(
            raw_diff > 5.0 * mean_abs_diff,
            "raw {raw_diff} vs {mean_abs_diff}"
        );
    }

    #[test]
    fn degenerate_frames_have_defined_results() {
        assert_eq!(normalize(&[77; 100]), vec![128; 100]);
        // Median at the minimum: most pixels are black.
        let mut frame = vec![0u8; 100];
        frame[99] = 200;
        let stats = Histogram::of(&frame).stats().unwrap();
        assert_eq!(stats.median, stats.min);
        let lut = GrayLut::normalization(stats);
        assert_eq!((lut.get(0), lut.get(200)), (0, 255));
        // Median at the maximum.
        let mut frame = vec![255u8; 100];
        frame[0] = 3;
        let lut = GrayLut::normalization(Histogram::of(&frame).stats().unwrap());
        assert_eq!((lut.get(3), lut.get(255)), (0, 255));
        // Two levels only.
        let lut = GrayLut::normalization(GrayStats {
            min: 10,
            max: 11,
            median: 10,
        });
        assert_eq!((lut.get(10), lut.get(11)), (0, 255));
    }

    #[test]
    fn diversification_with_gamma_one_is_identity() {
        assert_eq!(GrayLut::gamma(1.0).unwrap(), GrayLut::identity());
        let frame = random_frame(5, 1000, 0, 255);
        let copies = diversify(&frame, &[1.0, 0.8, 1.2]).unwrap();
        assert_eq!(copies[0], frame);
        // gamma < 1 brightens, gamma > 1 darkens (eq. 6 on [0, 1]).
        let mean = |v: &[u8]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        assert!(mean(&copies[1]) > mean(&frame));
        assert!(mean(&copies[2]) < mean(&frame));
        assert!(diversify(&frame, &[0.0]).is_err());
        assert!(diversify(&frame, &[f32::NAN]).is_err());
    }

    #[test]
    fn simd_and_portable_application_agree() {
        // A gamma table and a table of random entries (every row and
        // column of it different), every length around the vector widths.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let scrambled = GrayLut(std::array::from_fn(|_| rng.random::<u8>()));
        for lut in [GrayLut::gamma(0.7).unwrap(), scrambled] {
            for len in [0, 1, 31, 32, 33, 63, 64, 65, 640 * 480 + 13] {
                let frame = random_frame(len as u64, len, 0, 255);
                let mut portable = vec![0; len];
                apply_portable(&lut.0, &frame, &mut portable);
                assert_eq!(lut.applied(&frame), portable, "length {len}");
                #[cfg(target_arch = "x86_64")]
                if crate::cpu::has_avx2_fma() {
                    let mut avx2 = vec![0; len];
                    // SAFETY: AVX2 was detected.
                    unsafe { apply_avx2(&lut.0, &frame, &mut avx2) };
                    assert_eq!(avx2, portable, "AVX2, length {len}");
                }
            }
        }
    }
}
