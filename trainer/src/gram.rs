//! The Gram matrix `G_ij = x_i . x_j` of u8 frames, exactly, in integers.
//!
//! This is the core cost of the snapshot PCA: for 817 VGA frames, 334 000
//! dot products of 307 200 pixels (10^11 multiply-adds). Frames are u8, so
//! the products are exact in integer arithmetic, and AVX-512 VNNI
//! `vpdpbusd` does 64 u8 x i8 multiply-adds per instruction: four times
//! what f32 FMA does, with no f32 copy of the frames at all (an f32 copy of
//! 817 VGA frames is 1 GB).
//!
//! `vpdpbusd` multiplies unsigned by signed bytes, so the second operand is
//! shifted: `b - 128` is `b ^ 0x80` read as i8, and
//! `a . b = a . (b - 128) + 128 * sum(a)`.
//!
//! Blocking (the frames do not fit any cache; a 4 KiB slice of every frame
//! does fit L3): for each 4 KiB depth slice, blocks of 32 rows (128 KiB, in
//! L2) are processed in parallel; inside a block, a 4-frame column tile
//! (16 KiB, in L1) meets each 4-frame row tile of the block. Only the lower
//! triangle is computed, then mirrored.

use rayon::prelude::*;

/// Bytes of every frame processed per depth slice.
const DEPTH: usize = 4096;
/// Frames per register tile side.
const TILE: usize = 4;
/// Rows per parallel block (a multiple of TILE).
const BLOCK_ROWS: usize = 32;
/// Bytes per SIMD step.
const LANE_BYTES: usize = 64;

/// Full symmetric `M x M` Gram matrix, row-major. All rows must have the
/// same length (the caller checks).
pub fn gram_u8(rows: &[&[u8]]) -> Vec<i64> {
    gram_u8_with(rows, vtp_policy::cpu::has_avx512_vnni())
}

/// [`gram_u8`] with the kernel chosen by the caller (`vnni` only where
/// AVX-512 VNNI was detected).
fn gram_u8_with(rows: &[&[u8]], vnni: bool) -> Vec<i64> {
    let m = rows.len();
    let mut gram = vec![0i64; m * m];
    if m == 0 {
        return gram;
    }
    let depth = rows[0].len();
    let simd_depth = depth / LANE_BYTES * LANE_BYTES;

    let mut start = 0;
    while start < simd_depth {
        let end = (start + DEPTH).min(simd_depth);
        gram.par_chunks_mut(BLOCK_ROWS * m)
            .enumerate()
            .for_each(|(block, block_rows)| {
                let first_row = block * BLOCK_ROWS;
                accumulate_block(rows, first_row, start..end, block_rows, vnni);
            });
        start = end;
    }
    if vnni {
        // Undo the shift of the VNNI kernel: row i's products lacked
        // 128 * sum(x_i) over the SIMD depth.
        let sums: Vec<i64> = rows
            .par_iter()
            .map(|row| row[..simd_depth].iter().map(|&v| v as i64).sum())
            .collect();
        for i in 0..m {
            for j in 0..=i {
                gram[i * m + j] += 128 * sums[i];
            }
        }
    }
    if simd_depth < depth {
        for i in 0..m {
            for j in 0..=i {
                gram[i * m + j] += dot_portable(&rows[i][simd_depth..], &rows[j][simd_depth..]);
            }
        }
    }
    for i in 0..m {
        for j in 0..i {
            gram[j * m + i] = gram[i * m + j];
        }
    }
    gram
}

/// `A B^T` exactly: the `a.len() x b.len()` products of every row of `a`
/// with every row of `b`, row-major. All rows must have one length. What
/// a Gram matrix needs for rows added to frames whose products are known
/// ([`crate::gram_cache`]): the new rows against all rows.
pub fn cross_u8(a: &[&[u8]], b: &[&[u8]]) -> Vec<i64> {
    cross_u8_with(a, b, vtp_policy::cpu::has_avx512_vnni())
}

