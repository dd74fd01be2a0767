//! The planner: ranking, reproducibility, deadline and bad-input behaviour on a
//! random Small Interlacer and the synthetic table scene.

use std::time::{Duration, Instant};

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics, Skeleton, StepInput};
use hdvpd_runtime::plan::{Planner, Plans, PushCost, Rolled};
use hdvpd_runtime::synthetic::{table_scene, Scene};
use hdvpd_runtime::Weights;

const N: usize = 1000;
const H: usize = 3;

fn setup(max_candidates: usize) -> (Planner, Scene, Weights) {
    let config = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let w = Weights::init(&config, 11, false);
    let s = table_scene(N, config.feature_dim, 5);
    let mut p = Planner::new(&w, N, max_candidates, 2).unwrap();
    p.set_state(
        &s.x_prev,
        &s.f_prev,
        &s.x_last,
        &s.f_last,
        [s.skeletons[0], s.skeletons[1]],
    )
    .unwrap();
    (p, s, w)
}

/// M plans: candidate k moves the skeleton's gripper points by k·2 cm along y.
fn plans(s: &Scene, m: usize) -> Vec<Skeleton> {
    (0..m * H)
        .map(|i| {
            let (k, h) = (i / H, i % H);
            let mut sk = s.skeletons[2];
            for p in sk.iter_mut().skip(8).take(5) {
                p[1] += 0.02 * k as f32 * (h + 1) as f32;
            }
            sk
        })
        .collect()
}

fn centroid_y(x: &[[f32; 3]]) -> f32 {
    x.iter().map(|p| p[1]).sum::<f32>() / x.len() as f32
}

#[test]
fn ranking_sorts_costs_and_final_states_are_reproducible() {
    let (mut p, s, _) = setup(8);
    let sk = plans(&s, 6);
    let plans = Plans::new(&sk, H).unwrap();
    let mut finals = Vec::new();
    let mut cost = |r: &Rolled<'_>| {
        // Deterministic and plan-dependent: the mean y of the predicted state.
        let c = centroid_y(r.final_x);
        finals.push(r.final_x.to_vec());
        c
    };
    let ev = p.evaluate(&plans, &mut cost, None).unwrap();
    assert_eq!(
        (ev.evaluated, ev.candidates, ev.deadline_hit),
        (6, 6, false)
    );
    let costs = ev.costs.to_vec();
    let ranking = ev.ranking.to_vec();
    for w in ranking.windows(2) {
        assert!(costs[w[0] as usize] <= costs[w[1] as usize]);
    }
    let mut seen = ranking.clone();
    seen.sort();
    assert_eq!(seen, (0..6).collect::<Vec<u32>>());
    // The plans differ, so the predictions do.
    assert!(
        costs.iter().any(|&c| c != costs[0]),
        "all candidates cost the same: {costs:?}"
    );
    // Re-rolling a candidate gives the very state its cost saw.
    for k in [ranking[0] as usize, ranking[5] as usize] {
        let (x, _) = p.rollout_candidate(plans.candidate(k)).unwrap();
        assert_eq!(x, &finals[k][..], "candidate {k}");
    }
}

#[test]
fn one_step_plan_equals_a_runtime_step_and_same_plans_cost_the_same() {
    let (mut p, s, w) = setup(4);
    // Candidates 0 and 2 identical: common random numbers give identical costs.
    let sk: Vec<Skeleton> = vec![s.skeletons[2], s.skeletons[1], s.skeletons[2]];
    let plans = Plans::new(&sk, 1).unwrap();
    let mut cost = |r: &Rolled<'_>| centroid_y(r.final_x);
    let ev = p.evaluate(&plans, &mut cost, None).unwrap();
    assert_eq!(ev.costs[0], ev.costs[2]);
    // A one-step plan is one dynamics step with the inputs' skeletons before it; any
    // anchors give a state of the same shape, and the planner's own state is finite
    // and near the input (a random network moves particles a little).
    let mut rt = Dynamics::new(&w, N, 2).unwrap();
    let f = w.config().feature_dim;
    let (mut x, mut fe) = (vec![[0f32; 3]; N], vec![0f32; N * f]);
    let skel = s.skeletons;
    rt.step(
        &StepInput {
            x_prev: &s.x_prev,
            f_prev: &s.f_prev,
            x_last: &s.x_last,
            f_last: &s.f_last,
            skeletons: &skel,
        },
        AnchorChoice::Seeded(1),
        &mut x,
        &mut fe,
    )
    .unwrap();
    let (px, _) = p.rollout_candidate(&sk[..1]).unwrap();
    let d_rt = centroid_y(&x) - centroid_y(&s.x_last);
    let d_pl = centroid_y(px) - centroid_y(&s.x_last);
    assert!(px.iter().flatten().all(|v| v.is_finite()));
    // Same network, same inputs, other anchors: the mean motion agrees to a few mm.
    assert!((d_rt - d_pl).abs() < 5e-3, "runtime {d_rt}, planner {d_pl}");
}

