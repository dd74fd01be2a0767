//! The encoder U-Net of docs/model.md §2.3 on preallocated feature maps.
//!
//! Data flow (level l has size H/2^l × W/2^l; `cat_l` are concatenation buffers with
//! the upsampled path in their first channels and the skip in the rest):
//!
//! ```text
//! rgb ─down0.conv0→ a0 ─down0.conv1→ cat0[c6..] (=b0) ─pool→ p1
//! p1  ─down1.conv0→ a1 ─down1.conv1→ cat1[c5..] (=b1) ─pool→ p2
//! p2  ─down2.conv0→ a2 ─down2.conv1→ cat2[c4..] (=b2) ─pool→ p3
//! p3  ─down3.conv0→ a3 ─down3.conv1→ b3
//! b3  ─up0.conv0→ a3' ─up0.conv1→ up2 → cat2[..c4]
//! cat2 ─up1.conv0→ a2' ─up1.conv1→ up2 → cat1[..c5]
//! cat1 ─up2.conv0→ a1' ─up2.conv1→ up2 → cat0[..c6]
//! cat0 ─up3.conv0→ a0' ─up3.conv1→ cat0[..c7] (= u3; cat0 is dead by then; the 1×1
//!                                   `out` conv runs only at sampled pixels)
//! ```

use super::conv::{Conv3x3, FeatureMap, Output};
use super::winograd::{Winograd3x3, WinogradScratch};
use crate::kernels::MatmulPrecision;
use crate::parallel::ThreadPool;
use crate::schema;
use crate::scratch::PerThread;
use crate::weights::Weights;

/// The 1×1 output conv, transposed to `[cin][F]` for a vectorizable inner loop.
pub struct OutConv {
    cin: usize,
    f: usize,
    weight_t: Vec<f32>,
    bias: Vec<f32>,
}

impl OutConv {
    fn new(weight: &[f32], bias: &[f32], cin: usize, f: usize) -> Self {
        let mut weight_t = vec![0.0; cin * f];
        for o in 0..f {
            for c in 0..cin {
                weight_t[c * f + o] = weight[o * cin + c];
            }
        }
        OutConv {
            cin,
            f,
            weight_t,
            bias: bias.to_vec(),
        }
    }

    /// `out[..F] = W · x + b` (no activation).
    #[inline]
    pub fn apply(&self, x: &[f32], out: &mut [f32]) {
        let out = &mut out[..self.f];
        out.copy_from_slice(&self.bias);
        for (c, &xc) in x[..self.cin].iter().enumerate() {
            let w = &self.weight_t[c * self.f..(c + 1) * self.f];
            for (o, &wv) in out.iter_mut().zip(w) {
                *o += xc * wv;
            }
        }
    }

    /// F, the features written per pixel.
    pub fn features(&self) -> usize {
        self.f
    }
}

/// One 3×3 conv of the net: Winograd where the input has ≥ 8 channels, direct for
/// the RGB layer; level-3 layers keep the direct form too for odd sides (H or W not
/// divisible by 16).
pub struct ConvLayer {
    direct: Option<Conv3x3>,
    winograd: Option<Winograd3x3>,
}

impl ConvLayer {
    /// From PyTorch layout `weight [cout, cin, 3, 3]`; `level` is the U-Net level
    /// (0 = full resolution) the layer runs at.
    pub fn new(weight: &[f32], bias: &[f32], cin: usize, cout: usize, level: usize) -> Self {
        let wino = cin >= 8;
        ConvLayer {
            direct: (!wino || level == 3).then(|| Conv3x3::new(weight, bias, cin, cout)),
            winograd: wino.then(|| Winograd3x3::new(weight, bias, cin, cout)),
        }
    }

    /// Runs the layer on `input` into `out` (fused bias + ReLU).
    pub fn run(
        &self,
        pool: &ThreadPool,
        scratch: &PerThread<WinogradScratch>,
        input: &FeatureMap,
        out: Output<'_>,
    ) {
        let even = input.height().is_multiple_of(2) && input.width().is_multiple_of(2);
        match (&self.winograd, &self.direct) {
            (Some(w), _) if even => w.run(pool, scratch, input, out),
            (_, Some(d)) => d.run(pool, input, out),
            _ => unreachable!("level < 3 maps have even sides"),
        }
    }

