//! The encoder U-Net's training pass: the forward runs the runtime's own convolution
//! kernels (the code `hdvpd_runtime::encode::unet` runs at inference: Winograd F(2,3)
//! where the input has ≥ 8 channels and even sides, the direct kernel elsewhere, with
//! the fused bias + ReLU and the fused pooling / upsampling / concatenation writes), but
//! keeps every activation; the backward is written by hand.
//!
//! Backward of one 3×3 conv (padding 1) on the padded channels-last maps: with pixel
//! rows P of the padded map and tap offset s = (ky−1)(w+2) + (kx−1),
//! `out[P] = relu(b + Σ_tap in[P+s]·W_tapᵀ)`, so with `g = ∂L/∂out ⊙ [out > 0]`
//! - `∂W_tap = Σ_P g[P]ᵀ in[P+s]` (a GEMM over pixel rows per tap),
//! - `∂b = Σ_P g[P]`,
//! - `∂in[Q] = Σ_tap g[Q−s]·W_tap` (the ring of g is zero, so no bounds checks).
//!
//! Work is split in fixed row chunks; each chunk writes its own rows of ∂in and its own
//! partial ∂W, and partials are summed in chunk order: the bits depend on the thread
//! count of nobody.
//!
//! ReLU's derivative at exactly 0 is taken as 0 (PyTorch's convention; candle's
//! autodiff passes the gradient there). Max pooling splits the gradient evenly among
//! tied maxima, as the candle trainer's `max_pool2` does.

use std::sync::Mutex;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use hdvpd_runtime::encode::conv::{FeatureMap, Output};
use hdvpd_runtime::encode::unet::ConvLayer;
use hdvpd_runtime::encode::winograd::{Winograd3x3, WinogradScratch};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::schema::{bias, unet_block_channels, unet_conv, weight, ENCODER_OUT};
use hdvpd_runtime::scratch::PerThread;
use hdvpd_runtime::ModelConfig;

/// Image rows per backward task.
const ROWS_PER_TASK: usize = 8;

/// The 16 convs' names in network order (`encoder.{block}.conv{0,1}`).
pub fn conv_names(c: &ModelConfig) -> Vec<String> {
    unet_block_channels(c)
        .iter()
        .flat_map(|(n, _, _)| [unet_conv(n, 0), unet_conv(n, 1)])
        .collect()
}

struct Conv {
    /// The inference layer (the runtime's kernel choice: Winograd from 8 input channels
    /// on even sides, the direct kernel elsewhere).
    layer: ConvLayer,
    cin: usize,
    cout: usize,
    /// `[tap][cout][cin]` (tap = 3·ky + kx).
    taps: Vec<f32>,
    /// ∂in as a forward convolution of the output gradient with the flipped,
    /// transposed kernel (`cout → cin`, no bias, no ReLU) on the runtime's Winograd
    /// kernels: 2.25× fewer multiplies than the 9 shifted GEMMs, used where the
    /// map's sides are even (Winograd F(2,3) tiles).
    back: Winograd3x3,
}

impl Conv {
    fn new(weight: &[f32], bias: &[f32], cin: usize, cout: usize, level: usize) -> Self {
        let mut taps = vec![0.0; 9 * cout * cin];
        for co in 0..cout {
            for ci in 0..cin {
                for t in 0..9 {
                    taps[(t * cout + co) * cin + ci] = weight[(co * cin + ci) * 9 + t];
                }
            }
        }
        // K[ci][co][r][c] = W[co][ci][2 − r][2 − c].
        let mut flipped = vec![0.0; 9 * cout * cin];
        for ci in 0..cin {
            for co in 0..cout {
                for t in 0..9 {
                    flipped[(ci * cout + co) * 9 + t] = weight[(co * cin + ci) * 9 + (8 - t)];
                }
            }
        }
        Conv {
            layer: ConvLayer::new(weight, bias, cin, cout, level),
            cin,
            cout,
            taps,
            back: Winograd3x3::new(&flipped, &vec![0.0; cin], cout, cin).without_relu(),
        }
    }
}

/// Gradients of every U-Net tensor, in PyTorch layouts (as the schema).
#[derive(Clone, Debug, PartialEq)]
pub struct UnetGrads {
    /// Per conv (network order): `[cout, cin, 3, 3]` and `[cout]`.
    pub weight: Vec<Vec<f32>>,
    pub bias: Vec<Vec<f32>>,
    /// The 1×1 output conv: `[F, c7, 1, 1]` and `[F]`.
    pub out_weight: Vec<f32>,
    pub out_bias: Vec<f32>,
}

impl UnetGrads {
    fn zeroed(net: &NativeUnet) -> Self {
        UnetGrads {
            weight: net
                .convs
                .iter()
                .map(|c| vec![0.0; 9 * c.cin * c.cout])
                .collect(),
            bias: net.convs.iter().map(|c| vec![0.0; c.cout]).collect(),
            out_weight: vec![0.0; net.out_weight.len()],
            out_bias: vec![0.0; net.f],
        }
    }

