//! The bf16 (AMX) matmul path against the f32 reference path: whole dynamics steps
//! and whole encodes agree within the bf16 bounds stated in docs/model.md, the bf16
//! path is deterministic, and switching back to f32 restores the reference bits.
//! Skipped (with a message) on CPUs without AMX-BF16.

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::encode::{render_view, rig_camera, Encoder, Observation};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

/// ‖a − b‖ / ‖b‖ in f64.
fn normalized_error(a: impl Iterator<Item = f32>, b: impl Iterator<Item = f32>) -> f64 {
    let (mut num, mut den) = (0f64, 0f64);
    for (x, y) in a.zip(b) {
        num += (x as f64 - y as f64).powi(2);
        den += (y as f64).powi(2);
    }
    (num / den.max(1e-30)).sqrt()
}

/// Every test here runs where the CPU has AMX-BF16 (else it is reported ignored,
/// `build.rs`); there the runtime must use it.
fn require_amx() {
    assert!(
        MatmulPrecision::Bf16.available(),
        "the CPU has AMX-BF16 but the runtime does not use it (OS tile permission?)"
    );
}

#[test]
#[cfg_attr(
    not(hdvpd_host_amx_bf16),
    ignore = "needs AMX-BF16 (this CPU lacks it)"
)]
fn bf16_step_matches_f32_within_bound_and_is_deterministic() {
    require_amx();
    for variant in [Variant::Interlacer, Variant::PerformerPct, Variant::Gnn] {
        let c = ModelConfig::preset(Preset::Paper, variant);
        let w = Weights::init(&c, 5, false);
        let (n, f) = (3000, c.feature_dim);
        let s = table_scene(n, f, 6);
        let input = s.step_input();
        let run = |rt: &mut Dynamics| {
            let (mut x, mut fe) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
            rt.step(&input, AnchorChoice::Seeded(3), &mut x, &mut fe)
                .unwrap();
            (x, fe)
        };
        let mut rt = Dynamics::new(&w, n, 2).unwrap();
        let (x32, f32_) = run(&mut rt);
        rt.set_matmul_precision(MatmulPrecision::Bf16).unwrap();
        assert_eq!(rt.matmul_precision(), MatmulPrecision::Bf16);
        let (x16, f16_) = run(&mut rt);
        let (x16b, f16b) = run(&mut rt);
        assert_eq!(x16, x16b, "{variant:?}: bf16 positions not deterministic");
        assert_eq!(f16_, f16b, "{variant:?}: bf16 features not deterministic");
        // Compare what the network predicts: Δx and Δf.
        let dx = |x: &[[f32; 3]]| -> Vec<f32> {
            x.iter()
                .zip(&s.x_last)
                .flat_map(|(a, b)| (0..3).map(move |k| a[k] - b[k]))
                .collect()
        };
        let ex = normalized_error(dx(&x16).into_iter(), dx(&x32).into_iter());
        let df =
            |fe: &[f32]| -> Vec<f32> { fe.iter().zip(&s.f_last).map(|(a, b)| a - b).collect() };
        let ef = normalized_error(df(&f16_).into_iter(), df(&f32_).into_iter());
        eprintln!("{variant:?}: bf16 vs f32 normalized error Δx {ex:.2e}, Δf {ef:.2e}");
        // Measured 2.8e-3 … 4.6e-3 (paper preset, random weights): bf16 operands carry
        // 2⁻⁹ relative rounding each; bound ≈ 3× the measurement.
        assert!(ex < 1.5e-2 && ef < 1.5e-2, "{variant:?}: Δx {ex}, Δf {ef}");
        rt.set_matmul_precision(MatmulPrecision::F32).unwrap();
        let (xb, fb) = run(&mut rt);
        assert_eq!(
            xb, x32,
            "{variant:?}: back to f32 must give the reference bits"
        );
        assert_eq!(fb, f32_);
    }
}

#[test]
#[cfg_attr(
    not(hdvpd_host_amx_bf16),
    ignore = "needs AMX-BF16 (this CPU lacks it)"
)]
fn bf16_encode_matches_f32_within_bound() {
    require_amx();
    let cfg = ModelConfig::preset(Preset::Paper, Variant::Interlacer);
    let weights = Weights::init(&cfg, 3, true);
    let f = cfg.feature_dim;
    let (h, w, n) = (48, 64, 3000);
    let views: Vec<_> = (0..2).map(|c| render_view(&rig_camera(c, h, w))).collect();
    let obs: Vec<Observation<'_>> = views.iter().map(|v| v.observation()).collect();
    let pool = ThreadPool::new(2);
    let mut enc = Encoder::new(&weights, h, w, 2, n, 2);
    let (mut x32, mut f32_) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
    enc.encode(&pool, &obs, 7, &mut x32, &mut f32_).unwrap();
    enc.set_matmul_precision(MatmulPrecision::Bf16).unwrap();
    let (mut x16, mut f16_) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
    enc.encode(&pool, &obs, 7, &mut x16, &mut f16_).unwrap();
    assert_eq!(x16, x32, "positions do not depend on the matmul precision");
    let e = normalized_error(f16_.iter().copied(), f32_.iter().copied());
    eprintln!("encoder features: bf16 vs f32 normalized error {e:.2e}");
    assert!(e > 0.0, "the bf16 path was not taken");
    // Measured 2.8e-4 (the Winograd GEMMs only; f32 accumulation).
    assert!(e < 2e-3, "encoder features: normalized error {e}");
}

#[test]
#[cfg_attr(
    not(hdvpd_host_amx_bf16),
    ignore = "needs AMX-BF16 (this CPU lacks it)"
)]
fn layers_wider_than_the_amx_kernel_stay_f32() {
    use hdvpd_runtime::kernels::Linear;
    let mut wide = Linear::new(600, 8, vec![0.1; 600 * 8], vec![0.0; 8]);
    assert!(!wide.set_precision(MatmulPrecision::Bf16));
    assert_eq!(wide.precision(), MatmulPrecision::F32);
    let mut narrow = Linear::new(64, 8, vec![0.1; 64 * 8], vec![0.0; 8]);
    assert_eq!(
        narrow.set_precision(MatmulPrecision::Bf16),
        MatmulPrecision::Bf16.available()
    );
    assert!("f16".parse::<MatmulPrecision>().is_err());
    assert_eq!("bf16".parse::<MatmulPrecision>(), Ok(MatmulPrecision::Bf16));
}
