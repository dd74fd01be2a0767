//! BF16 matmul on Intel AMX tiles (Sapphire Rapids and later): `out {=, +=} x·W`
//! with x rounded to bf16, W prepacked in bf16 and f32 accumulation.
//!
//! Why: the dynamics' matmuls have K = 16…128 and reach ~45 % of the f32 FMA peak
//! (faer); one `tdpbf16ps` does 16·16·32 multiply-adds, 16× an AVX-512 FMA's work.
//! The price is bf16 rounding of both operands (relative 2⁻⁹ each, accumulation
//! stays f32): tested against the f64 reference with a bf16 bound, and opt-in
//! (`MatmulPrecision::Bf16`); the f32 path is the reference and the default.
//!
//! Layout: tiles of 16 rows × 64 bytes. A tile = 16 rows of x × 32 k (bf16);
//! B tile = 16 k-pairs × 16 columns (VNNI: pairs of consecutive k per column);
//! C tile = 16 × 16 f32. A call computes 32 × 32 blocks of `out` with 2 A, 2 B and
//! 4 C tiles (all 8 registers), loading C from `out` for `+=` so accumulation
//! costs nothing extra. Rows are converted to bf16 32 at a time on the stack.
//!
//! The instructions are written as inline assembly: Rust's AMX intrinsics are not
//! stable. Linux hands out AMX state only on request (`arch_prctl`), once per process.

// Off x86-64 only the portable fallbacks of this module are reached.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code, unused_variables))]

use std::sync::OnceLock;

use crate::aligned::AlignedVec;

/// Largest K (after padding to 32) a packed weight may have.
pub const MAX_K: usize = 512;

/// Whether a matmul with this K fits the kernel (K padded to 32 ≤ [`MAX_K`]).
pub fn fits(k: usize) -> bool {
    k.div_ceil(32) * 32 <= MAX_K
}

/// Whether this CPU and OS run AMX-BF16 (checked once; requests the tile state).
pub fn available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(detect)
}

