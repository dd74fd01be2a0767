//! The trunk NA's stage 1 and spatial index done ahead by the step encoders' last
//! passes (bf16 matmuls with fp16 gather rows) give the bits of the trunk doing
//! them itself — with a particle count whose tiles straddle the two states and the
//! kinematic rows. The choice is per runtime: two runtimes in one process keep their
//! own.

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::kernels::{half, MatmulPrecision};
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

#[test]
#[cfg_attr(
    not(all(hdvpd_host_amx_bf16, hdvpd_host_avx512fp16)),
    ignore = "needs AMX-BF16 and AVX512-FP16 (this CPU lacks them)"
)]
fn stage1_ahead_gives_the_same_bits() {
    assert!(
        MatmulPrecision::Bf16.available() && half::available(),
        "the CPU has AMX-BF16 and AVX512-FP16 but the runtime does not use them (OS tile permission?)"
    );
    for (preset, n) in [(Preset::Paper, 3000), (Preset::Small, 1000)] {
        let c = ModelConfig::preset(preset, Variant::Interlacer);
        let w = Weights::init(&c, 5, false);
        let f = c.feature_dim;
        let s = table_scene(n, f, 9);
        let input = s.step_input();
        // Capacity above the count: buffers are longer than the rows used.
        let mut rt = Dynamics::new(&w, n + 300, 2).unwrap();
        rt.set_matmul_precision(MatmulPrecision::Bf16).unwrap();
        let mut run = |ahead: bool| {
            rt.set_trunk_stage1_ahead(ahead);
            let (mut x, mut fe) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
            rt.step(&input, AnchorChoice::Seeded(4), &mut x, &mut fe)
                .unwrap();
            (x, fe)
        };
        let own = run(false);
        let ahead = run(true);
        assert!(own.0.iter().flatten().all(|v| v.is_finite()));
        assert_eq!(ahead, own, "{preset:?}: stage 1 ahead changed the step");
        assert_eq!(run(true), ahead, "{preset:?}: not deterministic");
        assert_eq!(
            run(false),
            own,
            "{preset:?}: switching back changed the step"
        );
    }
}

/// Two runtimes in one process keep their own setting (on by default), and both give
/// the same bits (where the path exists: AMX + AVX512-FP16).
#[test]
fn each_runtime_keeps_its_own_choice() {
    let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let w = Weights::init(&c, 5, false);
    let n = 1000;
    let s = table_scene(n, c.feature_dim, 9);
    let input = s.step_input();
    let mut own = Dynamics::new(&w, n, 2).unwrap();
    let mut ahead = Dynamics::new(&w, n, 2).unwrap();
    assert!(own.trunk_stage1_ahead(), "on by default");
    own.set_trunk_stage1_ahead(false);
    ahead.set_trunk_stage1_ahead(true);
    assert!(!own.trunk_stage1_ahead() && ahead.trunk_stage1_ahead());
    if !cfg!(all(hdvpd_host_amx_bf16, hdvpd_host_avx512fp16)) {
        eprintln!("bits not compared: this CPU lacks AMX-BF16 or AVX512-FP16");
        return;
    }
    assert!(
        MatmulPrecision::Bf16.available() && half::available(),
        "the CPU has AMX-BF16 and AVX512-FP16 but the runtime does not use them"
    );
    let run = |rt: &mut Dynamics| {
        rt.set_matmul_precision(MatmulPrecision::Bf16).unwrap();
        let (mut x, mut fe) = (vec![[0f32; 3]; n], vec![0f32; n * c.feature_dim]);
        rt.step(&input, AnchorChoice::Seeded(4), &mut x, &mut fe)
            .unwrap();
        (x, fe)
    };
    assert_eq!(run(&mut own), run(&mut ahead));
    assert!(!own.trunk_stage1_ahead() && ahead.trunk_stage1_ahead());
}
