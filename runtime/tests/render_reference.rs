//! Renderer vs a naive reference written from docs/model.md §5: brute-force sample
//! placement, f64 brute-force 16-NN, kernels, MLP and compositing. Also: the DDA keeps
//! exactly the brute-force sample set, never skips a candidate within 2 cm of a
//! particle, images do not depend on the thread count, and bad inputs are errors.

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::{look_at, Camera, Intrinsics};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::{
    Renderer, SampleParams, SamplePlacement, DEFAULT_TRANSMITTANCE_CUTOFF,
};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::{InputError, Weights};

fn cloud(rng: &mut SplitMix64, n: usize) -> Vec<[f32; 3]> {
    // A sheet plus a blob: surface-like and volume-like parts.
    (0..n)
        .map(|i| {
            let u = |r: &mut SplitMix64| r.next_f64() as f32;
            if i % 3 == 0 {
                [0.3 + 0.1 * u(rng), 0.3 + 0.1 * u(rng), 0.05 + 0.1 * u(rng)]
            } else {
                [0.2 + 0.3 * u(rng), 0.2 + 0.3 * u(rng), 0.002 * u(rng)]
            }
        })
        .collect()
}

fn params() -> SampleParams {
    SampleParams {
        near: 0.1,
        far: 2.0,
        step: 0.005,
        offset: 0.5,
        max_samples: 64,
    }
}

fn random_ray(rng: &mut SplitMix64) -> ([f32; 3], [f32; 3]) {
    let u = |r: &mut SplitMix64| r.next_f64() as f32;
    let o = match rng.below(3) {
        0 => [0.35 + 0.05 * u(rng), 0.35, 0.08], // inside the grid
        _ => [u(rng) * 1.2 - 0.1, u(rng) * 1.2 - 0.1, 0.3 + 0.5 * u(rng)],
    };
    let target = [0.2 + 0.3 * u(rng), 0.2 + 0.3 * u(rng), 0.1 * u(rng)];
    let mut d = [target[0] - o[0], target[1] - o[1], target[2] - o[2]];
    match rng.below(6) {
        0 => d = [0.0, 0.0, -1.0], // axis-aligned
        1 => d[1] = 0.0,
        _ => {}
    }
    // Camera-style direction: scale so the "z" component magnitude is ~1.
    let s = 1.0 / d.iter().fold(0f32, |m, v| m.max(v.abs()));
    ([o[0], o[1], o[2]], [d[0] * s, d[1] * s, d[2] * s])
}

