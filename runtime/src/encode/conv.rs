//! 3×3 convolution (padding 1) with fused bias + ReLU, as an implicit GEMM over a
//! padded channels-last feature map: no im2col, no separate pooling, upsampling or
//! concatenation passes.
//!
//! Layout: a [`FeatureMap`] stores `(h+2)×(w+2)` pixels of `cs` floats with a ring of
//! zero pixels, so a 3×3 window never needs bounds checks. A conv writes its output
//! through an [`Output`]:
//! - `Plain`: into channels `[off, off+cout)` of a map of the same size (this is how a
//!   skip connection lands directly in the slice of the later concatenation buffer);
//! - `Pooled`: as `Plain`, and also the 2×2 max into a half-size map (ReLU outputs are
//!   ≥ 0 and a task owns a whole row pair, so the max needs no second pass);
//! - `Upsampled`: each output pixel into its 2×2 block of a double-size map (nearest
//!   upsampling, written straight into the concatenation buffer of the next level).
//!
//! Kernel: a tile of 8 output pixels × 32 (or 16) output channels kept in AVX-512
//! registers while the 9 taps × C_in inputs stream past; on AVX2 + FMA the same tile
//! in strips of ≤ 12 eight-lane accumulators (`encode/fma_avx2.rs`); a portable
//! version of the same loop serves other CPUs. The kernel set is chosen once at
//! construction ([`KernelSet`]). Results depend only on the pixel, never on the thread.

use crate::kernels::KernelSet;
use crate::parallel::ThreadPool;

/// Pixels per register tile.
const TILE: usize = 8;

/// A feature map in padded channels-last layout with a zero border.
pub struct FeatureMap {
    data: Vec<f32>,
    cs: usize,
    h: usize,
    w: usize,
    max_h: usize,
    max_w: usize,
}

impl FeatureMap {
    /// Room for maps up to `max_h × max_w` with `cs` floats per pixel.
    pub fn with_capacity(max_h: usize, max_w: usize, cs: usize) -> Self {
        FeatureMap {
            data: vec![0.0; (max_h + 2) * (max_w + 2) * cs],
            cs,
            h: 0,
            w: 0,
            max_h,
            max_w,
        }
    }

    /// Sets the interior size and zeroes the border ring (interior values are left
    /// for the producer to overwrite).
    pub fn set_size(&mut self, h: usize, w: usize) {
        assert!(h <= self.max_h && w <= self.max_w, "feature map capacity");
        let changed = (h, w) != (self.h, self.w);
        self.h = h;
        self.w = w;
        if changed {
            let pitch = self.pitch();
            self.data[..pitch].fill(0.0);
            self.data[(h + 1) * pitch..(h + 2) * pitch].fill(0.0);
            for y in 1..=h {
                let row = &mut self.data[y * pitch..(y + 1) * pitch];
                row[..self.cs].fill(0.0);
                row[(w + 1) * self.cs..].fill(0.0);
            }
        }
    }

    /// Interior height (pixels, border ring excluded).
    pub fn height(&self) -> usize {
        self.h
    }

    /// Interior width (pixels, border ring excluded).
    pub fn width(&self) -> usize {
        self.w
    }

    /// Floats per pixel.
    pub fn stride(&self) -> usize {
        self.cs
    }

    fn pitch(&self) -> usize {
        (self.w + 2) * self.cs
    }

    /// The padded `(h+2)×(w+2)` pixels of the current size, `stride()` floats each,
    /// ring included (for training passes that treat the map as a matrix of pixel
    /// rows: a 3×3 tap is then a constant row offset).
    pub fn padded_data(&self) -> &[f32] {
        &self.data[..(self.h + 2) * self.pitch()]
    }

    /// As [`FeatureMap::padded_data`], writable; callers keep the ring at zero.
    pub fn padded_data_mut(&mut self) -> &mut [f32] {
        let n = (self.h + 2) * self.pitch();
        &mut self.data[..n]
    }

    /// Offset of interior pixel (y, x).
    #[inline]
    fn offset(&self, y: usize, x: usize) -> usize {
        ((y + 1) * (self.w + 2) + x + 1) * self.cs
    }

    /// Channels of interior pixel (y, x).
    #[inline]
    pub fn pixel(&self, y: usize, x: usize) -> &[f32] {
        let o = self.offset(y, x);
        &self.data[o..o + self.cs]
    }

    /// Channels of padded pixel (py, px) (the border ring is row/column 0 and h+1/w+1).
    #[inline]
    pub(crate) fn padded(&self, py: usize, px: usize) -> &[f32] {
        let o = (py * (self.w + 2) + px) * self.cs;
        &self.data[o..o + self.cs]
    }

