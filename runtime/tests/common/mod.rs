//! Shared by the step-vs-reference tests (AVX-512 kernels and portable kernels).

use hdvpd_runtime::config::{ModelConfig, Variant};
use hdvpd_runtime::dynamics::{anchor_count, AnchorChoice, Dynamics};
use hdvpd_runtime::reference::{dynamics_step, RefInput};
use hdvpd_runtime::synthetic::table_scene as scene;
use hdvpd_runtime::Weights;

fn normalized_error(got: &[f64], want: &[f64]) -> f64 {
    let num: f64 = got.iter().zip(want).map(|(a, b)| (a - b).powi(2)).sum();
    let den: f64 = want.iter().map(|b| b * b).sum();
    (num / den.max(1e-300)).sqrt()
}

pub fn check_against_reference(config: ModelConfig, n: usize, seed: u64) {
    let mut w = Weights::init(&config, seed, false);
    w.round_to_f16();
    let f = config.feature_dim;
    let s = scene(n, f, seed + 1);
    let input = s.step_input();
    let mut rt = Dynamics::new(&w, n + 7, 2).unwrap();
    let mut x_next = vec![[0f32; 3]; n];
    let mut f_next = vec![0f32; n * f];
    rt.step(&input, AnchorChoice::Seeded(seed), &mut x_next, &mut f_next)
        .unwrap();
    let used = rt.used_anchors();
    let div = config.dynamics.anchor_divisor;
    assert_eq!(used.prev.len(), anchor_count(n, div));
    let trunk_div = match config.dynamics.variant {
        Variant::Gnn => config.dynamics.gnn.abstract_divisor,
        _ => div,
    };
    assert_eq!(used.trunk.len(), anchor_count(2 * n + 78, trunk_div));
    let (rx, rf) = dynamics_step(
        &w,
        &RefInput {
            x_prev: &s.x_prev,
            f_prev: &s.f_prev,
            x_last: &s.x_last,
            f_last: &s.f_last,
            skeletons: &s.skeletons,
            anchors: [used.prev, used.last, used.trunk],
        },
    );
    let dx_got: Vec<f64> = (0..n)
        .flat_map(|i| (0..3).map(move |a| (i, a)))
        .map(|(i, a)| x_next[i][a] as f64 - s.x_last[i][a] as f64)
        .collect();
    let dx_ref: Vec<f64> = (0..n)
        .flat_map(|i| (0..3).map(move |a| (i, a)))
        .map(|(i, a)| rx[i][a] - s.x_last[i][a] as f64)
        .collect();
    let df_got: Vec<f64> = (0..n * f)
        .map(|i| f_next[i] as f64 - s.f_last[i] as f64)
        .collect();
    let df_ref: Vec<f64> = (0..n * f)
        .map(|i| rf.data[i] - s.f_last[i] as f64)
        .collect();
    let ex = normalized_error(&dx_got, &dx_ref);
    let ef = normalized_error(&df_got, &df_ref);
    let name = config.dynamics.variant.name();
    eprintln!(
        "{name} D={} n={n}: Δx err {ex:.2e}, Δf err {ef:.2e}",
        config.dynamics.width
    );
    assert!(
        dx_ref.iter().any(|v| v.abs() > 1e-3),
        "reference predicts no motion"
    );
    assert!(
        ex < 1e-5 && ef < 1e-5,
        "{name}: Δx err {ex:e}, Δf err {ef:e}"
    );
}
