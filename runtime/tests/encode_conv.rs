//! The encoder's 3×3 conv (fused ReLU, pooled and upsampled outputs) and the whole
//! U-Net against naive f64 loops written from docs/model.md §2.3, on fresh random inputs.
//! Tolerance: max |err| / max |ref| < 1e-5 (f32 accumulation over ≤ 9·C_in terms).

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::conv::{Conv3x3, FeatureMap, Output};
use hdvpd_runtime::encode::unet::UNet;
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::Weights;

/// Channels-first f64 image.
struct Img {
    c: usize,
    h: usize,
    w: usize,
    v: Vec<f64>,
}

impl Img {
    fn at(&self, c: usize, y: isize, x: isize) -> f64 {
        if y < 0 || x < 0 || y >= self.h as isize || x >= self.w as isize {
            0.0
        } else {
            self.v[(c * self.h + y as usize) * self.w + x as usize]
        }
    }
}

fn conv_ref(x: &Img, w: &[f32], b: &[f32], cout: usize) -> Img {
    conv_ref_act(x, w, b, cout, true)
}

/// [`conv_ref`] with or without the ReLU.
fn conv_ref_act(x: &Img, w: &[f32], b: &[f32], cout: usize, relu: bool) -> Img {
    let mut v = vec![0.0; cout * x.h * x.w];
    for o in 0..cout {
        for y in 0..x.h {
            for xx in 0..x.w {
                let mut s = b[o] as f64;
                for i in 0..x.c {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            s += w[((o * x.c + i) * 3 + ky) * 3 + kx] as f64
                                * x.at(
                                    i,
                                    y as isize + ky as isize - 1,
                                    xx as isize + kx as isize - 1,
                                );
                        }
                    }
                }
                v[(o * x.h + y) * x.w + xx] = if relu { s.max(0.0) } else { s };
            }
        }
    }
    Img {
        c: cout,
        h: x.h,
        w: x.w,
        v,
    }
}

fn pool_ref(x: &Img) -> Img {
    let (h, w) = (x.h / 2, x.w / 2);
    let mut v = vec![0.0; x.c * h * w];
    for c in 0..x.c {
        for y in 0..h {
            for xx in 0..w {
                let mut m = f64::NEG_INFINITY;
                for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    m = m.max(x.at(c, (2 * y + dy) as isize, (2 * xx + dx) as isize));
                }
                v[(c * h + y) * w + xx] = m;
            }
        }
    }
    Img { c: x.c, h, w, v }
}

fn up_ref(x: &Img) -> Img {
    let (h, w) = (x.h * 2, x.w * 2);
    let mut v = vec![0.0; x.c * h * w];
    for c in 0..x.c {
        for y in 0..h {
            for xx in 0..w {
                v[(c * h + y) * w + xx] = x.at(c, (y / 2) as isize, (xx / 2) as isize);
            }
        }
    }
    Img { c: x.c, h, w, v }
}

fn cat(a: &Img, b: &Img) -> Img {
    let mut v = a.v.clone();
    v.extend_from_slice(&b.v);
    Img {
        c: a.c + b.c,
        h: a.h,
        w: a.w,
        v,
    }
}

fn random(rng: &mut SplitMix64, n: usize, scale: f64) -> Vec<f32> {
    (0..n)
        .map(|_| ((rng.next_f64() * 2.0 - 1.0) * scale) as f32)
        .collect()
}

/// A random `cin × h × w` image (values in ±1), 3×3 weights (±0.5) and bias (±0.2)
/// for `cout` channels, drawn in that order.
fn random_case(
    rng: &mut SplitMix64,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
) -> (Img, Vec<f32>, Vec<f32>) {
    let x = Img {
        c: cin,
        h,
        w,
        v: random(rng, cin * h * w, 1.0)
            .iter()
            .map(|&v| v as f64)
            .collect(),
    };
    let wt = random(rng, cout * cin * 9, 0.5);
    let b = random(rng, cout, 0.2);
    (x, wt, b)
}

