//! The decoded steps of the episodes fitted last, kept between jobs, so
//! that a retrain after one more demonstration reads only the new one
//! from the store.
//!
//! Reading an episode is two copies of every frame (the file into memory,
//! each record's frame out of it) into freshly faulted pages: at 12
//! demonstrations, 663 MB and 0.45 s of a retrain. An episode is named by
//! its identity (cell, number and the verified digest of its records), so
//! kept steps are the stored ones for as long as the identity stands.
//!
//! Bounded by [`MAX_STEPS_CACHE_BYTES`]; when an episode would not fit,
//! the least recently used ones go first, and an episode larger than the
//! whole bound is not kept. Nothing is lost by eviction but time: a
//! missing episode is read again.

use std::collections::HashMap;
use std::sync::Arc;
use vtp_proto::episode::Step;

/// Frame bytes kept at most: 13 demonstrations of 170 VGA frames (the
/// coverage target's 12 and the one being added), about 690 MB.
pub const MAX_STEPS_CACHE_BYTES: usize = 768 << 20;

/// One episode's steps and when they were last asked for.
#[derive(Debug)]
struct Kept {
    steps: Arc<Vec<Step>>,
    /// Their frames' bytes (what the bound counts).
    bytes: usize,
    /// [`StepsCache::clock`] at the last use.
    used: u64,
}

/// Decoded steps by episode identity, least recently used out first.
#[derive(Debug)]
pub struct StepsCache {
    /// Frame bytes kept at most ([`MAX_STEPS_CACHE_BYTES`] by default).
    bound: usize,
    kept: HashMap<Arc<str>, Kept>,
    /// Sum of the kept episodes' `bytes`.
    bytes: usize,
    /// Counts uses, to order them.
    clock: u64,
}

impl Default for StepsCache {
    fn default() -> Self {
        StepsCache::with_bound(MAX_STEPS_CACHE_BYTES)
    }
}

impl StepsCache {
    /// A cache keeping at most `bound` frame bytes.
    pub fn with_bound(bound: usize) -> StepsCache {
        StepsCache {
            bound,
            kept: HashMap::new(),
            bytes: 0,
            clock: 0,
        }
    }

    /// The steps of `identity`, if kept (and marks them used).
    pub fn get(&mut self, identity: &str) -> Option<Arc<Vec<Step>>> {
        self.clock += 1;
        let kept = self.kept.get_mut(identity)?;
        kept.used = self.clock;
        Some(kept.steps.clone())
    }

    /// Keeps `steps` as `identity`'s, making room by dropping the least
    /// recently used; an episode larger than the bound is not kept.
    pub fn insert(&mut self, identity: Arc<str>, steps: Arc<Vec<Step>>) {
        let bytes: usize = steps.iter().map(|step| step.frame.len()).sum();
        if bytes > self.bound {
            return;
        }
        if let Some(old) = self.kept.remove(&identity) {
            self.bytes -= old.bytes;
        }
        while self.bytes + bytes > self.bound {
            let oldest = self
                .kept
                .iter()
                .min_by_key(|(_, kept)| kept.used)
                .map(|(identity, _)| identity.clone())
                .expect("over the bound, something is kept");
            let evicted = self.kept.remove(&oldest).expect("just found");
            self.bytes -= evicted.bytes;
        }
        self.clock += 1;
        self.bytes += bytes;
        self.kept.insert(
            identity,
            Kept {
                steps,
                bytes,
                used: self.clock,
            },
        );
    }

    /// Frame bytes kept now.
    pub fn bytes(&self) -> usize {
        self.bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(frames: usize, bytes_each: usize) -> Arc<Vec<Step>> {
        Arc::new(
            (0..frames as u64)
                .map(|sequence| Step {
                    sequence,
                    capture_ns: sequence,
                    frame: vec![7; bytes_each],
                    movement_mm: [0.0, 0.0],
                    hand_mm: [200.0, 10.0, 24.0],
                })
                .collect(),
        )
    }

    #[test]
    fn kept_steps_come_back_and_the_least_recently_used_go_first() {
        let third = 100;
        let mut cache = StepsCache::with_bound(3 * third);
        for name in ["a", "b", "c"] {
            cache.insert(name.into(), episode(1, third));
        }
        assert_eq!(cache.bytes(), 3 * third);
        // "a" is used again, so "b" is the oldest when "d" needs room.
        assert_eq!(cache.get("a").unwrap()[0].frame.len(), third);
        cache.insert("d".into(), episode(1, third));
        assert!(cache.get("b").is_none(), "the least recently used went");
        for name in ["a", "c", "d"] {
            assert!(cache.get(name).is_some(), "{name} is kept");
        }
        assert!(cache.bytes() <= 3 * third);
    }

    #[test]
    fn an_episode_larger_than_the_bound_is_not_kept_and_evicts_nothing() {
        let mut cache = StepsCache::with_bound(100);
        cache.insert("small".into(), episode(2, 10));
        cache.insert("huge".into(), episode(1, 101));
        assert!(cache.get("huge").is_none());
        assert!(cache.get("small").is_some());
        assert_eq!(cache.bytes(), 20);
    }

    #[test]
    fn keeping_an_episode_again_replaces_it_without_counting_it_twice() {
        let mut cache = StepsCache::default();
        cache.insert("a".into(), episode(3, 10));
        cache.insert("a".into(), episode(3, 10));
        assert_eq!(cache.bytes(), 30);
    }
}
