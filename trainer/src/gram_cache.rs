//! What earlier frames already cost: the Gram matrix's blocks kept between
//! fits, so that a retrain after one more demonstration computes only the
//! new frames' products with every frame.
//!
//! A fit's training images come in groups: one demonstration's frames as
//! one preprocessing variant made them (as captured, normalised, or one
//! diversification gamma's copy). A group with a [`GroupKey`] names its
//! content, and the products of two named groups never change: they are
//! kept as one block of exact integers. The next fit that holds both groups
//! copies the block instead of computing it. With 12 demonstrations known
//! and a 13th added, that is 13 of every 169 blocks to compute, not the
//! whole triangle.
//!
//! The cache is bounded by [`MAX_GRAM_CACHE_BYTES`]; when a fit's blocks
//! would exceed it, the least recently used blocks go first. Nothing is
//! lost by eviction but time: a missing block is computed again.

use crate::gram::{cross_u8, gram_u8};
use std::collections::HashMap;
use std::sync::Arc;

/// Bytes of kept blocks at most: the whole Gram of 5800 training images
/// (for example 34 demonstrations of 170 frames as captured).
pub const MAX_GRAM_CACHE_BYTES: usize = 256 << 20;

/// What a group of training images is, for as long as its content is the
/// same: who recorded it, and how it was preprocessed.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct GroupKey {
    /// The episode's identity, including its content digest, so that two
    /// episodes never share a key even if a number were reused.
    pub episode: Arc<str>,
    /// The preprocessing applied to its frames.
    pub variant: Variant,
}

/// How a group's frames were turned into training images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Variant {
    /// As captured.
    Captured,
    /// Gray-level normalization (eq. 5).
    Normalized,
    /// Diversification's copy under this gamma (its f32 bits).
    Gamma(u32),
}

/// One group's rows in a fit's training images.
#[derive(Clone, Debug)]
pub struct Group {
    /// Its name, or `None` for a group that is never kept (its products
    /// are computed each time).
    pub key: Option<GroupKey>,
    /// Its first row among the training images.
    pub first_row: usize,
    /// Its rows.
    pub rows: usize,
}

/// One kept block and when it was last used.
struct Block {
    /// `rows(first) x rows(second)` products, row-major.
    products: Arc<[i64]>,
    /// The cache's use counter at its last use (least recently used goes
    /// first).
    last_used: u64,
}

/// Kept Gram blocks, by the ordered pair of group keys (the smaller first).
pub struct GramCache {
    /// Blocks by (smaller key, larger key).
    blocks: HashMap<(GroupKey, GroupKey), Block>,
    /// Bytes of all kept blocks.
    bytes: usize,
    /// Incremented by each fit, for least-recent use.
    uses: u64,
    /// At most this many bytes are kept ([`MAX_GRAM_CACHE_BYTES`] unless
    /// a test says otherwise).
    limit: usize,
}

/// Groups whose rows, computed against every row, give every pair in
/// `unkept`: each pair has a member among them. Greedy, the group in most
/// uncovered pairs first; a retrain's new demonstration is in every unkept
/// pair, so it alone is chosen.
fn covering_groups(count: usize, mut unkept: Vec<(usize, usize)>) -> Vec<usize> {
    let mut chosen = Vec::new();
    while !unkept.is_empty() {
        let mut pairs_of = vec![0usize; count];
        for &(a, b) in &unkept {
            pairs_of[a] += 1;
            if b != a {
                pairs_of[b] += 1;
            }
        }
        let most = (0..count)
            .max_by_key(|&g| (pairs_of[g], std::cmp::Reverse(g)))
            .expect("an unkept pair has a group");
        chosen.push(most);
        unkept.retain(|&(a, b)| a != most && b != most);
    }
    chosen.sort_unstable();
    chosen
}

impl Default for GramCache {
    /// [`GramCache::new`].
    fn default() -> GramCache {
        GramCache::new()
    }
}