fn cross_u8_with(a: &[&[u8]], b: &[&[u8]], vnni: bool) -> Vec<i64> {
    let (rows, columns) = (a.len(), b.len());
    let mut products = vec![0i64; rows * columns];
    if rows == 0 || columns == 0 {
        return products;
    }
    let depth = a[0].len();
    let simd_depth = depth / LANE_BYTES * LANE_BYTES;
    let mut start = 0;
    while start < simd_depth {
        let end = (start + DEPTH).min(simd_depth);
        products
            .par_chunks_mut(BLOCK_ROWS * columns)
            .enumerate()
            .for_each(|(block, block_rows)| {
                let first = block * BLOCK_ROWS;
                let last = (first + BLOCK_ROWS).min(rows);
                accumulate_cross(&a[first..last], b, start..end, block_rows, vnni);
            });
        start = end;
    }
    for (i, row) in a.iter().enumerate() {
        let line = &mut products[i * columns..(i + 1) * columns];
        if vnni {
            // The VNNI kernel's shift (module docs), over the SIMD depth.
            let shift = 128 * row[..simd_depth].iter().map(|&v| v as i64).sum::<i64>();
            line.iter_mut().for_each(|product| *product += shift);
        }
        if simd_depth < depth {
            for (product, column) in line.iter_mut().zip(b) {
                *product += dot_portable(&row[simd_depth..], &column[simd_depth..]);
            }
        }
    }
    products
}

/// The depth slice of `slices[first..first + TILE]`; members past the end
/// of an edge tile repeat the first slice, and their products are
/// discarded.
fn tile_of<'a>(
    slices: &[&'a [u8]],
    first: usize,
    depth: &std::ops::Range<usize>,
) -> [&'a [u8]; TILE] {
    std::array::from_fn(|k| {
        let index = if first + k < slices.len() {
            first + k
        } else {
            0
        };
        &slices[index][depth.clone()]
    })
}

/// Adds the products of `rows` (one block) with every one of `columns`,
/// over one depth slice.
fn accumulate_cross(
    rows: &[&[u8]],
    columns: &[&[u8]],
    depth: std::ops::Range<usize>,
    block: &mut [i64],
    vnni: bool,
) {
    let width = columns.len();
    let mut column_tile = 0;
    while column_tile < width {
        let tile_columns = tile_of(columns, column_tile, &depth);
        let mut row_tile = 0;
        while row_tile < rows.len() {
            let tile_rows = tile_of(rows, row_tile, &depth);
            let products = micro_tile(&tile_rows, &tile_columns, vnni);
            for (r, row_products) in products.iter().enumerate().take(rows.len() - row_tile) {
                let line = &mut block[(row_tile + r) * width..(row_tile + r + 1) * width];
                for (c, &product) in row_products.iter().enumerate().take(width - column_tile) {
                    line[column_tile + c] += product as i64;
                }
            }
            row_tile += TILE;
        }
        column_tile += TILE;
    }
}

/// Adds the lower-triangle products of rows `first_row..` (one block) with
/// every column `j <= i`, over one depth slice.
fn accumulate_block(
    rows: &[&[u8]],
    first_row: usize,
    depth: std::ops::Range<usize>,
    block: &mut [i64],
    vnni: bool,
) {
    let m = rows.len();
    let block_end = (first_row + BLOCK_ROWS).min(m);
    let mut column_tile = 0;
    while column_tile < block_end {
        let columns = tile_of(rows, column_tile, &depth);
        // Tiles start at multiples of TILE, so the first row tile that
        // reaches the diagonal starts at the column tile itself.
        let mut row_tile = first_row.max(column_tile);
        while row_tile < block_end {
            let tile_rows = tile_of(rows, row_tile, &depth);
            let products = micro_tile(&tile_rows, &columns, vnni);
            for (r, row_products) in products.iter().enumerate() {
                let i = row_tile + r;
                if i >= block_end {
                    break;
                }
                for (c, &product) in row_products.iter().enumerate() {
                    let j = column_tile + c;
                    if j <= i {
                        block[(i - first_row) * m + j] += product as i64;
                    }
                }
            }
            row_tile += TILE;
        }
        column_tile += TILE;
    }
}

