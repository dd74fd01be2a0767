//! CPU kernels: the matmul core (faer, sequential per tile) with fused epilogues, and
//! the element-wise math they need. Element-wise loops are written once as plain
//! slices and compiled for several instruction sets by `multiversion` (AVX-512,
//! AVX2+FMA, NEON; generic fallback), chosen at run time.
//!
//! Every kernel has a naive f64 reference in `crate::reference` and a test.

pub mod activation;
pub mod amx;
pub mod half;
pub mod linear;
pub mod norm;
pub mod peak;

pub use activation::{fast_exp, gelu, Activation};
pub use linear::{Linear, MatmulPrecision};
pub use norm::{layer_norm_rows, LayerNorm};

/// Rows per tile: a tile's activations (≤ 256 × 128 f32 = 128 KiB) stay in L2
/// between the fused stages of a layer.
pub const TILE: usize = 256;

/// Hint the CPU to fetch `data` into L1 (one request per 64-byte line); for rows
/// whose address is known a few iterations before they are read (gathers by index,
/// which the hardware prefetcher cannot predict). A no-op where there is no hint.
#[inline(always)]
pub fn prefetch(data: &[f32]) {
    prefetch_raw(data.as_ptr(), data.len());
}

/// [`prefetch`] of `floats` values from `p`, for memory the caller also holds
/// mutably (a prefetch reads nothing the program can observe; `p` need not even be
/// valid).
#[inline(always)]
pub fn prefetch_raw(p: *const f32, floats: usize) {
    // Every line the range touches (a row need not start on a line).
    #[cfg(target_arch = "x86_64")]
    {
        let (start, end) = (p as usize & !63, p as usize + 4 * floats);
        for line in (start..end).step_by(64) {
            // SAFETY: a prefetch never faults and does not change memory.
            unsafe {
                std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                    line as *const i8,
                )
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (p, floats);
}

static PORTABLE_ONLY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether the AVX-512 intrinsics kernels run: the CPU has the subsets they use
/// (F, BW, VL, DQ) and [`set_portable_kernels`] has not turned them off. Some give
/// their portable versions' bits (LayerNorm, kNN), the rest agree within stated
/// bounds (GELU, exp; see docs/model.md); all are tested against the references.
pub fn avx512_available() -> bool {
    !PORTABLE_ONLY.load(std::sync::atomic::Ordering::Relaxed) && avx512_detected()
}

/// The CPU has AVX-512 F, BW, VL and DQ (checked once), whatever the switch says.
pub(crate) fn avx512_detected() -> bool {
    static DETECTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DETECTED.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("avx512vl")
                && std::arch::is_x86_feature_detected!("avx512dq")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

/// Process-wide: run the portable kernels even where AVX-512 is present (for tests
/// of the code other CPUs run, and comparisons). Affects kernels chosen after the
/// call; grids made earlier keep their choice (see `KnnGrid::set_portable`).
pub fn set_portable_kernels(portable: bool) {
    PORTABLE_ONLY.store(portable, std::sync::atomic::Ordering::Relaxed);
}