#[cfg(target_arch = "x86_64")]
fn detect() -> bool {
    use std::arch::x86_64::__cpuid_count;
    let leaf7 = __cpuid_count(7, 0);
    let (amx_bf16, amx_tile) = (leaf7.edx >> 22 & 1 == 1, leaf7.edx >> 24 & 1 == 1);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    // The conversion and staging loops use AVX-512 (with BF16): present on every
    // AMX CPU so far, checked all the same.
    let avx512 = super::avx512_detected() && std::arch::is_x86_feature_detected!("avx512bf16");
    avx512 && request_tile_state()
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> bool {
    false
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_state() -> bool {
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: the arch_prctl syscall (158) only changes this process's permission to
    // use the AMX tile state; no memory is passed.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") 158i64 => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack)
        );
    }
    ret == 0
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_tile_state() -> bool {
    false
}

/// f32 → bf16, round to nearest even (inputs are finite).
#[inline(always)]
pub fn to_bf16(v: f32) -> u16 {
    let b = v.to_bits();
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// bf16 → f32 (exact).
#[inline(always)]
pub fn from_bf16(v: u16) -> f32 {
    f32::from_bits((v as u32) << 16)
}

/// A `[k, n]` weight in bf16 B-tile layout, k padded to 32 and n to 32.
#[derive(Clone, Debug)]
pub struct PackedBf16 {
    /// Rows of the weight (the inputs), before padding.
    pub k: usize,
    /// Columns of the weight (the outputs), before padding.
    pub n: usize,
    kp: usize,
    np: usize,
    /// Tile (column tile ct, k step ks) at `((ct·ksteps + ks)·16)·32` u16, 64-byte
    /// rows, each on a cache line.
    data: AlignedVec<u16>,
}

impl PackedBf16 {
    /// From a row-major `[k, n]` f32 matrix.
    pub fn pack(w: &[f32], k: usize, n: usize) -> Self {
        assert_eq!(w.len(), k * n);
        let (kp, np) = (k.div_ceil(32) * 32, n.div_ceil(32) * 32);
        assert!(kp <= MAX_K, "K {k} above the AMX kernel's {MAX_K}");
        let ksteps = kp / 32;
        let mut data = AlignedVec::zeroed(kp * np);
        for ct in 0..np / 16 {
            for ks in 0..ksteps {
                let tile = (ct * ksteps + ks) * 16 * 32;
                for r in 0..16 {
                    for c in 0..16 {
                        for p in 0..2 {
                            let (kk, col) = (ks * 32 + 2 * r + p, ct * 16 + c);
                            if kk < k && col < n {
                                data[tile + r * 32 + c * 2 + p] = to_bf16(w[kk * n + col]);
                            }
                        }
                    }
                }
            }
        }
        PackedBf16 { k, n, kp, np, data }
    }

    /// K padded to a multiple of 32: the row length of bf16 activations for
    /// [`matmul_bf16_input`].
    pub fn padded_k(&self) -> usize {
        self.kp
    }

    fn tile(&self, ct: usize, ks: usize) -> *const u16 {
        let ksteps = self.kp / 32;
        self.data[(ct * ksteps + ks) * 16 * 32..].as_ptr()
    }
}

/// Palette-1 tile configuration: 8 tiles of 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

impl TileConfig {
    fn full() -> Self {
        let mut c = [0u8; 64];
        c[0] = 1; // palette
        for t in 0..8 {
            c[16 + 2 * t] = 64; // bytes per row (u16 little endian)
            c[48 + t] = 16; // rows
        }
        TileConfig(c)
    }
}

/// `out (rows × n) {=, +=} bf16(x) (rows × k) · W`; `add` selects `+=`.
/// Panics unless [`available`] (callers check it when choosing the path).
pub fn matmul(x: &[f32], w: &PackedBf16, out: &mut [f32], add: bool) {
    matmul_with(x, w, out, if add { Start::Out } else { Start::Zero });
}

/// `out (rows × n) = base + bf16(x) (rows × k) · W`: the residual form without a
/// copy of `base` into `out` first (the C tiles load from `base`).
pub fn matmul_onto(x: &[f32], w: &PackedBf16, base: &[f32], out: &mut [f32]) {
    assert!(base.len() >= x.len() / w.k * w.n);
    matmul_with(x, w, out, Start::Base(base));
}

/// What the accumulators start from: zero, `out`'s values, or a separate base.
#[derive(Clone, Copy)]
pub enum Start<'a> {
    /// From zero: `out = a · W`.
    Zero,
    /// From `out`'s values: `out += a · W`.
    Out,
    /// From this slice (`rows × n`, row-major): `out = base + a · W`.
    Base(&'a [f32]),
}

/// `out (rows × n) = start + a · W` for `a` already in bf16: rows of `w.k` padded
/// with zeros to a multiple of 32 (see [`PackedBf16::padded_k`]).
/// Skips the conversion (and an f32 pass over `a`) where the producer of the
/// activations can write bf16 directly.
pub fn matmul_bf16_input(a: &[u16], w: &PackedBf16, out: &mut [f32], start: Start<'_>) {
    assert!(available(), "AMX matmul called on a CPU/OS without AMX");
    let rows = a.len() / w.kp;
    assert!(out.len() >= rows * w.n);
    if let Start::Base(b) = start {
        assert!(b.len() >= rows * w.n);
    }
    if rows == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    // SAFETY: as in `matmul_with`; `a` holds `rows` rows of kp.
    unsafe {
        matmul_tiles(Input::Bf16(&a[..rows * w.kp]), w, out, rows, start)
    }
}

/// The activations of a matmul: f32 (converted 32 rows at a time) or bf16 rows
/// padded to kp.
#[derive(Clone, Copy)]
enum Input<'a> {
    F32(&'a [f32]),
    Bf16(&'a [u16]),
}

fn matmul_with(x: &[f32], w: &PackedBf16, out: &mut [f32], start: Start<'_>) {
    assert!(available(), "AMX matmul called on a CPU/OS without AMX");
    let (k, n) = (w.k, w.n);
    let rows = x.len() / k;
    assert!(out.len() >= rows * n);
    if rows == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AMX is available (checked above); every tile access stays inside the
    // stack buffers, the packed weight, or the `rows × n` ranges of `out` and
    // `base` (partial blocks go through the staging buffer).
    unsafe {
        matmul_tiles(Input::F32(x), w, out, rows, start)
    }
}

// `detect` checked the AVX-512 subsets the conversion and staging loops use.
/// # Safety
/// The CPU has AMX-BF16 and AVX-512 F/BW/VL/BF16 (`detect`), the thread may use AMX
/// tiles, and `out` / the inputs have the shapes the safe callers check.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
unsafe fn matmul_tiles(
    input: Input<'_>,
    w: &PackedBf16,
    out: &mut [f32],
    rows: usize,
    start: Start<'_>,
) {
    let (k, n, kp) = (w.k, w.n, w.kp);
    let add = !matches!(start, Start::Zero);
    // One pointer into `out` for every access below; the accumulators load from
    // `out` itself or from `base` (when `add`).
    let out_ptr = out.as_mut_ptr();
    let c_src_ptr: *const f32 = match start {
        Start::Base(b) => b.as_ptr(),
        _ => out_ptr,
    };
    let ksteps = kp / 32;
    configure_tiles();
    // 32 rows of x in bf16, k padded with zeros; rows past the end stay zero. On a
    // cache line, as the tile loads need (see `crate::aligned`).
    #[repr(C, align(64))]
    struct Rows([u16; 32 * MAX_K]);
    let mut a_buf = std::mem::MaybeUninit::<Rows>::uninit();
    // SAFETY: every element of the first 32·kp is written below before a tile load.
    let a = &mut (*a_buf.as_mut_ptr()).0;
    let a_stride = kp * 2;
    let mut stage = Staging([0f32; 32 * 32]); // 4 KiB: only partial blocks use it
    for r0 in (0..rows).step_by(32) {
        let rb = (rows - r0).min(32);
        let tile_rows = if rb <= 16 { 16 } else { 32 };
        let a_ptr: *const u16 = match input {
            // bf16 rows that fill their tiles are read in place.
            Input::Bf16(xb) if rb == tile_rows => xb.as_ptr().add(r0 * kp),
            Input::Bf16(xb) => {
                for r in 0..tile_rows {
                    let dst = &mut a[r * kp..(r + 1) * kp];
                    if r < rb {
                        dst.copy_from_slice(&xb[(r0 + r) * kp..(r0 + r + 1) * kp]);
                    } else {
                        dst.fill(0);
                    }
                }
                a.as_ptr()
            }
            Input::F32(x) => {
                // The next block's input rows (often token rows on their way from
                // memory).
                let next = ((r0 + 32) * k).min(x.len());
                super::prefetch(&x[next..((r0 + 64) * k).min(x.len())]);
                for r in 0..tile_rows {
                    let dst = &mut a[r * kp..(r + 1) * kp];
                    if r < rb {
                        row_to_bf16(&x[(r0 + r) * k..(r0 + r + 1) * k], dst);
                    } else {
                        dst.fill(0);
                    }
                }
                a.as_ptr()
            }
        };
        for c0 in (0..w.np).step_by(32) {
            let direct = (rb == 32 || rb == 16) && c0 + 32 <= n;
            let (c_ptr, c_load, c_stride) = if direct {
                let at = r0 * n + c0;
                (out_ptr.add(at), c_src_ptr.add(at), n * 4)
            } else {
                let s = &mut stage.0;
                for r in 0..32 {
                    for c in 0..32 {
                        s[r * 32 + c] = if add && r < rb && c0 + c < n {
                            *c_src_ptr.add((r0 + r) * n + c0 + c)
                        } else {
                            0.0
                        };
                    }
                }
                (s.as_mut_ptr(), s.as_ptr(), 32 * 4)
            };
            if rb <= 16 {
                // One row tile: half the tiles, no work on padding rows.
                block_16x32(
                    c_ptr,
                    c_load,
                    c_stride,
                    add || !direct,
                    a_ptr,
                    a_stride,
                    w,
                    c0,
                    ksteps,
                );
            } else {
                block_32x32(
                    c_ptr,
                    c_load,
                    c_stride,
                    add || !direct,
                    a_ptr,
                    a_stride,
                    w,
                    c0,
                    ksteps,
                );
            }
            if !direct {
                let s = &stage.0;
                for r in 0..rb {
                    for c in 0..32.min(n.saturating_sub(c0)) {
                        *out_ptr.add((r0 + r) * n + c0 + c) = s[r * 32 + c];
                    }
                }
            }
        }
    }
}

/// `dst` (a multiple of 32 long) ← bf16(`src`), zero past `src`'s end: one
/// `vcvtne2ps2bf16` per 32 values (round to nearest even, as [`to_bf16`]; it also
/// flushes subnormal inputs to zero).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
fn row_to_bf16(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let k = src.len();
    for c in (0..dst.len()).step_by(32) {
        let lanes = |from: usize| {
            let n = k.saturating_sub(from).min(16);
            ((1u32 << n) - 1) as u16
        };
        // SAFETY: masked loads read only src[c..k]; the store writes dst[c..c + 32].
        unsafe {
            let lo = _mm512_maskz_loadu_ps(lanes(c), src.as_ptr().wrapping_add(c));
            let hi = _mm512_maskz_loadu_ps(lanes(c + 16), src.as_ptr().wrapping_add(c + 16));
            let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(dst[c..c + 32].as_mut_ptr().cast(), v);
        }
    }
}

thread_local! {
    /// Whether this thread has loaded the tile configuration.
    static CONFIGURED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Loads the (one, fixed) tile configuration once per thread. `ldtilecfg` +
/// `tilerelease` per call cost ~700 cycles — more than a 16×32×32 product (the
/// encoder's Winograd GEMMs make ~40 k such calls per layer) — so the configuration
/// stays loaded; the OS saves and restores tile state with the thread's other
/// registers. Nothing else in the process uses AMX.
///
/// # Safety
/// The CPU has AMX and the OS has granted this thread the tile state (`detect`).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn configure_tiles() {
    if !CONFIGURED.get() {
        let cfg = TileConfig::full();
        std::arch::asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack));
        CONFIGURED.set(true);
    }
}

/// Releases this thread's AMX tile configuration (`tilerelease`) where an AMX
/// matmul loaded it; a no-op (one thread-local read) on threads that never ran one,
/// on CPUs without AMX and with f32 matmuls. The next AMX matmul on the thread loads
/// the configuration again (~700 cycles once). For the C ABI, whose calls run on the
/// caller's thread as pool thread 0: it releases the configuration before returning
/// so that nothing of the library's AMX state stays on a thread the library does not
/// own (the pool's workers keep theirs).
pub fn release_tiles() {
    #[cfg(target_arch = "x86_64")]
    if CONFIGURED.get() {
        // SAFETY: the flag is set only after `ldtilecfg` ran on this thread, so AMX
        // is present and the OS granted tile state; `tilerelease` has no operands.
        unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
        CONFIGURED.set(false);
    }
}

/// Whether this thread holds a tile configuration loaded by an AMX matmul.
pub fn tiles_configured() -> bool {
    CONFIGURED.get()
}

/// C (32 × 32 at `c_ptr`, row stride `c_stride` bytes) = (0 or the C block at
/// `c_load`, same stride) + A (32 rows at `a`, stride `a_stride` bytes) · W columns
/// c0..c0+32.
///
/// # Safety
/// Tiles configured on this thread ([`configure_tiles`]); every pointer is valid for
/// the 32 rows × 32 columns (A: the packed K depth) it addresses at its stride.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn block_32x32(
    c_ptr: *mut f32,
    c_load: *const f32,
    c_stride: usize,
    load_c: bool,
    a: *const u16,
    a_stride: usize,
    w: &PackedBf16,
    c0: usize,
    ksteps: usize,
) {
    use std::arch::asm;
    let kp = w.kp;
    let c_lo = c_ptr.add(16 * c_stride / 4);
    if load_c {
        let l_lo = c_load.add(16 * c_stride / 4);
        asm!(
            "tileloadd tmm0, [{p} + {s}*1]",
            "tileloadd tmm1, [{q} + {s}*1]",
            "tileloadd tmm2, [{r} + {s}*1]",
            "tileloadd tmm3, [{t} + {s}*1]",
            p = in(reg) c_load,
            q = in(reg) c_load.add(16),
            r = in(reg) l_lo,
            t = in(reg) l_lo.add(16),
            s = in(reg) c_stride,
            options(nostack, readonly)
        );
    } else {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
    }
    let (ct0, ct1) = (c0 / 16, c0 / 16 + 1);
    for ks in 0..ksteps {
        let a0 = a.add(ks * 32);
        let a1 = a0.add(16 * kp);
        asm!(
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm5, [{a1} + {sa}*1]",
            "tileloadd tmm6, [{b0} + {sb}*1]",
            "tileloadd tmm7, [{b1} + {sb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            a0 = in(reg) a0,
            a1 = in(reg) a1,
            b0 = in(reg) w.tile(ct0, ks),
            b1 = in(reg) w.tile(ct1, ks),
            sa = in(reg) a_stride,
            sb = in(reg) 64usize,
            options(nostack, readonly)
        );
    }
    asm!(
        "tilestored [{p} + {s}*1], tmm0",
        "tilestored [{q} + {s}*1], tmm1",
        "tilestored [{r} + {s}*1], tmm2",
        "tilestored [{t} + {s}*1], tmm3",
        p = in(reg) c_ptr,
        q = in(reg) c_ptr.add(16),
        r = in(reg) c_lo,
        t = in(reg) c_lo.add(16),
        s = in(reg) c_stride,
        options(nostack)
    );
}

