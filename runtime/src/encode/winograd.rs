//! 3×3 convolution by Winograd F(2×2, 3×3): 16 multiplies per 2×2 output tile and
//! channel pair instead of 36 (2.25× fewer), same fused bias + ReLU and the same
//! outputs (plain / pooled / upsampled) as [`super::conv::Conv3x3`].
//!
//! Per task (one row of 2×2 output tiles, a chunk of [`CHUNK`] tiles): transform the
//! 4×4 input patches `V = Bᵀ d B` into per-thread scratch `[16][tiles][cin]`, run 16
//! small GEMMs `M_ξ = V_ξ · U_ξ` (`U = G g Gᵀ` packed at load), then `Y = Aᵀ M A`,
//! bias, ReLU, emit. F(2,3) with interpolation points 0, ±1, ∞ has transforms of
//! 0/±1/½ entries, so its rounding error stays at a few ulps × C_in (tested against
//! the f64 direct convolution with the same tolerance as the direct kernel).
//!
//! Kernel sets ([`KernelSet`], chosen at construction): AVX-512 (16 lanes, masked
//! tails), AVX2 + FMA (`encode/fma_avx2.rs`: 8 lanes, the GEMMs as 12-accumulator
//! tiles over all of a chunk's rows at once), portable. The transforms are the same
//! additions in every set (same bits); the GEMMs' FMAs round once per step where the
//! portable loop rounds twice.

use super::conv::{FeatureMap, Output, Sink};
use crate::aligned::AlignedVec;
use crate::kernels::amx::{self, PackedBf16};
use crate::kernels::{KernelSet, MatmulPrecision};
use crate::parallel::{run_with_scratch, ThreadPool};
use crate::scratch::PerThread;

/// Output tiles per task.
pub const CHUNK: usize = 16;

struct Block {
    co0: usize,
    width: usize,
}

/// A 3×3 conv (padding 1, fused bias + ReLU) by Winograd F(2×2, 3×3), weights transformed and
/// packed once at construction.
pub struct Winograd3x3 {
    cin: usize,
    cout: usize,
    blocks: Vec<Block>,
    /// `[ξ][block][ci][width]`, blocks concatenated per ξ.
    packed: Vec<f32>,
    bias: Vec<f32>,
    kernels: KernelSet,
    /// `U_ξ` `[cin, cout_pad]` in bf16 AMX layout, one per ξ, while the layer runs
    /// in bf16.
    amx: Option<Vec<PackedBf16>>,
    /// Whether the output goes through ReLU (the U-Net's layers) or not (the
    /// trainer's input-gradient convolution).
    relu: bool,
}

/// Per-thread scratch: transformed inputs and products for one chunk.
pub struct WinogradScratch {
    v: AlignedVec<f32>,
    /// The AMX products' rows (on cache lines: see `crate::aligned`).
    m: AlignedVec<f32>,
    /// One tile's 2×2 output pixels (`cout` ≤ 512 each), reused by every tile: a
    /// zeroed stack array per task cost a measurable memset.
    y: [[[f32; 512]; 2]; 2],
}

impl WinogradScratch {
    /// Scratch for layers of up to `max_cin` input and `max_cout` output channels (allocated here).
    pub fn new(max_cin: usize, max_cout: usize) -> Self {
        WinogradScratch {
            v: AlignedVec::zeroed(16 * CHUNK * max_cin),
            m: AlignedVec::zeroed(16 * CHUNK * (max_cout.div_ceil(16) * 16)),
            y: [[[0.0; 512]; 2]; 2],
        }
    }
}

