//! The native dynamics ops (fused forward, hand-written backward) against the candle
//! graphs they replace: outputs and the gradients of a random linear loss with respect
//! to the inputs and every weight, in f64 (normalized error ≤ 1e-10: the same maths in
//! another order) and in f32 (≤ 1e-4). The candle graphs are checked against finite
//! differences in tests/gradients.rs, so this chains the native ops to the same truth.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use common::{normalized, params, state, tiny, values, var, SHIFT_INVARIANT};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::Variant;
use hdvpd_trainer::dynamics::{
    attention_block, dynamics_step, performer_block_native, points_of, SceneState, StepPlan,
};
use hdvpd_trainer::Params;

/// `Σ y ⊙ R` for a fixed random R (so every output element carries gradient).
fn random_loss(y: &Tensor, seed: u64) -> Tensor {
    let mut r = SplitMix64::new(seed);
    let w: Vec<f64> = (0..y.elem_count()).map(|_| r.next_f64() - 0.5).collect();
    let w = Tensor::from_vec(w, y.shape(), &Device::Cpu)
        .unwrap()
        .to_dtype(y.dtype())
        .unwrap();
    (y * w).unwrap().sum_all().unwrap()
}

/// (name, values) of the output and of the gradients of `inputs` and all weights.
fn outputs_and_grads(p: &Params, inputs: &[(&str, &Var)], y: &Tensor) -> Vec<(String, Vec<f64>)> {
    let g = random_loss(y, 5).backward().unwrap();
    let mut out = vec![("output".to_string(), values(y))];
    for (n, v) in inputs {
        out.push((format!("d{n}"), values(g.get(v.as_tensor()).unwrap())));
    }
    // Shift-invariant weights have zero gradient by construction: their computed
    // gradient is rounding noise in either engine.
    for n in p
        .names()
        .iter()
        .filter(|n| !SHIFT_INVARIANT.iter().any(|s| n.ends_with(s)))
    {
        if let Some(t) = g.get(p.var(n).unwrap().as_tensor()) {
            out.push((format!("d{n}"), values(t)));
        }
    }
    out
}

fn compare(a: &[(String, Vec<f64>)], b: &[(String, Vec<f64>)], tol: f64) {
    assert_eq!(
        a.iter().map(|x| &x.0).collect::<Vec<_>>(),
        b.iter().map(|x| &x.0).collect::<Vec<_>>(),
        "the same tensors carry gradients"
    );
    for ((n, x), (_, y)) in a.iter().zip(b) {
        let e = normalized(x, y);
        eprintln!("{n:<45} {e:.2e}");
        assert!(e <= tol, "{n}: normalized error {e:.2e} > {tol:.0e}");
    }
}

#[test]
fn native_performer_block_matches_the_candle_graph() {
    let c = tiny(Variant::Interlacer);
    let p64 = params(&c, DType::F64);
    let p32 = Params::from_weights(&p64.to_weights().unwrap(), DType::F32).unwrap();
    let h64 = var(37, c.dynamics.width, -1.0, 1.0, 7);
    let h32 = Var::from_tensor(&h64.as_tensor().to_dtype(DType::F32).unwrap()).unwrap();
    let prefix = "dynamics.trunk.block0";
    for (p, h, tol) in [(&p64, &h64, 1e-10), (&p32, &h32, 1e-4)] {
        let graph = attention_block(p, prefix, h.as_tensor(), false).unwrap();
        let native = performer_block_native(p, prefix, h.as_tensor()).unwrap();
        let a = outputs_and_grads(p, &[("h", h)], &native);
        let b = outputs_and_grads(p, &[("h", h)], &graph);
        eprintln!("{:?}", p.dtype());
        compare(&a, &b, tol);
    }
    // The f32 op against the f64 graph: f32 rounding only.
    let native = performer_block_native(&p32, prefix, h32.as_tensor()).unwrap();
    let graph = attention_block(&p64, prefix, h64.as_tensor(), false).unwrap();
    assert!(normalized(&values(&native), &values(&graph)) < 1e-5);
}

#[test]
fn performer_block_rejects_tokens_of_the_wrong_width() {
    let c = tiny(Variant::Interlacer);
    let p = params(&c, DType::F64);
    let h = var(5, c.dynamics.width + 1, -1.0, 1.0, 7);
    let e = performer_block_native(&p, "dynamics.trunk.block0", h.as_tensor()).unwrap_err();
    assert!(e.to_string().contains("do not fit"), "{e}");
}