impl std::fmt::Debug for GramCache {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("GramCache")
            .field("blocks", &self.blocks.len())
            .field("bytes", &self.bytes)
            .field("limit", &self.limit)
            .finish()
    }
}

/// How a Gram matrix was assembled.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GramReuse {
    /// Products copied from kept blocks.
    pub reused_products: usize,
    /// Products computed.
    pub computed_products: usize,
}

impl GramCache {
    /// An empty cache of at most [`MAX_GRAM_CACHE_BYTES`].
    pub fn new() -> GramCache {
        GramCache::with_limit(MAX_GRAM_CACHE_BYTES)
    }

    /// An empty cache of at most `limit` bytes.
    pub fn with_limit(limit: usize) -> GramCache {
        GramCache {
            blocks: HashMap::new(),
            bytes: 0,
            uses: 0,
            limit,
        }
    }

    /// Bytes kept.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// The full symmetric Gram matrix of `rows` (`M x M`, row-major), whose
    /// consecutive `groups` cover every row once in order; what is kept is
    /// copied, what is missing is computed and kept.
    pub fn gram(&mut self, rows: &[&[u8]], groups: &[Group]) -> (Vec<i64>, GramReuse) {
        let m = rows.len();
        debug_assert_eq!(groups.iter().map(|g| g.rows).sum::<usize>(), m);
        self.uses += 1;
        let use_now = self.uses;
        // Which group pairs are kept, and which are not.
        let mut found: Vec<(usize, usize, Arc<[i64]>, bool)> = Vec::new();
        let mut unkept: Vec<(usize, usize)> = Vec::new();
        for (a, first) in groups.iter().enumerate() {
            for (b, second) in groups.iter().enumerate().skip(a) {
                match self.lookup(first, second, use_now) {
                    Some((products, swapped)) => found.push((a, b, products, swapped)),
                    None => unkept.push((a, b)),
                }
            }
        }
        let missing = covering_groups(groups.len(), unkept);
        let missing_rows: usize = missing.iter().map(|&g| groups[g].rows).sum();
        // The missing groups' rows against all rows cost `missing_rows x
        // m` products; the triangle of the whole `m (m + 1) / 2`. A
        // lighting-diversified fit adds 4 variants of the kept frames, 80 %
        // of the rows: its rectangle was 1.6 times the triangle (Gram 0.32
        // s against 0.21 s in `vtp demo`). Every group missing is the case
        // `missing_rows == m`.
        if missing_rows * m >= m * (m + 1) / 2 {
            // The triangle of the whole is cheapest, and what is kept is
            // not copied first.
            let gram = gram_u8(rows);
            self.keep(&gram, m, groups, use_now);
            let computed = GramReuse {
                reused_products: 0,
                computed_products: m * (m + 1) / 2,
            };
            return (gram, computed);
        }
        let mut gram = vec![0i64; m * m];
        let mut reuse = GramReuse::default();
        for (a, b, products, swapped) in &found {
            let (first, second) = (&groups[*a], &groups[*b]);
            for i in 0..first.rows {
                for j in 0..second.rows {
                    let value = if *swapped {
                        products[j * first.rows + i]
                    } else {
                        products[i * second.rows + j]
                    };
                    let (row, column) = (first.first_row + i, second.first_row + j);
                    gram[row * m + column] = value;
                    gram[column * m + row] = value;
                }
            }
            reuse.reused_products += first.rows * second.rows;
        }
        if !missing.is_empty() {
            // The rows of every group with a missing pair, against all rows.
            let missing_rows: Vec<usize> = missing
                .iter()
                .flat_map(|&g| groups[g].first_row..groups[g].first_row + groups[g].rows)
                .collect();
            let left: Vec<&[u8]> = missing_rows.iter().map(|&row| rows[row]).collect();
            let products = cross_u8(&left, rows);
            for (index, &row) in missing_rows.iter().enumerate() {
                let line = &products[index * m..(index + 1) * m];
                for (column, &value) in line.iter().enumerate() {
                    gram[row * m + column] = value;
                    gram[column * m + row] = value;
                }
            }
            reuse.computed_products += left.len() * m;
            self.keep(&gram, m, groups, use_now);
        }
        (gram, reuse)
    }