    fn set_precision(&mut self, p: MatmulPrecision) -> bool {
        self.winograd.as_mut().is_none_or(|w| w.set_precision(p))
    }

    fn flops(&self, h: usize, w: usize) -> u64 {
        match (&self.winograd, &self.direct) {
            (Some(c), _) => c.flops(h, w),
            (_, Some(c)) => c.flops(h, w),
            _ => 0,
        }
    }

    fn channels(&self) -> (usize, usize) {
        match (&self.winograd, &self.direct) {
            (Some(c), _) => (c.cin(), c.cout()),
            (_, Some(c)) => (c.cin(), c.cout()),
            _ => (0, 0),
        }
    }
}

/// The encoder's U-Net (docs/model.md §2): packed weights and every feature map, sized at
/// construction for images up to a maximum size and a thread count.
pub struct UNet {
    convs: Vec<ConvLayer>,
    scratch: PerThread<WinogradScratch>,
    scratch_threads: usize,
    pub(crate) out: OutConv,
    rgb: FeatureMap,
    /// Intermediate (first conv of a block) per level.
    mid: [FeatureMap; 4],
    /// Concatenation buffers, levels 0..2; `cat[0]` is reused for u3 at the end.
    cat: [FeatureMap; 3],
    /// Pooled maps, levels 1..3 (index l−1).
    pooled: [FeatureMap; 3],
    b3: FeatureMap,
    channels: [usize; 8],
}

impl UNet {
    /// The Winograd layers' GEMMs in `p`; false where `p` is not available.
    pub fn set_precision(&mut self, p: MatmulPrecision) -> bool {
        self.convs.iter_mut().all(|l| l.set_precision(p))
    }

    /// Packs the weights and sizes every buffer for images up to `max_h × max_w`
    /// (sides divisible by 8).
    pub fn new(weights: &Weights, max_h: usize, max_w: usize, threads: usize) -> Self {
        let cfg = weights.config();
        let c = cfg.encoder.channels;
        let mut convs = Vec::new();
        for (i, (block, cin, cout)) in schema::unet_block_channels(cfg).iter().enumerate() {
            for (j, cin) in [(0, *cin), (1, *cout)] {
                let conv = schema::unet_conv(block, j);
                let w = weights.get(&schema::weight(&conv));
                let b = weights.get(&schema::bias(&conv));
                let level = if i < 4 { i } else { 7 - i };
                convs.push(ConvLayer::new(w, b, cin, *cout, level));
            }
        }
        let out = OutConv::new(
            weights.get(&schema::weight(schema::ENCODER_OUT)),
            weights.get(&schema::bias(schema::ENCODER_OUT)),
            c[7],
            cfg.feature_dim,
        );
        let lv = |l: usize| (max_h >> l, max_w >> l);
        let map = |l: usize, cs: usize| FeatureMap::with_capacity(lv(l).0, lv(l).1, cs);
        // Mid maps hold the widest block-internal map of each level (down or up).
        let (max_cin, max_cout) = convs.iter().fold((1, 1), |(a, b), l| {
            let (i, o) = l.channels();
            (a.max(i), b.max(o))
        });
        UNet {
            scratch: PerThread::new(threads.max(1), || WinogradScratch::new(max_cin, max_cout)),
            scratch_threads: threads.max(1),
            convs,
            out,
            rgb: map(0, 3),
            mid: [
                map(0, c[0].max(c[7])),
                map(1, c[1].max(c[6])),
                map(2, c[2].max(c[5])),
                map(3, c[3].max(c[4])),
            ],
            cat: [
                map(0, (c[6] + c[0]).max(c[7])),
                map(1, c[5] + c[1]),
                map(2, c[4] + c[2]),
            ],
            pooled: [map(1, c[0]), map(2, c[1]), map(3, c[2])],
            b3: map(3, c[3]),
            channels: c,
        }
    }

    /// FLOPs of one image (3×3 convs; the 1×1 output conv is counted per sample).
    pub fn flops(&self, h: usize, w: usize) -> u64 {
        self.convs
            .iter()
            .enumerate()
            .map(|(i, cv)| {
                let l = (i / 2).min(7);
                let level = if l < 4 { l } else { 7 - l };
                cv.flops(h >> level, w >> level)
            })
            .sum()
    }