    /// Channels of interior pixel (y, x), writable (`stride()` floats).
    #[inline]
    pub fn pixel_mut(&mut self, y: usize, x: usize) -> &mut [f32] {
        let o = self.offset(y, x);
        &mut self.data[o..o + self.cs]
    }
}

/// One block of output channels: `[co0, co0 + width)`, weights `[tap][ci][width]`.
struct Block {
    co0: usize,
    width: usize,
    offset: usize,
}

/// A 3×3 conv's weights, packed once for the register tile.
pub struct Conv3x3 {
    cin: usize,
    cout: usize,
    blocks: Vec<Block>,
    packed: Vec<f32>,
    bias: Vec<f32>,
    kernels: KernelSet,
}

impl Conv3x3 {
    /// From PyTorch layout `weight [cout, cin, 3, 3]`, `bias [cout]`.
    pub fn new(weight: &[f32], bias: &[f32], cin: usize, cout: usize) -> Self {
        assert_eq!(weight.len(), cout * cin * 9);
        assert_eq!(bias.len(), cout);
        let mut blocks = Vec::new();
        let mut packed = Vec::new();
        let mut co0 = 0;
        while co0 < cout {
            let width = if cout - co0 > 16 { 32 } else { 16 };
            let offset = packed.len();
            for tap in 0..9 {
                for ci in 0..cin {
                    for j in 0..width {
                        let co = co0 + j;
                        packed.push(if co < cout {
                            weight[(co * cin + ci) * 9 + tap]
                        } else {
                            0.0
                        });
                    }
                }
            }
            blocks.push(Block { co0, width, offset });
            co0 += width;
        }
        Conv3x3 {
            cin,
            cout,
            blocks,
            packed,
            bias: bias.to_vec(),
            kernels: KernelSet::best(),
        }
    }

    /// Forces the portable kernel (to test it on machines with AVX-512).
    pub fn portable(self) -> Self {
        self.with_kernel_set(KernelSet::Portable)
    }

    /// Forces kernel set `set` (tests, benches of one set).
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

    /// Multiply-adds × 2 for an `h × w` output.
    pub fn flops(&self, h: usize, w: usize) -> u64 {
        2 * 9 * (self.cin * self.cout * h * w) as u64
    }

    /// Raw accumulators of `n ≤ TILE` pixels starting at interior (y, x0) for `block`,
    /// into `acc[p·32 + j]`.
    fn tile(&self, input: &FeatureMap, y: usize, x0: usize, n: usize, b: &Block, acc: &mut [f32]) {
        // Top-left of the 3×3 window of interior (y, x0) is padded (y, x0).
        let start = (y * (input.w + 2) + x0) * input.cs;
        let needed = start + 2 * input.pitch() + (n + 1) * input.cs + self.cin;
        assert!(needed <= input.data.len() && input.cs >= self.cin && acc.len() >= n * 32);
        let inp = input.data[start..].as_ptr();
        let w = self.packed[b.offset..b.offset + 9 * self.cin * b.width].as_ptr();
        let (cs, pitch, cin) = (input.cs, input.pitch(), self.cin);
        // SAFETY: the assert above bounds every input read (rows y..y+2, columns
        // x0..x0+n+1 of the padded map); weights are sliced to the block.
        unsafe {
            macro_rules! go {
                ($v:literal) => {
                    match n {
                        12 => kernel::<12, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        11 => kernel::<11, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        10 => kernel::<10, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        9 => kernel::<9, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        8 => kernel::<8, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        7 => kernel::<7, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        6 => kernel::<6, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        5 => kernel::<5, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        4 => kernel::<4, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        3 => kernel::<3, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        2 => kernel::<2, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                        _ => kernel::<1, $v>(self.kernels, inp, cs, pitch, cin, w, acc),
                    }
                };
            }
            if b.width == 32 {
                go!(2)
            } else {
                go!(1)
            }
        }
    }