#[test]
fn deadline_returns_best_so_far() {
    let (mut p, s, _) = setup(12);
    let sk = plans(&s, 12);
    let plans = Plans::new(&sk, H).unwrap();
    let mut cost = |r: &Rolled<'_>| centroid_y(r.final_x);
    // Already past: nothing evaluated, no best.
    let ev = p.evaluate(&plans, &mut cost, Some(Instant::now())).unwrap();
    assert_eq!((ev.evaluated, ev.best(), ev.deadline_hit), (0, None, true));
    // Time one candidate, then allow about 3 of 12.
    let t = Instant::now();
    p.rollout_candidate(plans.candidate(0)).unwrap();
    let one = t.elapsed();
    let deadline = Instant::now() + one * 3;
    let ev = p.evaluate(&plans, &mut cost, Some(deadline)).unwrap();
    assert!(
        ev.deadline_hit && ev.evaluated >= 1 && ev.evaluated < 12,
        "{ev:?}"
    );
    let best = ev.best().unwrap();
    assert!(best < ev.evaluated);
    assert!(ev.costs.iter().all(|&c| c >= ev.costs[best]));
    assert_eq!(ev.candidate_seconds.len(), ev.evaluated);
    // Far away: all of them.
    let ev = p
        .evaluate(
            &plans,
            &mut cost,
            Some(Instant::now() + Duration::from_secs(3600)),
        )
        .unwrap();
    assert_eq!((ev.evaluated, ev.deadline_hit), (12, false));
}

#[test]
fn bad_inputs_are_errors() {
    let config = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let w = Weights::init(&config, 11, false);
    let s = table_scene(N, config.feature_dim, 5);
    let mut p = Planner::new(&w, N, 2, 2).unwrap();
    let sk = plans(&s, 3);
    let three = Plans::new(&sk, H).unwrap();
    let mut cost = |r: &Rolled<'_>| r.final_x[0][0];
    // No state yet.
    assert!(p.evaluate(&three, &mut cost, None).is_err());
    assert!(p.rollout_candidate(&sk[..H]).is_err());
    // Lengths.
    let sk2 = [s.skeletons[0], s.skeletons[1]];
    assert!(p
        .set_state(&s.x_prev[..10], &s.f_prev, &s.x_last, &s.f_last, sk2)
        .is_err());
    assert!(p
        .set_state(&s.x_prev, &s.f_prev, &s.x_last, &s.f_last[..5], sk2)
        .is_err());
    p.set_state(&s.x_prev, &s.f_prev, &s.x_last, &s.f_last, sk2)
        .unwrap();
    // More candidates than the capacity.
    assert!(p.evaluate(&three, &mut cost, None).is_err());
    // Plans that are not whole.
    assert!(Plans::new(&sk[..H + 1], H).is_err());
    assert!(Plans::new(&sk, 0).is_err());
    assert!(Plans::new(&[], 1).is_err());
    // A selection beyond the state.
    let two = Plans::new(&sk[..2 * H], H).unwrap();
    let mut out_of_range = PushCost::new(vec![N as u32], [0.0, 1.0, 0.0], 0.1).unwrap();
    assert!(p.evaluate(&two, &mut out_of_range, None).is_err());
    // A non-finite skeleton is the runtime's typed error, not a panic.
    let mut bad = sk[..2 * H].to_vec();
    bad[1][3][0] = f32::NAN;
    let bad = Plans::new(&bad, H).unwrap();
    assert!(p.evaluate(&bad, &mut cost, None).is_err());
    assert!(Planner::new(&w, N, 0, 2).is_err());
}
