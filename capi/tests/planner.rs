//! The planner handle through the C ABI: the same costs, ranking and final states as
//! the Rust `Planner` on the same inputs (bit for bit), the deadline, and NULL /
//! wrong-length / bad arguments as errors.

mod common;

use std::ptr;

use common::*;
use hdvpd_capi::*;
use hdvpd_runtime::encode::{render_view, rig_camera, Encoder};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::plan::{centroid, GraspCost, Planner, Plans, PushCost, Region};
use hdvpd_runtime::Weights;

const H: usize = TEST_H;
const W: usize = TEST_W;
const THREADS: usize = TEST_THREADS;
const M: usize = 4;
const HORIZON: usize = 2;

fn planner(w: *const HdvpdWeights, capacity: usize) -> *mut HdvpdPlanner {
    let mut p = ptr::null_mut();
    // SAFETY: a live weights handle and a writable out-parameter.
    ok(unsafe {
        hdvpd_planner_create(
            w,
            capacity,
            M,
            HORIZON,
            THREADS,
            HdvpdPrecision::F32 as i32,
            &mut p,
        )
    });
    p
}

/// Candidate plans that differ: the input pair's last skeleton with the "hand"
/// points moved further along +y for each candidate and step.
fn plans(last_skeleton: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(M * HORIZON * 78);
    for k in 0..M {
        for h in 0..HORIZON {
            let mut s = last_skeleton.to_vec();
            for p in 0..26 {
                s[3 * p + 1] += 0.01 * (k as f32 + 1.0) * (h as f32 + 1.0);
            }
            out.extend_from_slice(&s);
        }
    }
    out
}

struct Outcome {
    costs: Vec<f32>,
    ranking: Vec<u32>,
    summary: HdvpdPlanSummary,
}

/// # Safety
/// `p` is a live planner with an input state.
unsafe fn evaluate(
    p: *mut HdvpdPlanner,
    plans: &[f32],
    cost: &HdvpdPlanCost,
    seed: u64,
    deadline_ms: f64,
) -> (HdvpdStatus, Outcome) {
    let mut o = Outcome {
        costs: vec![0.0; M],
        ranking: vec![0; M],
        summary: HdvpdPlanSummary::default(),
    };
    // SAFETY: the caller's contract; buffers of the stated lengths.
    let s = unsafe {
        hdvpd_planner_evaluate(
            p,
            plans.as_ptr(),
            plans.len(),
            M,
            HORIZON,
            cost,
            seed,
            deadline_ms,
            o.costs.as_mut_ptr(),
            o.costs.len(),
            o.ranking.as_mut_ptr(),
            o.ranking.len(),
            &mut o.summary,
        )
    };
    (s, o)
}

/// A sphere around the encoded particle `i` of `x` (flat xyz).
fn sphere_around(x: &[f32], i: usize, radius: f32) -> HdvpdRegion {
    HdvpdRegion {
        kind: HdvpdRegionKind::Sphere as i32,
        center: [x[3 * i], x[3 * i + 1], x[3 * i + 2]],
        radius,
        ..Default::default()
    }
}

fn push_cost(region: HdvpdRegion) -> HdvpdPlanCost {
    HdvpdPlanCost {
        kind: HdvpdCostKind::Push as i32,
        region,
        axis: [0.0, 2.0, 0.0],
        goal: 0.05,
    }
}

