//! The native kernel-features op (fused forward, hand-written backward) against the
//! candle graph it replaces, in f64: rendered colours and the gradients of a loss on
//! them with respect to particle positions, features and the renderer's weights
//! (normalized error ≤ 1e-4; the candle graph's gradients are checked against finite
//! differences in tests/gradients.rs).

mod common;

use candle_core::{DType, Device, Tensor, Var};
use common::{params, state, tiny};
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

fn normalized(a: &[f64], b: &[f64]) -> f64 {
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    diff / b.iter().map(|x| x.abs()).fold(0.0, f64::max).max(1e-12)
}

fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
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

/// The native NA edge op, GELU and LayerNorm against the candle graph, in f64 and in
/// f32: one dynamics
/// step's outputs and the gradients of a loss on them with respect to both states'
/// positions and features and every dynamics weight (normalized error ≤ 1e-4).
#[test]
fn native_na_edges_match_the_candle_graph() {
    use hdvpd_trainer::dynamics::{dynamics_step, StepPlan};
    let c = tiny(Variant::Interlacer);
    let p64 = params(&c, DType::F64);
    let p32 = Params::from_weights(&p64.to_weights().unwrap(), DType::F32).unwrap();
    let (x0, f0) = state(c.particles, c.feature_dim, 21);
    let (x1, f1) = state(c.particles, c.feature_dim, 23);
    let kin: Vec<[f32; 3]> = (0..78)
        .map(|i| [0.45 + 0.001 * i as f32, 0.5, 0.12])
        .collect();
    let (pts0, pts1) = (
        points_of(x0.as_tensor()).unwrap(),
        points_of(x1.as_tensor()).unwrap(),
    );
    let run = |p: &Params, native: bool| {
        let _fused = native.then(hdvpd_trainer::native::elementwise::Enable::new);
        let dt = p.dtype();
        let vars: Vec<Var> = [&x0, &f0, &x1, &f1]
            .iter()
            .map(|v| Var::from_tensor(&v.as_tensor().to_dtype(dt).unwrap()).unwrap())
            .collect();
        let s0 = SceneState {
            x: vars[0].as_tensor().clone(),
            f: vars[1].as_tensor().clone(),
        };
        let s1 = SceneState {
            x: vars[2].as_tensor().clone(),
            f: vars[3].as_tensor().clone(),
        };
        let mut plan = StepPlan::build(p, &pts0, &pts1, &kin, 5).unwrap();
        plan.set_native(native);
        let next = dynamics_step(p, &s0, &s1, &kin, &plan).unwrap();
        let mut r = SplitMix64::new(9);
        let n = c.particles;
        let wx: Vec<f64> = (0..n * 3).map(|_| r.next_f64() - 0.5).collect();
        let wf: Vec<f64> = (0..n * c.feature_dim).map(|_| r.next_f64() - 0.5).collect();
        let t = |v: Vec<f64>, cols| {
            Tensor::from_vec(v, (n, cols), &Device::Cpu)
                .unwrap()
                .to_dtype(dt)
                .unwrap()
        };
        let loss = ((&next.x * t(wx, 3)).unwrap().sum_all().unwrap()
            + (&next.f * t(wf, c.feature_dim)).unwrap().sum_all().unwrap())
        .unwrap();
        let g = loss.backward().unwrap();
        let mut out = vec![
            ("x_next".to_string(), values(&next.x)),
            ("f_next".to_string(), values(&next.f)),
        ];
        for (name, v) in ["x0", "f0", "x1", "f1"].iter().zip(&vars) {
            out.push((name.to_string(), values(g.get(v.as_tensor()).unwrap())));
        }
        for n in p.names().iter().filter(|n| n.starts_with("dynamics.")) {
            if let Some(gi) = g.get(p.get(n).unwrap()) {
                out.push((n.clone(), values(gi)));
            }
        }
        out
    };
    let reference = run(&p64, false);
    for (p, bound) in [(&p64, 1e-9), (&p32, 1e-4)] {
        let native = run(p, true);
        assert_eq!(native.len(), reference.len());
        let mut worst = (0.0, String::new());
        for ((name, a), (_, b)) in native.iter().zip(&reference) {
            // Shift-invariant biases have (near-)zero reference gradients: absolute.
            let e = if common::SHIFT_INVARIANT.iter().any(|t| name.ends_with(t)) {
                a.iter()
                    .zip(b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f64::max)
            } else {
                normalized(a, b)
            };
            if e > worst.0 {
                worst = (e, name.clone());
            }
            assert!(
                e <= bound,
                "{name} ({:?}): normalized error {e:.2e}",
                p.dtype()
            );
        }
        eprintln!(
            "NA edges {:?}: worst {:.2e} ({})",
            p.dtype(),
            worst.0,
            worst.1
        );
    }
}