    /// `(name, shape, values)` of every tensor, schema names.
    pub fn named(&self, c: &ModelConfig) -> Vec<(String, Vec<usize>, &[f32])> {
        let mut v = Vec::new();
        let names = conv_names(c);
        for (i, n) in names.iter().enumerate() {
            let cout = self.bias[i].len();
            let cin = self.weight[i].len() / (9 * cout);
            v.push((weight(n), vec![cout, cin, 3, 3], &self.weight[i][..]));
            v.push((bias(n), vec![cout], &self.bias[i][..]));
        }
        let f = self.out_bias.len();
        v.push((
            weight(ENCODER_OUT),
            vec![f, self.out_weight.len() / f, 1, 1],
            &self.out_weight[..],
        ));
        v.push((bias(ENCODER_OUT), vec![f], &self.out_bias[..]));
        v
    }
}

/// Every activation of one image's forward pass (and, reused, its gradients).
pub struct ImageTape {
    h: usize,
    w: usize,
    max_h: usize,
    max_w: usize,
    rgb: FeatureMap,
    /// First conv of each down block, levels 0..3.
    a: [FeatureMap; 4],
    /// Concatenation maps of levels 0..2: upsampled path first, skip in the rest.
    cat: [FeatureMap; 3],
    /// Pooled maps of levels 1..3.
    p: [FeatureMap; 3],
    b3: FeatureMap,
    /// First conv of each up block, by level (`m[3]` is up0's, `m[0]` up3's).
    m: [FeatureMap; 4],
    u3: FeatureMap,
}

impl ImageTape {
    /// Buffers for images up to `max_h × max_w` (sides divisible by 8).
    pub fn new(c: &ModelConfig, max_h: usize, max_w: usize) -> Self {
        let ch = c.encoder.channels;
        let map = |l: usize, cs: usize| FeatureMap::with_capacity(max_h >> l, max_w >> l, cs);
        ImageTape {
            h: 0,
            w: 0,
            max_h,
            max_w,
            rgb: map(0, 3),
            a: [map(0, ch[0]), map(1, ch[1]), map(2, ch[2]), map(3, ch[3])],
            cat: [
                map(0, ch[6] + ch[0]),
                map(1, ch[5] + ch[1]),
                map(2, ch[4] + ch[2]),
            ],
            p: [map(1, ch[0]), map(2, ch[1]), map(3, ch[2])],
            b3: map(3, ch[3]),
            m: [map(0, ch[7]), map(1, ch[6]), map(2, ch[5]), map(3, ch[4])],
            u3: map(0, ch[7]),
        }
    }

    /// Whether this tape can hold an `h × w` image.
    pub fn fits(&self, h: usize, w: usize) -> bool {
        self.max_h == h && self.max_w == w
    }

    pub fn height(&self) -> usize {
        self.h
    }

    pub fn width(&self) -> usize {
        self.w
    }

    /// The last block's output at pixel (y, x) (input of the 1×1 output conv).
    pub fn last_block(&self, y: usize, x: usize) -> &[f32] {
        self.u3.pixel(y, x)
    }
}

/// The U-Net of one parameter set, packed for the runtime's kernels.
pub struct NativeUnet {
    convs: Vec<Conv>,
    /// `[F][c7]`.
    out_weight: Vec<f32>,
    out_bias: Vec<f32>,
    channels: [usize; 8],
    f: usize,
    scratch: PerThread<WinogradScratch>,
    threads: usize,
}

