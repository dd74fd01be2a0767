//! CPU kernels: the matmul core (faer, sequential per tile) with fused epilogues, and
//! the element-wise math they need. Element-wise loops are written once as plain
//! slices and compiled for several instruction sets by `multiversion` (AVX-512,
//! AVX2+FMA, NEON; generic fallback), chosen at run time.
//!
//! Every kernel has a naive f64 reference in `crate::reference` and a test.

pub mod activation;
pub mod amx;
mod choice;
pub mod half;
pub mod linear;
pub mod norm;
pub mod peak;

pub use activation::{fast_exp, gelu, Activation};
pub use choice::{KernelChoice, KernelScope};
pub use linear::{Linear, MatmulPrecision};
pub use norm::{layer_norm_rows, LayerNorm};

/// Rows per tile: a tile's activations (≤ 256 × 128 f32 = 128 KiB) stay in L2
/// between the fused stages of a layer.
pub const TILE: usize = 256;

/// `dst ← src` (equal lengths) for short rows, without a library call. Neither
/// `copy_from_slice` nor an element loop will do: LLVM turns both into a `memcpy`
/// call per row (seen in profiles: 2 % of the step for 16-value rows), so the copy
/// is written as masked AVX-512 moves, or as volatile element stores (which the
/// compiler may not merge into a call) without AVX-512 or where the active
/// [`KernelChoice`] excludes it.
#[inline(always)]
pub fn copy_row(dst: &mut [f32], src: &[f32]) {
    let n = dst.len().min(src.len());
    #[cfg(target_arch = "x86_64")]
    if avx512_available() {
        // SAFETY: the CPU has AVX-512 F; both slices hold n values.
        unsafe { copy_row_avx512(&mut dst[..n], &src[..n]) };
        return;
    }
    for (a, b) in dst[..n].iter_mut().zip(&src[..n]) {
        // SAFETY: `a` is a valid, exclusive reference.
        unsafe { std::ptr::write_volatile(a, *b) };
    }
}

/// # Safety
/// The CPU has AVX-512 F; `dst.len() == src.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn copy_row_avx512(dst: &mut [f32], src: &[f32]) {
    use std::arch::x86_64::*;
    let n = dst.len();
    for c in (0..n).step_by(16) {
        let m = ((1u32 << (n - c).min(16)) - 1) as u16;
        // SAFETY: the masks keep the loads and stores inside both slices.
        unsafe {
            let v = _mm512_maskz_loadu_ps(m, src.as_ptr().add(c));
            _mm512_mask_storeu_ps(dst.as_mut_ptr().add(c), m, v);
        }
    }
}

/// Whether the active [`KernelChoice`] has streaming stores on.
#[inline(always)]
pub fn streaming_stores() -> bool {
    KernelChoice::active().streaming_stores
}

/// [`copy_row`] for rows that will not be read again soon: where the CPU has
/// AVX-512 and `dst` starts on a 64-byte line, non-temporal stores of its whole
/// lines (no read of each line before the write, no eviction of the working set;
/// a partial last line is stored normally). Call [`stream_fence`] before other
/// threads read the rows.
#[inline(always)]
pub fn stream_row(dst: &mut [f32], src: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if streaming_stores() && (dst.as_ptr() as usize).is_multiple_of(64) && avx512_available() {
        let n = dst.len().min(src.len());
        // SAFETY: the CPU has AVX-512 F; `dst` starts on a line (checked).
        unsafe { stream_lines_avx512(&mut dst[..n], &src[..n]) };
        return;
    }
    copy_row(dst, src);
}

/// Orders this thread's non-temporal stores before its later stores (so that a
/// thread synchronizing with it afterwards sees the rows).
#[inline(always)]
pub fn stream_fence() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `sfence` has no preconditions (SSE, part of x86-64).
    unsafe {
        std::arch::x86_64::_mm_sfence()
    };
}

/// # Safety
/// The CPU has AVX-512 F; `dst.len() == src.len()`, `dst` starts on a 64-byte line.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn stream_lines_avx512(dst: &mut [f32], src: &[f32]) {
    use std::arch::x86_64::*;
    let whole = dst.len() / 16 * 16;
    for c in (0..whole).step_by(16) {
        // SAFETY: 16 values of each slice from c; dst + c is on a line (dst is).
        unsafe {
            _mm512_stream_ps(
                dst.as_mut_ptr().add(c),
                _mm512_loadu_ps(src.as_ptr().add(c)),
            )
        };
    }
    // SAFETY: the CPU has AVX-512 F; both tails hold the same length.
    unsafe { copy_row_avx512(&mut dst[whole..], &src[whole..]) };
}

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

/// Whether the AVX-512 intrinsics kernels run: the CPU has the subsets they use
/// (F, BW, VL, DQ) and the active [`KernelChoice`] allows them. Some give their
/// portable versions' bits (LayerNorm, kNN), the rest agree within stated bounds
/// (GELU, exp; see docs/model.md); all are tested against the references.
#[inline]
pub fn avx512_available() -> bool {
    KernelChoice::active().allows(KernelSet::Avx512) && avx512_detected()
}

