//! One mini-batch on two cores: the calling thread takes the batch's
//! first half, a helper thread the second, and their gradients are added.
//!
//! Why not `rayon::join`: a batch of 32 samples takes about 10 us, and
//! waking a pool thread costs a good part of that. The helper here lives
//! for one epoch and spins on an atomic counter between batches, so a
//! hand-over costs a cache line's trip between cores.
//!
//! Why a claim and not an assignment: on a loaded machine the helper may
//! not be running when a batch is published. Whoever claims the second
//! half first computes it, so the caller never waits for a helper that
//! has not started; it waits only for one that is in the middle of the
//! half. Either way the half is computed by the same function into the
//! same buffers, so the weights' bits do not depend on who did it, nor on
//! whether there was a helper at all (the caller then computes both
//! halves itself, in the same split).
//!
//! The protocol (every counter holds a batch's generation number `g`):
//! the caller writes the job, then stores `generation = g` (release). A
//! thread that reads `generation == g` (acquire) may claim the half by
//! moving `claimed` from `g - 1` to `g`; the claimer alone touches the
//! half, and a helper that claimed it stores `done = g` (release) when it
//! is written. The caller reads the half only after its own claim or after
//! reading `done == g` (acquire), and writes the next job only then.

use super::TrainingSet;
use super::kernel::{self, BatchScratch, Packed};
use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// One half's working memory: what its pass over the samples leaves.
pub(super) struct Half {
    /// The half's gradient (written, not added, by each batch).
    pub(super) gradient: Packed,
    /// Activations and deltas between the passes.
    pub(super) scratch: BatchScratch,
    /// The half's summed squared error.
    pub(super) total: f64,
}

impl Half {
    pub(super) fn new(weights: &Packed) -> Half {
        Half {
            gradient: Packed::zeros(weights.inputs, weights.hidden, weights.outputs),
            scratch: BatchScratch::default(),
            total: 0.0,
        }
    }

    /// This half's pass over `samples`, with the widest vector unit there
    /// is (the same bits on every path: `kernel`'s module docs).
    pub(super) fn compute(&mut self, weights: &Packed, set: &TrainingSet, samples: &[usize]) {
        #[cfg(target_arch = "x86_64")]
        if vtp_policy::cpu::has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected.
            unsafe { self.compute_avx2(weights, set, samples) };
            return;
        }
        self.compute_body(weights, set, samples);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn compute_avx2(&mut self, weights: &Packed, set: &TrainingSet, samples: &[usize]) {
        self.compute_body(weights, set, samples);
    }

    #[inline(always)]
    pub(super) fn compute_body(&mut self, weights: &Packed, set: &TrainingSet, samples: &[usize]) {
        self.total = kernel::batch(
            weights,
            set,
            samples,
            &mut self.scratch,
            Some(&mut self.gradient),
        );
    }
}

/// What the second half of the current batch is computed from.
struct Job {
    /// The weights, which the caller leaves alone until the half is done.
    weights: *const Packed,
    /// The half's samples: a stretch of the epoch's order.
    samples: *const [usize],
}

/// Spins before a waiting thread starts yielding its core (20 000
/// `spin_loop` hints; how long that takes depends on the CPU's pause
/// instruction, and was not measured): meant to cover the caller's weight
/// update between two batches without holding a core another process
/// needs for long.
const SPINS_BEFORE_YIELD: u32 = 20_000;

/// The second half of every batch of one epoch, shared with the helper.
pub(super) struct Pair<'a> {
    /// The epoch's training set (read only).
    set: &'a TrainingSet,
    /// Generation of the batch last published (0: none yet).
    generation: AtomicU64,
    /// Generation whose second half has been claimed.
    claimed: AtomicU64,
    /// Generation whose second half a helper has finished.
    done: AtomicU64,
    /// The epoch is over: the helper returns.
    stop: AtomicBool,
    /// The current generation's job; written by the caller only while no
    /// half of an earlier generation is in flight (module docs).
    job: UnsafeCell<Job>,
    /// The second half's memory; touched only by the claimer of the
    /// current generation, and by the caller once it is done.
    half: UnsafeCell<Half>,
}

// SAFETY: the job and the half are shared under the protocol of the
// module docs: each is written by one thread at a time, and the hand-over
// between threads goes through release stores and acquire loads of the
// counters. The raw pointers in the job point at data the caller keeps
// alive and unchanged for the half's duration.
unsafe impl Sync for Pair<'_> {}