#[test]
fn evaluation_agrees_exactly_with_the_rust_planner() {
    let w = load_weights();
    let i = info(w);
    let (n, f) = (i.particles, i.feature_dim);
    let rust_w = Weights::load(&weights_path()).unwrap();
    let views = [View::new(0, H, W), View::new(1, H, W)];
    let obs = [views[0].observation(), views[1].observation()];
    let pair_skel = skeletons(5, 2);
    let plan_floats = plans(&pair_skel[78..]);
    let seed = 21;

    // Through the C ABI: encode the pair, set it, evaluate a push and a lift.
    let enc = encoder(w, n);
    let p = planner(w, n);
    let mut prev = State::zeros(n, f);
    let mut last = State::zeros(n, f);
    let mut fin = State::zeros(n, f);
    // SAFETY: live handles; every buffer valid for its length.
    let (push, lift, box_region) = unsafe {
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 30, prev.output()));
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 31, last.output()));
        ok(hdvpd_planner_set_state(
            p,
            prev.input(),
            last.input(),
            pair_skel.as_ptr(),
            pair_skel.len(),
        ));
        let push_c = push_cost(sphere_around(&last.x, 0, 0.08));
        let (s, push) = evaluate(p, &plan_floats, &push_c, seed, -1.0);
        ok(s);
        // A box around particle 1, a lift of 0.2 m.
        let c = &last.x[3..6];
        let box_region = HdvpdRegion {
            kind: HdvpdRegionKind::Box as i32,
            min: [c[0] - 0.06, c[1] - 0.06, c[2] - 0.06],
            max: [c[0] + 0.06, c[1] + 0.06, c[2] + 0.06],
            ..Default::default()
        };
        let lift_c = HdvpdPlanCost {
            kind: HdvpdCostKind::Lift as i32,
            region: box_region,
            axis: [0.0; 3],
            goal: 0.2,
        };
        let (s, lift) = evaluate(p, &plan_floats, &lift_c, seed, 1e9);
        ok(s);
        // The best push plan's final state.
        let best = push.ranking[0] as usize;
        let plan = &plan_floats[best * HORIZON * 78..(best + 1) * HORIZON * 78];
        ok(hdvpd_planner_rollout(
            p,
            plan.as_ptr(),
            plan.len(),
            seed,
            fin.output(),
        ));
        (push, lift, box_region)
    };
    for o in [&push, &lift] {
        assert_eq!(o.summary.evaluated, M);
        assert_eq!(o.summary.candidates, M);
        assert_eq!(o.summary.deadline_hit, 0);
        assert!(o.summary.selected > 0);
        assert!(o.summary.elapsed_ms > 0.0);
        assert!(o.costs.iter().all(|c| c.is_finite()), "{:?}", o.costs);
        let mut sorted = o.ranking.clone();
        sorted.sort();
        assert_eq!(sorted, (0..M as u32).collect::<Vec<_>>());
    }
    assert!(
        push.costs.windows(2).any(|c| c[0] != c[1]),
        "the candidates differ in cost: {:?}",
        push.costs
    );

    // Through the Rust API on the same inputs.
    let pool = ThreadPool::try_new(THREADS).unwrap();
    let mut r_enc = Encoder::try_new(&rust_w, H, W, 2, n, pool.threads()).unwrap();
    let r_views = [
        render_view(&rig_camera(0, H, W)),
        render_view(&rig_camera(1, H, W)),
    ];
    let r_obs = [r_views[0].observation(), r_views[1].observation()];
    let (mut xp, mut fp) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
    let (mut xl, mut fl) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
    r_enc.encode(&pool, &r_obs, 30, &mut xp, &mut fp).unwrap();
    r_enc.encode(&pool, &r_obs, 31, &mut xl, &mut fl).unwrap();
    let ps = skeleton_array(&pair_skel);
    let mut rp = Planner::new(&rust_w, n, M, THREADS).unwrap();
    // No warm-up here although the C planner warms up at create: a step's bits do
    // not depend on earlier steps, so the costs must match bit for bit anyway.
    rp.set_state(&xp, &fp, &xl, &fl, [ps[0], ps[1]]).unwrap();
    rp.set_seed(seed);
    let plan_skel = skeleton_array(&plan_floats);
    let r_plans = Plans::new(&plan_skel, HORIZON).unwrap();
    let sel = Region::Sphere {
        center: xl[0],
        radius: 0.08,
    }
    .select(rp.initial_x())
    .unwrap();
    assert_eq!(push.summary.selected, sel.len());
    let mut r_push = PushCost::new(sel, [0.0, 2.0, 0.0], 0.05).unwrap();
    let ev = rp.evaluate(&r_plans, &mut r_push, None).unwrap();
    assert_eq!(
        push.costs.iter().map(|c| c.to_bits()).collect::<Vec<_>>(),
        ev.costs.iter().map(|c| c.to_bits()).collect::<Vec<_>>()
    );
    assert_eq!(push.ranking, ev.ranking);
    let sel = Region::Box {
        min: box_region.min,
        max: box_region.max,
    }
    .select(rp.initial_x())
    .unwrap();
    assert_eq!(lift.summary.selected, sel.len());
    let c0 = centroid(rp.initial_x(), &sel);
    let mut r_lift = GraspCost::new(sel, [c0[0], c0[1], c0[2] + 0.2]).unwrap();
    let ev = rp.evaluate(&r_plans, &mut r_lift, None).unwrap();
    assert_eq!(
        lift.costs.iter().map(|c| c.to_bits()).collect::<Vec<_>>(),
        ev.costs.iter().map(|c| c.to_bits()).collect::<Vec<_>>()
    );
    assert_eq!(lift.ranking, ev.ranking);
    let best = push.ranking[0] as usize;
    let (rx, rf) = rp.rollout_candidate(r_plans.candidate(best)).unwrap();
    assert_eq!(fin.points(), rx);
    assert_eq!(fin.f, rf);
    assert_ne!(fin.x, last.x, "the plan moved something");

    // Encoding the pair through the planner gives the same bits as encoding it
    // with hdvpd_encode (seeds s, s + 1) and setting it.
    let p2 = planner(w, n);
    // SAFETY: live handles; every buffer valid for its length.
    unsafe {
        ok(hdvpd_planner_encode(
            p2,
            enc,
            obs.as_ptr(),
            2,
            obs.as_ptr(),
            2,
            30,
            pair_skel.as_ptr(),
            pair_skel.len(),
        ));
        let (s, again) = evaluate(
            p2,
            &plan_floats,
            &push_cost(sphere_around(&last.x, 0, 0.08)),
            seed,
            -1.0,
        );
        ok(s);
        assert_eq!(again.costs, push.costs);
        assert_eq!(again.ranking, push.ranking);
        // Another seed draws other anchors: other costs.
        let (s, other) = evaluate(
            p2,
            &plan_floats,
            &push_cost(sphere_around(&last.x, 0, 0.08)),
            seed + 1,
            -1.0,
        );
        ok(s);
        assert_ne!(other.costs, push.costs);
        hdvpd_planner_free(p2);
        hdvpd_planner_free(p);
        hdvpd_encoder_free(enc);
        hdvpd_weights_free(w);
    }
}