impl NativeUnet {
    /// Packs the weights given by `get(name)` (schema names and layouts) for pools of
    /// up to `threads` threads.
    pub fn new<'a>(c: &ModelConfig, threads: usize, get: impl Fn(&str) -> &'a [f32]) -> Self {
        let specs = unet_block_channels(c);
        let mut convs = Vec::new();
        for (block, (name, cin, cout)) in specs.iter().enumerate() {
            // Down blocks run at levels 0..3, up blocks at 3..0.
            let level = if block < 4 { block } else { 7 - block };
            for (j, ci) in [(0, *cin), (1, *cout)] {
                let conv = unet_conv(name, j);
                convs.push(Conv::new(
                    get(&weight(&conv)),
                    get(&bias(&conv)),
                    ci,
                    *cout,
                    level,
                ));
            }
        }
        let (max_cin, max_cout) = convs
            .iter()
            .fold((1, 1), |(a, b), l| (a.max(l.cin), b.max(l.cout)));
        let threads = threads.max(1);
        NativeUnet {
            convs,
            out_weight: get(&weight(ENCODER_OUT)).to_vec(),
            out_bias: get(&bias(ENCODER_OUT)).to_vec(),
            channels: c.encoder.channels,
            f: c.feature_dim,
            // The input-gradient convs run cout → cin: one size for both directions.
            scratch: PerThread::new(threads, || {
                let m = max_cin.max(max_cout);
                WinogradScratch::new(m, m)
            }),
            threads,
        }
    }

    pub fn feature_dim(&self) -> usize {
        self.f
    }

    /// Zeroed gradients of this network's shapes.
    pub fn zero_grads(&self) -> UnetGrads {
        UnetGrads::zeroed(self)
    }

    /// The forward pass of an `h × w` row-major RGB image into `tape`.
    pub fn forward(&self, pool: &ThreadPool, rgb: &[u8], h: usize, w: usize, t: &mut ImageTape) {
        assert!(h.is_multiple_of(8) && w.is_multiple_of(8) && rgb.len() == h * w * 3);
        assert!(
            pool.threads() <= self.threads,
            "pool larger than the scratch"
        );
        t.h = h;
        t.w = w;
        t.rgb.set_size(h, w);
        for y in 0..h {
            for x in 0..w {
                let px = t.rgb.pixel_mut(y, x);
                for k in 0..3 {
                    px[k] = rgb[(y * w + x) * 3 + k] as f32 * (1.0 / 255.0);
                }
            }
        }
        let c = self.channels;
        let (cv, sc) = (&self.convs, &self.scratch);
        let [a0, a1, a2, a3] = &mut t.a;
        let [cat0, cat1, cat2] = &mut t.cat;
        let [p1, p2, p3] = &mut t.p;
        let [m0, m1, m2, m3] = &mut t.m;
        cv[0].layer.run(pool, sc, &t.rgb, plain(a0));
        cv[1].layer.run(pool, sc, a0, pooled(cat0, c[6], p1));
        cv[2].layer.run(pool, sc, p1, plain(a1));
        cv[3].layer.run(pool, sc, a1, pooled(cat1, c[5], p2));
        cv[4].layer.run(pool, sc, p2, plain(a2));
        cv[5].layer.run(pool, sc, a2, pooled(cat2, c[4], p3));
        cv[6].layer.run(pool, sc, p3, plain(a3));
        cv[7].layer.run(pool, sc, a3, plain(&mut t.b3));
        cv[8].layer.run(pool, sc, &t.b3, plain(m3));
        cv[9].layer.run(pool, sc, m3, upsampled(cat2));
        cv[10].layer.run(pool, sc, cat2, plain(m2));
        cv[11].layer.run(pool, sc, m2, upsampled(cat1));
        cv[12].layer.run(pool, sc, cat1, plain(m1));
        cv[13].layer.run(pool, sc, m1, upsampled(cat0));
        cv[14].layer.run(pool, sc, cat0, plain(m0));
        cv[15].layer.run(pool, sc, m0, plain(&mut t.u3));
    }

    /// The F features of pixel (y, x) after [`NativeUnet::forward`]: the 1×1 output
    /// conv, summed in the runtime's order (bias first, then input channels).
    pub fn features_at(&self, t: &ImageTape, y: usize, x: usize, out: &mut [f32]) {
        let x_in = t.u3.pixel(y, x);
        let c7 = self.channels[7];
        let out = &mut out[..self.f];
        out.copy_from_slice(&self.out_bias);
        for (c, &xc) in x_in[..c7].iter().enumerate() {
            for (o, v) in out.iter_mut().enumerate() {
                *v += xc * self.out_weight[o * c7 + c];
            }
        }
    }

    /// Adds to `grads` the gradient of a loss whose gradient with respect to the
    /// features of pixels `pixels[i]` (row-major index `y·w + x`) is
    /// `grad_features[i·F..(i+1)·F]`. `work` holds the gradient maps (an
    /// [`ImageTape`] of the same size, reused); `tape` is the forward's.
    pub fn backward(
        &self,
        pool: &ThreadPool,
        tape: &ImageTape,
        pixels: &[usize],
        grad_features: &[f32],
        grads: &mut UnetGrads,
        work: &mut GradMaps,
    ) {
        let (h, w, f, c) = (tape.h, tape.w, self.f, self.channels);
        assert_eq!(grad_features.len(), pixels.len() * f);
        let g = &mut work.g;
        g.h = h;
        g.w = w;
        // 1×1 output conv at the sampled pixels (a pixel drawn twice adds twice).
        let c7 = c[7];
        zero_map(&mut g.u3, h, w);
        for (i, &px) in pixels.iter().enumerate() {
            let (y, x) = (px / w, px % w);
            let gf = &grad_features[i * f..(i + 1) * f];
            let u = tape.u3.pixel(y, x);
            let gu = g.u3.pixel_mut(y, x);
            for (o, &go) in gf.iter().enumerate() {
                grads.out_bias[o] += go;
                let wrow = &self.out_weight[o * c7..(o + 1) * c7];
                let grow = &mut grads.out_weight[o * c7..(o + 1) * c7];
                for k in 0..c7 {
                    grow[k] += go * u[k];
                    gu[k] += go * wrow[k];
                }
            }
        }
        let gp = &mut work.pre;
        // up3: m0 → u3, cat0 → m0.
        mask_plain(&mut gp[0], &g.u3, &tape.u3, c[7]);
        self.conv_back(pool, 15, &tape.m[0], &gp[0], grads, Some(&mut g.m[0]));
        mask_plain(&mut gp[0], &g.m[0], &tape.m[0], c[7]);
        self.conv_back(pool, 14, &tape.cat[0], &gp[0], grads, Some(&mut g.cat[0]));
        // up2: m1 → (upsampled) cat0 head, cat1 → m1.
        mask_upsampled(&mut gp[1], &g.cat[0], &tape.cat[0], c[6]);
        self.conv_back(pool, 13, &tape.m[1], &gp[1], grads, Some(&mut g.m[1]));
        mask_plain(&mut gp[1], &g.m[1], &tape.m[1], c[6]);
        self.conv_back(pool, 12, &tape.cat[1], &gp[1], grads, Some(&mut g.cat[1]));
        // up1.
        mask_upsampled(&mut gp[2], &g.cat[1], &tape.cat[1], c[5]);
        self.conv_back(pool, 11, &tape.m[2], &gp[2], grads, Some(&mut g.m[2]));
        mask_plain(&mut gp[2], &g.m[2], &tape.m[2], c[5]);
        self.conv_back(pool, 10, &tape.cat[2], &gp[2], grads, Some(&mut g.cat[2]));
        // up0.
        mask_upsampled(&mut gp[3], &g.cat[2], &tape.cat[2], c[4]);
        self.conv_back(pool, 9, &tape.m[3], &gp[3], grads, Some(&mut g.m[3]));
        mask_plain(&mut gp[3], &g.m[3], &tape.m[3], c[4]);
        self.conv_back(pool, 8, &tape.b3, &gp[3], grads, Some(&mut g.b3));
        // down3.
        mask_plain(&mut gp[3], &g.b3, &tape.b3, c[3]);
        self.conv_back(pool, 7, &tape.a[3], &gp[3], grads, Some(&mut g.a[3]));
        mask_plain(&mut gp[3], &g.a[3], &tape.a[3], c[3]);
        self.conv_back(pool, 6, &tape.p[2], &gp[3], grads, Some(&mut g.p[2]));
        // down2: the skip b2 (cat2's tail) also fed the pool.
        mask_skip(
            &mut gp[2],
            &g.cat[2],
            &tape.cat[2],
            c[4],
            &g.p[2],
            &tape.p[2],
            c[2],
        );
        self.conv_back(pool, 5, &tape.a[2], &gp[2], grads, Some(&mut g.a[2]));
        mask_plain(&mut gp[2], &g.a[2], &tape.a[2], c[2]);
        self.conv_back(pool, 4, &tape.p[1], &gp[2], grads, Some(&mut g.p[1]));
        // down1.
        mask_skip(
            &mut gp[1],
            &g.cat[1],
            &tape.cat[1],
            c[5],
            &g.p[1],
            &tape.p[1],
            c[1],
        );
        self.conv_back(pool, 3, &tape.a[1], &gp[1], grads, Some(&mut g.a[1]));
        mask_plain(&mut gp[1], &g.a[1], &tape.a[1], c[1]);
        self.conv_back(pool, 2, &tape.p[0], &gp[1], grads, Some(&mut g.p[0]));
        // down0.
        mask_skip(
            &mut gp[0],
            &g.cat[0],
            &tape.cat[0],
            c[6],
            &g.p[0],
            &tape.p[0],
            c[0],
        );
        self.conv_back(pool, 1, &tape.a[0], &gp[0], grads, Some(&mut g.a[0]));
        mask_plain(&mut gp[0], &g.a[0], &tape.a[0], c[0]);
        self.conv_back(pool, 0, &tape.rgb, &gp[0], grads, None);
    }

    /// ∂W, ∂b (added to `grads`) and ∂in (written to `dx`) of conv `i`, from its
    /// masked output gradient `gpre` (first `cout` channels; ring zero).
    fn conv_back(
        &self,
        pool: &ThreadPool,
        i: usize,
        input: &FeatureMap,
        gpre: &FeatureMap,
        grads: &mut UnetGrads,
        dx: Option<&mut FeatureMap>,
    ) {
        let conv = &self.convs[i];
        let (cin, cout) = (conv.cin, conv.cout);
        let (h, w) = (input.height(), input.width());
        assert_eq!((gpre.height(), gpre.width()), (h, w));
        let pw = w + 2;
        let tasks = h.div_ceil(ROWS_PER_TASK);
        // Interior pixels of rows [y0, y1): padded pixel rows [first, last).
        let span = |t: usize| {
            let y0 = t * ROWS_PER_TASK;
            let y1 = (y0 + ROWS_PER_TASK).min(h);
            ((y0 + 1) * pw + 1, y1 * pw + w + 1)
        };
        let shift =
            |tap: usize| (tap / 3) as isize * pw as isize + (tap % 3) as isize - pw as isize - 1;
        let (ics, gcs) = (input.stride(), gpre.stride());
        let (idata, gdata) = (input.padded_data(), gpre.padded_data());
        // ∂W and ∂b: per-task partials, summed in task order. The three taps of a
        // kernel row (kx = 0, 1, 2) read pixel rows 1 apart, i.e. channel columns
        // `ics` apart of one overlapping view of the input (`cols` = 2·ics + cin
        // columns, row stride ics): one GEMM per kernel row instead of three.
        let cols = 2 * ics + cin;
        let per = 3 * cout * cols + cout;
        let mut partial = vec![0.0f32; tasks * per];
        {
            let slots: Vec<Mutex<&mut [f32]>> = partial.chunks_mut(per).map(Mutex::new).collect();
            pool.run(tasks, &|t, _| {
                let mut slot = slots[t].lock().unwrap_or_else(|e| e.into_inner());
                let (dw, db) = slot.split_at_mut(3 * cout * cols);
                let (first, last) = span(t);
                let n = last - first;
                let g = rows(gdata, gcs, first, n, cout);
                for ky in 0..3 {
                    let start = (first as isize + shift(3 * ky)) as usize;
                    let x = rows(idata, ics, start, n, cols);
                    let dst = MatMut::from_row_major_slice_mut(
                        &mut dw[ky * cout * cols..(ky + 1) * cout * cols],
                        cout,
                        cols,
                    );
                    matmul(dst, Accum::Replace, g.transpose(), x, 1.0, Par::Seq);
                }
                for p in first..last {
                    for (b, v) in db.iter_mut().zip(&gdata[p * gcs..p * gcs + cout]) {
                        *b += v;
                    }
                }
            });
        }
        let (gw, gb) = (&mut grads.weight[i], &mut grads.bias[i]);
        for part in partial.chunks(per) {
            for ky in 0..3 {
                for co in 0..cout {
                    let src = &part[(ky * cout + co) * cols..(ky * cout + co + 1) * cols];
                    for kx in 0..3 {
                        let tap = 3 * ky + kx;
                        for ci in 0..cin {
                            gw[(co * cin + ci) * 9 + tap] += src[kx * ics + ci];
                        }
                    }
                }
            }
            for (b, v) in gb.iter_mut().zip(&part[3 * cout * cols..]) {
                *b += v;
            }
        }
        // ∂in: each task writes its own pixel rows.
        let Some(dx) = dx else { return };
        dx.set_size(h, w);
        let dcs = dx.stride();
        assert!(dcs >= cin);
        if h.is_multiple_of(2) && w.is_multiple_of(2) {
            conv.back.run(pool, &self.scratch, gpre, plain(dx));
        } else {
            let data = dx.padded_data_mut();
            let mut parts: Vec<Mutex<&mut [f32]>> = Vec::with_capacity(tasks);
            let mut rest = &mut data[..];
            let mut offset = 0;
            for t in 0..tasks {
                let (first, last) = span(t);
                let (_, tail) = std::mem::take(&mut rest).split_at_mut(first * dcs - offset);
                let (mine, tail) = tail.split_at_mut((last - first) * dcs);
                parts.push(Mutex::new(mine));
                rest = tail;
                offset = last * dcs;
            }
            let taps = &conv.taps;
            pool.run(tasks, &|t, _| {
                let mut part = parts[t].lock().unwrap_or_else(|e| e.into_inner());
                let (first, last) = span(t);
                let n = last - first;
                let len = part.len();
                // Row-major with a row stride, built as the transpose of a column-major
                // view: faer 0.24.4's `from_row_major_slice_with_stride_mut` swaps the
                // strides (it builds a column-major view; tested below).
                let mut dst =
                    MatMut::from_column_major_slice_with_stride_mut(&mut part[..len], cin, n, dcs)
                        .transpose_mut();
                for tap in 0..9 {
                    let start = (first as isize - shift(tap)) as usize;
                    let g = rows(gdata, gcs, start, n, cout);
                    let wt = MatRef::from_row_major_slice(
                        &taps[tap * cout * cin..(tap + 1) * cout * cin],
                        cout,
                        cin,
                    );
                    let accum = if tap == 0 { Accum::Replace } else { Accum::Add };
                    matmul(dst.as_mut(), accum, g, wt, 1.0, Par::Seq);
                }
            });
        }
        // The ring columns inside the row spans got sums too: back to zero.
        zero_ring(dx);
    }
}