fn load(map: &mut FeatureMap, x: &Img) {
    map.set_size(x.h, x.w);
    for y in 0..x.h {
        for xx in 0..x.w {
            for c in 0..x.c {
                map.pixel_mut(y, xx)[c] = x.at(c, y as isize, xx as isize) as f32;
            }
        }
    }
}

/// max |map[off..off+c] − ref| / max |ref|.
fn rel_err(map: &FeatureMap, off: usize, r: &Img) -> f64 {
    assert_eq!((map.height(), map.width()), (r.h, r.w));
    let (mut e, mut m) = (0.0f64, 1e-12f64);
    for c in 0..r.c {
        for y in 0..r.h {
            for x in 0..r.w {
                let want = r.at(c, y as isize, x as isize);
                let got = map.pixel(y, x)[off + c] as f64;
                e = e.max((got - want).abs());
                m = m.max(want.abs());
            }
        }
    }
    e / m
}

#[test]
fn conv_pool_and_upsample_match_naive_f64() {
    let mut rng = SplitMix64::new(11);
    for threads in [1, 2] {
        let pool = ThreadPool::new(threads);
        // (cin, cout, h, w): 16- and 32-wide channel blocks, a mixed 32+16 split,
        // widths that leave partial pixel tiles, C_in = 3 like the first layer.
        for &(cin, cout, h, w) in &[
            (3, 8, 6, 10),
            (5, 32, 4, 12),
            (7, 40, 8, 6),
            (16, 64, 2, 18),
        ] {
            let (x, wt, b) = random_case(&mut rng, cin, cout, h, w);
            for portable in [false, true] {
                let conv = Conv3x3::new(&wt, &b, cin, cout);
                let conv = if portable { conv.portable() } else { conv };
                let mut input = FeatureMap::with_capacity(h, w, cin + 2); // stride > cin
                load(&mut input, &x);
                let want = conv_ref(&x, &wt, &b, cout);

                let off = 3;
                let mut out = FeatureMap::with_capacity(h, w, cout + off + 1);
                let mut pooled = FeatureMap::with_capacity(h / 2, w / 2, cout);
                conv.run(
                    &pool,
                    &input,
                    Output::Pooled {
                        map: &mut out,
                        channel: off,
                        pooled: &mut pooled,
                    },
                );
                let e = rel_err(&out, off, &want);
                assert!(e < 1e-5, "conv {cin}->{cout} {h}x{w}: rel err {e}");
                let e = rel_err(&pooled, 0, &pool_ref(&want));
                assert!(e < 1e-5, "pool {cin}->{cout}: rel err {e}");

                let mut up = FeatureMap::with_capacity(2 * h, 2 * w, cout + 1);
                conv.run(
                    &pool,
                    &input,
                    Output::Upsampled {
                        map: &mut up,
                        channel: 1,
                    },
                );
                let e = rel_err(&up, 1, &up_ref(&want));
                assert!(e < 1e-5, "upsampled {cin}->{cout}: rel err {e}");

                // Plain output, and a relu'd negative bias really clips.
                let mut plain = FeatureMap::with_capacity(h, w, cout);
                conv.run(
                    &pool,
                    &input,
                    Output::Plain {
                        map: &mut plain,
                        channel: 0,
                    },
                );
                assert!(rel_err(&plain, 0, &want) < 1e-5);
            }
        }
    }
}

