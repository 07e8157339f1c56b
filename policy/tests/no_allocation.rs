//! `Policy::step` allocates nothing of its own once warm: the 30 Hz loop
//! must not depend on the allocator. Counted with a wrapping global
//! allocator. The step's halves run on the policy's own helper thread,
//! which allocates nothing per step. The one allocation left is rayon's,
//! for f32 playback's goal residual (its frame is projected again on
//! rayon's pool): jobs submitted from a thread outside the pool go through
//! its global injector queue, which allocates a block per 63 jobs. The
//! bound below allows exactly that, and nothing for int8 playback.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use vtp_policy::{ComponentPrecision, Policy};
use vtp_proto::{
    BpmParams, Envelope, Goal, GoalResidual, ImageSize, LightingMeasure, Model, Network,
    NoveltyReference, PcaBasis, Preprocessing, StopReason, Termination, TrainingMeta,
};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, pointer: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(pointer, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn model(image: ImageSize, n: usize, preprocessing: Preprocessing) -> Model {
    let d = image.pixels();
    let inputs = n + 2;
    let hidden = 8;
    Model {
        image,
        preprocessing,
        pca: PcaBasis {
            component_count: n as u32,
            mean: vec![100.0; d],
            components: (0..n * d).map(|i| ((i % 7) as f32 - 3.0) * 1e-3).collect(),
            eigenvalues: vec![1.0; n],
            total_variance: n as f32,
        },
        network: Network {
            inputs: inputs as u32,
            hidden: hidden as u32,
            outputs: 2,
            hidden_weights: vec![0.01; hidden * inputs],
            hidden_bias: vec![0.0; hidden],
            output_weights: vec![0.1; 2 * hidden],
            output_bias: vec![0.0; 2],
            input_mean: vec![0.0; inputs],
            input_scale: vec![1.0; inputs],
            output_mean: vec![0.0; 2],
            output_scale: vec![1.0; 2],
        },
        // Eq. 3 holds on every view, so every step measures the goal
        // residual too.
        termination: Termination {
            score_threshold: f32::MAX,
            position_threshold_mm: f32::MAX,
            goals: vec![Goal {
                scores: vec![0.0; n],
                hand_mm: [0.0, 0.0],
            }],
        },
        novelty: NoveltyReference {
            sample_count: 3,
            samples: vec![0.0; 3 * n],
            spread: 1.0,
            stop_threshold: 0.5,
        },
        envelope: Envelope {
            max_step_mm: 1.0,
            hand_min_mm: [0.0, 0.0],
            hand_max_mm: [1.0, 1.0],
        },
        training: TrainingMeta {
            frames: 3,
            training_images: 3,
            demonstrations: 1,
            lighting: LightingMeasure::None,
            bpm: BpmParams::default(),
            epochs: 1,
            final_residual: 0.0,
            stop_reason: StopReason::Converged,
            pca_seconds: 0.0,
            bpm_seconds: 0.0,
            trainer_version: "test".into(),
        },
        probes: Vec::new(),
        calibration: None,
        goal_residual: Some(GoalResidual {
            floor: 1.0,
            threshold: 1e9,
        }),
    }
}

#[test]
fn a_warm_policy_step_allocates_nothing() {
    let image = ImageSize::VGA;
    let frame: Vec<u8> = (0..image.pixels()).map(|i| (i % 251) as u8).collect();
    for preprocessing in [Preprocessing::None, Preprocessing::Normalize] {
        for precision in [ComponentPrecision::Int8, ComponentPrecision::F32] {
            let mut policy = Policy::new(&model(image, 10, preprocessing), precision).unwrap();
            // Warm up: the helper and the thread pool start on first use.
            for _ in 0..3 {
                policy.step(&frame, [0.0, 0.0], [0.0, 0.0]).unwrap();
            }
            let steps: usize = 252;
            let before = ALLOCATIONS.load(Ordering::SeqCst);
            for _ in 0..steps {
                std::hint::black_box(policy.step(&frame, [0.1, 0.0], [0.0, 0.0]).unwrap());
            }
            let allocated = ALLOCATIONS.load(Ordering::SeqCst) - before;
            // Int8 playback: none. F32: one rayon job per step for the goal
            // residual's halves (every step here measures it); 63 jobs per
            // injector block.
            let allowed = match precision {
                ComponentPrecision::Int8 => 0,
                ComponentPrecision::F32 => steps.div_ceil(63) + 1,
            };
            assert!(
                allocated <= allowed,
                "{preprocessing:?} {precision:?}: {allocated} allocations in {steps} steps (allowed: {allowed})"
            );
        }
    }
}