    /// Runs the conv over the whole of `input` (output has the input's size, or twice
    /// it for `Output::Upsampled`), in parallel over (row pair, channel block) tasks.
    pub fn run(&self, pool: &ThreadPool, input: &FeatureMap, out: Output<'_>) {
        let (h, w) = (input.h, input.w);
        assert!(input.cs >= self.cin);
        let sink = Sink::new(out, h, w, self.cout);
        let pairs = h.div_ceil(2);
        let nb = self.blocks.len();
        pool.run(pairs * nb, &|task, _thread| {
            let (pair, bi) = (task / nb, task % nb);
            let b = &self.blocks[bi];
            let valid = b.width.min(self.cout - b.co0);
            let bias = &self.bias[b.co0..b.co0 + valid];
            let mut acc = [0.0f32; TILE * 32];
            let mut vals = [0.0f32; 32];
            for y in 2 * pair..(2 * pair + 2).min(h) {
                let mut x0 = 0;
                while x0 < w {
                    let n = TILE.min(w - x0);
                    self.tile(input, y, x0, n, b, &mut acc);
                    for p in 0..n {
                        let a = &acc[p * b.width..p * b.width + valid];
                        for j in 0..valid {
                            vals[j] = (a[j] + bias[j]).max(0.0);
                        }
                        // SAFETY: this task is the only writer of pixel rows
                        // {2·pair, 2·pair+1} (and their pooled / upsampled images)
                        // in channels [co0, co0+valid).
                        unsafe { sink.emit(y, x0 + p, b.co0, &vals[..valid]) };
                    }
                    x0 += n;
                }
            }
        });
    }
}

/// Where a conv writes its ReLU'd output.
pub enum Output<'a> {
    /// Into channels `[channel, channel + cout)` of `map`, resized to the input's size.
    Plain {
        /// The map written (its stride must hold `channel + cout`).
        map: &'a mut FeatureMap,
        /// The first channel written.
        channel: usize,
    },
    /// As `Plain`, and the 2×2 max of the output into channels `[0, cout)` of
    /// `pooled`, resized to half the input's size (both sides must be even).
    Pooled {
        /// The full-size map written.
        map: &'a mut FeatureMap,
        /// The first channel written in `map`.
        channel: usize,
        /// The half-size map that receives the 2×2 max.
        pooled: &'a mut FeatureMap,
    },
    /// Each output pixel into its 2×2 block (nearest upsampling) of `map`, resized to
    /// twice the input's size, channels `[channel, channel + cout)`.
    Upsampled {
        /// The double-size map written.
        map: &'a mut FeatureMap,
        /// The first channel written.
        channel: usize,
    },
}

#[derive(Clone, Copy)]
struct RawMap {
    ptr: *mut f32,
    len: usize,
    cs: usize,
    w: usize,
    channel: usize,
}

impl RawMap {
    fn new(map: &mut FeatureMap, channel: usize, h: usize, w: usize, cout: usize) -> Self {
        map.set_size(h, w);
        assert!(
            channel + cout <= map.cs,
            "output channels exceed the map's stride"
        );
        RawMap {
            ptr: map.data.as_mut_ptr(),
            len: map.data.len(),
            cs: map.cs,
            w,
            channel,
        }
    }

    /// # Safety
    /// No other thread writes these channels of this pixel concurrently.
    #[inline]
    unsafe fn write(&self, y: usize, x: usize, c0: usize, v: &[f32], max: Option<bool>) {
        let o = ((y + 1) * (self.w + 2) + x + 1) * self.cs + self.channel + c0;
        assert!(o + v.len() <= self.len);
        let dst = std::slice::from_raw_parts_mut(self.ptr.add(o), v.len());
        match max {
            Some(false) => {
                for (d, s) in dst.iter_mut().zip(v) {
                    *d = d.max(*s);
                }
            }
            _ => dst.copy_from_slice(v),
        }
    }
}

pub(crate) struct Sink {
    main: RawMap,
    pooled: Option<RawMap>,
    upsampled: bool,
}

// SAFETY: tasks write disjoint pixels/channels (see `Conv3x3::run`).
unsafe impl Sync for Sink {}

impl Sink {
    pub(crate) fn new(out: Output<'_>, h: usize, w: usize, cout: usize) -> Self {
        match out {
            Output::Plain { map, channel } => Sink {
                main: RawMap::new(map, channel, h, w, cout),
                pooled: None,
                upsampled: false,
            },
            Output::Pooled {
                map,
                channel,
                pooled,
            } => {
                assert!(
                    h.is_multiple_of(2) && w.is_multiple_of(2),
                    "pooling needs even sides"
                );
                Sink {
                    main: RawMap::new(map, channel, h, w, cout),
                    pooled: Some(RawMap::new(pooled, 0, h / 2, w / 2, cout)),
                    upsampled: false,
                }
            }
            Output::Upsampled { map, channel } => Sink {
                main: RawMap::new(map, channel, 2 * h, 2 * w, cout),
                pooled: None,
                upsampled: true,
            },
        }
    }