#[test]
fn a_past_deadline_evaluates_nothing_and_says_so() {
    let w = load_weights();
    let i = info(w);
    let (n, f) = (i.particles, i.feature_dim);
    let views = [View::new(0, H, W), View::new(1, H, W)];
    let obs = [views[0].observation(), views[1].observation()];
    let enc = encoder(w, n);
    let p = planner(w, n);
    let pair_skel = skeletons(5, 2);
    let plan_floats = plans(&pair_skel[78..]);
    let mut last = State::zeros(n, f);
    // SAFETY: live handles; every buffer valid for its length.
    unsafe {
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 31, last.output()));
        ok(hdvpd_planner_set_state(
            p,
            last.input(),
            last.input(),
            pair_skel.as_ptr(),
            pair_skel.len(),
        ));
        let cost = push_cost(sphere_around(&last.x, 0, 0.08));
        let (s, o) = evaluate(p, &plan_floats, &cost, 1, 0.0);
        ok(s);
        assert_eq!(o.summary.evaluated, 0);
        assert_eq!(o.summary.deadline_hit, 1);
        assert!(o.costs.iter().all(|c| c.is_nan()));
        assert!(o.ranking.iter().all(|&r| r == u32::MAX));
        // A deadline that leaves room for one candidate (the first always starts
        // when time is left) but not for all: fewer than M evaluated. One candidate
        // (2 steps) takes tens of ms; 1 µs is past after the first.
        let (s, o) = evaluate(p, &plan_floats, &cost, 1, 1e-3);
        ok(s);
        assert!(o.summary.evaluated < M, "{:?}", o.summary);
        assert_eq!(o.summary.deadline_hit, 1);
        let (s, o) = evaluate(p, &plan_floats, &cost, 1, f64::INFINITY);
        ok(s);
        assert_eq!(o.summary.evaluated, M);
        hdvpd_planner_free(p);
        hdvpd_encoder_free(enc);
        hdvpd_weights_free(w);
    }
}