/// The U-Net of docs/model.md §2.3 in f64, straight from the text.
fn unet_ref(weights: &Weights, rgb: &[u8], h: usize, w: usize) -> Img {
    let c = weights.config().encoder.channels;
    let x = Img {
        c: 3,
        h,
        w,
        v: (0..3 * h * w)
            .map(|i| {
                let (ch, p) = (i / (h * w), i % (h * w));
                rgb[p * 3 + ch] as f64 / 255.0
            })
            .collect(),
    };
    let block = |name: &str, x: &Img, cout: usize| {
        let a = conv_ref(
            x,
            weights.get(&format!("encoder.{name}.conv0.weight")),
            weights.get(&format!("encoder.{name}.conv0.bias")),
            cout,
        );
        conv_ref(
            &a,
            weights.get(&format!("encoder.{name}.conv1.weight")),
            weights.get(&format!("encoder.{name}.conv1.bias")),
            cout,
        )
    };
    let b0 = block("down0", &x, c[0]);
    let b1 = block("down1", &pool_ref(&b0), c[1]);
    let b2 = block("down2", &pool_ref(&b1), c[2]);
    let b3 = block("down3", &pool_ref(&b2), c[3]);
    let u0 = block("up0", &b3, c[4]);
    let u1 = block("up1", &cat(&up_ref(&u0), &b2), c[5]);
    let u2 = block("up2", &cat(&up_ref(&u1), &b1), c[6]);
    let u3 = block("up3", &cat(&up_ref(&u2), &b0), c[7]);
    // 1×1 output conv, no activation.
    let f = weights.config().feature_dim;
    let (ow, ob) = (
        weights.get("encoder.out.weight"),
        weights.get("encoder.out.bias"),
    );
    let mut v = vec![0.0; f * h * w];
    for o in 0..f {
        for p in 0..h * w {
            let mut s = ob[o] as f64;
            for i in 0..c[7] {
                s += ow[o * c[7] + i] as f64 * u3.v[i * h * w + p];
            }
            v[o * h * w + p] = s;
        }
    }
    Img { c: f, h, w, v }
}

#[test]
fn unet_matches_naive_f64_and_is_thread_count_independent() {
    let mut cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    cfg.encoder.channels = [8, 16, 24, 32, 40, 24, 16, 8];
    let weights = Weights::init(&cfg, 5, true);
    // 16×24: level 3 is 2×3 (odd → direct kernel); 32×32: level 3 is 4×4 (Winograd).
    for (h, w) in [(16usize, 24usize), (32, 32)] {
        let mut rng = SplitMix64::new(3);
        let rgb: Vec<u8> = (0..h * w * 3).map(|_| rng.below(256) as u8).collect();
        let want = unet_ref(&weights, &rgb, h, w);
        let f = cfg.feature_dim;
        let mut results = Vec::new();
        for threads in [1, 2] {
            let pool = ThreadPool::new(threads);
            // Capacity larger than the image: buffers are reused at a smaller size.
            let mut net = UNet::new(&weights, 32, 40, 2);
            net.run(&pool, &vec![200u8; 32 * 40 * 3], 32, 40);
            net.run(&pool, &rgb, h, w);
            let (mut e, mut m) = (0.0f64, 1e-12f64);
            let mut got = vec![0.0f32; f * h * w];
            for y in 0..h {
                for x in 0..w {
                    net.features_at(y, x, &mut got[(y * w + x) * f..(y * w + x + 1) * f]);
                    for o in 0..f {
                        let r = want.v[o * h * w + y * w + x];
                        e = e.max((got[(y * w + x) * f + o] as f64 - r).abs());
                        m = m.max(r.abs());
                    }
                }
            }
            assert!(e / m < 1e-5, "U-Net rel err {} ({threads} threads)", e / m);
            results.push(got);
        }
        assert_eq!(
            results[0], results[1],
            "bits differ between 1 and 2 threads"
        );
    }
}

