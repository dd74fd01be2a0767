//! One harness over the kernel sets: for each set the CPU has (capped with a
//! [`KernelChoice`], so an AVX-512 machine runs the AVX2 and portable sets too), the
//! element-wise GELU against the f64 reference, the kNN and the renderer's ray kNN
//! against brute force, and the
//! three variants' dynamics step against the naive f64 reference, each with its stated
//! bound (docs/model.md): GELU 5e-7 (relative to 1 + |y|), kNN exact, the step's
//! normalized error 1e-5. A set the CPU lacks is reported *ignored* by name (the
//! `hdvpd_host_*` cfgs of build.rs). The cap is per thread (and per instance built
//! under it), so the tests of this binary run side by side.

mod common;

use common::check_against_reference;
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::kernels::activation::{bias_activation, Activation};
use hdvpd_runtime::kernels::{KernelChoice, KernelSet};
use hdvpd_runtime::neighbors::{brute_force_knn, KnnGrid, RayKnn, DEFAULT_RAY_CANDIDATES};
use hdvpd_runtime::rng::SplitMix64;

fn with_set(set: KernelSet, body: impl FnOnce()) {
    assert!(set.supported(), "the CPU lacks {}", set.requirement());
    let _choice = KernelChoice::DEFAULT.with_fastest(set).enter();
    assert_eq!(KernelSet::best(), set, "the cap did not take");
    body();
}

fn gelu_within_bound() {
    // Rows of 48 (a multiple of 16 and 8: every set's vector path) and a row of 7
    // (the portable tail).
    for width in [48usize, 7] {
        let bias: Vec<f32> = (0..width).map(|i| (i as f32 - 20.0) * 0.05).collect();
        let x: Vec<f32> = (0..width * 400)
            .map(|i| ((i * 7919 % 2003) as f32 - 1001.0) * 0.01)
            .collect();
        let mut y = x.clone();
        bias_activation(&mut y, &bias, Activation::Gelu);
        for (i, (&x, &y)) in x.iter().zip(&y).enumerate() {
            let want = hdvpd_runtime::reference::gelu(x as f64 + bias[i % width] as f64);
            let err = (y as f64 - want).abs() / (1.0 + want.abs());
            assert!(err < 5e-7, "width {width}: gelu({x}) = {y}, want {want}");
        }
    }
}

fn knn_exact() {
    let mut rng = SplitMix64::new(31);
    let pts: Vec<[f32; 3]> = (0..4000)
        .map(|_| {
            [
                rng.next_f64() as f32,
                rng.next_f64() as f32,
                0.05 * rng.next_f64() as f32,
            ]
        })
        .collect();
    let mut grid = KnnGrid::with_capacity(pts.len());
    grid.build(&pts).unwrap();
    let (mut idx, mut d2) = ([0u32; 16], [0f32; 16]);
    for q in pts.iter().step_by(13) {
        for k in [4, 8, 16] {
            let m = grid.knn(*q, k, &mut idx, &mut d2);
            let mut got = idx[..m].to_vec();
            let mut want = brute_force_knn(&pts, *q, k);
            got.sort();
            want.sort();
            assert_eq!(got, want, "k {k}, query {q:?}");
        }
    }
}