impl Winograd3x3 {
    /// From PyTorch layout `weight [cout, cin, 3, 3]`, `bias [cout]`.
    pub fn new(weight: &[f32], bias: &[f32], cin: usize, cout: usize) -> Self {
        assert_eq!(weight.len(), cout * cin * 9);
        let mut blocks = Vec::new();
        let mut co0 = 0;
        while co0 < cout {
            let width = if cout - co0 > 16 { 32 } else { 16 };
            blocks.push(Block { co0, width });
            co0 += width;
        }
        let cout_pad = co0;
        let g = [
            [1.0, 0.0, 0.0],
            [0.5, 0.5, 0.5],
            [0.5, -0.5, 0.5],
            [0.0, 0.0, 1.0],
        ];
        // U = G g Gᵀ per (o, i), in f64, written straight into the packed layout
        // `[xi][block][i][j]` (zero for the padding outputs of the last block).
        let mut packed = vec![0.0f32; 16 * cin * cout_pad];
        for blk in &blocks {
            for j in 0..blk.width.min(cout - blk.co0) {
                let o = blk.co0 + j;
                for i in 0..cin {
                    let k = |r: usize, c: usize| weight[((o * cin + i) * 3 + r) * 3 + c] as f64;
                    // Separably: t = g Gᵀ (3×4), then U = G t. The entries of G are 0,
                    // ±½ and 1, so every product is exact and the f64 sums of a few
                    // f32 values are too: the same values as the 3×3-term sum per entry.
                    let mut t = [[0.0f64; 4]; 3];
                    for (r, row) in t.iter_mut().enumerate() {
                        for (b, v) in row.iter_mut().enumerate() {
                            *v = k(r, 0) * g[b][0] + k(r, 1) * g[b][1] + k(r, 2) * g[b][2];
                        }
                    }
                    let at = blk.co0 * cin + i * blk.width + j;
                    for a in 0..4 {
                        for b in 0..4 {
                            let s = g[a][0] * t[0][b] + g[a][1] * t[1][b] + g[a][2] * t[2][b];
                            packed[(a * 4 + b) * cin * cout_pad + at] = s as f32;
                        }
                    }
                }
            }
        }
        Winograd3x3 {
            cin,
            cout,
            blocks,
            packed,
            bias: bias.to_vec(),
            kernels: KernelSet::best(),
            amx: None,
            relu: true,
        }
    }

    /// This layer without the ReLU: `out = conv(input) + bias` (the same arithmetic up
    /// to the activation).
    pub fn without_relu(mut self) -> Self {
        self.relu = false;
        self
    }

    /// The 16 GEMMs in `p` (bf16 on AMX packs `U` once); false where unavailable.
    pub fn set_precision(&mut self, p: MatmulPrecision) -> bool {
        match p {
            MatmulPrecision::F32 => self.amx = None,
            MatmulPrecision::Bf16 => {
                if !amx::available() || !amx::fits(self.cin) {
                    return false;
                }
                let cout_pad: usize = self.blocks.iter().map(|b| b.width).sum();
                let cin = self.cin;
                let per_xi = cin * cout_pad;
                let packs = (0..16)
                    .map(|xi| {
                        let mut u = vec![0f32; per_xi];
                        let mut off = xi * per_xi;
                        for b in &self.blocks {
                            for i in 0..cin {
                                for j in 0..b.width {
                                    u[i * cout_pad + b.co0 + j] =
                                        self.packed[off + i * b.width + j];
                                }
                            }
                            off += cin * b.width;
                        }
                        PackedBf16::pack(&u, cin, cout_pad)
                    })
                    .collect();
                self.amx = Some(packs);
            }
        }
        true
    }

    /// Forces the portable kernels (tests).
    pub fn portable(self) -> Self {
        self.with_kernel_set(KernelSet::Portable)
    }

    /// Forces kernel set `set` for the transforms and the f32 GEMMs (tests, benches
    /// of one set; bf16 AMX products, where set, stay AMX).
    ///
    /// # Panics
    /// Where the CPU lacks the set's instructions (its kernels would fault).
    pub fn with_kernel_set(mut self, set: KernelSet) -> Self {
        assert!(set.supported(), "CPU lacks {}", set.requirement());
        self.kernels = set;
        self
    }

    /// The kernel set this layer runs.
    pub fn kernel_set(&self) -> KernelSet {
        self.kernels
    }

    /// Input channels read.
    pub fn cin(&self) -> usize {
        self.cin
    }

