//! Finite-difference gradient tests (f64, central differences) of every layer of the
//! trainer and of the whole loss w.r.t. weights and particle positions.
//! Metric: max |fd − autodiff| / max |autodiff| over random probes per tensor.

mod common;

use candle_core::{DType, Tensor, Var};
use common::*;
use hdvpd_runtime::Variant;
use hdvpd_trainer::data::synthetic_snippet;
use hdvpd_trainer::dynamics::{
    attention_block, dynamics_step, neighbor_attender, points_of, NaPlan, StepPlan,
};
use hdvpd_trainer::encoder::{encode, EncodePlan};
use hdvpd_trainer::gradcheck::{assert_ok, check, project};
use hdvpd_trainer::model::{render_loss_planned, rollout_planned, snippet_loss_planned, Plans};
use hdvpd_trainer::nn::{gelu, layer_norm, linear, safe_norm, sigmoid, softplus};
use hdvpd_trainer::render::{render, Ray, RenderPlan};
use std::cell::RefCell;

const H: f64 = 1e-6;
/// Layers are smooth at the probed points: errors are FD truncation/rounding only.
const TOL_LAYER: f64 = 1e-5;
/// Composite losses chain kernels of 1 cm width and exp/log: allow more FD error.
const TOL_LOSS: f64 = 1e-4;

fn show(checks: &[hdvpd_trainer::gradcheck::GradCheck]) {
    for c in checks {
        eprintln!(
            "{:<45} err {:.2e} |g| {:.2e} ({} probes)",
            c.name, c.normalized_error, c.max_abs_grad, c.probes
        );
    }
}

#[test]
fn elementwise_ops_and_layer_norm_have_exact_gradients() {
    let c = tiny(Variant::Interlacer);
    let p = params(&c, DType::F64);
    let x = var(5, 8, -3.0, 3.0, 1);
    let mut all = vec![("x".to_string(), x.clone())];
    all.extend(vars(&p, "dynamics.head.ln"));
    let checks = check(
        &all,
        || {
            let t = x.as_tensor();
            let y = Tensor::cat(
                &[
                    gelu(t)?,
                    softplus(t)?,
                    sigmoid(t)?,
                    safe_norm(t)?,
                    layer_norm(&p, "dynamics.head.ln", t)?,
                ],
                1,
            )?;
            project(&y, 5)
        },
        40,
        H,
        2,
    )
    .unwrap();
    show(&checks);
    assert_ok(&checks, TOL_LAYER);
}

#[test]
fn linear_layer_gradients() {
    let c = tiny(Variant::Interlacer);
    let p = params(&c, DType::F64);
    let x = var(7, 8, -1.0, 1.0, 3);
    let mut all = vec![("x".to_string(), x.clone())];
    all.extend(vars(&p, "dynamics.head.linear"));
    let checks = check(
        &all,
        || project(&linear(&p, "dynamics.head.linear", x.as_tensor())?, 6),
        30,
        H,
        4,
    )
    .unwrap();
    show(&checks);
    assert_ok(&checks, TOL_LAYER);
}

#[test]
fn performer_and_softmax_blocks_gradients() {
    let c = tiny(Variant::Interlacer);
    let p = params(&c, DType::F64);
    let h = var(20, 8, -1.0, 1.0, 7);
    for (prefix, soft) in [
        ("dynamics.trunk.block0", false),
        ("dynamics.kinematic_block", true),
    ] {
        let mut all = vec![("h".to_string(), h.clone())];
        all.extend(vars(&p, prefix));
        let checks = check(
            &all,
            || project(&attention_block(&p, prefix, h.as_tensor(), soft)?, 8),
            12,
            H,
            9,
        )
        .unwrap();
        show(&checks);
        assert_ok(&checks, TOL_LAYER);
    }
}

#[test]
fn neighbor_attender_gradients_wrt_weights_positions_and_features() {
    let c = tiny(Variant::Interlacer);
    let p = params(&c, DType::F64);
    let (x, f) = state(40, 8, 21);
    let plan = NaPlan::build(&points_of(x.as_tensor()).unwrap(), 4, 6, 99).unwrap();
    assert_eq!((plan.r, plan.s), (10, 6));
    let mut all = vec![("x".to_string(), x.clone()), ("h".to_string(), f.clone())];
    all.extend(vars(&p, "dynamics.trunk.na"));
    let checks = check(
        &all,
        || {
            project(
                &neighbor_attender(&p, "dynamics.trunk.na", x.as_tensor(), f.as_tensor(), &plan)?,
                10,
            )
        },
        12,
        H,
        11,
    )
    .unwrap();
    show(&checks);
    assert_ok(&checks, TOL_LAYER);
}