/// 4 x 4 dot products over one depth slice (at most DEPTH bytes, a multiple
/// of 64). With VNNI the result is shifted (see the module docs).
fn micro_tile(rows: &[&[u8]; TILE], columns: &[&[u8]; TILE], vnni: bool) -> [[i32; TILE]; TILE] {
    #[cfg(target_arch = "x86_64")]
    if vnni {
        // SAFETY: VNNI detected by the caller; slices checked inside.
        return unsafe { micro_tile_vnni(rows, columns) };
    }
    let _ = vnni;
    #[cfg(target_arch = "x86_64")]
    if vtp_policy::cpu::has_avx2_fma() {
        // SAFETY: AVX2 detected; slices checked inside.
        return unsafe { micro_tile_avx2(rows, columns) };
    }
    std::array::from_fn(|r| std::array::from_fn(|c| dot_portable(rows[r], columns[c]) as i32))
}

/// The micro tile without VNNI (AVX2 machines): bytes widened to i16 and
/// multiplied pairwise into i32 lanes (`vpmaddwd`). Exact and unshifted,
/// like [`dot_portable`]: a lane takes 2 products of at most 255 * 255 per
/// 16 bytes, at most 33e6 over DEPTH bytes.
///
/// Two passes of 2 rows x 4 columns, not one of 4 x 4: sixteen i32
/// accumulators and the five widened operands need 21 of AVX2's 16
/// registers, and the compiler kept seven accumulators on the stack (a
/// load and a store beside every multiply). Eight accumulators stay in
/// registers; the columns are read twice, from L1.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn micro_tile_avx2(rows: &[&[u8]; TILE], columns: &[&[u8]; TILE]) -> [[i32; TILE]; TILE] {
    let length = rows[0].len();
    assert!(length.is_multiple_of(16) && length <= DEPTH);
    assert!(
        rows.iter()
            .chain(columns)
            .all(|slice| slice.len() == length)
    );
    // SAFETY: AVX2 is enabled on this function; the lengths were checked.
    let [first, second] = unsafe {
        [
            half_tile_avx2([rows[0], rows[1]], columns),
            half_tile_avx2([rows[2], rows[3]], columns),
        ]
    };
    [first[0], first[1], second[0], second[1]]
}

/// Two rows' products with four columns, for [`micro_tile_avx2`]; every
/// slice has one length, a multiple of 16 (the caller checks).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn half_tile_avx2(rows: [&[u8]; 2], columns: &[&[u8]; TILE]) -> [[i32; TILE]; 2] {
    use std::arch::x86_64::*;
    let length = rows[0].len();
    let mut sums = [[_mm256_setzero_si256(); TILE]; 2];
    let mut offset = 0;
    while offset < length {
        // SAFETY: offset + 16 <= length for every slice (checked by the
        // caller).
        unsafe {
            let a: [__m256i; 2] = std::array::from_fn(|r| {
                _mm256_cvtepu8_epi16(_mm_loadu_si128(rows[r].as_ptr().add(offset).cast()))
            });
            for c in 0..TILE {
                let b =
                    _mm256_cvtepu8_epi16(_mm_loadu_si128(columns[c].as_ptr().add(offset).cast()));
                for r in 0..2 {
                    sums[r][c] = _mm256_add_epi32(sums[r][c], _mm256_madd_epi16(a[r], b));
                }
            }
        }
        offset += 16;
    }
    std::array::from_fn(|r| {
        std::array::from_fn(|c| {
            let mut parts = [0i32; 8];
            // SAFETY: 8 i32 fit the 32-byte store.
            unsafe { _mm256_storeu_si256(parts.as_mut_ptr().cast(), sums[r][c]) };
            parts.iter().sum()
        })
    })
}