    /// Output channels written.
    pub fn cout(&self) -> usize {
        self.cout
    }

    /// Direct-convolution-equivalent FLOPs (what the GFLOP/s figures count).
    pub fn flops(&self, h: usize, w: usize) -> u64 {
        2 * 9 * (self.cin * self.cout * h * w) as u64
    }

    /// Runs on `input` (even height and width) into `out`.
    pub fn run(
        &self,
        pool: &ThreadPool,
        scratch: &PerThread<WinogradScratch>,
        input: &FeatureMap,
        out: Output<'_>,
    ) {
        let (h, w) = (input.height(), input.width());
        assert!(h.is_multiple_of(2) && w.is_multiple_of(2) && input.stride() >= self.cin);
        let sink = Sink::new(out, h, w, self.cout);
        let (trows, tcols) = (h / 2, w / 2);
        let chunks = tcols.div_ceil(CHUNK);
        run_with_scratch(pool, trows * chunks, scratch, &|task, s| {
            let (ty, tx0) = (task / chunks, (task % chunks) * CHUNK);
            let n = CHUNK.min(tcols - tx0);
            self.tile_row(input, ty, tx0, n, s, &sink);
        });
    }

    fn tile_row(
        &self,
        input: &FeatureMap,
        ty: usize,
        tx0: usize,
        n: usize,
        s: &mut WinogradScratch,
        sink: &Sink,
    ) {
        let cin = self.cin;
        // Input transform: V[ξ][t][ci].
        let v = &mut s.v[..16 * CHUNK * cin];
        for t in 0..n {
            let tx = tx0 + t;
            // Padded rows 2ty..2ty+3, columns 2tx..2tx+3 = interior (2ty−1.., 2tx−1..).
            let d: [&[f32]; 16] =
                std::array::from_fn(|i| &input.padded(2 * ty + i / 4, 2 * tx + i % 4)[..cin]);
            let base = t * cin;
            #[cfg(target_arch = "x86_64")]
            if self.kernels != KernelSet::Portable {
                let src: [*const f32; 16] = std::array::from_fn(|i| d[i].as_ptr());
                let dst: [*mut f32; 16] =
                    std::array::from_fn(|xi| v[xi * CHUNK * cin + base..].as_mut_ptr());
                // SAFETY: each source row has `cin` floats; each destination row has
                // ≥ `cin` floats (rows of V are CHUNK·cin apart, t < CHUNK); the set's
                // instructions were checked against the CPU at construction.
                unsafe {
                    if self.kernels == KernelSet::Avx512 {
                        avx512::input_transform(&src, &dst, cin)
                    } else {
                        super::fma_avx2::input_transform(&src, &dst, cin)
                    }
                };
                continue;
            }
            let mut c0 = 0;
            while c0 < cin {
                let l = LANES.min(cin - c0);
                let mut x = [[0f32; LANES]; 16];
                for (xi, row) in x.iter_mut().enumerate() {
                    row[..l].copy_from_slice(&d[xi][c0..c0 + l]);
                }
                let y = input_transform(&x);
                for (xi, row) in y.iter().enumerate() {
                    let o = xi * CHUNK * cin + base + c0;
                    v[o..o + l].copy_from_slice(&row[..l]);
                }
                c0 += l;
            }
        }
        // 16 GEMMs per channel block: M[ξ][t][co].
        let cout_pad: usize = self.blocks.iter().map(|b| b.width).sum();
        let m = &mut s.m[..16 * CHUNK * cout_pad];
        if let Some(packs) = &self.amx {
            for (xi, u) in packs.iter().enumerate() {
                let a = &v[xi * CHUNK * cin..(xi * CHUNK + n) * cin];
                let o = xi * CHUNK * cout_pad;
                amx::matmul(a, u, &mut m[o..o + n * cout_pad], false);
            }
        }
        for xi in (0..16).filter(|_| self.amx.is_none()) {
            let mut off = xi * cin * cout_pad;
            for b in &self.blocks {
                let wts = &self.packed[off..off + cin * b.width];
                off += cin * b.width;
                #[cfg(target_arch = "x86_64")]
                if self.kernels == KernelSet::Avx2Fma {
                    // All n ≤ CHUNK rows in one call: the kernel splits them into
                    // balanced register tiles itself.
                    let a = &v[xi * CHUNK * cin..(xi * CHUNK + n) * cin];
                    let o = xi * CHUNK * cout_pad + b.co0;
                    let out = &mut m[o..o + (n - 1) * cout_pad + b.width];
                    assert!(wts.len() >= cin * b.width && b.width.is_multiple_of(16));
                    // SAFETY: `a` holds n rows of cin, `wts` cin rows of b.width, `out`
                    // n rows (cout_pad apart) of b.width (sliced above); AVX2 + FMA
                    // checked at construction.
                    unsafe {
                        super::fma_avx2::gemm_rows_dyn(
                            n,
                            a.as_ptr(),
                            cin,
                            &[0],
                            cin,
                            wts.as_ptr(),
                            b.width,
                            0,
                            out.as_mut_ptr(),
                            cout_pad,
                            b.width,
                        )
                    };
                    continue;
                }
                let mut t0 = 0;
                while t0 < n {
                    let p = 8.min(n - t0);
                    let a = &v[(xi * CHUNK + t0) * cin..(xi * CHUNK + t0 + p) * cin];
                    let o = (xi * CHUNK + t0) * cout_pad + b.co0;
                    let out = &mut m[o..o + (p - 1) * cout_pad + b.width];
                    gemm_tile(self.kernels, a, cin, p, wts, b.width, out, cout_pad);
                    t0 += p;
                }
            }
        }
        // Output transform Y = Aᵀ M A, bias, ReLU, emit the 2×2 pixels.
        let cout = self.cout;
        let y = &mut s.y;
        assert!(cout <= 512);
        for t in 0..n {
            let mrow: [&[f32]; 16] = std::array::from_fn(|xi| {
                let o = (xi * CHUNK + t) * cout_pad;
                &m[o..o + cout]
            });
            #[cfg(target_arch = "x86_64")]
            let done = self.kernels != KernelSet::Portable && {
                let src: [*const f32; 16] = std::array::from_fn(|xi| mrow[xi].as_ptr());
                let [[y00, y01], [y10, y11]] = &mut *y;
                let dst = [
                    y00.as_mut_ptr(),
                    y01.as_mut_ptr(),
                    y10.as_mut_ptr(),
                    y11.as_mut_ptr(),
                ];
                let bias = self.bias.as_ptr();
                // SAFETY: rows of M hold `cout` floats, outputs 512 ≥ cout; the set's
                // instructions were checked against the CPU at construction.
                unsafe {
                    match (self.kernels == KernelSet::Avx512, self.relu) {
                        (true, true) => avx512::output_transform::<true>(&src, &dst, bias, cout),
                        (true, false) => avx512::output_transform::<false>(&src, &dst, bias, cout),
                        (false, true) => {
                            super::fma_avx2::output_transform::<true>(&src, &dst, bias, cout)
                        }
                        (false, false) => {
                            super::fma_avx2::output_transform::<false>(&src, &dst, bias, cout)
                        }
                    }
                };
                true
            };
            #[cfg(not(target_arch = "x86_64"))]
            let done = false;
            let mut c0 = if done { cout } else { 0 };
            while c0 < cout {
                let l = LANES.min(cout - c0);
                let mut x = [[0f32; LANES]; 16];
                for (xi, row) in x.iter_mut().enumerate() {
                    row[..l].copy_from_slice(&mrow[xi][c0..c0 + l]);
                }
                let mut bias = [0f32; LANES];
                bias[..l].copy_from_slice(&self.bias[c0..c0 + l]);
                let out = output_transform(&x, &bias, self.relu);
                for r in 0..2 {
                    for c in 0..2 {
                        y[r][c][c0..c0 + l].copy_from_slice(&out[r * 2 + c][..l]);
                    }
                }
                c0 += l;
            }
            let tx = tx0 + t;
            for r in 0..2 {
                for c in 0..2 {
                    // SAFETY: this task owns output rows 2ty, 2ty+1 at these columns.
                    unsafe { sink.emit(2 * ty + r, 2 * tx + c, 0, &y[r][c][..cout]) };
                }
            }
        }
    }
}