#[test]
fn dynamics_step_gradients_for_all_variants() {
    for v in [Variant::Interlacer, Variant::PerformerPct, Variant::Gnn] {
        let c = tiny(v);
        let p = params(&c, DType::F64);
        let (x0, f0) = state(30, 4, 31);
        let (x1, f1) = state(30, 4, 33);
        let kin: Vec<[f32; 3]> =
            points_of(&common::var(78, 3, 0.4, 0.6, 35).as_tensor().clone()).unwrap();
        let plan = StepPlan::build(
            &p,
            &points_of(x0.as_tensor()).unwrap(),
            &points_of(x1.as_tensor()).unwrap(),
            &kin,
            5,
        )
        .unwrap();
        let mut all: Vec<(String, Var)> = vec![
            ("x0".into(), x0.clone()),
            ("f0".into(), f0.clone()),
            ("x1".into(), x1.clone()),
            ("f1".into(), f1.clone()),
        ];
        all.extend(vars(&p, "dynamics."));
        let checks = check(
            &all,
            || {
                let s = dynamics_step(&p, &scene(&x0, &f0), &scene(&x1, &f1), &kin, &plan)?;
                project(&Tensor::cat(&[&s.x, &s.f], 1)?, 12)
            },
            3,
            H,
            13,
        )
        .unwrap();
        show(&checks);
        assert_ok(&checks, TOL_LAYER);
    }
}

#[test]
fn encoder_gradients() {
    let c = tiny(Variant::Interlacer);
    let p = params(&c, DType::F64);
    let sn = synthetic_snippet(1, 16, 16, 0.0, 1);
    let plan = EncodePlan::build(&c, &sn.frames[0], c.particles, 3).unwrap();
    let all = vars(&p, "encoder.");
    let checks = check(
        &all,
        || project(&encode(&p, &sn.frames[0], &plan)?.f, 14),
        4,
        H,
        15,
    )
    .unwrap();
    show(&checks);
    assert_ok(&checks, TOL_LAYER);
}

fn rays_through(center: [f32; 3], n: usize) -> Vec<Ray> {
    (0..n)
        .map(|i| {
            let a = i as f32 / n as f32 * std::f32::consts::TAU;
            let dir = [
                (center[0] + 0.02 * a.cos()) / center[2],
                (center[1] + 0.02 * a.sin()) / center[2],
                1.0,
            ];
            Ray {
                origin: [0.0; 3],
                dir,
            }
        })
        .collect()
}

#[test]
fn renderer_gradients_wrt_mlp_positions_and_features() {
    let c = tiny(Variant::Interlacer);
    let p = params(&c, DType::F64);
    let (x, f) = state(60, 4, 41);
    let rays = rays_through([0.5, 0.5, 0.1], 6);
    let plan = RenderPlan::build(
        &c,
        &points_of(x.as_tensor()).unwrap(),
        &rays,
        None,
        DType::F64,
    )
    .unwrap();
    assert!(plan.samples > 6, "rays must hit the particle cloud");
    let mut all = vec![("x".to_string(), x.clone()), ("f".to_string(), f.clone())];
    all.extend(vars(&p, "renderer."));
    let checks = check(
        &all,
        || project(&render(&p, &scene(&x, &f), &plan)?, 16),
        12,
        1e-7,
        17,
    )
    .unwrap();
    show(&checks);
    assert_ok(&checks, TOL_LAYER * 10.0);
}

#[test]
fn rollout_loss_gradients_wrt_particle_positions_and_weights() {
    let c = tiny(Variant::Interlacer);
    let p = params(&c, DType::F64);
    let sn = synthetic_snippet(4, 16, 16, 0.01, 2);
    let plan0 = EncodePlan::build(&c, &sn.frames[0], c.particles, 1).unwrap();
    let plan1 = EncodePlan::build(&c, &sn.frames[1], c.particles, 2).unwrap();
    let s0 = encode(&p, &sn.frames[0], &plan0).unwrap();
    let s1 = encode(&p, &sn.frames[1], &plan1).unwrap();
    let (x0, x1) = (
        Var::from_tensor(&s0.x).unwrap(),
        Var::from_tensor(&s1.x).unwrap(),
    );
    let (f0, f1) = (
        Var::from_tensor(&s0.f.detach()).unwrap(),
        Var::from_tensor(&s1.f.detach()).unwrap(),
    );
    let kin: Vec<Vec<[f32; 3]>> = (2..4).map(|t| sn.kinematic_points(t)).collect();
    let mut all: Vec<(String, Var)> = vec![
        ("x0".into(), x0.clone()),
        ("x1".into(), x1.clone()),
        ("f1".into(), f1.clone()),
    ];
    for n in [
        "dynamics.step1.na.edge_mlp.0.weight",
        "dynamics.trunk.block0.attn.k.weight",
        "dynamics.head.linear.weight",
        "renderer.mlp.0.weight",
    ] {
        all.push((n.into(), p.var(n).unwrap().clone()));
    }
    // Plans (graphs, samples) recorded on the first pass, then frozen.
    let plans = RefCell::new(Plans::default());
    let checks = check(
        &all,
        || {
            let mut pl = plans.borrow_mut();
            let states = rollout_planned(&p, scene(&x0, &f0), scene(&x1, &f1), &kin, 7, &mut pl)?;
            let loss =
                render_loss_planned(&p, &states, &sn.frames, &[], 16, 9, false, &mut pl)?.loss;
            pl.frozen = true;
            Ok(loss)
        },
        4,
        1e-7,
        19,
    )
    .unwrap();
    show(&checks);
    assert_ok(&checks, TOL_LOSS);
}

