//! The trainer's candle model and the runtime compute the same dynamics: same anchors
//! from the same seed, and outputs that agree with the runtime's f64 reference and its
//! optimized f32 step, for all three variants, one step and a 2-step rollout.
//!
//! Tolerances (normalized error ‖a − b‖/‖b‖ of Δx and Δf): trainer f64 vs reference
//! 1e-6 (the trainer's edge distance √(d² + 1e-12) − 1e-6 differs from d by < 1e-6 m);
//! trainer f64 vs runtime f32 1e-4 (f32 arithmetic, fast exp/tanh, chained steps).

use candle_core::{DType, Device, Tensor};
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics, StepInput};
use hdvpd_runtime::reference::{dynamics_step as reference_step, RefInput};
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;
use hdvpd_trainer::dynamics::{dynamics_step, SceneState, StepPlan};
use hdvpd_trainer::model::rollout;
use hdvpd_trainer::Params;

fn err(got: &[f64], want: &[f64]) -> f64 {
    let num: f64 = got.iter().zip(want).map(|(a, b)| (a - b).powi(2)).sum();
    let den: f64 = want.iter().map(|b| b * b).sum();
    (num / den.max(1e-300)).sqrt()
}

fn state(x: &[[f32; 3]], f: &[f32], fd: usize) -> SceneState {
    let flat: Vec<f64> = x.iter().flatten().map(|&v| v as f64).collect();
    SceneState {
        x: Tensor::from_vec(flat, (x.len(), 3), &Device::Cpu).unwrap(),
        f: Tensor::from_vec(
            f.iter().map(|&v| v as f64).collect::<Vec<_>>(),
            (x.len(), fd),
            &Device::Cpu,
        )
        .unwrap(),
    }
}

fn rows(t: &Tensor) -> Vec<f64> {
    t.flatten_all().unwrap().to_vec1::<f64>().unwrap()
}

fn deltas(s: &SceneState, base: &SceneState) -> (Vec<f64>, Vec<f64>) {
    let d = |a: &Tensor, b: &Tensor| rows(a).iter().zip(rows(b)).map(|(x, y)| x - y).collect();
    (d(&s.x, &base.x), d(&s.f, &base.f))
}