/// Gradient maps of one image (same shapes as its tape) plus the masked output
/// gradient of each level's convs.
pub struct GradMaps {
    g: ImageTape,
    pre: [FeatureMap; 4],
    max_h: usize,
    max_w: usize,
}

impl GradMaps {
    /// Whether these maps can hold the gradients of `tape`'s image.
    pub fn fits(&self, tape: &ImageTape) -> bool {
        self.max_h >= tape.h && self.max_w >= tape.w
    }

    pub fn new(c: &ModelConfig, max_h: usize, max_w: usize) -> Self {
        let ch = c.encoder.channels;
        let widest = |l: usize| ch[l].max(ch[7 - l]);
        GradMaps {
            g: ImageTape::new(c, max_h, max_w),
            pre: std::array::from_fn(|l| {
                FeatureMap::with_capacity(max_h >> l, max_w >> l, widest(l))
            }),
            max_h,
            max_w,
        }
    }
}

fn pooled<'a>(map: &'a mut FeatureMap, channel: usize, pooled: &'a mut FeatureMap) -> Output<'a> {
    Output::Pooled {
        map,
        channel,
        pooled,
    }
}

/// `n` pixel rows of `cols` channels from pixel `start` of a map's padded data.
fn rows(data: &[f32], cs: usize, start: usize, n: usize, cols: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice_with_stride(&data[start * cs..], n, cols, cs)
}

