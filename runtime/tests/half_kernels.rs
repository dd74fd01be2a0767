//! The fp16 (AVX512-FP16) elementwise kernels of the bf16 path: whole dynamics steps
//! with them agree with the same bf16 steps in f32 elementwise math within the bound
//! stated in docs/model.md, are deterministic, and a runtime built with them off
//! ([`KernelChoice`] `fp16: false`) gives the f32-elementwise bits, whatever the
//! other runtime in the process does. Skipped (with a message) on CPUs without
//! AMX-BF16 or AVX512-FP16.

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::kernels::{half, KernelChoice, MatmulPrecision};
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
        let build = |choice: KernelChoice| {
            let _choice = choice.enter();
            let mut rt = Dynamics::new(&w, n, 2).unwrap();
            rt.set_matmul_precision(MatmulPrecision::Bf16).unwrap();
            rt
        };
        let mut with_fp16 = build(KernelChoice::DEFAULT);
        let mut without = build(KernelChoice {
            fp16: false,
            ..KernelChoice::DEFAULT
        });
        let run = |rt: &mut Dynamics| {
            let (mut x, mut fe) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
            rt.step(&input, AnchorChoice::Seeded(4), &mut x, &mut fe)
                .unwrap();
            let mut delta: Vec<f32> = x
                .iter()
                .zip(&s.x_last)
                .flat_map(|(a, b)| (0..3).map(move |k| a[k] - b[k]))
                .collect();
            delta.extend(fe.iter().zip(&s.f_last).map(|(a, b)| a - b));
            delta
        };
        let elementwise_f32 = run(&mut without);
        let fp16 = run(&mut with_fp16);
        assert_eq!(
            fp16,
            run(&mut with_fp16),
            "{variant:?}: fp16 path not deterministic"
        );
        let err = normalized_error(&fp16, &elementwise_f32);
        eprintln!(
            "{preset:?} {variant:?}: fp16 vs f32 elementwise (both bf16 matmuls): Δ {err:.2e}"
        );
        // Measured 2.4e-3 … 3.2e-3 (paper preset, random weights; the bf16 matmuls
        // vs f32 are 4e-3 … 4.6e-3 with or without fp16); bound ≈ 3×.
        assert!(err < 1e-2, "{variant:?}: {err}");
        assert_eq!(
            run(&mut without),
            elementwise_f32,
            "{variant:?}: the fp16 runtime changed the other's bits"
        );
    }
}