    /// Runs the 3×3 part of the network on an `h × w` RGB image (row-major u8 RGB);
    /// afterwards [`UNet::features_at`] gives F features of any pixel.
    pub fn run(&mut self, pool: &ThreadPool, rgb: &[u8], h: usize, w: usize) {
        assert!(h.is_multiple_of(8) && w.is_multiple_of(8) && rgb.len() == h * w * 3);
        assert!(
            pool.threads() <= self.scratch_threads,
            "pool larger than the U-Net's scratch"
        );
        self.rgb.set_size(h, w);
        for y in 0..h {
            for x in 0..w {
                let px = self.rgb.pixel_mut(y, x);
                let s = &rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
                for k in 0..3 {
                    px[k] = s[k] as f32 * (1.0 / 255.0);
                }
            }
        }
        let c = self.channels;
        let cv = &self.convs;
        let sc = &self.scratch;
        let [m0, m1, m2, m3] = &mut self.mid;
        let [cat0, cat1, cat2] = &mut self.cat;
        let [p1, p2, p3] = &mut self.pooled;
        // Down path; each block's second conv writes the skip into its cat slice.
        cv[0].run(
            pool,
            sc,
            &self.rgb,
            Output::Plain {
                map: m0,
                channel: 0,
            },
        );
        cv[1].run(pool, sc, m0, pooled(cat0, c[6], p1));
        cv[2].run(
            pool,
            sc,
            p1,
            Output::Plain {
                map: m1,
                channel: 0,
            },
        );
        cv[3].run(pool, sc, m1, pooled(cat1, c[5], p2));
        cv[4].run(
            pool,
            sc,
            p2,
            Output::Plain {
                map: m2,
                channel: 0,
            },
        );
        cv[5].run(pool, sc, m2, pooled(cat2, c[4], p3));
        cv[6].run(
            pool,
            sc,
            p3,
            Output::Plain {
                map: m3,
                channel: 0,
            },
        );
        cv[7].run(
            pool,
            sc,
            m3,
            Output::Plain {
                map: &mut self.b3,
                channel: 0,
            },
        );
        // Up path; each block's second conv writes its upsampled output into the next
        // level's cat buffer.
        cv[8].run(
            pool,
            sc,
            &self.b3,
            Output::Plain {
                map: m3,
                channel: 0,
            },
        );
        cv[9].run(
            pool,
            sc,
            m3,
            Output::Upsampled {
                map: cat2,
                channel: 0,
            },
        );
        cv[10].run(
            pool,
            sc,
            cat2,
            Output::Plain {
                map: m2,
                channel: 0,
            },
        );
        cv[11].run(
            pool,
            sc,
            m2,
            Output::Upsampled {
                map: cat1,
                channel: 0,
            },
        );
        cv[12].run(
            pool,
            sc,
            cat1,
            Output::Plain {
                map: m1,
                channel: 0,
            },
        );
        cv[13].run(
            pool,
            sc,
            m1,
            Output::Upsampled {
                map: cat0,
                channel: 0,
            },
        );
        cv[14].run(
            pool,
            sc,
            cat0,
            Output::Plain {
                map: m0,
                channel: 0,
            },
        );
        cv[15].run(
            pool,
            sc,
            m0,
            Output::Plain {
                map: cat0,
                channel: 0,
            },
        );
    }

    /// The last block's output (c7 channels) at pixel (y, x), after [`UNet::run`].
    #[inline]
    pub fn last_block(&self, y: usize, x: usize) -> &[f32] {
        &self.cat[0].pixel(y, x)[..self.channels[7]]
    }

    /// The F output features of pixel (y, x) (1×1 conv of the last block).
    #[inline]
    pub fn features_at(&self, y: usize, x: usize, out: &mut [f32]) {
        self.out.apply(self.cat[0].pixel(y, x), out);
    }

    /// F, the features per pixel of the output.
    pub fn feature_dim(&self) -> usize {
        self.out.f
    }

    /// Largest pool (threads) the scratch was sized for.
    pub fn max_threads(&self) -> usize {
        self.scratch_threads
    }

    /// Input width of the 1×1 output conv (c7).
    pub fn out_cin(&self) -> usize {
        self.out.cin
    }
}

fn pooled<'a>(map: &'a mut FeatureMap, channel: usize, pooled: &'a mut FeatureMap) -> Output<'a> {
    Output::Pooled {
        map,
        channel,
        pooled,
    }
}
