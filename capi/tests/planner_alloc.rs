//! The planner through the C ABI allocates nothing after its create call: setting
//! the input pair, evaluating push and lift costs (with and without a deadline) and
//! rolling a plan out, counted by the library's allocation counter from the first
//! call on (no warm-up). One test in this binary, so no other test thread allocates
//! meanwhile.

mod common;

use std::ptr;

use common::*;
use hdvpd_capi::*;

fn allocations() -> u64 {
    let mut a = 0;
    // SAFETY: a writable out-parameter.
    ok(unsafe { hdvpd_allocation_count(&mut a) });
    a
}

#[test]
fn planner_calls_allocate_nothing_after_create() {
    const M: usize = 3;
    const HORIZON: usize = 2;
    let w = load_weights();
    let i = info(w);
    let (n, f) = (i.particles, i.feature_dim);
    let views = [View::new(0, 48, 64), View::new(1, 48, 64)];
    let obs = [views[0].observation(), views[1].observation()];
    let pair = skeletons(3, 2);
    let plans = skeletons(4, M * HORIZON);
    let mut last = State::zeros(n, f);
    let mut fin = State::zeros(n, f);
    let mut costs = vec![0f32; M];
    let mut ranking = vec![0u32; M];
    let mut summary = HdvpdPlanSummary::default();
    let (mut enc, mut p) = (ptr::null_mut(), ptr::null_mut());
    // SAFETY: live handles; every buffer valid for its length.
    unsafe {
        ok(hdvpd_encoder_create(w, 48, 64, 2, n, 2, 0, &mut enc));
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 1, last.output()));
        ok(hdvpd_planner_create(w, n, M, HORIZON, 2, 0, &mut p));
        let x = &last.x;
        let push = HdvpdPlanCost {
            kind: HdvpdCostKind::Push as i32,
            region: HdvpdRegion {
                kind: HdvpdRegionKind::Sphere as i32,
                center: [x[0], x[1], x[2]],
                radius: 0.1,
                ..Default::default()
            },
            axis: [0.0, 1.0, 0.0],
            goal: 0.05,
        };
        let lift = HdvpdPlanCost {
            kind: HdvpdCostKind::Lift as i32,
            region: HdvpdRegion {
                kind: HdvpdRegionKind::Box as i32,
                min: [x[0] - 0.1, x[1] - 0.1, x[2] - 0.1],
                max: [x[0] + 0.1, x[1] + 0.1, x[2] + 0.1],
                ..Default::default()
            },
            axis: [0.0; 3],
            goal: 0.2,
        };
        let a0 = allocations();
        ok(hdvpd_planner_set_state(
            p,
            last.input(),
            last.input(),
            pair.as_ptr(),
            pair.len(),
        ));
        for (k, (cost, deadline)) in [(&push, -1.0), (&lift, 1e6), (&push, 0.0), (&lift, -1.0)]
            .into_iter()
            .enumerate()
        {
            ok(hdvpd_planner_evaluate(
                p,
                plans.as_ptr(),
                plans.len(),
                M,
                HORIZON,
                cost,
                k as u64,
                deadline,
                costs.as_mut_ptr(),
                costs.len(),
                ranking.as_mut_ptr(),
                ranking.len(),
                &mut summary,
            ));
            let want = if deadline == 0.0 { 0 } else { M };
            assert_eq!(summary.evaluated, want);
        }
        ok(hdvpd_planner_rollout(
            p,
            plans.as_ptr(),
            HORIZON * 78,
            5,
            fin.output(),
        ));
        ok(hdvpd_planner_encode(
            p,
            enc,
            obs.as_ptr(),
            2,
            obs.as_ptr(),
            2,
            7,
            pair.as_ptr(),
            pair.len(),
        ));
        let a1 = allocations();
        assert_eq!(a1 - a0, 0, "allocations after hdvpd_planner_create");
        hdvpd_planner_free(p);
        hdvpd_encoder_free(enc);
        hdvpd_weights_free(w);
    }
}