fn plain(map: &mut FeatureMap) -> Output<'_> {
    Output::Plain { map, channel: 0 }
}

fn upsampled(map: &mut FeatureMap) -> Output<'_> {
    Output::Upsampled { map, channel: 0 }
}

fn zero_map(m: &mut FeatureMap, h: usize, w: usize) {
    m.set_size(h, w);
    m.padded_data_mut().fill(0.0);
}

fn zero_ring(m: &mut FeatureMap) {
    let (h, w, cs) = (m.height(), m.width(), m.stride());
    let pitch = (w + 2) * cs;
    let d = m.padded_data_mut();
    d[..pitch].fill(0.0);
    d[(h + 1) * pitch..(h + 2) * pitch].fill(0.0);
    for y in 1..=h {
        d[y * pitch..y * pitch + cs].fill(0.0);
        d[y * pitch + (w + 1) * cs..(y + 1) * pitch].fill(0.0);
    }
}

/// `pre = gout ⊙ [out > 0]` over the first `n` channels, same size. Row slices of
/// the padded layout (no per-pixel offset arithmetic or bounds checks in the loop).
fn mask_plain(pre: &mut FeatureMap, gout: &FeatureMap, out: &FeatureMap, n: usize) {
    let (h, w) = (out.height(), out.width());
    debug_assert_eq!((gout.height(), gout.width()), (h, w));
    pre.set_size(h, w);
    let (cp, cg, co) = (pre.stride(), gout.stride(), out.stride());
    let (g, o) = (gout.padded_data(), out.padded_data());
    let p = pre.padded_data_mut();
    for y in 0..h {
        let (gr, or, pr) = (
            &g[interior_row(y, w, cg)],
            &o[interior_row(y, w, co)],
            &mut p[interior_row(y, w, cp)],
        );
        let pixels = pr
            .chunks_exact_mut(cp)
            .zip(gr.chunks_exact(cg).zip(or.chunks_exact(co)));
        for (pp, (gg, oo)) in pixels {
            for ((p, &g), &o) in pp[..n].iter_mut().zip(&gg[..n]).zip(&oo[..n]) {
                *p = if o > 0.0 { g } else { 0.0 };
            }
        }
    }
}