impl<'a> Pair<'a> {
    pub(super) fn new(set: &'a TrainingSet, half: Half) -> Pair<'a> {
        Pair {
            set,
            generation: AtomicU64::new(0),
            claimed: AtomicU64::new(0),
            done: AtomicU64::new(0),
            stop: AtomicBool::new(false),
            job: UnsafeCell::new(Job {
                weights: std::ptr::null(),
                samples: &[] as *const [usize],
            }),
            half: UnsafeCell::new(half),
        }
    }

    /// The half's memory back, once the epoch is over.
    pub(super) fn into_half(self) -> Half {
        self.half.into_inner()
    }

    /// The helper's loop: claims and computes second halves until the
    /// [`Pair::stop_on_drop`] guard is dropped.
    pub(super) fn serve(&self) {
        let mut seen = 0;
        loop {
            let mut spins = 0u32;
            let generation = loop {
                if self.stop.load(Ordering::Acquire) {
                    return;
                }
                let generation = self.generation.load(Ordering::Acquire);
                if generation != seen {
                    break generation;
                }
                wait(&mut spins);
            };
            seen = generation;
            if self.claim(generation) {
                // SAFETY: the claim makes this thread the half's only user
                // until `done`; the job was written before `generation`
                // was released and stays valid until then (module docs).
                unsafe { self.compute_claimed() };
                self.done.store(generation, Ordering::Release);
            }
        }
    }

    /// Tells the helper to return (after any half it is computing) when
    /// the guard is dropped.
    pub(super) fn stop_on_drop(&self) -> StopOnDrop<'_, 'a> {
        StopOnDrop(self)
    }

    fn claim(&self, generation: u64) -> bool {
        self.claimed
            .compare_exchange(
                generation - 1,
                generation,
                Ordering::AcqRel,
                Ordering::Acquire,
            )
            .is_ok()
    }

    /// # Safety
    /// The caller holds the current generation's claim.
    unsafe fn compute_claimed(&self) {
        // SAFETY: see the function's contract and the module docs.
        unsafe {
            let job = &*self.job.get();
            (*self.half.get()).compute(&*job.weights, self.set, &*job.samples);
        }
    }

    /// Runs one batch: publishes `second` for the helper, computes `first`
    /// into `own`, then the second half (itself, if the helper has not
    /// claimed it), and hands `then` the weights and both finished halves.
    ///
    /// # Safety
    /// Only the thread that created the pair calls this (the helper only
    /// [`Pair::serve`]s): two batches at once would share the half.
    pub(super) unsafe fn batch(
        &self,
        weights: &mut Packed,
        first: &[usize],
        second: &[usize],
        own: &mut Half,
        then: impl FnOnce(&mut Packed, &Half, &Half),
    ) {
        let generation = self.generation.load(Ordering::Relaxed) + 1;
        // SAFETY: no half of an earlier generation is in flight (this
        // method returns only once it is done), so nothing reads the job.
        unsafe {
            *self.job.get() = Job {
                weights: &*weights,
                samples: second,
            };
        }
        self.generation.store(generation, Ordering::Release);
        own.compute(weights, self.set, first);
        if self.claim(generation) {
            // SAFETY: this thread holds the claim.
            unsafe { self.compute_claimed() };
        } else {
            let mut spins = 0u32;
            while self.done.load(Ordering::Acquire) != generation {
                wait(&mut spins);
            }
        }
        // SAFETY: the half is done and claimed, so no other thread touches
        // it (or the weights) until the next generation is published.
        let half = unsafe { &*self.half.get() };
        then(weights, own, half);
    }
}

/// Stops a [`Pair`]'s helper when dropped.
pub(super) struct StopOnDrop<'p, 'a>(&'p Pair<'a>);

impl Drop for StopOnDrop<'_, '_> {
    fn drop(&mut self) {
        self.0.stop.store(true, Ordering::Release);
    }
}

/// One step of a wait: spin a while, then give the core away.
fn wait(spins: &mut u32) {
    if *spins < SPINS_BEFORE_YIELD {
        *spins += 1;
        std::hint::spin_loop();
    } else {
        std::thread::yield_now();
    }
}