/// The renderer's ray cache (`RayKnn`, whose scan has an AVX-512 and a portable
/// selection) against the grid's answer and brute force, along rays that cross a
/// thin slab of points from 3 cm above to 3 cm below (as render samples do).
fn ray_knn_exact() {
    let mut rng = SplitMix64::new(37);
    let pts: Vec<[f32; 3]> = (0..6000)
        .map(|_| {
            [
                0.3 * rng.next_f64() as f32,
                0.3 * rng.next_f64() as f32,
                0.004 * rng.next_f64() as f32,
            ]
        })
        .collect();
    let mut grid = KnnGrid::with_capacity(pts.len());
    grid.build(&pts).unwrap();
    let mut ray = RayKnn::with_capacity(DEFAULT_RAY_CANDIDATES);
    let (mut i1, mut d1) = ([0u32; 16], [0f32; 16]);
    let (mut i2, mut d2) = ([0u32; 16], [0f32; 16]);
    for r in 0..60 {
        let (x, y) = (0.3 * rng.next_f64() as f32, 0.3 * rng.next_f64() as f32);
        let (dx, dy) = (
            0.2 * rng.next_f64() as f32 - 0.1,
            0.2 * rng.next_f64() as f32 - 0.1,
        );
        let k = [16, 16, 8, 3][r % 4];
        for s in 0..24 {
            let t = s as f32 * 0.0025;
            let q = [x + dx * t, y + dy * t, 0.03 - t];
            let ahead = [dx * 0.01, dy * 0.01, -0.01];
            let m1 = ray.knn(&grid, q, ahead, k, &mut i1, &mut d1);
            let m2 = grid.knn(q, k, &mut i2, &mut d2);
            assert_eq!(
                (&i1[..m1], &d1[..m1]),
                (&i2[..m2], &d2[..m2]),
                "k {k}, query {q:?}"
            );
            let mut want = brute_force_knn(&pts, q, k);
            let mut got = i1[..m1].to_vec();
            got.sort();
            want.sort();
            assert_eq!(got, want, "k {k}, query {q:?}: vs brute force");
        }
    }
    assert!(ray.stats.cached * 2 > ray.stats.queries, "{:?}", ray.stats);
}

fn all_ops() {
    gelu_within_bound();
    knn_exact();
    ray_knn_exact();
    check_against_reference(
        ModelConfig::preset(Preset::Small, Variant::Interlacer),
        600,
        41,
    );
    check_against_reference(
        ModelConfig::preset(Preset::Small, Variant::PerformerPct),
        500,
        42,
    );
    check_against_reference(ModelConfig::preset(Preset::Small, Variant::Gnn), 500, 43);
}

#[test]
#[cfg_attr(not(hdvpd_host_avx512), ignore = "needs AVX-512 (this CPU lacks it)")]
fn avx512_set_matches_the_references() {
    with_set(KernelSet::Avx512, all_ops);
}

#[test]
#[cfg_attr(
    not(hdvpd_host_avx2),
    ignore = "needs AVX2 + FMA + POPCNT (this CPU lacks them)"
)]
fn avx2_set_matches_the_references() {
    with_set(KernelSet::Avx2Fma, all_ops);
}

#[test]
fn portable_set_matches_the_references() {
    with_set(KernelSet::Portable, all_ops);
}

/// Two runtimes in one process, one on the portable kernels and one on the fastest
/// set, stepping side by side on two threads: each gives the bits it gives alone.
/// (A process-wide switch could not do this; the choice is per instance.)
#[test]
fn runtimes_with_different_kernel_sets_do_not_change_each_other() {
    use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
    use hdvpd_runtime::synthetic::table_scene;
    use hdvpd_runtime::Weights;
    let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let w = Weights::init(&c, 3, false);
    let (n, f) = (1500, c.feature_dim);
    let s = table_scene(n, f, 6);
    let build = |choice: KernelChoice| {
        let _choice = choice.enter();
        Dynamics::new(&w, n, 2).unwrap()
    };
    let mut fast = build(KernelChoice::DEFAULT);
    let mut portable = build(KernelChoice::PORTABLE);
    assert_eq!(portable.kernel_choice(), KernelChoice::PORTABLE);
    let step = |rt: &mut Dynamics| {
        let (mut x, mut fe) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
        rt.step(&s.step_input(), AnchorChoice::Seeded(1), &mut x, &mut fe)
            .unwrap();
        (x, fe)
    };
    let (alone_fast, alone_portable) = (step(&mut fast), step(&mut portable));
    if KernelSet::best() != KernelSet::Portable {
        // Different arithmetic (FMA, GELU approximations): the test can tell them apart.
        assert_ne!(alone_fast, alone_portable);
    }
    std::thread::scope(|scope| {
        let a = scope.spawn(|| (0..4).map(|_| step(&mut fast)).collect::<Vec<_>>());
        let b = scope.spawn(|| (0..4).map(|_| step(&mut portable)).collect::<Vec<_>>());
        for r in a.join().unwrap() {
            assert!(
                r == alone_fast,
                "the fast runtime changed beside the portable one"
            );
        }
        for r in b.join().unwrap() {
            assert!(
                r == alone_portable,
                "the portable runtime changed beside the fast one"
            );
        }
    });
}
