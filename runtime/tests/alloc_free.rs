//! Zero heap allocations per dynamics step and per rollout step after warm-up,
//! counted by a global allocator (this file holds one test, so no other test thread
//! allocates meanwhile).

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics, StepInput};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::measure::{allocations, CountingAllocator};
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn steps_and_rollouts_do_not_allocate_after_warm_up() {
    // bf16 (AMX) only where the CPU has it; f32 everywhere.
    let precisions: Vec<MatmulPrecision> = [MatmulPrecision::F32, MatmulPrecision::Bf16]
        .into_iter()
        .filter(|p| p.available())
        .collect();
    // (variant, the trunk NA's kinematic neighbours k: docs/model.md §4.3)
    let cases = [
        (Variant::Interlacer, 0),
        (Variant::Interlacer, 6),
        (Variant::PerformerPct, 0),
        (Variant::Gnn, 0),
    ]
    .into_iter()
    .flat_map(|v| precisions.iter().map(move |&p| (v, p)));
    for ((variant, k), precision) in cases {
        let mut config = ModelConfig::preset(Preset::Small, variant);
        config.dynamics.kinematic_neighbors = k;
        let w = Weights::init(&config, 3, false);
        let f = config.feature_dim;
        let n = 1500;
        let s = table_scene(n, f, 4);
        let mut rt = Dynamics::new(&w, 2000, 2).unwrap();
        rt.set_matmul_precision(precision).unwrap();
        let input = s.step_input();
        let mut x = vec![[0f32; 3]; n];
        let mut fe = vec![0f32; n * f];
        let horizon = 4;
        let skels: Vec<_> = (0..horizon + 2).map(|i| s.skeletons[i % 3]).collect();
        let mut xr = vec![[0f32; 3]; horizon * n];
        let mut fr = vec![0f32; horizon * n * f];
        let given: Vec<Vec<u32>> = {
            rt.step(&input, AnchorChoice::Seeded(1), &mut x, &mut fe)
                .unwrap();
            let u = rt.used_anchors();
            vec![u.prev.to_vec(), u.last.to_vec(), u.trunk.to_vec()]
        };
        rt.rollout(
            &s.x_prev, &s.f_prev, &s.x_last, &s.f_last, &skels, 9, &mut xr, &mut fr,
        )
        .unwrap();

        let before = allocations();
        for i in 0..5 {
            rt.step(&input, AnchorChoice::Seeded(i), &mut x, &mut fe)
                .unwrap();
        }
        let choice = AnchorChoice::Given {
            prev: &given[0],
            last: &given[1],
            trunk: &given[2],
        };
        rt.step(&input, choice, &mut x, &mut fe).unwrap();
        rt.rollout(
            &s.x_prev, &s.f_prev, &s.x_last, &s.f_last, &skels, 10, &mut xr, &mut fr,
        )
        .unwrap();
        // Smaller inputs than the capacity are fine and allocation-free too.
        let m = 700;
        let small = StepInput {
            x_prev: &s.x_prev[..m],
            f_prev: &s.f_prev[..m * f],
            x_last: &s.x_last[..m],
            f_last: &s.f_last[..m * f],
            skeletons: &s.skeletons,
        };
        rt.step(
            &small,
            AnchorChoice::Seeded(5),
            &mut x[..m],
            &mut fe[..m * f],
        )
        .unwrap();
        let after = allocations();
        assert_eq!(
            after - before,
            0,
            "{variant:?} k {k} {precision:?}: allocations in steady state"
        );
    }
}
