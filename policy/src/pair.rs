//! Work in two halves on two cores: the calling thread takes the first
//! half, a helper thread the second. A [`crate::Policy`] keeps one for
//! its steps; the trainer's BPM one for each descent's mini-batches.
//!
//! Why not `rayon::join`: the playback thread is not one of rayon's
//! workers, so each join from it is injected into the pool, wakes a
//! worker (which then wakes a second one to steal the other half) and puts
//! the caller to sleep until both are done. A step made two such joins,
//! and on one of this project's 2-core machines their waits and wake-ups
//! cost about 0.15 ms of CPU a step, twice the LUT's (a `perf` profile of
//! `vtp bench`). Here the caller
//! computes its own half while the helper computes the other, and the
//! helper spins a short while after each half, so the step's second join
//! finds it awake.
//!
//! Why a claim and not an assignment (as in the trainer's BPM pair): the
//! helper may not be running when a half is published (asleep between
//! steps, or its core taken by the camera or the robot's cycle). Whoever
//! claims the half first computes it, so the caller never waits for a
//! helper that has not started; it waits only for one in the middle of the
//! half. The half is the same closure on the same data whoever runs it, so
//! a step's result does not depend on the helper.
//!
//! The protocol (every counter holds a join's generation number `g`): the
//! caller stores the job, then `generation = g` (release). A thread that
//! reads `generation == g` (acquire) may claim the half by moving `claimed`
//! from `g - 1` to `g`; the claimer alone runs the half, and a helper that
//! claimed it stores `done = g` (release) after. The caller returns only
//! after its own claim or after reading `done == g` (acquire), so the
//! job's borrows outlive its use.
//!
//! Sleep: a helper that has seen no job for [`SPIN_BEFORE_PARK`] sets
//! `sleeping`, checks `generation` once more and parks; a caller that
//! publishes and then reads `sleeping` unparks it. Both sides use
//! sequentially consistent operations on the two flags, so either the
//! helper sees the job or the caller sees the helper asleep.

use std::cell::UnsafeCell;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a helper stays awake after a half: long enough to cover the
/// gap between a step's two joins (the histogram's merge and the LUT's
/// build, a few microseconds) many times over, short against the 33 ms
/// between two steps at 30 Hz, so the helper spends under 1 % of a core
/// awake between steps.
const SPIN_BEFORE_PARK: Duration = Duration::from_micros(200);

/// Spins a waiting caller makes before it starts yielding its core: a
/// half takes about 0.15 ms, so a caller normally spins it out; a helper
/// preempted mid-half makes the caller yield to whatever runs instead.
const CALLER_SPINS_BEFORE_YIELD: u32 = 50_000;