/// Channels per vectorized transform step.
const LANES: usize = 16;

/// `Bᵀ d B` for 16 channels at once; `d[r·4 + c]` is patch row r, column c.
#[inline(always)]
fn input_transform(d: &[[f32; LANES]; 16]) -> [[f32; LANES]; 16] {
    let mut e = [[0f32; LANES]; 16];
    for c in 0..4 {
        for j in 0..LANES {
            let (d0, d1, d2, d3) = (d[c][j], d[4 + c][j], d[8 + c][j], d[12 + c][j]);
            e[c][j] = d0 - d2;
            e[4 + c][j] = d1 + d2;
            e[8 + c][j] = d2 - d1;
            e[12 + c][j] = d1 - d3;
        }
    }
    let mut v = [[0f32; LANES]; 16];
    for r in 0..4 {
        for j in 0..LANES {
            let (e0, e1, e2, e3) = (
                e[4 * r][j],
                e[4 * r + 1][j],
                e[4 * r + 2][j],
                e[4 * r + 3][j],
            );
            v[4 * r][j] = e0 - e2;
            v[4 * r + 1][j] = e1 + e2;
            v[4 * r + 2][j] = e2 - e1;
            v[4 * r + 3][j] = e1 - e3;
        }
    }
    v
}

/// `Aᵀ M A + bias`, ReLU where `relu`, for 16 channels: the 2×2 outputs in row-major order.
#[inline(always)]
fn output_transform(m: &[[f32; LANES]; 16], bias: &[f32; LANES], relu: bool) -> [[f32; LANES]; 4] {
    let act = |v: f32| if relu { v.max(0.0) } else { v };
    let mut q = [[0f32; LANES]; 8];
    for c in 0..4 {
        for j in 0..LANES {
            let (m0, m1, m2, m3) = (m[c][j], m[4 + c][j], m[8 + c][j], m[12 + c][j]);
            q[c][j] = m0 + m1 + m2;
            q[4 + c][j] = m1 - m2 - m3;
        }
    }
    let mut y = [[0f32; LANES]; 4];
    for r in 0..2 {
        for j in 0..LANES {
            let (q0, q1, q2, q3) = (
                q[4 * r][j],
                q[4 * r + 1][j],
                q[4 * r + 2][j],
                q[4 * r + 3][j],
            );
            y[2 * r][j] = act(q0 + q1 + q2 + bias[j]);
            y[2 * r + 1][j] = act(q1 - q2 - q3 + bias[j]);
        }
    }
    y
}