/// As [`block_32x32`] for 16 rows (tiles 0, 1 = C, 4 = A, 6, 7 = B).
///
/// # Safety
/// As [`block_32x32`], for 16 rows.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn block_16x32(
    c_ptr: *mut f32,
    c_load: *const f32,
    c_stride: usize,
    load_c: bool,
    a: *const u16,
    a_stride: usize,
    w: &PackedBf16,
    c0: usize,
    ksteps: usize,
) {
    use std::arch::asm;
    if load_c {
        asm!(
            "tileloadd tmm0, [{p} + {s}*1]",
            "tileloadd tmm1, [{q} + {s}*1]",
            p = in(reg) c_load,
            q = in(reg) c_load.add(16),
            s = in(reg) c_stride,
            options(nostack, readonly)
        );
    } else {
        asm!("tilezero tmm0", "tilezero tmm1", options(nostack, nomem));
    }
    let (ct0, ct1) = (c0 / 16, c0 / 16 + 1);
    for ks in 0..ksteps {
        asm!(
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm6, [{b0} + {sb}*1]",
            "tileloadd tmm7, [{b1} + {sb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            a0 = in(reg) a.add(ks * 32),
            b0 = in(reg) w.tile(ct0, ks),
            b1 = in(reg) w.tile(ct1, ks),
            sa = in(reg) a_stride,
            sb = in(reg) 64usize,
            options(nostack, readonly)
        );
    }
    asm!(
        "tilestored [{p} + {s}*1], tmm0",
        "tilestored [{q} + {s}*1], tmm1",
        p = in(reg) c_ptr,
        q = in(reg) c_ptr.add(16),
        s = in(reg) c_stride,
        options(nostack)
    );
}