#[test]
fn null_wrong_lengths_and_bad_arguments_are_errors() {
    use HdvpdStatus as S;
    let w = load_weights();
    let i = info(w);
    let (n, f) = (i.particles, i.feature_dim);
    let views = [View::new(0, H, W), View::new(1, H, W)];
    let obs = [views[0].observation(), views[1].observation()];
    let enc = encoder(w, n);
    let pair_skel = skeletons(5, 2);
    let plan_floats = plans(&pair_skel[78..]);
    let mut last = State::zeros(n, f);
    // SAFETY (whole block): every non-NULL pointer is valid for its length.
    unsafe {
        let mut p = ptr::null_mut();
        fails(
            hdvpd_planner_create(ptr::null(), n, M, HORIZON, 1, 0, &mut p),
            S::NullPointer,
            "weights",
        );
        fails(
            hdvpd_planner_create(w, n, M, HORIZON, 1, 0, ptr::null_mut()),
            S::NullPointer,
            "out",
        );
        fails(
            hdvpd_planner_create(w, n, 0, HORIZON, 1, 0, &mut p),
            S::Input,
            "candidate",
        );
        fails(
            hdvpd_planner_create(w, n, M, 0, 1, 0, &mut p),
            S::InvalidArgument,
            "max_horizon",
        );
        fails(
            hdvpd_planner_create(w, n, M, HORIZON, 1, 7, &mut p),
            S::InvalidArgument,
            "precision",
        );
        assert!(p.is_null(), "a failed create leaves *out alone");
        hdvpd_planner_free(ptr::null_mut()); // a no-op

        let p = planner(w, n);
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 31, last.output()));
        let cost = push_cost(sphere_around(&last.x, 0, 0.08));
        // No input state yet.
        let (s, _) = evaluate(p, &plan_floats, &cost, 1, -1.0);
        fails(s, S::InvalidArgument, "no input state");
        let mut out = State::zeros(n, f);
        fails(
            hdvpd_planner_rollout(p, plan_floats.as_ptr(), HORIZON * 78, 1, out.output()),
            S::InvalidArgument,
            "no input state",
        );

        // set_state: NULL planner, wrong lengths, too many particles.
        fails(
            hdvpd_planner_set_state(
                ptr::null_mut(),
                last.input(),
                last.input(),
                pair_skel.as_ptr(),
                pair_skel.len(),
            ),
            S::NullPointer,
            "planner",
        );
        fails(
            hdvpd_planner_set_state(p, last.input(), last.input(), pair_skel.as_ptr(), 78),
            S::Length,
            "skeletons",
        );
        let mut short = last.input();
        short.f_len -= 1;
        fails(
            hdvpd_planner_set_state(p, last.input(), short, pair_skel.as_ptr(), pair_skel.len()),
            S::Length,
            "f_last",
        );
        let big = State::zeros(n + 1, f);
        fails(
            hdvpd_planner_set_state(
                p,
                big.input(),
                big.input(),
                pair_skel.as_ptr(),
                pair_skel.len(),
            ),
            S::Input,
            "capacity",
        );
        let mut null_x = last.input();
        null_x.x = ptr::null();
        fails(
            hdvpd_planner_set_state(p, null_x, last.input(), pair_skel.as_ptr(), pair_skel.len()),
            S::NullPointer,
            "prev.x",
        );
        ok(hdvpd_planner_set_state(
            p,
            last.input(),
            last.input(),
            pair_skel.as_ptr(),
            pair_skel.len(),
        ));

        // encode: NULL encoder or observations, too many particles for the encoder.
        fails(
            hdvpd_planner_encode(
                p,
                ptr::null_mut(),
                obs.as_ptr(),
                2,
                obs.as_ptr(),
                2,
                0,
                pair_skel.as_ptr(),
                pair_skel.len(),
            ),
            S::NullPointer,
            "encoder",
        );
        fails(
            hdvpd_planner_encode(
                p,
                enc,
                ptr::null(),
                2,
                obs.as_ptr(),
                2,
                0,
                pair_skel.as_ptr(),
                pair_skel.len(),
            ),
            S::NullPointer,
            "observations",
        );
        fails(
            hdvpd_planner_encode(
                p,
                enc,
                obs.as_ptr(),
                0,
                obs.as_ptr(),
                2,
                0,
                pair_skel.as_ptr(),
                pair_skel.len(),
            ),
            S::Input,
            "camera",
        );
        ok(hdvpd_planner_set_state(
            p,
            last.input(),
            last.input(),
            pair_skel.as_ptr(),
            pair_skel.len(),
        ));

        // evaluate: NULLs, shapes, lengths, kinds, regions, deadline, overlap.
        let mut costs = vec![0f32; M];
        let mut ranking = vec![0u32; M];
        let mut summary = HdvpdPlanSummary::default();
        let call = |p: *mut HdvpdPlanner,
                    plans: *const f32,
                    plans_len: usize,
                    m: usize,
                    hz: usize,
                    cost: *const HdvpdPlanCost,
                    deadline: f64,
                    costs: (*mut f32, usize),
                    ranking: (*mut u32, usize),
                    summary: *mut HdvpdPlanSummary| {
            hdvpd_planner_evaluate(
                p, plans, plans_len, m, hz, cost, 0, deadline, costs.0, costs.1, ranking.0,
                ranking.1, summary,
            )
        };
        let (pl, pn) = (plan_floats.as_ptr(), plan_floats.len());
        let cs = (costs.as_mut_ptr(), M);
        let rk = (ranking.as_mut_ptr(), M);
        let sm: *mut HdvpdPlanSummary = &mut summary;
        fails(
            call(ptr::null_mut(), pl, pn, M, HORIZON, &cost, -1.0, cs, rk, sm),
            S::NullPointer,
            "planner",
        );
        fails(
            call(p, ptr::null(), pn, M, HORIZON, &cost, -1.0, cs, rk, sm),
            S::NullPointer,
            "plans",
        );
        fails(
            call(p, pl, pn, M, HORIZON, ptr::null(), -1.0, cs, rk, sm),
            S::NullPointer,
            "cost",
        );
        fails(
            call(p, pl, pn, M, HORIZON, &cost, -1.0, cs, rk, ptr::null_mut()),
            S::NullPointer,
            "summary",
        );
        fails(
            call(
                p,
                pl,
                pn,
                M,
                HORIZON,
                &cost,
                -1.0,
                (ptr::null_mut(), M),
                rk,
                sm,
            ),
            S::NullPointer,
            "costs",
        );
        fails(
            call(p, pl, pn - 1, M, HORIZON, &cost, -1.0, cs, rk, sm),
            S::Length,
            "plans",
        );
        fails(
            call(p, pl, pn, M, HORIZON, &cost, -1.0, (cs.0, M - 1), rk, sm),
            S::Length,
            "costs",
        );
        fails(
            call(p, pl, pn, M, HORIZON, &cost, -1.0, cs, (rk.0, M + 1), sm),
            S::Length,
            "ranking",
        );
        fails(
            call(p, pl, pn, M + 1, HORIZON, &cost, -1.0, cs, rk, sm),
            S::InvalidArgument,
            "max_candidates",
        );
        fails(
            call(p, pl, pn, 0, HORIZON, &cost, -1.0, cs, rk, sm),
            S::InvalidArgument,
            "candidates 0",
        );
        fails(
            call(p, pl, pn, M, HORIZON + 1, &cost, -1.0, cs, rk, sm),
            S::InvalidArgument,
            "max_horizon",
        );
        fails(
            call(p, pl, pn, M, HORIZON, &cost, f64::NAN, cs, rk, sm),
            S::InvalidArgument,
            "NaN",
        );
        let mut bad = cost;
        bad.kind = 9;
        fails(
            call(p, pl, pn, M, HORIZON, &bad, -1.0, cs, rk, sm),
            S::InvalidArgument,
            "cost kind",
        );
        let mut bad = cost;
        bad.region.kind = 9;
        fails(
            call(p, pl, pn, M, HORIZON, &bad, -1.0, cs, rk, sm),
            S::InvalidArgument,
            "region kind",
        );
        let mut bad = cost;
        bad.axis = [0.0; 3];
        fails(
            call(p, pl, pn, M, HORIZON, &bad, -1.0, cs, rk, sm),
            S::Input,
            "axis",
        );
        let mut bad = cost;
        bad.region.center = [50.0; 3];
        fails(
            call(p, pl, pn, M, HORIZON, &bad, -1.0, cs, rk, sm),
            S::Input,
            "holds none",
        );
        let mut bad = cost;
        bad.region.radius = -1.0;
        fails(
            call(p, pl, pn, M, HORIZON, &bad, -1.0, cs, rk, sm),
            S::Input,
            "radius",
        );
        let mut bad = cost;
        bad.region = HdvpdRegion {
            kind: HdvpdRegionKind::Box as i32,
            min: [1.0; 3],
            max: [0.0; 3],
            ..Default::default()
        };
        fails(
            call(p, pl, pn, M, HORIZON, &bad, -1.0, cs, rk, sm),
            S::Input,
            "min",
        );
        let mut bad = cost;
        bad.kind = HdvpdCostKind::Lift as i32;
        bad.goal = f32::NAN;
        fails(
            call(p, pl, pn, M, HORIZON, &bad, -1.0, cs, rk, sm),
            S::Input,
            "finite",
        );
        // Outputs overlapping each other.
        let mut both = vec![0u32; M];
        fails(
            call(
                p,
                pl,
                pn,
                M,
                HORIZON,
                &cost,
                -1.0,
                (both.as_mut_ptr().cast(), M),
                (both.as_mut_ptr(), M),
                sm,
            ),
            S::InvalidArgument,
            "overlaps",
        );
        // Nothing was written by the failed calls.
        assert_eq!(costs, vec![0.0; M]);
        assert_eq!(summary.candidates, 0);
        ok(call(p, pl, pn, M, HORIZON, &cost, -1.0, cs, rk, sm));
        assert_eq!(summary.evaluated, M);

        // rollout: lengths and horizon.
        fails(
            hdvpd_planner_rollout(p, pl, HORIZON * 78 - 1, 1, out.output()),
            S::Length,
            "plan",
        );
        fails(
            hdvpd_planner_rollout(p, pl, (HORIZON + 1) * 78, 1, out.output()),
            S::InvalidArgument,
            "max_horizon",
        );
        let mut small = State::zeros(n - 1, f);
        fails(
            hdvpd_planner_rollout(p, pl, HORIZON * 78, 1, small.output()),
            S::Length,
            "out.x",
        );
        ok(hdvpd_planner_rollout(p, pl, HORIZON * 78, 1, out.output()));
        hdvpd_planner_free(p);
        hdvpd_encoder_free(enc);
        hdvpd_weights_free(w);
    }
}

#[test]
fn planner_workers_can_be_pinned() {
    let w = load_weights();
    let p = planner(w, info(w).particles);
    let far = [1usize << 20];
    // SAFETY: a live handle; buffers valid for their lengths.
    unsafe {
        fails(
            hdvpd_planner_pin_workers(p, far.as_ptr(), 1),
            HdvpdStatus::InvalidArgument,
            "CPU",
        );
        ok(hdvpd_planner_pin_workers(p, [0usize].as_ptr(), 1));
        hdvpd_planner_free(p);
        hdvpd_weights_free(w);
    }
}
