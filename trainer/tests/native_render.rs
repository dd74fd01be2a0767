//! The native kernel-features op (fused forward, hand-written backward) against the
//! candle graph it replaces, in f64: rendered colours and the gradients of a loss on
//! them with respect to particle positions, features and the renderer's weights
//! (normalized error ≤ 1e-4; the candle graph's gradients are checked against finite
//! differences in tests/gradients.rs).

mod common;

use candle_core::{DType, Device, Tensor, Var};
use common::{normalized, params, state, tiny, values};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::Variant;
use hdvpd_trainer::dynamics::{points_of, SceneState};
use hdvpd_trainer::render::{render, Ray, RenderPlan};
use hdvpd_trainer::Params;

fn rays_through(center: [f32; 3], n: usize) -> Vec<Ray> {
    (0..n)
        .map(|i| {
            let a = i as f32 / n as f32 * std::f32::consts::TAU;
            let r = 0.01 + 0.03 * (i % 5) as f32 / 5.0;
            Ray {
                origin: [0.0; 3],
                dir: [
                    (center[0] + r * a.cos()) / center[2],
                    (center[1] + r * a.sin()) / center[2],
                    1.0,
                ],
            }
        })
        .collect()
}

#[test]
fn native_kernel_features_match_the_candle_graph() {
    let c = tiny(Variant::Interlacer);
    let p64 = params(&c, DType::F64);
    let p32 = Params::from_weights(&p64.to_weights().unwrap(), DType::F32).unwrap();
    let (x, f) = state(300, c.feature_dim, 8);
    let rays = rays_through([0.5, 0.5, 0.1], 60);
    let points = points_of(x.as_tensor()).unwrap();
    let mut r = SplitMix64::new(4);
    let weights: Vec<f64> = (0..rays.len() * 3).map(|_| r.next_f64() - 0.5).collect();
    let run = |p: &Params, native: bool| {
        let dt = p.dtype();
        let xv = Var::from_tensor(&x.as_tensor().to_dtype(dt).unwrap()).unwrap();
        let fv = Var::from_tensor(&f.as_tensor().to_dtype(dt).unwrap()).unwrap();
        let mut plan = RenderPlan::build(&c, &points, &rays, None, dt).unwrap();
        plan.native = native;
        let s = SceneState {
            x: xv.as_tensor().clone(),
            f: fv.as_tensor().clone(),
        };
        let rgb = render(p, &s, &plan).unwrap();
        let wt = Tensor::from_vec(weights.clone(), (rays.len(), 3), &Device::Cpu)
            .unwrap()
            .to_dtype(dt)
            .unwrap();
        let loss = (&rgb * wt).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let mut out = vec![
            ("rgb".to_string(), values(&rgb)),
            ("x".to_string(), values(g.get(xv.as_tensor()).unwrap())),
            ("f".to_string(), values(g.get(fv.as_tensor()).unwrap())),
        ];
        for n in p.names().iter().filter(|n| n.starts_with("renderer.")) {
            out.push((n.clone(), values(g.get(p.get(n).unwrap()).unwrap())));
        }
        (plan.samples, out)
    };
    let (samples, reference) = run(&p64, false);
    assert!(
        samples > 100,
        "rays must hit the particle cloud ({samples} samples)"
    );
    let (_, native) = run(&p32, true);
    for ((name, a), (_, b)) in native.iter().zip(&reference) {
        let e = normalized(a, b);
        eprintln!("{name}: {e:.2e}");
        assert!(e <= 1e-4, "{name}: normalized error {e:.2e}");
    }
}