/// Exact `a . b`; auto-vectorized by the compiler.
pub fn dot_portable(a: &[u8], b: &[u8]) -> i64 {
    // u32 lanes are exact for 66 000 products of at most 255 * 255.
    a.chunks(65536)
        .zip(b.chunks(65536))
        .map(|(a, b)| {
            a.iter()
                .zip(b)
                .map(|(&x, &y)| x as u32 * y as u32)
                .sum::<u32>() as i64
        })
        .sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn micro_tile_vnni(rows: &[&[u8]; TILE], columns: &[&[u8]; TILE]) -> [[i32; TILE]; TILE] {
    use std::arch::x86_64::*;
    let length = rows[0].len();
    assert!(length.is_multiple_of(LANE_BYTES) && length <= DEPTH);
    assert!(
        rows.iter()
            .chain(columns)
            .all(|slice| slice.len() == length)
    );
    let shift = _mm512_set1_epi8(-128);
    let mut sums = [[_mm512_setzero_si512(); TILE]; TILE];
    let mut offset = 0;
    while offset < length {
        // SAFETY: offset + 64 <= length for every slice (asserted above).
        unsafe {
            let a: [__m512i; TILE] =
                std::array::from_fn(|r| _mm512_loadu_si512(rows[r].as_ptr().add(offset).cast()));
            for c in 0..TILE {
                let b = _mm512_xor_si512(
                    _mm512_loadu_si512(columns[c].as_ptr().add(offset).cast()),
                    shift,
                );
                for r in 0..TILE {
                    sums[r][c] = _mm512_dpbusd_epi32(sums[r][c], a[r], b);
                }
            }
        }
        offset += LANE_BYTES;
    }
    // A lane holds at most DEPTH / 64 * 4 * 255 * 128 = 8.4e6, the 16-lane
    // sum at most 1.3e8: i32 is exact.
    std::array::from_fn(|r| std::array::from_fn(|c| _mm512_reduce_add_epi32(sums[r][c])))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn naive(rows: &[&[u8]]) -> Vec<i64> {
        let m = rows.len();
        let mut gram = vec![0; m * m];
        for i in 0..m {
            for j in 0..m {
                gram[i * m + j] = rows[i]
                    .iter()
                    .zip(rows[j])
                    .map(|(&a, &b)| a as i64 * b as i64)
                    .sum();
            }
        }
        gram
    }

    #[test]
    fn matches_naive_on_odd_shapes_and_extremes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for (m, d) in [
            (1, 1),
            (3, 64),
            (5, 100),
            (37, 4096 * 2 + 64 * 3 + 17),
            (70, 5000),
        ] {
            let data: Vec<Vec<u8>> = (0..m)
                .map(|i| {
                    (0..d)
                        .map(|k| match (i + k) % 7 {
                            0 => 255,
                            1 => 0,
                            _ => rng.random(),
                        })
                        .collect()
                })
                .collect();
            let rows: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
            assert_eq!(gram_u8(&rows), naive(&rows), "m = {m}, d = {d}");
        }
    }

    #[test]
    fn vnni_and_portable_kernels_agree_exactly() {
        if !vtp_policy::cpu::has_avx512_vnni() {
            eprintln!(
                "SKIPPED: no AVX-512 VNNI on this CPU; the portable kernel is the one in use"
            );
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let data: Vec<Vec<u8>> = (0..45)
            .map(|_| (0..4096 * 3 + 100).map(|_| rng.random()).collect())
            .collect();
        let rows: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
        assert_eq!(gram_u8_with(&rows, true), gram_u8_with(&rows, false));
    }

    #[test]
    fn cross_products_match_naive_on_odd_shapes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for (rows, columns, d) in [
            (1, 1, 1),
            (3, 7, 64),
            (33, 5, 4096 + 64 * 2 + 9),
            (6, 41, 300),
        ] {
            let data: Vec<Vec<u8>> = (0..rows + columns)
                .map(|i| {
                    (0..d)
                        .map(|k| match (i * 3 + k) % 5 {
                            0 => 255,
                            1 => 0,
                            _ => rng.random(),
                        })
                        .collect()
                })
                .collect();
            let all: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
            let (a, b) = all.split_at(rows);
            let whole = naive(&all);
            let m = rows + columns;
            let expected: Vec<i64> = (0..rows)
                .flat_map(|i| (rows..m).map(move |j| (i, j)))
                .map(|(i, j)| whole[i * m + j])
                .collect();
            assert_eq!(cross_u8(a, b), expected, "{rows} x {columns}, d = {d}");
            if vtp_policy::cpu::has_avx512_vnni() {
                assert_eq!(cross_u8_with(a, b, true), cross_u8_with(a, b, false));
            }
        }
    }

    #[test]
    fn all_white_frames_do_not_overflow() {
        let data = vec![vec![255u8; 640 * 480]; 5];
        let rows: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
        let gram = gram_u8(&rows);
        assert!(gram.iter().all(|&value| value == 255 * 255 * 640 * 480));
    }
}