    /// The kept block of `first x second` and whether it is stored the
    /// other way round; marks it used.
    fn lookup(
        &mut self,
        first: &Group,
        second: &Group,
        use_now: u64,
    ) -> Option<(Arc<[i64]>, bool)> {
        let (Some(a), Some(b)) = (&first.key, &second.key) else {
            return None;
        };
        let swapped = a > b;
        let pair = if swapped {
            (b.clone(), a.clone())
        } else {
            (a.clone(), b.clone())
        };
        let block = self.blocks.get_mut(&pair)?;
        block.last_used = use_now;
        Some((block.products.clone(), swapped))
    }

    /// Keeps every named pair of `gram` not kept yet, then evicts the
    /// least recently used blocks beyond the limit (this fit's own last).
    fn keep(&mut self, gram: &[i64], m: usize, groups: &[Group], use_now: u64) {
        for first in groups {
            for second in groups {
                let (Some(a), Some(b)) = (&first.key, &second.key) else {
                    continue;
                };
                if a > b {
                    continue;
                }
                let pair = (a.clone(), b.clone());
                if self.blocks.contains_key(&pair) {
                    continue;
                }
                let bytes = first.rows * second.rows * size_of::<i64>();
                if bytes > self.limit {
                    continue;
                }
                let products: Arc<[i64]> = (0..first.rows)
                    .flat_map(|i| {
                        let row = first.first_row + i;
                        gram[row * m + second.first_row..row * m + second.first_row + second.rows]
                            .iter()
                            .copied()
                    })
                    .collect();
                self.bytes += bytes;
                self.blocks.insert(
                    pair,
                    Block {
                        products,
                        last_used: use_now,
                    },
                );
            }
        }
        while self.bytes > self.limit {
            let Some(oldest) = self
                .blocks
                .iter()
                .min_by_key(|(pair, block)| (block.last_used, (*pair).clone()))
                .map(|(pair, _)| pair.clone())
            else {
                break;
            };
            if let Some(block) = self.blocks.remove(&oldest) {
                self.bytes -= block.products.len() * size_of::<i64>();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn frames(count: usize, pixels: usize, seed: u64) -> Vec<Vec<u8>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..count)
            .map(|_| (0..pixels).map(|_| rng.random()).collect())
            .collect()
    }

    fn key(name: &str, variant: Variant) -> Option<GroupKey> {
        Some(GroupKey {
            episode: name.into(),
            variant,
        })
    }

    /// Groups of `sizes` rows, named `names` (None: unnamed).
    fn groups(sizes: &[usize], names: &[Option<GroupKey>]) -> Vec<Group> {
        let mut first_row = 0;
        sizes
            .iter()
            .zip(names)
            .map(|(&rows, key)| {
                let group = Group {
                    key: key.clone(),
                    first_row,
                    rows,
                };
                first_row += rows;
                group
            })
            .collect()
    }

    #[test]
    fn a_retrain_computes_only_the_new_rows_and_matches_the_whole() {
        let data = frames(23, 4096 + 100, 1);
        let all: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
        let mut cache = GramCache::new();
        let first = groups(
            &[7, 9],
            &[key("a", Variant::Captured), key("b", Variant::Captured)],
        );
        let (gram, reuse) = cache.gram(&all[..16], &first);
        assert_eq!(gram, gram_u8(&all[..16]));
        assert_eq!(reuse.reused_products, 0);
        // One more demonstration, listed first: the kept blocks are found
        // by name wherever the groups now sit.
        let second = groups(
            &[7, 7, 9],
            &[
                key("c", Variant::Captured),
                key("a", Variant::Captured),
                key("b", Variant::Captured),
            ],
        );
        let reordered: Vec<&[u8]> = all[16..].iter().chain(&all[..16]).copied().collect();
        let (gram, reuse) = cache.gram(&reordered, &second);
        assert_eq!(gram, gram_u8(&reordered));
        assert_eq!(reuse.reused_products, 7 * 7 + 7 * 9 + 9 * 9);
        assert_eq!(reuse.computed_products, 7 * 23);
        // Everything is kept now: nothing is computed.
        let (gram_again, reuse) = cache.gram(&reordered, &second);
        assert_eq!(gram_again, gram);
        assert_eq!(reuse.computed_products, 0);
    }

    #[test]
    fn a_variant_or_an_unnamed_group_is_never_taken_for_another() {
        let data = frames(12, 200, 2);
        let all: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
        let mut cache = GramCache::new();
        cache.gram(
            &all[..10],
            &groups(
                &[2, 8],
                &[key("a", Variant::Captured), key("b", Variant::Captured)],
            ),
        );
        // a under another variant (other content), a's frames unnamed,
        // and b as before: only b x b is b x b (b large enough that the
        // other rows against all cost less than the whole triangle).
        let other = groups(
            &[2, 2, 8],
            &[
                key("a", Variant::Gamma(1.2f32.to_bits())),
                None,
                key("b", Variant::Captured),
            ],
        );
        let rows: Vec<&[u8]> = all[10..].iter().chain(&all[..10]).copied().collect();
        let (gram, reuse) = cache.gram(&rows, &other);
        assert_eq!(gram, gram_u8(&rows));
        assert_eq!(reuse.reused_products, 8 * 8);
        assert_eq!(reuse.computed_products, 4 * 12);
    }

    #[test]
    fn mostly_new_rows_compute_the_whole_triangle_instead() {
        let data = frames(10, 300, 4);
        let all: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
        let mut cache = GramCache::new();
        let captured = key("a", Variant::Captured);
        cache.gram(&all[..2], &groups(&[2], std::slice::from_ref(&captured)));
        // Four lighting variants of the kept frames, as a diversified fit
        // has: their rows against all (8 x 10) would cost more than the
        // triangle of the whole (55), so the whole is computed.
        let variants: Vec<Option<GroupKey>> = std::iter::once(captured)
            .chain([0.8f32, 0.9, 1.1, 1.2].map(|gamma| key("a", Variant::Gamma(gamma.to_bits()))))
            .collect();
        let (gram, reuse) = cache.gram(&all, &groups(&[2, 2, 2, 2, 2], &variants));
        assert_eq!(gram, gram_u8(&all));
        assert_eq!(reuse.reused_products, 0);
        assert_eq!(reuse.computed_products, 10 * 11 / 2);
        // All of it is kept for the next fit.
        let (again, reuse) = cache.gram(&all, &groups(&[2, 2, 2, 2, 2], &variants));
        assert_eq!(again, gram);
        assert_eq!(reuse.computed_products, 0);
    }

    #[test]
    fn the_limit_holds_and_evicts_the_least_recently_used() {
        let data = frames(12, 300, 3);
        let all: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
        let block = 4 * 4 * size_of::<i64>();
        // Room for three 4 x 4 blocks.
        let mut cache = GramCache::with_limit(3 * block);
        let names = [key("a", Variant::Captured), key("b", Variant::Captured)];
        cache.gram(&all[..8], &groups(&[4, 4], &names));
        assert_eq!(cache.bytes(), 3 * block);
        // A fit of c alone uses its own block; a x a (unused longest) goes.
        cache.gram(&all[8..], &groups(&[4], &[key("c", Variant::Captured)]));
        assert!(cache.bytes() <= 3 * block);
        let (gram, _) = cache.gram(&all[..8], &groups(&[4, 4], &names));
        assert_eq!(gram, gram_u8(&all[..8]));
        assert!(cache.bytes() <= 3 * block);
    }
}