#[test]
fn winograd_conv_without_relu_matches_naive_f64() {
    use hdvpd_runtime::encode::winograd::{Winograd3x3, WinogradScratch};
    use hdvpd_runtime::scratch::PerThread;
    let mut rng = SplitMix64::new(13);
    let pool = ThreadPool::new(2);
    let scratch = PerThread::new(2, || WinogradScratch::new(64, 64));
    for &(cin, cout, h, w) in &[(7, 5, 18, 10), (16, 40, 8, 36)] {
        let (x, wt, b) = random_case(&mut rng, cin, cout, h, w);
        let want = conv_ref_act(&x, &wt, &b, cout, false);
        assert!(want.v.iter().any(|&v| v < -0.1), "negative outputs to keep");
        for portable in [false, true] {
            let conv = Winograd3x3::new(&wt, &b, cin, cout).without_relu();
            let conv = if portable { conv.portable() } else { conv };
            let mut input = FeatureMap::with_capacity(h, w, cin);
            load(&mut input, &x);
            let mut out = FeatureMap::with_capacity(h, w, cout);
            conv.run(
                &pool,
                &scratch,
                &input,
                Output::Plain {
                    map: &mut out,
                    channel: 0,
                },
            );
            let e = rel_err(&out, 0, &want);
            assert!(
                e < 1e-5,
                "{cin}->{cout} {h}x{w} portable {portable}: rel err {e}"
            );
        }
    }
}

#[test]
fn winograd_conv_matches_naive_f64() {
    use hdvpd_runtime::encode::winograd::{Winograd3x3, WinogradScratch};
    use hdvpd_runtime::scratch::PerThread;
    let mut rng = SplitMix64::new(12);
    for threads in [1, 2] {
        let pool = ThreadPool::new(threads);
        let scratch = PerThread::new(threads, || WinogradScratch::new(64, 64));
        // Several chunks of tiles per row (w/2 > 16), partial chunks, 16/32/48 blocks.
        for &(cin, cout, h, w) in &[
            (3, 8, 6, 10),
            (5, 32, 4, 40),
            (7, 40, 8, 6),
            (64, 48, 2, 70),
        ] {
            let (x, wt, b) = random_case(&mut rng, cin, cout, h, w);
            let want = conv_ref(&x, &wt, &b, cout);
            for portable in [false, true] {
                let conv = Winograd3x3::new(&wt, &b, cin, cout);
                let conv = if portable { conv.portable() } else { conv };
                let mut input = FeatureMap::with_capacity(h, w, cin + 1);
                load(&mut input, &x);
                let mut out = FeatureMap::with_capacity(h, w, cout + 2);
                let mut pooled = FeatureMap::with_capacity(h / 2, w / 2, cout);
                conv.run(
                    &pool,
                    &scratch,
                    &input,
                    Output::Pooled {
                        map: &mut out,
                        channel: 2,
                        pooled: &mut pooled,
                    },
                );
                let e = rel_err(&out, 2, &want);
                assert!(e < 1e-5, "winograd {cin}->{cout} {h}x{w}: rel err {e}");
                assert!(rel_err(&pooled, 0, &pool_ref(&want)) < 1e-5);
                let mut up = FeatureMap::with_capacity(2 * h, 2 * w, cout);
                conv.run(
                    &pool,
                    &scratch,
                    &input,
                    Output::Upsampled {
                        map: &mut up,
                        channel: 0,
                    },
                );
                assert!(rel_err(&up, 0, &up_ref(&want)) < 1e-5);
            }
        }
    }
}

