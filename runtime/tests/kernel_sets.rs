//! One harness over the kernel sets: for each set the CPU has (capped with
//! `limit_kernel_set`, so an AVX-512 machine runs the AVX2 and portable sets too), the
//! element-wise GELU against the f64 reference, the kNN against brute force, and the
//! three variants' dynamics step against the naive f64 reference, each with its stated
//! bound (docs/model.md): GELU 5e-7 (relative to 1 + |y|), kNN exact, the step's
//! normalized error 1e-5. A set the CPU lacks is reported *ignored* by name (the
//! `hdvpd_host_*` cfgs of build.rs). The cap is process-wide, so the tests of this
//! binary take turns (a lock) and restore it.

mod common;

use std::sync::Mutex;

use common::check_against_reference;
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::kernels::activation::{bias_activation, Activation};
use hdvpd_runtime::kernels::{limit_kernel_set, KernelSet};
use hdvpd_runtime::neighbors::{brute_force_knn, KnnGrid};
use hdvpd_runtime::rng::SplitMix64;

static TURN: Mutex<()> = Mutex::new(());

fn with_set(set: KernelSet, body: impl FnOnce()) {
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    assert!(set.supported(), "the CPU lacks {}", set.requirement());
    limit_kernel_set(set);
    assert_eq!(KernelSet::best(), set, "the cap did not take");
    body();
    limit_kernel_set(KernelSet::Avx512);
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

fn all_ops() {
    gelu_within_bound();
    knn_exact();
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