#[test]
fn whole_snippet_loss_gradients_wrt_weights() {
    for v in [Variant::Interlacer, Variant::PerformerPct, Variant::Gnn] {
        let c = tiny(v);
        let p = params(&c, DType::F64);
        let sn = synthetic_snippet(3, 16, 16, 0.01, 3);
        let mut all = Vec::new();
        for n in [
            "encoder.down0.conv0.weight",
            "encoder.up3.conv1.bias",
            "encoder.out.weight",
            "dynamics.head.ln.weight",
            "renderer.mlp.2.bias",
        ] {
            all.push((n.to_string(), p.var(n).unwrap().clone()));
        }
        let dynamics: &[&str] = match v {
            Variant::Gnn => &[
                "dynamics.gnn.encode_step0.0.weight",
                "dynamics.gnn.process1.edge.0.weight",
                "dynamics.gnn.to_abstract.1.bias",
            ],
            _ => &[
                "dynamics.step0.block.ffn.0.weight",
                "dynamics.kinematic_embed.weight",
            ],
        };
        for n in dynamics {
            all.push((n.to_string(), p.var(n).unwrap().clone()));
        }
        let plans = RefCell::new(Plans::default());
        let checks = check(
            &all,
            || {
                let mut pl = plans.borrow_mut();
                let loss = snippet_loss_planned(&p, &sn, 1, 16, 5, false, &mut pl)?.loss;
                pl.frozen = true;
                Ok(loss)
            },
            3,
            H,
            21,
        )
        .unwrap();
        show(&checks);
        assert_ok(&checks, TOL_LOSS);
    }
}

#[test]
fn unet_ops_have_correct_gradients_including_tied_maxima() {
    use candle_core::Device;
    use hdvpd_trainer::encoder::max_pool2;
    let t4 = |v: Vec<f64>, s: (usize, usize, usize, usize)| {
        Var::from_tensor(&Tensor::from_vec(v, s, &Device::Cpu).unwrap()).unwrap()
    };
    let x = t4(uniform(1, 2 * 8 * 8, -1.0, 1.0, 1), (1, 2, 8, 8));
    let w = t4(uniform(1, 3 * 2 * 9, -1.0, 1.0, 2), (3, 2, 3, 3));
    // An input constant over 2×2 blocks (as uniform image regions are) through a 1×1
    // conv gives maxima tied in every pooling window, all moving together with w1.
    let mut v = uniform(1, 2 * 8 * 8, -1.0, 1.0, 5);
    for c in 0..2 {
        for i in 0..64 {
            let (y, xx) = (i / 8, i % 8);
            v[c * 64 + i] = v[c * 64 + (y / 2 * 2) * 8 + xx / 2 * 2];
        }
    }
    let tied = Tensor::from_vec(v, (1, 2, 8, 8), &Device::Cpu).unwrap();
    let w1 = t4(uniform(1, 3 * 2, -1.0, 1.0, 6), (3, 2, 1, 1));
    let all = vec![
        ("x".to_string(), x.clone()),
        ("w".to_string(), w.clone()),
        ("w1".to_string(), w1.clone()),
    ];
    for op in 0..4 {
        let checks = check(
            &all,
            || {
                let xt = x.as_tensor();
                let y = match op {
                    0 => xt.conv2d(w.as_tensor(), 1, 1, 1, 1)?,
                    1 => xt.conv2d(w.as_tensor(), 0, 1, 1, 1)?,
                    2 => Tensor::cat(
                        &[
                            max_pool2(&xt.conv2d(w.as_tensor(), 1, 1, 1, 1)?)?,
                            max_pool2(&tied.conv2d(w1.as_tensor(), 0, 1, 1, 1)?)?,
                        ],
                        1,
                    )?,
                    _ => xt
                        .upsample_nearest2d(16, 16)?
                        .conv2d(w.as_tensor(), 1, 1, 1, 1)?,
                };
                let extra = (w1.as_tensor().sum_all()? * 1e-3)?; // keeps w1 in every graph
                project(&y, 3)? + extra
            },
            40,
            H,
            4,
        )
        .unwrap();
        show(&checks);
        assert_ok(&checks, TOL_LAYER);
    }
    // The trap this replaces: candle 0.11's max_pool2d gradient is off by 4× (each of
    // the 32 windows of x should pass a total gradient of 1).
    let g = x
        .as_tensor()
        .max_pool2d(2)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let total = g
        .get(x.as_tensor())
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert!(
        (total - 32.0).abs() > 1.0,
        "candle max_pool2d backward looks fixed (sum {total}); max_pool2 may go"
    );
}
