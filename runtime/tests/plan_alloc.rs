//! Zero heap allocations per planner candidate after warm-up, counted by a global
//! allocator (one test in this file, so no other test thread allocates meanwhile).

use std::time::{Duration, Instant};

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::measure::{allocations, CountingAllocator};
use hdvpd_runtime::plan::{Cost, GraspCost, Planner, Plans, PushCost, Region, Rolled};
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn evaluating_candidates_does_not_allocate_after_warm_up() {
    let config = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let w = Weights::init(&config, 3, false);
    let f = config.feature_dim;
    let n = 1200;
    let s = table_scene(n, f, 4);
    let mut planner = Planner::new(&w, 1500, 8, 2).unwrap();
    planner
        .set_state(
            &s.x_prev,
            &s.f_prev,
            &s.x_last,
            &s.f_last,
            [s.skeletons[0], s.skeletons[1]],
        )
        .unwrap();
    let horizon = 3;
    let plans: Vec<_> = (0..6 * horizon)
        .map(|i| {
            let mut sk = s.skeletons[2];
            sk[8][1] += 0.01 * i as f32;
            sk
        })
        .collect();
    let plans = Plans::new(&plans, horizon).unwrap();
    // The synthetic scene's box cluster.
    let sel = Region::Box {
        min: [0.4, 0.5, 0.0],
        max: [0.5, 0.6, 0.15],
    }
    .select(planner.initial_x())
    .unwrap();
    let mut push = PushCost::new(sel.clone(), [0.0, 1.0, 0.0], 0.05).unwrap();
    let mut grasp = GraspCost::new(sel, [0.45, 0.55, 0.3]).unwrap();
    let mut closure = |r: &Rolled<'_>| r.final_x[0][2];
    let costs: [&mut dyn Cost; 3] = [&mut push, &mut grasp, &mut closure];
    for cost in costs {
        // Warm-up: first-touch of pages, lazily sized thread-local state.
        planner.evaluate(&plans, cost, None).unwrap();
        let before = allocations();
        let ev = planner.evaluate(&plans, cost, None).unwrap();
        assert_eq!(ev.evaluated, 6);
        let deadline = Instant::now() + Duration::from_secs(3600);
        let ev = planner.evaluate(&plans, cost, Some(deadline)).unwrap();
        assert_eq!(ev.evaluated, 6);
        let after = allocations();
        assert_eq!(
            after - before,
            0,
            "allocations while evaluating 12 candidates"
        );
    }
}