#[test]
fn one_step_matches_reference_and_runtime() {
    // (variant, seed, kinematic neighbours of the trunk NA: docs/model.md §4.3)
    for (variant, seed, k) in [
        (Variant::Interlacer, 3u64, 0),
        (Variant::PerformerPct, 4, 0),
        (Variant::Gnn, 5, 0),
        (Variant::Interlacer, 6, 6),
    ] {
        let mut c = ModelConfig::preset(Preset::Small, variant);
        c.dynamics.kinematic_neighbors = k;
        let (n, fd) = (300, c.feature_dim);
        let w = Weights::init(&c, seed, false);
        let p = Params::from_weights(&w, DType::F64).unwrap();
        let s = table_scene(n, fd, seed + 10);
        let kin: Vec<[f32; 3]> = s.skeletons.iter().flatten().cloned().collect();
        let plan = StepPlan::build(&p, &s.x_prev, &s.x_last, &kin, seed).unwrap();
        let (s0, s1) = (
            state(&s.x_prev, &s.f_prev, fd),
            state(&s.x_last, &s.f_last, fd),
        );
        let out = dynamics_step(&p, &s0, &s1, &kin, &plan).unwrap();
        let (dx, df) = deltas(&out, &s1);

        let mut rt = Dynamics::new(&w, n, 1).unwrap();
        let input = StepInput {
            x_prev: &s.x_prev,
            f_prev: &s.f_prev,
            x_last: &s.x_last,
            f_last: &s.f_last,
            skeletons: &s.skeletons,
        };
        let (mut xr, mut fr) = (vec![[0f32; 3]; n], vec![0f32; n * fd]);
        rt.step(&input, AnchorChoice::Seeded(seed), &mut xr, &mut fr)
            .unwrap();
        let used = rt.used_anchors();
        if variant == Variant::Interlacer {
            let mine = |i: usize| -> Vec<u32> {
                let t = if i < 2 {
                    &plan.step[i].anchors
                } else {
                    &plan.trunk.as_ref().unwrap().anchors
                };
                t.to_vec1::<u32>().unwrap()
            };
            assert_eq!(mine(0), used.prev);
            assert_eq!(mine(1), used.last);
            assert_eq!(mine(2), used.trunk);
        }
        if variant == Variant::Gnn {
            assert_eq!(
                plan.gnn.as_ref().unwrap().nodes.to_vec1::<u32>().unwrap(),
                used.trunk,
                "abstract nodes"
            );
        }
        let (rx, rf) = reference_step(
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
        let ref_dx: Vec<f64> = (0..n)
            .flat_map(|i| (0..3).map(move |a| (i, a)))
            .map(|(i, a)| rx[i][a] - s.x_last[i][a] as f64)
            .collect();
        let ref_df: Vec<f64> = (0..n * fd)
            .map(|i| rf.data[i] - s.f_last[i] as f64)
            .collect();
        let rt_dx: Vec<f64> = (0..n)
            .flat_map(|i| (0..3).map(move |a| (i, a)))
            .map(|(i, a)| xr[i][a] as f64 - s.x_last[i][a] as f64)
            .collect();
        let rt_df: Vec<f64> = (0..n * fd)
            .map(|i| fr[i] as f64 - s.f_last[i] as f64)
            .collect();
        let (e_ref, e_rt) = (
            err(&dx, &ref_dx).max(err(&df, &ref_df)),
            err(&dx, &rt_dx).max(err(&df, &rt_df)),
        );
        eprintln!(
            "{} (k {k}): vs reference {e_ref:.2e}, vs runtime {e_rt:.2e}",
            variant.name()
        );
        assert!(
            ref_dx.iter().any(|v| v.abs() > 1e-3),
            "reference predicts no motion"
        );
        assert!(
            e_ref < 1e-6,
            "{}: trainer vs reference {e_ref:e}",
            variant.name()
        );
        assert!(
            e_rt < 1e-4,
            "{}: trainer vs runtime {e_rt:e}",
            variant.name()
        );
    }
}

#[test]
fn rollout_matches_runtime_rollout_with_the_same_seed() {
    let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let (n, fd, seed) = (250, c.feature_dim, 77u64);
    let w = Weights::init(&c, 5, false);
    let p = Params::from_weights(&w, DType::F64).unwrap();
    let s = table_scene(n, fd, 6);
    let mut skel = s.skeletons.to_vec();
    skel.push(skel[2].map(|q| [q[0] + 0.01, q[1], q[2]]));
    let kin: Vec<Vec<[f32; 3]>> = (2..4)
        .map(|t| skel[t - 2..=t].iter().flatten().cloned().collect())
        .collect();
    let (s0, s1) = (
        state(&s.x_prev, &s.f_prev, fd),
        state(&s.x_last, &s.f_last, fd),
    );
    let states = rollout(&p, s0, s1.clone(), &kin, seed).unwrap();

    let mut rt = Dynamics::new(&w, n, 1).unwrap();
    let (mut xo, mut fo) = (vec![[0f32; 3]; 2 * n], vec![0f32; 2 * n * fd]);
    rt.rollout(
        &s.x_prev, &s.f_prev, &s.x_last, &s.f_last, &skel, seed, &mut xo, &mut fo,
    )
    .unwrap();
    for h in 0..2 {
        let mine = &states[2 + h];
        let x_rt: Vec<f64> = xo[h * n..(h + 1) * n]
            .iter()
            .flatten()
            .map(|&v| v as f64)
            .collect();
        let f_rt: Vec<f64> = fo[h * n * fd..(h + 1) * n * fd]
            .iter()
            .map(|&v| v as f64)
            .collect();
        let base_x = rows(&s1.x);
        let dx_mine: Vec<f64> = rows(&mine.x)
            .iter()
            .zip(&base_x)
            .map(|(a, b)| a - b)
            .collect();
        let dx_rt: Vec<f64> = x_rt.iter().zip(&base_x).map(|(a, b)| a - b).collect();
        let ex = err(&dx_mine, &dx_rt);
        let ef = err(&rows(&mine.f), &f_rt);
        eprintln!("rollout step {h}: Δx err {ex:.2e}, f err {ef:.2e}");
        assert!(ex < 1e-4 && ef < 1e-4, "rollout step {h}: {ex:e} {ef:e}");
    }
}