/// A whole dynamics step with native Performer blocks against the candle graph's,
/// gradients to both input states and all weights, for the two variants with blocks.
#[test]
fn native_blocks_in_a_dynamics_step_match_the_graph() {
    for v in [Variant::Interlacer, Variant::PerformerPct] {
        let c = tiny(v);
        let p = params(&c, DType::F64);
        let (x0, f0) = state(40, c.feature_dim, 21);
        let (x1, f1) = state(40, c.feature_dim, 23);
        let kin: Vec<[f32; 3]> = (0..78)
            .map(|i| [0.45 + 0.001 * i as f32, 0.5, 0.12])
            .collect();
        let run = |native: bool| {
            let mut plan = StepPlan::build(
                &p,
                &points_of(x0.as_tensor()).unwrap(),
                &points_of(x1.as_tensor()).unwrap(),
                &kin,
                9,
            )
            .unwrap();
            plan.native_blocks = native;
            let s = |x: &Var, f: &Var| SceneState {
                x: x.as_tensor().clone(),
                f: f.as_tensor().clone(),
            };
            let next = dynamics_step(&p, &s(&x0, &f0), &s(&x1, &f1), &kin, &plan).unwrap();
            let y = Tensor::cat(&[&next.x, &next.f], 1).unwrap();
            outputs_and_grads(
                &p,
                &[("x0", &x0), ("f0", &f0), ("x1", &x1), ("f1", &f1)],
                &y,
            )
        };
        eprintln!("{v:?}");
        compare(&run(true), &run(false), 1e-10);
    }
}

/// The native Neighbor-Attender op, GELU and LayerNorm against the candle graph, in
/// f64 and in f32: one dynamics step's outputs and the gradients of a loss on them with respect to both states'
/// positions and features and every dynamics weight (normalized error ≤ 1e-4).
#[test]
fn native_neighbor_attender_matches_the_candle_graph() {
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
            "neighbor attender {:?}: worst {:.2e} ({})",
            p.dtype(),
            worst.0,
            worst.1
        );
    }
}

/// A dynamics step of every variant with every native op on (fused NA, Performer,
/// MLP, GELU, LayerNorm) against the candle graph, in f64 (≤ 1e-9) and f32 (≤ 1e-4):
/// outputs and the gradients to both states and all weights.
#[test]
fn every_variant_with_all_native_ops_matches_the_graph() {
    // The interlacer twice: the paper's graph and with kinematic neighbours (rows of
    // s + 3 in the trunk NA, docs/model.md §4.3).
    for (v, k) in [
        (Variant::Interlacer, 0),
        (Variant::Interlacer, 3),
        (Variant::PerformerPct, 0),
        (Variant::Gnn, 0),
    ] {
        let mut c = tiny(v);
        c.dynamics.kinematic_neighbors = k;
        let p64 = params(&c, DType::F64);
        let p32 = Params::from_weights(&p64.to_weights().unwrap(), DType::F32).unwrap();
        let (x0, f0) = state(40, c.feature_dim, 31);
        let (x1, f1) = state(40, c.feature_dim, 33);
        let kin: Vec<[f32; 3]> = (0..78)
            .map(|i| [0.45 + 0.001 * i as f32, 0.5, 0.12])
            .collect();
        let run = |p: &Params, native: bool| {
            let _fused = native.then(hdvpd_trainer::native::elementwise::Enable::new);
            let dt = p.dtype();
            let vars: Vec<Var> = [&x0, &f0, &x1, &f1]
                .iter()
                .map(|v| Var::from_tensor(&v.as_tensor().to_dtype(dt).unwrap()).unwrap())
                .collect();
            let mut plan = StepPlan::build(
                p,
                &points_of(x0.as_tensor()).unwrap(),
                &points_of(x1.as_tensor()).unwrap(),
                &kin,
                9,
            )
            .unwrap();
            plan.set_native(native);
            plan.native_blocks = native;
            let s = |x: &Var, f: &Var| SceneState {
                x: x.as_tensor().clone(),
                f: f.as_tensor().clone(),
            };
            let next = dynamics_step(
                p,
                &s(&vars[0], &vars[1]),
                &s(&vars[2], &vars[3]),
                &kin,
                &plan,
            )
            .unwrap();
            let y = Tensor::cat(&[&next.x, &next.f], 1).unwrap();
            let named: Vec<(&str, &Var)> = ["x0", "f0", "x1", "f1"]
                .into_iter()
                .zip(vars.iter())
                .collect();
            outputs_and_grads(p, &named, &y)
        };
        let reference = run(&p64, false);
        for (p, tol) in [(&p64, 1e-9), (&p32, 1e-4)] {
            eprintln!("{v:?} kinematic neighbours {k} {:?}", p.dtype());
            compare(&run(p, true), &reference, tol);
        }
    }
}