/// Each kernel set this CPU has (AVX-512, AVX2 + FMA, portable) against the naive f64
/// conv and against the portable kernels, direct and Winograd, on shapes that cover
/// every register-tile class: C_in not a multiple of 8 (masked transform tails),
/// 16-, 32- and 32+16-wide channel blocks, 1..=16 rows per GEMM call and partial
/// pixel tiles. Bounds: max |err| / max |ref| < 1e-5 against f64 (as above), and
/// max |set − portable| / max |ref| < 1e-5 (the SIMD sets fuse each multiply-add, so
/// they round once where the portable loop rounds twice: a few ulps × 9·C_in, not
/// the same bits). A set the CPU lacks is reported as skipped, by name.
#[test]
fn every_kernel_set_matches_portable_and_naive_f64() {
    use hdvpd_runtime::encode::winograd::{Winograd3x3, WinogradScratch};
    use hdvpd_runtime::kernels::KernelSet;
    use hdvpd_runtime::scratch::PerThread;
    let mut rng = SplitMix64::new(17);
    let pool = ThreadPool::new(2);
    let scratch = PerThread::new(2, || WinogradScratch::new(64, 64));
    // (cin, cout, h, w)
    let shapes = [
        (3, 32, 4, 10),
        (5, 16, 3, 13),
        (9, 48, 4, 26),
        (12, 16, 4, 26),
        (64, 40, 2, 70),
    ];
    let mut ran = Vec::new();
    for set in KernelSet::ALL {
        assert_eq!(KernelSet::from_name(set.name()), Some(set));
        if !set.supported() {
            eprintln!(
                "skipped: {} encoder conv kernels (CPU lacks {})",
                set.name(),
                set.requirement()
            );
            continue;
        }
        ran.push(set.name());
        let (mut worst_ref, mut worst_portable) = (0.0f64, 0.0f64);
        for &(cin, cout, h, w) in &shapes {
            let (x, wt, b) = random_case(&mut rng, cin, cout, h, w);
            let want = conv_ref(&x, &wt, &b, cout);
            let mut input = FeatureMap::with_capacity(h, w, cin + 1);
            load(&mut input, &x);
            // [direct, winograd] outputs of `set`, then of the portable kernels.
            let run = |set: KernelSet| {
                let mut direct = FeatureMap::with_capacity(h, w, cout);
                let conv = Conv3x3::new(&wt, &b, cin, cout).with_kernel_set(set);
                assert_eq!(conv.kernel_set(), set);
                let out = Output::Plain {
                    map: &mut direct,
                    channel: 0,
                };
                conv.run(&pool, &input, out);
                let mut wino = FeatureMap::with_capacity(h, w, cout);
                if h % 2 == 0 && w % 2 == 0 {
                    let conv = Winograd3x3::new(&wt, &b, cin, cout).with_kernel_set(set);
                    assert_eq!(conv.kernel_set(), set);
                    let out = Output::Plain {
                        map: &mut wino,
                        channel: 0,
                    };
                    conv.run(&pool, &scratch, &input, out);
                }
                [direct, wino]
            };
            let got = run(set);
            let portable = run(KernelSet::Portable);
            for (kind, (g, p)) in ["direct", "winograd"].iter().zip(got.iter().zip(&portable)) {
                if g.height() == 0 {
                    continue; // odd side: no Winograd run
                }
                let e = rel_err(g, 0, &want);
                assert!(
                    e < 1e-5,
                    "{} {kind} {cin}->{cout} {h}x{w}: rel err {e}",
                    set.name()
                );
                // The portable output as an Img, to measure the two sets' distance on
                // the same scale (max |ref|).
                let mut pv = Img {
                    c: cout,
                    h,
                    w,
                    v: vec![0.0; cout * h * w],
                };
                for c in 0..cout {
                    for y in 0..h {
                        for xx in 0..w {
                            pv.v[(c * h + y) * w + xx] = p.pixel(y, xx)[c] as f64;
                        }
                    }
                }
                let scale = want.v.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
                let pm = pv.v.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
                let d = rel_err(g, 0, &pv) * pm / scale;
                assert!(
                    d < 1e-5,
                    "{} {kind} {cin}->{cout} {h}x{w}: vs portable {d}",
                    set.name()
                );
                worst_ref = worst_ref.max(e);
                worst_portable = worst_portable.max(d);
            }
        }
        eprintln!(
            "{}: max rel err vs f64 {worst_ref:.2e}, vs portable {worst_portable:.2e}",
            set.name()
        );
    }
    assert!(ran.contains(&"portable"));
}