/// The type-erased second half of the current join: a pointer to a
/// closure on the caller's stack (valid until the join returns).
type Job = *mut (dyn FnMut() + Send + 'static);

/// What the caller and the helper share.
struct Shared {
    /// Generation of the join last published (0: none yet).
    generation: AtomicU64,
    /// Generation whose second half has been claimed.
    claimed: AtomicU64,
    /// Generation whose second half the helper has finished.
    done: AtomicU64,
    /// The helper parked (or is about to): a publisher must unpark it.
    sleeping: AtomicBool,
    /// The pair is dropped: the helper returns.
    stop: AtomicBool,
    /// The helper has started and is serving.
    started: AtomicBool,
    /// The helper's half panicked; the caller re-raises it.
    panicked: AtomicBool,
    /// The current generation's half; written by the caller only while no
    /// half of an earlier generation is in flight (module docs).
    job: UnsafeCell<Option<Job>>,
    /// The panic of the helper's half, for the caller to resume.
    panic: std::sync::Mutex<Option<Box<dyn std::any::Any + Send>>>,
}

// SAFETY: `job` is written by the caller only while no half is in flight
// and read only by the generation's claimer, with the hand-over through
// release stores and acquire loads of the counters (module docs). The
// closure it points at is `Send`.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

/// Two halves of a step on two cores (module docs). Starts its helper
/// when it is made (before any step: a thread's start allocates, and the
/// loop's steps must not), and waits until it runs; with one core, or no
/// thread to be had, there is no helper and the caller runs both halves.
pub struct Pair {
    /// What the helper reads.
    shared: Arc<Shared>,
    /// The helper, once started; joined when the pair is dropped.
    helper: Option<JoinHandle<()>>,
    /// There is a second core to use (decided once).
    parallel: bool,
}

impl Pair {
    pub fn new() -> Pair {
        let mut pair = Pair {
            shared: Arc::new(Shared {
                generation: AtomicU64::new(0),
                claimed: AtomicU64::new(0),
                done: AtomicU64::new(0),
                sleeping: AtomicBool::new(false),
                stop: AtomicBool::new(false),
                started: AtomicBool::new(false),
                panicked: AtomicBool::new(false),
                job: UnsafeCell::new(None),
                panic: std::sync::Mutex::new(None),
            }),
            helper: None,
            parallel: std::thread::available_parallelism().is_ok_and(|cores| cores.get() > 1),
        };
        if pair.parallel {
            pair.start_helper();
        }
        pair
    }

    /// Whether there is a helper (a second core and a thread for it).
    pub fn has_helper(&self) -> bool {
        self.parallel
    }

    /// Runs `first` here and `second` on the helper (or here, if the
    /// helper has not claimed it by the time `first` is done), and returns
    /// both results: `rayon::join`'s contract. With `two_cores` false (or
    /// no helper) both run here, one after the other.
    pub fn join<A, B, RA, RB>(&mut self, two_cores: bool, first: A, second: B) -> (RA, RB)
    where
        A: FnOnce() -> RA,
        B: FnOnce() -> RB + Send,
        RB: Send,
    {
        if !self.parallel || !two_cores {
            return (first(), second());
        }
        let mut second = Some(second);
        let mut second_result = None;
        let mut run_second = || {
            if let Some(second) = second.take() {
                second_result = Some(second());
            }
        };
        let job: &mut (dyn FnMut() + Send + '_) = &mut run_second;
        // SAFETY: only the lifetime is erased. The helper calls the job
        // only under this generation's claim, and this function returns
        // only once the half is done (own claim or `done`), so the closure
        // and what it borrows outlive every use.
        let job: Job = unsafe { std::mem::transmute(job) };
        let shared = &*self.shared;
        let generation = shared.generation.load(Ordering::Relaxed) + 1;
        // SAFETY: no half of an earlier generation is in flight (each join
        // returns only once its half is done), so nothing reads the job.
        unsafe { *shared.job.get() = Some(job) };
        shared.generation.store(generation, Ordering::SeqCst);
        if shared.sleeping.load(Ordering::SeqCst)
            && let Some(helper) = &self.helper
        {
            helper.thread().unpark();
        }
        // A panic in `first` must not unwind past a half the helper is
        // still running on borrowed data: it is re-raised once that is done.
        let first_result = catch_unwind(AssertUnwindSafe(first));
        if claim(shared, generation) {
            // SAFETY: this thread holds the claim.
            unsafe { run_claimed(shared) };
        } else {
            let mut spins = 0u32;
            while shared.done.load(Ordering::Acquire) != generation {
                if spins < CALLER_SPINS_BEFORE_YIELD {
                    spins += 1;
                    std::hint::spin_loop();
                } else {
                    std::thread::yield_now();
                }
            }
            if shared.panicked.swap(false, Ordering::AcqRel) {
                let payload = shared
                    .panic
                    .lock()
                    .unwrap_or_else(|poisoned| poisoned.into_inner())
                    .take();
                resume_unwind(payload.unwrap_or_else(|| Box::new("step helper panicked")));
            }
        }
        // SAFETY: the half is done; clear the pointer before the closure
        // it points at goes out of scope.
        unsafe { *shared.job.get() = None };
        let first_result = first_result.unwrap_or_else(|payload| resume_unwind(payload));
        let second_result = second_result.expect("the second half ran under its claim");
        (first_result, second_result)
    }

    /// Starts the helper and waits until it runs; without a thread the
    /// caller runs both halves.
    fn start_helper(&mut self) {
        let shared = Arc::clone(&self.shared);
        match std::thread::Builder::new()
            .name("vtp-step-helper".into())
            .spawn(move || serve(&shared))
        {
            Ok(handle) => {
                while !self.shared.started.load(Ordering::Acquire) {
                    std::thread::yield_now();
                }
                self.helper = Some(handle);
            }
            Err(_) => self.parallel = false,
        }
    }
}

impl Default for Pair {
    fn default() -> Pair {
        Pair::new()
    }
}

impl Drop for Pair {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(helper) = self.helper.take() {
            helper.thread().unpark();
            // The helper returns at its next look at `stop`; it runs no
            // half now (joins return only when theirs is done).
            let _ = helper.join();
        }
    }
}

fn claim(shared: &Shared, generation: u64) -> bool {
    shared
        .claimed
        .compare_exchange(
            generation - 1,
            generation,
            Ordering::AcqRel,
            Ordering::Acquire,
        )
        .is_ok()
}

/// # Safety
/// The calling thread holds the current generation's claim.
unsafe fn run_claimed(shared: &Shared) {
    // SAFETY: see the contract; the job was stored before the generation
    // was released, and stays valid until the join returns.
    unsafe {
        if let Some(job) = *shared.job.get() {
            (*job)();
        }
    }
}

/// The helper's loop: claims and runs second halves until the pair is
/// dropped; spins [`SPIN_BEFORE_PARK`] after each, then parks.
fn serve(shared: &Shared) {
    shared.started.store(true, Ordering::Release);
    let mut seen = 0;
    let mut awake_since = Instant::now();
    let mut spins = 0u32;
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return;
        }
        let generation = shared.generation.load(Ordering::Acquire);
        if generation != seen {
            seen = generation;
            if claim(shared, generation) {
                // SAFETY: this thread holds the claim.
                let outcome = catch_unwind(AssertUnwindSafe(|| unsafe { run_claimed(shared) }));
                if let Err(payload) = outcome {
                    *shared
                        .panic
                        .lock()
                        .unwrap_or_else(|poisoned| poisoned.into_inner()) = Some(payload);
                    shared.panicked.store(true, Ordering::Release);
                }
                shared.done.store(generation, Ordering::Release);
            }
            awake_since = Instant::now();
            spins = 0;
            continue;
        }
        spins += 1;
        // Reading the clock every spin would cost more than the spin.
        if spins.is_multiple_of(64) && awake_since.elapsed() >= SPIN_BEFORE_PARK {
            shared.sleeping.store(true, Ordering::SeqCst);
            if shared.generation.load(Ordering::SeqCst) == seen
                && !shared.stop.load(Ordering::SeqCst)
            {
                std::thread::park();
            }
            shared.sleeping.store(false, Ordering::SeqCst);
            awake_since = Instant::now();
            spins = 0;
            continue;
        }
        std::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_halves_run_once_and_return_their_results() {
        let mut pair = Pair::new();
        for round in 0..2_000u64 {
            let mut left = vec![0u64; 64];
            let mut right = vec![0u64; 64];
            let (a, b) = pair.join(
                true,
                || {
                    left.iter_mut().for_each(|x| *x += round);
                    left.iter().sum::<u64>()
                },
                || {
                    right.iter_mut().for_each(|x| *x += 2 * round);
                    right.iter().sum::<u64>()
                },
            );
            assert_eq!(a, 64 * round);
            assert_eq!(b, 128 * round);
            assert!(right.iter().all(|&x| x == 2 * round));
        }
    }

    #[test]
    fn a_join_after_the_helper_parked_still_runs() {
        let mut pair = Pair::new();
        let _ = pair.join(true, || 1, || 2);
        // Well past SPIN_BEFORE_PARK, so the helper is asleep (or the
        // caller takes the half itself): either way the join completes.
        std::thread::sleep(Duration::from_millis(5));
        for _ in 0..100 {
            assert_eq!(pair.join(true, || 3, || 4), (3, 4));
            std::thread::sleep(Duration::from_micros(300));
        }
    }

    #[test]
    fn the_helper_runs_halves_when_it_claims_them() {
        // A second half slow enough that the helper, awake after the
        // first join, claims it before the caller's quick first half ends.
        let mut pair = Pair::new();
        let _ = pair.join(true, || (), || ());
        let caller = std::thread::current().id();
        let mut elsewhere = 0;
        for _ in 0..200 {
            let ((), ran_on) = pair.join(
                true,
                || std::thread::sleep(Duration::from_micros(50)),
                || std::thread::current().id(),
            );
            if ran_on != caller {
                elsewhere += 1;
            }
        }
        if std::thread::available_parallelism().is_ok_and(|cores| cores.get() > 1) {
            assert!(elsewhere > 0, "the helper never ran a half");
        } else {
            assert_eq!(elsewhere, 0);
        }
    }

    #[test]
    fn a_panic_in_the_helpers_half_reaches_the_caller() {
        let mut pair = Pair::new();
        let _ = pair.join(true, || (), || ());
        let outcome = catch_unwind(AssertUnwindSafe(|| {
            pair.join(
                true,
                || std::thread::sleep(Duration::from_millis(2)),
                || panic!("half failed"),
            )
        }));
        assert!(outcome.is_err());
        // The pair still works after it.
        assert_eq!(pair.join(true, || 5, || 6), (5, 6));
    }
}
