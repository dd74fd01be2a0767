//! The fp16 (AVX512-FP16) elementwise kernels of the bf16 path: whole dynamics steps
//! with them agree with the same bf16 steps in f32 elementwise math within the bound
//! stated in docs/model.md, are deterministic, and switching them off gives the
//! f32-elementwise bits back. Skipped (with a message) on CPUs without AMX-BF16 or
//! AVX512-FP16. One test per process: the switch is process-wide.

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::kernels::{half, MatmulPrecision};
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

fn normalized_error(a: &[f32], b: &[f32]) -> f64 {
    let (mut num, mut den) = (0f64, 0f64);
    for (x, y) in a.iter().zip(b) {
        num += (*x as f64 - *y as f64).powi(2);
        den += (*y as f64).powi(2);
    }
    (num / den.max(1e-30)).sqrt()
}

#[test]
#[cfg_attr(
    not(all(hdvpd_host_amx_bf16, hdvpd_host_avx512fp16)),
    ignore = "needs AMX-BF16 and AVX512-FP16 (this CPU lacks them)"
)]
fn fp16_elementwise_stays_within_bound_of_f32_elementwise() {
    assert!(
        MatmulPrecision::Bf16.available() && half::available(),
        "the CPU has AMX-BF16 and AVX512-FP16 but the runtime does not use them (OS tile permission?)"
    );
    let cases = [
        (Preset::Paper, Variant::Interlacer, None),
        (Preset::Paper, Variant::PerformerPct, None),
        (Preset::Paper, Variant::Gnn, None),
        // D = 32: one fp16 vector per edge-logit row.
        (Preset::Small, Variant::Interlacer, None),
        // More neighbours than the fp16 edge kernels take: the NAs keep f32 edges.
        (Preset::Small, Variant::Interlacer, Some(24)),
    ];
    for (preset, variant, neighbors) in cases {
        let mut c = ModelConfig::preset(preset, variant);
        if let Some(k) = neighbors {
            c.dynamics.neighbors = k;
        }
        let w = Weights::init(&c, 8, false);
        let (n, f) = (3000, c.feature_dim);
        let s = table_scene(n, f, 4);
        let input = s.step_input();
        let mut rt = Dynamics::new(&w, n, 2).unwrap();
        rt.set_matmul_precision(MatmulPrecision::Bf16).unwrap();
        let mut run = || {
            let (mut x, mut fe) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
            rt.step(&input, AnchorChoice::Seeded(2), &mut x, &mut fe)
                .unwrap();
            let mut delta: Vec<f32> = x
                .iter()
                .zip(&s.x_last)
                .flat_map(|(a, b)| (0..3).map(move |k| a[k] - b[k]))
                .collect();
            delta.extend(fe.iter().zip(&s.f_last).map(|(a, b)| a - b));
            delta
        };
        half::set_enabled(false);
        let elementwise_f32 = run();
        half::set_enabled(true);
        let fp16 = run();
        assert_eq!(fp16, run(), "{variant:?}: fp16 path not deterministic");
        let err = normalized_error(&fp16, &elementwise_f32);
        eprintln!(
            "{preset:?} {variant:?}: fp16 vs f32 elementwise (both bf16 matmuls): Δ {err:.2e}"
        );
        // Measured 2.4e-3 … 3.2e-3 (paper preset, random weights; the bf16 matmuls
        // vs f32 are 4e-3 … 4.6e-3 with or without fp16); bound ≈ 3×.
        assert!(err < 1e-2, "{variant:?}: {err}");
        half::set_enabled(false);
        assert_eq!(
            run(),
            elementwise_f32,
            "{variant:?}: switch off must restore the bits"
        );
        half::set_enabled(true);
    }
}
