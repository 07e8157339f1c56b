//! Which SIMD kernels this CPU can run, detected once.
//!
//! Every accelerated kernel has a portable twin that gives the same result
//! (bit-identical for the integer kernels); `VTP_PORTABLE=1` in the
//! environment forces the portable twins, and `VTP_NO_AVX512=1` the AVX2
//! kernels where AVX-512 ones exist, so tests and benchmarks can compare
//! the paths on one machine (what a CPU without AVX-512 runs).

use std::sync::OnceLock;

#[derive(Clone, Copy, Debug)]
struct Features {
    avx512_vbmi: bool,
    avx512_vnni: bool,
    avx512_fma: bool,
    avx2_fma: bool,
}

fn features() -> Features {
    static FEATURES: OnceLock<Features> = OnceLock::new();
    *FEATURES.get_or_init(|| {
        let set = |name: &str| std::env::var_os(name).is_some_and(|value| value != "0");
        detect(set("VTP_PORTABLE"), set("VTP_NO_AVX512"))
    })
}

#[cfg(target_arch = "x86_64")]
fn detect(portable: bool, no_avx512: bool) -> Features {
    let avx512 = !portable
        && !no_avx512
        && std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw");
    let avx2_fma = !portable
        && std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma");
    Features {
        avx512_vbmi: avx512 && std::arch::is_x86_feature_detected!("avx512vbmi"),
        avx512_vnni: avx512 && std::arch::is_x86_feature_detected!("avx512vnni"),
        avx512_fma: avx512 && avx2_fma && std::arch::is_x86_feature_detected!("avx512vl"),
        avx2_fma,
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect(_portable: bool, _no_avx512: bool) -> Features {
    Features {
        avx512_vbmi: false,
        avx512_vnni: false,
        avx512_fma: false,
        avx2_fma: false,
    }
}

/// AVX-512 with VBMI byte permutes (look-up tables).
pub fn has_avx512_vbmi() -> bool {
    features().avx512_vbmi
}

/// AVX-512 with VNNI u8 x i8 dot products (projection, Gram matrix).
pub fn has_avx512_vnni() -> bool {
    features().avx512_vnni
}

/// AVX-512 (with VL, so 32 registers for 256-bit values too) besides
/// AVX2 and FMA: f32 kernels that keep more sums in registers.
pub fn has_avx512_fma() -> bool {
    features().avx512_fma
}

/// AVX2 with FMA (f32 kernels).
pub fn has_avx2_fma() -> bool {
    features().avx2_fma
}

/// One line for reports: which kernels run here.
pub fn describe() -> String {
    let f = features();
    format!(
        "avx512-vnni: {}, avx512-vbmi: {}, avx512+fma: {}, avx2+fma: {}",
        f.avx512_vnni, f.avx512_vbmi, f.avx512_fma, f.avx2_fma
    )
}