/// Whether the AVX2 + FMA intrinsics kernels may run (GELU, the edge logits, kNN):
/// the CPU has AVX2, FMA and POPCNT and the active [`KernelChoice`] allows them.
/// They serve CPUs without AVX-512 (an AVX-512 CPU takes its own kernels first); they
/// agree with the portable ones within the stated bounds.
#[inline]
pub fn avx2_fma_available() -> bool {
    KernelChoice::active().allows(KernelSet::Avx2Fma) && avx2_fma_detected()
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

/// The instruction-set family a kernel was compiled for, chosen once when a layer is
/// built (the encoder's convolutions hold one; see [`KernelSet::best`]). Every set
/// has the same arithmetic order within a tile; the SIMD sets fuse multiply-adds
/// (one rounding instead of two), so they agree with [`KernelSet::Portable`] within
/// a few ulps × the reduction length rather than bit for bit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelSet {
    /// AVX-512 F (+ BW, VL, DQ): 16-lane registers, masked tails.
    Avx512,
    /// AVX2 + FMA: 8-lane registers (AMD Zen 1–3, Intel Core without AVX-512).
    Avx2Fma,
    /// Plain Rust, compiled for the target's baseline (SSE2 on x86-64): any CPU.
    Portable,
}

impl KernelSet {
    /// Every set, fastest first (tests iterate over it and skip what the CPU lacks).
    pub const ALL: [KernelSet; 3] = [KernelSet::Avx512, KernelSet::Avx2Fma, KernelSet::Portable];

    /// The fastest set this CPU runs that the active [`KernelChoice`] allows.
    pub fn best() -> KernelSet {
        let choice = KernelChoice::active();
        KernelSet::ALL
            .into_iter()
            .find(|&s| choice.allows(s) && s.supported())
            .unwrap_or(KernelSet::Portable)
    }

    /// Position in [`KernelSet::ALL`] (0 = fastest).
    pub(crate) const fn rank(self) -> u8 {
        match self {
            KernelSet::Avx512 => 0,
            KernelSet::Avx2Fma => 1,
            KernelSet::Portable => 2,
        }
    }

    /// Whether this CPU has the instructions the set's kernels use (whatever the
    /// active [`KernelChoice`] says: tests force a set explicitly).
    pub fn supported(self) -> bool {
        match self {
            KernelSet::Avx512 => avx512_detected(),
            KernelSet::Avx2Fma => avx2_fma_detected(),
            KernelSet::Portable => true,
        }
    }

    /// The set named `name` (as [`KernelSet::name`] writes it).
    pub fn from_name(name: &str) -> Option<KernelSet> {
        KernelSet::ALL.into_iter().find(|s| s.name() == name)
    }

    /// Short name for reports and bench JSON (`avx512`, `avx2`, `portable`).
    pub fn name(self) -> &'static str {
        match self {
            KernelSet::Avx512 => "avx512",
            KernelSet::Avx2Fma => "avx2",
            KernelSet::Portable => "portable",
        }
    }

    /// What a CPU needs for the set, for "skipped" messages.
    pub fn requirement(self) -> &'static str {
        match self {
            KernelSet::Avx512 => "AVX-512 F/BW/VL/DQ",
            KernelSet::Avx2Fma => "AVX2 + FMA + POPCNT",
            KernelSet::Portable => "nothing",
        }
    }
}

/// The CPU has AVX2, FMA and POPCNT (checked once; every AVX2 CPU has POPCNT, which
/// the AVX2 kNN counts lanes with).
pub(crate) fn avx2_fma_detected() -> bool {
    static DETECTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DETECTED.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
                && std::arch::is_x86_feature_detected!("popcnt")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn copy_row_copies_every_length_and_nothing_else() {
        for n in 0..40 {
            let src: Vec<f32> = (0..n).map(|i| i as f32 + 0.5).collect();
            let mut dst = vec![-1f32; n + 3];
            super::copy_row(&mut dst[1..n + 1], &src);
            assert_eq!(&dst[1..n + 1], &src[..], "n = {n}");
            assert_eq!([dst[0], dst[n + 1], dst[n + 2]], [-1.0; 3], "n = {n}");
        }
    }

    /// Non-temporal or not (on a line or off it, streaming on or off), the rows
    /// arrive whole and nothing past them is written.
    #[test]
    fn stream_row_copies_every_length_on_and_off_lines() {
        for on in [true, false] {
            let _choice = super::KernelChoice {
                streaming_stores: on,
                ..Default::default()
            }
            .enter();
            for offset in [0, 1, 16] {
                for n in 0..70 {
                    let src: Vec<f32> = (0..n).map(|i| i as f32 - 7.25).collect();
                    let mut buf = crate::aligned::AlignedVec::<f32>::zeroed(offset + n + 3);
                    buf.iter_mut().for_each(|v| *v = -1.0);
                    super::stream_row(&mut buf[offset..offset + n], &src);
                    super::stream_fence();
                    assert_eq!(
                        &buf[offset..offset + n],
                        &src[..],
                        "n = {n}, offset {offset}"
                    );
                    assert!(buf[..offset].iter().all(|&v| v == -1.0));
                    assert!(buf[offset + n..].iter().all(|&v| v == -1.0));
                }
            }
        }
    }
}