#[repr(C, align(64))]
struct Staging([f32; 32 * 32]);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn reference(x: &[f32], w: &[f32], k: usize, n: usize, init: &[f32]) -> Vec<f64> {
        let rows = x.len() / k;
        let mut out: Vec<f64> = init.iter().map(|&v| v as f64).collect();
        for r in 0..rows {
            for c in 0..n {
                let mut s = 0f64;
                for i in 0..k {
                    s += from_bf16(to_bf16(x[r * k + i])) as f64
                        * from_bf16(to_bf16(w[i * n + c])) as f64;
                }
                out[r * n + c] += s;
            }
        }
        out
    }

    #[test]
    fn bf16_rounding_is_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3F80);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
        // 1 + 2⁻⁸ is halfway between bf16 1 and 1 + 2⁻⁷: ties to even (1).
        assert_eq!(from_bf16(to_bf16(1.0 + 1.0 / 256.0)), 1.0);
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 / 512.0)), 1.0 + 1.0 / 128.0);
    }

    /// Against f64 sums of the same bf16-rounded operands: only the f32
    /// accumulation order differs, so the bound is f32-tight (1e-5 normalized).
    #[test]
    #[cfg_attr(
        not(hdvpd_host_amx_bf16),
        ignore = "needs AMX-BF16 (this CPU lacks it)"
    )]
    fn amx_matches_reference_on_awkward_shapes() {
        assert!(
            available(),
            "the CPU has AMX-BF16 but the runtime does not use it"
        );
        let mut rng = SplitMix64::new(11);
        for &(rows, k, n) in &[
            (1, 3, 1),
            (31, 16, 64),
            (32, 64, 128),
            (33, 64, 64),
            (256, 128, 64),
            (70, 74, 32),
            (5, 26, 3),
            (100, 200, 48),
            (16, 96, 48),
            (16, 32, 32),
        ] {
            for add in [false, true] {
                let x: Vec<f32> = (0..rows * k)
                    .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
                    .collect();
                let w: Vec<f32> = (0..k * n)
                    .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
                    .collect();
                let init: Vec<f32> = (0..rows * n)
                    .map(|_| if add { rng.next_f64() as f32 } else { 0.0 })
                    .collect();
                let packed = PackedBf16::pack(&w, k, n);
                let mut out = if add {
                    init.clone()
                } else {
                    vec![f32::NAN; rows * n]
                };
                matmul(&x, &packed, &mut out, add);
                let want = reference(&x, &w, k, n, &init);
                let (mut num, mut den) = (0f64, 0f64);
                for (o, r) in out.iter().zip(&want) {
                    num += (*o as f64 - r).powi(2);
                    den += r * r;
                }
                let err = (num / den.max(1e-30)).sqrt();
                assert!(
                    err < 1e-5,
                    "{rows}×{k}×{n} add={add}: normalized error {err}"
                );
                // From bf16 rows (k padded to 32 with zeros): the bits of the f32 input.
                let kp = packed.padded_k();
                let mut xb = vec![0u16; rows * kp];
                for r in 0..rows {
                    for i in 0..k {
                        xb[r * kp + i] = to_bf16(x[r * k + i]);
                    }
                }
                let mut from_bf16_rows = if add {
                    init.clone()
                } else {
                    vec![f32::NAN; rows * n]
                };
                let start = if add { Start::Out } else { Start::Zero };
                matmul_bf16_input(&xb, &packed, &mut from_bf16_rows, start);
                let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&from_bf16_rows),
                    bits(&out),
                    "{rows}×{k}×{n} bf16 rows"
                );
                if add {
                    // From a separate base: the same bits as `+=` onto a copy of it.
                    let mut onto = vec![f32::NAN; rows * n];
                    matmul_onto(&x, &packed, &init, &mut onto);
                    assert_eq!(bits(&onto), bits(&out), "{rows}×{k}×{n} onto");
                }
            }
        }
    }
}