/// The values of interior row `y` (all `w` pixels, `cs` floats each) in a padded map's
/// data.
#[inline]
fn interior_row(y: usize, w: usize, cs: usize) -> std::ops::Range<usize> {
    let start = ((y + 1) * (w + 2) + 1) * cs;
    start..start + w * cs
}

/// For a conv whose output was upsampled into the first `n` channels of `cat`:
/// `pre[y,x] = (Σ_{2×2} gcat[2y+i, 2x+j]) ⊙ [out > 0]` at half `cat`'s size.
fn mask_upsampled(pre: &mut FeatureMap, gcat: &FeatureMap, cat: &FeatureMap, n: usize) {
    let (h, w) = (cat.height() / 2, cat.width() / 2);
    pre.set_size(h, w);
    for y in 0..h {
        for x in 0..w {
            let o = cat.pixel(2 * y, 2 * x);
            let g = [
                gcat.pixel(2 * y, 2 * x),
                gcat.pixel(2 * y, 2 * x + 1),
                gcat.pixel(2 * y + 1, 2 * x),
                gcat.pixel(2 * y + 1, 2 * x + 1),
            ];
            let p = pre.pixel_mut(y, x);
            for k in 0..n {
                p[k] = if o[k] > 0.0 {
                    // Same order as candle's sum over the window: rows, then columns.
                    (g[0][k] + g[1][k]) + (g[2][k] + g[3][k])
                } else {
                    0.0
                };
            }
        }
    }
}