    /// # Safety
    /// See [`RawMap::write`].
    #[inline]
    pub(crate) unsafe fn emit(&self, y: usize, x: usize, c0: usize, v: &[f32]) {
        if self.upsampled {
            for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                self.main.write(2 * y + dy, 2 * x + dx, c0, v, None);
            }
            return;
        }
        self.main.write(y, x, c0, v, None);
        if let Some(p) = &self.pooled {
            // The first of the four pixels (even row, even column) assigns; the rest max.
            let first = y.is_multiple_of(2) && x.is_multiple_of(2);
            p.write(y / 2, x / 2, c0, v, Some(first));
        }
    }
}

/// # Safety
/// `inp` must be readable for the 3×3 windows of `P` pixels (`cs` floats apart, rows
/// `pitch` apart, `cin` channels), `w` for `9·cin·16V` floats, `acc` for `P·16V`.
#[inline]
unsafe fn kernel<const P: usize, const V: usize>(
    kernels: KernelSet,
    inp: *const f32,
    cs: usize,
    pitch: usize,
    cin: usize,
    w: *const f32,
    acc: &mut [f32],
) {
    match kernels {
        // SAFETY (both SIMD arms): the caller's bounds; the set was checked against
        // the CPU when the layer was built (`KernelSet::best` / `with_kernel_set`).
        #[cfg(target_arch = "x86_64")]
        KernelSet::Avx512 => avx512::tile::<P, V>(inp, cs, pitch, cin, w, acc.as_mut_ptr()),
        #[cfg(target_arch = "x86_64")]
        KernelSet::Avx2Fma => {
            // The 9 taps are 9 row offsets into the padded map; each tap's weights
            // are the next `cin` rows of the packed block.
            let taps: [usize; 9] = std::array::from_fn(|t| (t / 3) * pitch + (t % 3) * cs);
            super::fma_avx2::gemm_rows::<P>(
                inp,
                cs,
                &taps,
                cin,
                w,
                16 * V,
                cin * 16 * V,
                acc.as_mut_ptr(),
                16 * V,
            )
        }
        _ => portable::<P, V>(inp, cs, pitch, cin, w, acc),
    }
}

/// The same loop in plain Rust (any CPU).
///
/// # Safety
/// As the dispatching caller's contract: `inp` valid for the tile's P pixels × `cin`
/// channels at stride `cs` / `pitch`, `acc` for P × 16·V accumulators.
unsafe fn portable<const P: usize, const V: usize>(
    inp: *const f32,
    cs: usize,
    pitch: usize,
    cin: usize,
    w: *const f32,
    acc: &mut [f32],
) {
    let mut a = [[[0.0f32; 16]; V]; P];
    for tap in 0..9 {
        let base = inp.add((tap / 3) * pitch + (tap % 3) * cs);
        let wt = w.add(tap * cin * 16 * V);
        for ci in 0..cin {
            let wr = std::slice::from_raw_parts(wt.add(ci * 16 * V), 16 * V);
            for (p, ap) in a.iter_mut().enumerate() {
                let x = *base.add(p * cs + ci);
                for (v, av) in ap.iter_mut().enumerate() {
                    for j in 0..16 {
                        av[j] += x * wr[16 * v + j];
                    }
                }
            }
        }
    }
    for p in 0..P {
        for v in 0..V {
            acc[p * 16 * V + 16 * v..p * 16 * V + 16 * v + 16].copy_from_slice(&a[p][v]);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// # Safety
    /// As [`super::kernel`], and the CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn tile<const P: usize, const V: usize>(
        inp: *const f32,
        cs: usize,
        pitch: usize,
        cin: usize,
        w: *const f32,
        out: *mut f32,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; P];
        for ky in 0..3 {
            for kx in 0..3 {
                let base = inp.add(ky * pitch + kx * cs);
                let wt = w.add((ky * 3 + kx) * cin * 16 * V);
                for ci in 0..cin {
                    let mut wv = [_mm512_setzero_ps(); V];
                    for (v, x) in wv.iter_mut().enumerate() {
                        *x = _mm512_loadu_ps(wt.add(ci * 16 * V + 16 * v));
                    }
                    for (p, ap) in acc.iter_mut().enumerate() {
                        let a = _mm512_set1_ps(*base.add(p * cs + ci));
                        for v in 0..V {
                            ap[v] = _mm512_fmadd_ps(a, wv[v], ap[v]);
                        }
                    }
                }
            }
        }
        for (p, ap) in acc.iter().enumerate() {
            for (v, x) in ap.iter().enumerate() {
                _mm512_storeu_ps(out.add(p * 16 * V + 16 * v), *x);
            }
        }
    }
}