/// `acc[r·ldo + j] = Σ_kk a[r·k + kk] · w[kk·width + j]` for `p ≤ 8` rows, AVX-512
/// or portable (AVX2 + FMA calls `fma_avx2::gemm_rows_dyn` on whole chunks instead).
#[allow(clippy::too_many_arguments)]
fn gemm_tile(
    kernels: KernelSet,
    a: &[f32],
    k: usize,
    p: usize,
    w: &[f32],
    width: usize,
    acc: &mut [f32],
    ldo: usize,
) {
    assert!(a.len() >= p * k && w.len() >= k * width && acc.len() >= (p - 1) * ldo + width);
    #[cfg(target_arch = "x86_64")]
    if kernels == KernelSet::Avx512 {
        // SAFETY: bounds asserted above; AVX-512F detected at construction.
        unsafe {
            macro_rules! go {
                ($v:literal) => {
                    match p {
                        8 => {
                            avx512::gemm::<8, $v>(a.as_ptr(), k, w.as_ptr(), acc.as_mut_ptr(), ldo)
                        }
                        7 => {
                            avx512::gemm::<7, $v>(a.as_ptr(), k, w.as_ptr(), acc.as_mut_ptr(), ldo)
                        }
                        6 => {
                            avx512::gemm::<6, $v>(a.as_ptr(), k, w.as_ptr(), acc.as_mut_ptr(), ldo)
                        }
                        5 => {
                            avx512::gemm::<5, $v>(a.as_ptr(), k, w.as_ptr(), acc.as_mut_ptr(), ldo)
                        }
                        4 => {
                            avx512::gemm::<4, $v>(a.as_ptr(), k, w.as_ptr(), acc.as_mut_ptr(), ldo)
                        }
                        3 => {
                            avx512::gemm::<3, $v>(a.as_ptr(), k, w.as_ptr(), acc.as_mut_ptr(), ldo)
                        }
                        2 => {
                            avx512::gemm::<2, $v>(a.as_ptr(), k, w.as_ptr(), acc.as_mut_ptr(), ldo)
                        }
                        _ => {
                            avx512::gemm::<1, $v>(a.as_ptr(), k, w.as_ptr(), acc.as_mut_ptr(), ldo)
                        }
                    }
                };
            }
            if width == 32 {
                go!(2)
            } else {
                go!(1)
            }
        }
        return;
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = kernels;
    for r in 0..p {
        let out = &mut acc[r * ldo..r * ldo + width];
        out.fill(0.0);
        for (kk, &x) in a[r * k..(r + 1) * k].iter().enumerate() {
            for (o, &wv) in out.iter_mut().zip(&w[kk * width..(kk + 1) * width]) {
                *o += x * wv;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    #[inline(always)]
    fn mask(l: usize) -> __mmask16 {
        if l >= 16 {
            0xffff
        } else {
            ((1u32 << l) - 1) as __mmask16
        }
    }

    /// `Bᵀ d B` over `n` channels: `src[r·4+c]` patch rows, `dst[ξ]` outputs.
    ///
    /// # Safety
    /// Every pointer is valid for `n` floats; AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn input_transform(src: &[*const f32; 16], dst: &[*mut f32; 16], n: usize) {
        let mut c0 = 0;
        while c0 < n {
            let k = mask(n - c0);
            let d: [__m512; 16] = std::array::from_fn(|i| _mm512_maskz_loadu_ps(k, src[i].add(c0)));
            let mut e = [_mm512_setzero_ps(); 16];
            for c in 0..4 {
                e[c] = _mm512_sub_ps(d[c], d[8 + c]);
                e[4 + c] = _mm512_add_ps(d[4 + c], d[8 + c]);
                e[8 + c] = _mm512_sub_ps(d[8 + c], d[4 + c]);
                e[12 + c] = _mm512_sub_ps(d[4 + c], d[12 + c]);
            }
            for r in 0..4 {
                let (e0, e1, e2, e3) = (e[4 * r], e[4 * r + 1], e[4 * r + 2], e[4 * r + 3]);
                _mm512_mask_storeu_ps(dst[4 * r].add(c0), k, _mm512_sub_ps(e0, e2));
                _mm512_mask_storeu_ps(dst[4 * r + 1].add(c0), k, _mm512_add_ps(e1, e2));
                _mm512_mask_storeu_ps(dst[4 * r + 2].add(c0), k, _mm512_sub_ps(e2, e1));
                _mm512_mask_storeu_ps(dst[4 * r + 3].add(c0), k, _mm512_sub_ps(e1, e3));
            }
            c0 += 16;
        }
    }

    /// `Aᵀ M A + bias`, ReLU where `RELU`, over `n` channels into the four output pixels.
    ///
    /// # Safety
    /// `src[ξ]`, `bias` and `dst[i]` valid for `n` floats; AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn output_transform<const RELU: bool>(
        src: &[*const f32; 16],
        dst: &[*mut f32; 4],
        bias: *const f32,
        n: usize,
    ) {
        let zero = _mm512_setzero_ps();
        let mut c0 = 0;
        while c0 < n {
            let k = mask(n - c0);
            let m: [__m512; 16] = std::array::from_fn(|i| _mm512_maskz_loadu_ps(k, src[i].add(c0)));
            let b = _mm512_maskz_loadu_ps(k, bias.add(c0));
            let mut q = [zero; 8];
            for c in 0..4 {
                q[c] = _mm512_add_ps(_mm512_add_ps(m[c], m[4 + c]), m[8 + c]);
                q[4 + c] = _mm512_sub_ps(_mm512_sub_ps(m[4 + c], m[8 + c]), m[12 + c]);
            }
            for r in 0..2 {
                let (q0, q1, q2, q3) = (q[4 * r], q[4 * r + 1], q[4 * r + 2], q[4 * r + 3]);
                let y0 = _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(q0, q1), q2), b);
                let y1 = _mm512_add_ps(_mm512_sub_ps(_mm512_sub_ps(q1, q2), q3), b);
                let relu = |y| if RELU { _mm512_max_ps(y, zero) } else { y };
                _mm512_mask_storeu_ps(dst[2 * r].add(c0), k, relu(y0));
                _mm512_mask_storeu_ps(dst[2 * r + 1].add(c0), k, relu(y1));
            }
            c0 += 16;
        }
    }

    /// # Safety
    /// `a` readable for `P·k`, `w` for `k·16V`, `out` writable for `P·16V`; AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn gemm<const P: usize, const V: usize>(
        a: *const f32,
        k: usize,
        w: *const f32,
        out: *mut f32,
        ldo: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; P];
        for kk in 0..k {
            let mut wv = [_mm512_setzero_ps(); V];
            for (v, x) in wv.iter_mut().enumerate() {
                *x = _mm512_loadu_ps(w.add(kk * 16 * V + 16 * v));
            }
            for (p, ap) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(*a.add(p * k + kk));
                for v in 0..V {
                    ap[v] = _mm512_fmadd_ps(x, wv[v], ap[v]);
                }
            }
        }
        for (p, ap) in acc.iter().enumerate() {
            for (v, x) in ap.iter().enumerate() {
                _mm512_storeu_ps(out.add(p * ldo + 16 * v), *x);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// The separable transform gives the bits of the direct 3×3-term sum
    /// `U[a][b] = Σ_r Σ_c G[a][r]·g[r][c]·G[b][c]` it replaced.
    #[test]
    fn separable_weight_transform_matches_the_direct_sum_bit_for_bit() {
        let (cin, cout) = (13, 37);
        let mut r = SplitMix64::new(11);
        let weight: Vec<f32> = (0..9 * cin * cout)
            .map(|i| (r.next_f64() as f32 - 0.5) * [1e-3, 0.1, 3.0][i % 3])
            .collect();
        let w = Winograd3x3::new(&weight, &vec![0.0; cout], cin, cout);
        let g = [
            [1.0, 0.0, 0.0],
            [0.5, 0.5, 0.5],
            [0.5, -0.5, 0.5],
            [0.0, 0.0, 1.0],
        ];
        let mut checked = 0;
        for xi in 0..16 {
            let (a, b) = (xi / 4, xi % 4);
            let mut p = xi * cin * w.blocks.iter().map(|b| b.width).sum::<usize>();
            for blk in &w.blocks {
                for i in 0..cin {
                    for j in 0..blk.width {
                        let o = blk.co0 + j;
                        if o < cout {
                            let k = |rr: usize, c: usize| {
                                weight[((o * cin + i) * 3 + rr) * 3 + c] as f64
                            };
                            let mut s = 0.0f64;
                            for rr in 0..3 {
                                for c in 0..3 {
                                    s += g[a][rr] * k(rr, c) * g[b][c];
                                }
                            }
                            assert_eq!(w.packed[p].to_bits(), (s as f32).to_bits());
                            checked += 1;
                        }
                        p += 1;
                    }
                }
            }
        }
        assert_eq!(checked, 16 * cin * cout);
    }
}
