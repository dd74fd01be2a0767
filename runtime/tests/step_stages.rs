//! The attention variants' step is an explicit list of stages (`dynamics::stages`),
//! decided at construction and rebuilt when a choice that shapes it changes; the gnn
//! variant is not planned. The bits do not depend on the plan's fusions
//! (`stage1_ahead.rs`, where the CPU has the fp16 path).

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::stages::Stage;
use hdvpd_runtime::dynamics::Dynamics;
use hdvpd_runtime::Weights;

fn dynamics(preset: Preset, variant: Variant) -> Dynamics {
    let c = ModelConfig::preset(preset, variant);
    Dynamics::new(&Weights::init(&c, 1, false), 512, 1).unwrap()
}

/// Invariants every plan keeps: sort first, kinematic positions before the step
/// encoders, each block knows whether its key pass ran, the trunk blocks last and
/// reading the trunk NA's output where there is one.
fn check_shape(stages: &[Stage]) {
    assert_eq!(stages[0], Stage::Sort);
    assert_eq!(stages[1], Stage::KinematicPositions);
    let mut keys_of = [None; 2];
    for s in stages {
        match *s {
            Stage::StepEncoder { state, keys } => keys_of[state] = Some(keys),
            Stage::StepBlock {
                state, after_keys, ..
            } => assert_eq!(
                Some(after_keys),
                keys_of[state],
                "block {state} before its encoder"
            ),
            _ => {}
        }
    }
    let trunk_na = stages.iter().find_map(|s| match s {
        Stage::TrunkNa { keys, .. } => Some(*keys),
        _ => None,
    });
    match *stages.last().unwrap() {
        Stage::TrunkBlocks { after_keys, in_alt } => {
            assert_eq!(in_alt, trunk_na.is_some());
            assert_eq!(after_keys, trunk_na == Some(true));
        }
        s => panic!("last stage {s:?}"),
    }
}

#[test]
fn interlacer_step_is_planned_in_order() {
    let rt = dynamics(Preset::Paper, Variant::Interlacer);
    let stages = rt.stages().unwrap();
    check_shape(stages);
    // f32 matmuls: no fp16 rows, so no stage 1 ahead whatever the choice.
    let block = |state| Stage::StepBlock {
        state,
        after_keys: true,
        trunk_rows: false,
        trunk_index: false,
    };
    assert_eq!(
        stages,
        [
            Stage::Sort,
            Stage::KinematicPositions,
            Stage::StepEncoder {
                state: 0,
                keys: true
            },
            block(0),
            Stage::StepEncoder {
                state: 1,
                keys: true
            },
            block(1),
            Stage::Kinematic,
            Stage::TrunkNa {
                keys: true,
                rows_ahead: false
            },
            Stage::TrunkBlocks {
                after_keys: true,
                in_alt: true
            },
        ]
    );
}

#[test]
fn every_attention_variant_has_a_plan_and_gnn_none() {
    for preset in [Preset::Paper, Preset::Small] {
        for variant in [Variant::Interlacer, Variant::PerformerPct] {
            let mut rt = dynamics(preset, variant);
            check_shape(rt.stages().unwrap());
            rt.set_trunk_stage1_ahead(false);
            let stages = rt.stages().unwrap();
            check_shape(stages);
            assert!(stages.iter().all(|s| !matches!(
                s,
                Stage::StepBlock {
                    trunk_rows: true,
                    ..
                } | Stage::TrunkNa {
                    rows_ahead: true,
                    ..
                }
            )));
        }
        assert!(dynamics(preset, Variant::Gnn).stages().is_none());
    }
}

/// With bf16 matmuls on an AVX512-FP16 CPU the trunk's stage 1 moves into the step
/// blocks (state 1's also builds the trunk index), and turning the choice off moves it
/// back.
#[test]
#[cfg_attr(
    not(all(hdvpd_host_amx_bf16, hdvpd_host_avx512fp16)),
    ignore = "needs AMX-BF16 and AVX512-FP16 (this CPU lacks them)"
)]
fn bf16_with_fp16_rows_plans_stage1_ahead() {
    use hdvpd_runtime::kernels::MatmulPrecision;
    let mut rt = dynamics(Preset::Paper, Variant::Interlacer);
    rt.set_matmul_precision(MatmulPrecision::Bf16).unwrap();
    let ahead = |rt: &Dynamics| {
        rt.stages().unwrap().iter().any(|s| {
            matches!(
                s,
                Stage::StepBlock {
                    state: 1,
                    trunk_rows: true,
                    trunk_index: true,
                    ..
                }
            )
        })
    };
    assert!(ahead(&rt));
    rt.set_trunk_stage1_ahead(false);
    assert!(!ahead(&rt));
}