/// For a down block's second conv, whose output `b` is the tail of `cat` (from channel
/// `c0`, `n` channels) and the input of the 2×2 max pool `p`:
/// `pre = (gcat_tail + pool_backward(gp)) ⊙ [b > 0]`, the pooled gradient split evenly
/// among tied maxima. Per 2×2 window, its four pixels' channel slices are taken once.
#[allow(clippy::too_many_arguments)]
fn mask_skip(
    pre: &mut FeatureMap,
    gcat: &FeatureMap,
    cat: &FeatureMap,
    c0: usize,
    gp: &FeatureMap,
    p: &FeatureMap,
    n: usize,
) {
    let (h, w) = (cat.height(), cat.width());
    debug_assert_eq!((gcat.height(), gcat.width()), (h, w));
    debug_assert_eq!((p.height(), p.width()), (h / 2, w / 2));
    pre.set_size(h, w);
    let (cp, cc) = (pre.stride(), cat.stride());
    let (cd, gd) = (cat.padded_data(), gcat.padded_data());
    let pd = pre.padded_data_mut();
    for py in 0..h / 2 {
        let (y0, y1) = (2 * py, 2 * py + 1);
        let (r0, r1) = (interior_row(y0, w, cp), interior_row(y1, w, cp));
        let (top, bottom) = pd.split_at_mut(r1.start);
        let (pre0, pre1) = (&mut top[r0], &mut bottom[..w * cp]);
        let (b0, b1) = (&cd[interior_row(y0, w, cc)], &cd[interior_row(y1, w, cc)]);
        let (g0, g1) = (&gd[interior_row(y0, w, cc)], &gd[interior_row(y1, w, cc)]);
        for px in 0..w / 2 {
            let (pm, pg) = (&p.pixel(py, px)[..n], &gp.pixel(py, px)[..n]);
            let (x0, x1) = (2 * px * cc + c0, (2 * px + 1) * cc + c0);
            let b = [
                &b0[x0..x0 + n],
                &b0[x1..x1 + n],
                &b1[x0..x0 + n],
                &b1[x1..x1 + n],
            ];
            let g = [
                &g0[x0..x0 + n],
                &g0[x1..x1 + n],
                &g1[x0..x0 + n],
                &g1[x1..x1 + n],
            ];
            let (q0, q1) = (2 * px * cp, (2 * px + 1) * cp);
            let (p00, p01) = pre0.split_at_mut(q1);
            let (p10, p11) = pre1.split_at_mut(q1);
            let o = [
                &mut p00[q0..q0 + n],
                &mut p01[..n],
                &mut p10[q0..q0 + n],
                &mut p11[..n],
            ];
            for k in 0..n {
                let ties = b.iter().filter(|v| v[k] == pm[k]).count().max(1);
                let share = pg[k] / ties as f32;
                for i in 0..4 {
                    let v = b[i][k];
                    let mut gi = g[i][k];
                    if v == pm[k] {
                        gi += share;
                    }
                    o[i][k] = if v > 0.0 { gi } else { 0.0 };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdvpd_runtime::rng::SplitMix64;

    fn random_map(h: usize, w: usize, cs: usize, seed: u64) -> FeatureMap {
        let mut m = FeatureMap::with_capacity(h, w, cs);
        m.set_size(h, w);
        let mut r = SplitMix64::new(seed);
        for y in 0..h {
            for x in 0..w {
                for v in m.pixel_mut(y, x) {
                    *v = r.next_f64() as f32 - 0.5;
                }
            }
        }
        m
    }

    /// One conv's ∂W, ∂b, ∂in against naive f64 sums over the definition.
    #[test]
    fn conv_backward_matches_naive_sums() {
        // Even sides: ∂in by the Winograd input-gradient conv; odd: by shifted GEMMs.
        for (h, w) in [(18, 10), (15, 10)] {
            conv_backward_case(h, w);
        }
    }

    fn conv_backward_case(h: usize, w: usize) {
        let (cin, cout) = (5, 7);
        let mut r = SplitMix64::new(3);
        let weight: Vec<f32> = (0..9 * cin * cout)
            .map(|_| r.next_f64() as f32 - 0.5)
            .collect();
        let bias = vec![0.0; cout];
        let conv = Conv::new(&weight, &bias, cin, cout, 0);
        let input = random_map(h, w, cin + 2, 4);
        let gpre = random_map(h, w, cout, 5);
        let mut net_grads = UnetGrads {
            weight: vec![vec![0.0; 9 * cin * cout]],
            bias: vec![vec![0.0; cout]],
            out_weight: vec![],
            out_bias: vec![],
        };
        let net = NativeUnet {
            convs: vec![conv],
            out_weight: vec![],
            out_bias: vec![],
            channels: [0; 8],
            f: 0,
            scratch: PerThread::new(2, || WinogradScratch::new(8, 8)),
            threads: 2,
        };
        let mut dx = FeatureMap::with_capacity(h, w, cin + 1);
        let pool = ThreadPool::new(2);
        net.conv_back(&pool, 0, &input, &gpre, &mut net_grads, Some(&mut dx));
        let at = |m: &FeatureMap, y: isize, x: isize, c: usize| -> f64 {
            if y < 0 || x < 0 || y >= h as isize || x >= w as isize {
                0.0
            } else {
                m.pixel(y as usize, x as usize)[c] as f64
            }
        };
        let mut worst: f64 = 0.0;
        for co in 0..cout {
            for ci in 0..cin {
                for t in 0..9 {
                    let (ky, kx) = ((t / 3) as isize - 1, (t % 3) as isize - 1);
                    let mut s = 0.0;
                    for y in 0..h as isize {
                        for x in 0..w as isize {
                            s += at(&gpre, y, x, co) * at(&input, y + ky, x + kx, ci);
                        }
                    }
                    let got = net_grads.weight[0][(co * cin + ci) * 9 + t] as f64;
                    worst = worst.max((got - s).abs());
                }
            }
        }
        assert!(worst < 1e-4, "dW: {worst:e}");
        for y in 0..h as isize {
            for x in 0..w as isize {
                for ci in 0..cin {
                    let mut s = 0.0;
                    for co in 0..cout {
                        for t in 0..9 {
                            let (ky, kx) = ((t / 3) as isize - 1, (t % 3) as isize - 1);
                            s += at(&gpre, y - ky, x - kx, co)
                                * weight[(co * cin + ci) * 9 + t] as f64;
                        }
                    }
                    let got = dx.pixel(y as usize, x as usize)[ci] as f64;
                    assert!(
                        (got - s).abs() < 1e-4,
                        "{h}x{w} dx ({y},{x},{ci}): {got} vs {s}"
                    );
                }
            }
        }
    }
    /// The ReLU masks of the backward pass against per-pixel statements of their
    /// definitions (bit-equal: the same operations in the same order), with ties in
    /// the pooled windows and channel strides wider than the masked channels.
    #[test]
    fn relu_masks_match_their_definitions() {
        let (h, w, n, c0) = (6, 10, 5, 3);
        let (gout, out) = (random_map(h, w, n + 2, 11), random_map(h, w, n + 1, 12));
        let mut pre = FeatureMap::with_capacity(h, w, n + 3);
        mask_plain(&mut pre, &gout, &out, n);
        for y in 0..h {
            for x in 0..w {
                for k in 0..n {
                    let o = out.pixel(y, x)[k];
                    let want = if o > 0.0 { gout.pixel(y, x)[k] } else { 0.0 };
                    assert_eq!(
                        pre.pixel(y, x)[k].to_bits(),
                        want.to_bits(),
                        "({y},{x},{k})"
                    );
                }
            }
        }
        let (gcat, mut cat) = (random_map(h, w, c0 + n, 13), random_map(h, w, c0 + n, 14));
        // Ties: copy a window's max to a second pixel of the window in some channels.
        for (py, px, k) in [(0, 0, 0), (1, 2, 3), (2, 4, 1)] {
            let v = (0..4)
                .map(|i| cat.pixel(2 * py + i / 2, 2 * px + i % 2)[c0 + k])
                .fold(f32::NEG_INFINITY, f32::max)
                .abs();
            cat.pixel_mut(2 * py, 2 * px)[c0 + k] = v;
            cat.pixel_mut(2 * py + 1, 2 * px + 1)[c0 + k] = v;
        }
        let mut pooled = FeatureMap::with_capacity(h / 2, w / 2, n);
        pooled.set_size(h / 2, w / 2);
        for py in 0..h / 2 {
            for px in 0..w / 2 {
                for k in 0..n {
                    pooled.pixel_mut(py, px)[k] = (0..4)
                        .map(|i| cat.pixel(2 * py + i / 2, 2 * px + i % 2)[c0 + k])
                        .fold(f32::NEG_INFINITY, f32::max);
                }
            }
        }
        let gp = random_map(h / 2, w / 2, n, 15);
        let mut pre = FeatureMap::with_capacity(h, w, n + 1);
        mask_skip(&mut pre, &gcat, &cat, c0, &gp, &pooled, n);
        let mut tied = 0;
        for y in 0..h {
            for x in 0..w {
                let (py, px) = (y / 2, x / 2);
                for k in 0..n {
                    let pm = pooled.pixel(py, px)[k];
                    let window = [(0, 0), (0, 1), (1, 0), (1, 1)];
                    let ties = window
                        .iter()
                        .filter(|&&(i, j)| cat.pixel(2 * py + i, 2 * px + j)[c0 + k] == pm)
                        .count()
                        .max(1);
                    tied += (ties > 1) as usize;
                    let b = cat.pixel(y, x)[c0 + k];
                    let mut g = gcat.pixel(y, x)[c0 + k];
                    if b == pm {
                        g += gp.pixel(py, px)[k] / ties as f32;
                    }
                    let want = if b > 0.0 { g } else { 0.0 };
                    assert_eq!(
                        pre.pixel(y, x)[k].to_bits(),
                        want.to_bits(),
                        "({y},{x},{k})"
                    );
                }
            }
        }
        assert!(tied >= 3 * 4, "the test has tied windows ({tied})");
    }
}
