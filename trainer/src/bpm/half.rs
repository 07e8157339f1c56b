//! One half of a mini-batch: the memory its pass over its samples
//! leaves (gradient, scratch, error). Every batch is split in two halves
//! whose gradients are added; the second may run on a helper thread
//! (`vtp_policy::pair`), and is the same function into the same buffers
//! either way, so the weights' bits do not depend on where it ran.

use super::TrainingSet;
use super::kernel::{self, BatchScratch, Packed};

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
        if vtp_policy::cpu::has_avx512_fma() {
            // SAFETY: AVX-512 (F, VL), AVX2 and FMA were detected.
            unsafe { self.compute_avx512(weights, set, samples) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if vtp_policy::cpu::has_avx2_fma() {
            // SAFETY: AVX2 and FMA were detected.
            unsafe { self.compute_avx2(weights, set, samples) };
            return;
        }
        self.compute_body::<1, { kernel::BLOCK }>(weights, set, samples);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,avx512f,avx512vl")]
    fn compute_avx512(&mut self, weights: &Packed, set: &TrainingSet, samples: &[usize]) {
        self.compute_body::<{ kernel::AVX512_SAMPLES }, { kernel::AVX512_GROUPS }>(
            weights, set, samples,
        );
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn compute_avx2(&mut self, weights: &Packed, set: &TrainingSet, samples: &[usize]) {
        self.compute_body::<{ kernel::AVX2_SAMPLES }, { kernel::AVX2_GROUPS }>(
            weights, set, samples,
        );
    }

    /// `S`, `G`: samples side by side and lane groups at a time in the
    /// kernel ([`kernel::batch`]).
    #[inline(always)]
    pub(super) fn compute_body<const S: usize, const G: usize>(
        &mut self,
        weights: &Packed,
        set: &TrainingSet,
        samples: &[usize],
    ) {
        self.total = kernel::batch::<S, G>(
            weights,
            set,
            samples,
            &mut self.scratch,
            Some(&mut self.gradient),
        );
    }
}