#[test]
fn dda_placement_equals_brute_force_and_keeps_everything_within_2cm() {
    let mut rng = SplitMix64::new(21);
    let p = params();
    let mut grid = SamplePlacement::with_capacity(0.02, 1 << 20);
    let (mut a, mut b) = (vec![0u32; 64], vec![0u32; 64]);
    let mut total = 0;
    for trial in 0..6 {
        let pts = cloud(&mut rng, 50 + 400 * trial);
        grid.build(&pts).unwrap();
        for _ in 0..400 {
            let (o, d) = random_ray(&mut rng);
            let sp = SampleParams {
                max_samples: [64, 8, 64][rng.below(3)],
                ..p
            };
            let na = grid.place(o, d, &sp, &mut a);
            let nb = grid.place_reference(o, d, &sp, &mut b);
            assert_eq!(&a[..na], &b[..nb], "ray o {o:?} d {d:?}");
            total += na;
            // Bound: every candidate within 2 cm (= one cell) of a particle is kept,
            // unless S_max samples were kept before it.
            for k in 0..sp.candidates() {
                let t = sp.t(k);
                let q = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                let near = pts.iter().any(|x| {
                    let e = [
                        (q[0] - x[0]) as f64,
                        (q[1] - x[1]) as f64,
                        (q[2] - x[2]) as f64,
                    ];
                    (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt() <= 0.02
                });
                if near {
                    let full_before = na == sp.max_samples && a[na - 1] < k as u32;
                    assert!(
                        a[..na].contains(&(k as u32)) || full_before,
                        "candidate {k} within 2 cm skipped"
                    );
                }
            }
        }
    }
    assert!(
        total > 1000,
        "test rays must hit the particles ({total} samples)"
    );
}

fn camera(h: usize, w: usize) -> Camera {
    Camera {
        width: w,
        height: h,
        intrinsics: Intrinsics {
            fx: 0.9 * w as f32,
            fy: 0.9 * w as f32,
            cx: w as f32 / 2.0,
            cy: h as f32 / 2.0,
        },
        camera_to_world: look_at([0.35, -0.1, 0.45], [0.35, 0.35, 0.03]),
    }
}

/// docs/model.md §5 in f64 for one pixel (placement by the shared predicate: it is the
/// definition, and its f32 arithmetic is part of it).
#[allow(clippy::too_many_arguments)]
fn reference_pixel(
    weights: &Weights,
    grid: &SamplePlacement,
    cam: &Camera,
    u: usize,
    v: usize,
    pts: &[[f32; 3]],
    feats: &[f32],
) -> ([f64; 3], f64) {
    let cfg = weights.config();
    let r = &cfg.renderer;
    let f = cfg.feature_dim;
    let sp = SampleParams {
        near: r.near,
        far: r.far,
        step: r.step,
        offset: 0.5,
        max_samples: r.max_samples,
    };
    let (o, d) = cam.ray(u, v);
    let mut ks = vec![0u32; r.max_samples];
    let n = grid.place_reference(o, d, &sp, &mut ks);
    let dn = (d.iter().map(|&x| (x as f64).powi(2)).sum::<f64>()).sqrt();
    let lin = |i: usize, x: &[f64], relu: bool| -> Vec<f64> {
        let w = weights.get(&format!("renderer.mlp.{i}.weight"));
        let b = weights.get(&format!("renderer.mlp.{i}.bias"));
        (0..b.len())
            .map(|o| {
                let s = b[o] as f64
                    + (0..x.len())
                        .map(|j| w[o * x.len() + j] as f64 * x[j])
                        .sum::<f64>();
                if relu {
                    s.max(0.0)
                } else {
                    s
                }
            })
            .collect()
    };
    let (mut trans, mut rgb, mut acc, mut dep) = (1.0f64, [0.0f64; 3], 0.0, 0.0);
    for &k in &ks[..n] {
        let t = sp.t(k as usize);
        let q = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        let mut nb: Vec<(f64, usize)> = pts
            .iter()
            .enumerate()
            .map(|(j, x)| {
                (
                    (0..3)
                        .map(|a| ((q[a] - x[a]) as f64).powi(2))
                        .sum::<f64>()
                        .sqrt(),
                    j,
                )
            })
            .collect();
        nb.sort_by(|a, b| a.partial_cmp(b).unwrap());
        nb.truncate(r.neighbors);
        let mut x = Vec::new();
        let mut s_total = 0.0;
        for kern in &r.kernels {
            let w: Vec<f64> = nb
                .iter()
                .map(|&(dj, _)| (-((dj - kern[0] as f64) / kern[1] as f64).powi(2)).exp())
                .collect();
            let s: f64 = w.iter().sum();
            for c in 0..f {
                x.push(
                    nb.iter()
                        .zip(&w)
                        .map(|(&(_, j), wj)| wj * feats[j * f + c] as f64)
                        .sum::<f64>()
                        / (s + 1e-6),
                );
            }
            x.push((1.0 + s).ln());
            s_total += s;
        }
        x.extend(d.iter().map(|&c| c as f64 / dn));
        let h1 = lin(0, &x, true);
        let h2 = lin(1, &h1, true);
        let out = lin(2, &h2, false);
        let softplus = (1.0 + out[0].exp()).ln();
        let sigma = r.sigma_scale as f64 * (1.0 - (-s_total).exp()) * softplus;
        let alpha = 1.0 - (-sigma * r.step as f64 * dn).exp();
        for c in 0..3 {
            rgb[c] += trans * alpha / (1.0 + (-out[1 + c]).exp());
        }
        acc += trans * alpha;
        dep += trans * alpha * t as f64;
        trans *= 1.0 - alpha;
    }
    for c in rgb.iter_mut() {
        *c += trans;
    }
    (rgb, if acc < 1e-3 { 0.0 } else { dep / acc })
}

#[test]
fn render_matches_naive_reference_and_is_thread_count_independent() {
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let weights = Weights::init(&cfg, 17, true);
    let f = cfg.feature_dim;
    let mut rng = SplitMix64::new(8);
    let pts = cloud(&mut rng, 600);
    let feats: Vec<f32> = (0..pts.len() * f)
        .map(|_| (rng.next_f64() * 4.0 - 2.0) as f32)
        .collect();
    let (h, w) = (12, 16);
    let cam = camera(h, w);
    let mut images = Vec::new();
    for threads in [1, 2] {
        let pool = ThreadPool::new(threads);
        let mut r = Renderer::new(&weights, 1000, threads, 1 << 20);
        // The exact composite (early termination off): the reference sums every sample.
        r.set_transmittance_cutoff(0.0).unwrap();
        let (mut rgb, mut depth) = (vec![0f32; h * w * 3], vec![0f32; h * w]);
        let stats = r
            .render(&pool, &cam, &pts, &feats, &mut rgb, &mut depth)
            .unwrap();
        assert!(
            stats.rays_with_samples > h * w / 4 && stats.samples > 0,
            "{stats:?}"
        );
        images.push((rgb, depth));
    }
    assert_eq!(images[0], images[1]);
    let (rgb, depth) = &images[0];
    let mut grid = SamplePlacement::with_capacity(cfg.renderer.cell, 1 << 20);
    grid.build(&pts).unwrap();
    let (mut e_rgb, mut e_depth, mut opaque) = (0.0f64, 0.0f64, 0);
    for v in 0..h {
        for u in 0..w {
            let (want, want_d) = reference_pixel(&weights, &grid, &cam, u, v, &pts, &feats);
            let p = v * w + u;
            for c in 0..3 {
                e_rgb = e_rgb.max((rgb[p * 3 + c] as f64 - want[c]).abs());
            }
            e_depth = e_depth.max((depth[p] as f64 - want_d).abs());
            opaque += (want.iter().sum::<f64>() < 2.9) as usize;
        }
    }
    assert!(
        opaque > 10,
        "reference images must not be blank ({opaque} pixels darker than white)"
    );
    // Colours in [0,1] and depths in metres: absolute tolerances.
    assert!(e_rgb < 2e-4, "max RGB error {e_rgb}");
    assert!(e_depth < 5e-4, "max depth error {e_depth}");
}

#[test]
fn empty_state_renders_white_and_bad_inputs_are_errors() {
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let weights = Weights::init(&cfg, 1, true);
    let f = cfg.feature_dim;
    let pool = ThreadPool::new(2);
    let mut r = Renderer::new(&weights, 100, 2, 1 << 16);
    let cam = camera(8, 8);
    let (mut rgb, mut depth) = (vec![0f32; 8 * 8 * 3], vec![1f32; 64]);
    r.render(&pool, &cam, &[], &[], &mut rgb, &mut depth)
        .unwrap();
    assert!(rgb.iter().all(|&c| c == 1.0) && depth.iter().all(|&d| d == 0.0));

    let pts = vec![[0.3f32, 0.3, 0.0]; 10];
    let feats = vec![0f32; 10 * f];
    let mut bad = pts.clone();
    bad[3][1] = f32::NAN;
    let e = r
        .render(&pool, &cam, &bad, &feats, &mut rgb, &mut depth)
        .unwrap_err();
    assert!(matches!(e, InputError::NonFinite { index: 3, .. }), "{e}");
    let e = r
        .render(&pool, &cam, &pts, &feats[..5], &mut rgb, &mut depth)
        .unwrap_err();
    assert!(matches!(e, InputError::Length { .. }));
    let many = vec![[0.3f32, 0.3, 0.0]; 101];
    let e = r
        .render(
            &pool,
            &cam,
            &many,
            &vec![0f32; 101 * f],
            &mut rgb,
            &mut depth,
        )
        .unwrap_err();
    assert!(matches!(e, InputError::OverCapacity { .. }));
    let mut spread = pts.clone();
    spread[0] = [5.0, 5.0, 5.0]; // bounding box over 2^16 cells
    let e = r
        .render(&pool, &cam, &spread, &feats, &mut rgb, &mut depth)
        .unwrap_err();
    assert!(matches!(e, InputError::GridTooLarge { .. }), "{e}");
    let e = r
        .render(&pool, &cam, &pts, &feats, &mut rgb[..3], &mut depth)
        .unwrap_err();
    assert!(matches!(e, InputError::Length { .. }));
    let mut skew = cam;
    skew.camera_to_world[0][1] = 0.5;
    let e = r
        .render(&pool, &skew, &pts, &feats, &mut rgb, &mut depth)
        .unwrap_err();
    assert!(matches!(e, InputError::NonRigidPose { .. }));
}

#[test]
fn early_termination_stays_within_its_bound() {
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let weights = Weights::init(&cfg, 17, true);
    let f = cfg.feature_dim;
    let mut rng = SplitMix64::new(8);
    let pts = cloud(&mut rng, 3000);
    let feats: Vec<f32> = (0..pts.len() * f)
        .map(|_| (rng.next_f64() * 4.0 - 2.0) as f32)
        .collect();
    let (h, w) = (24, 32);
    let cam = camera(h, w);
    let pool = ThreadPool::new(2);
    let mut r = Renderer::new(&weights, pts.len(), 2, 1 << 20);
    assert_eq!(
        r.transmittance_cutoff(),
        DEFAULT_TRANSMITTANCE_CUTOFF,
        "on by default"
    );
    r.set_transmittance_cutoff(0.0).unwrap();
    let (mut rgb, mut depth) = (vec![0f32; h * w * 3], vec![0f32; h * w]);
    let full = r
        .render(&pool, &cam, &pts, &feats, &mut rgb, &mut depth)
        .unwrap();
    assert_eq!(full.terminated_rays, 0, "0 turns it off");
    // The default (1e-3) among them.
    for cutoff in [1e-1f32, 1e-2, DEFAULT_TRANSMITTANCE_CUTOFF, 1e-4] {
        r.set_transmittance_cutoff(cutoff).unwrap();
        let (mut rgb2, mut depth2) = (vec![0f32; h * w * 3], vec![0f32; h * w]);
        let cut = r
            .render(&pool, &cam, &pts, &feats, &mut rgb2, &mut depth2)
            .unwrap();
        if cutoff >= 1e-2 {
            assert!(cut.terminated_rays > 10, "cutoff {cutoff}: {cut:?}");
            assert!(cut.samples < full.samples, "cutoff {cutoff}: {cut:?}");
        }
        // Colour: at most the cutoff per channel (plus f32 rounding of the MLP
        // run on other tiles). Depth: 2·ε·far/(1 − ε) where the ray was opaque.
        let far = cfg.renderer.far;
        for p in 0..h * w {
            for c in 0..3 {
                let e = (rgb2[p * 3 + c] - rgb[p * 3 + c]).abs();
                assert!(e <= cutoff + 1e-5, "cutoff {cutoff} pixel {p}: {e}");
            }
            if depth2[p] > 0.0 && depth[p] > 0.0 {
                let e = (depth2[p] - depth[p]).abs();
                assert!(
                    e <= 2.0 * cutoff * far / (1.0 - cutoff) + 1e-4,
                    "depth {p}: {e}"
                );
            }
        }
    }
    assert!(r.set_transmittance_cutoff(1.0).is_err());
    assert!(r.set_transmittance_cutoff(f32::NAN).is_err());
    assert!(r.set_transmittance_cutoff(-0.1).is_err());
}
