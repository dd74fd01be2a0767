//! `Pipeline` = encoder + dynamics + renderer over one pool: the same bits as the
//! stages called by hand, 0 allocations per call after warm-up, typed errors for calls
//! out of order.

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics, StepInput};
use hdvpd_runtime::encode::{render_view, rig_camera, Encoder, Observation};
use hdvpd_runtime::measure::{allocations, CountingAllocator};
use hdvpd_runtime::render::{Renderer, DEFAULT_GRID_CELLS};
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::{Pipeline, PipelineOptions, Weights};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

const H: usize = 48;
const W: usize = 64;
const N: usize = 1500;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn pipeline_matches_the_stages_allocates_nothing_and_checks_call_order() {
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let weights = Weights::init(&cfg, 5, true);
    let f = cfg.feature_dim;
    let views: Vec<_> = (0..2).map(|c| render_view(&rig_camera(c, H, W))).collect();
    let obs: Vec<Observation<'_>> = views.iter().map(|v| v.observation()).collect();
    let sk = table_scene(16, f, 1).skeletons;
    let cam = rig_camera(0, 24, 32);

    let mut p = Pipeline::new(&weights, &PipelineOptions::new(N, H, W, 2)).unwrap();
    let (mut rgb, mut depth) = (vec![0f32; 24 * 32 * 3], vec![0f32; 24 * 32]);
    assert!(
        p.render(&cam, &mut rgb, &mut depth).is_err(),
        "nothing observed"
    );
    p.observe(&obs, &sk[0], 10).unwrap();
    assert!(p.predict(&sk[2], 3).is_err(), "one state only");
    p.observe(&obs, &sk[1], 11).unwrap();
    p.predict(&sk[2], 3).unwrap();
    p.render(&cam, &mut rgb, &mut depth).unwrap();

    // The same calls by hand.
    let mut rt = Dynamics::new(&weights, N, 2).unwrap();
    let mut enc = Encoder::new(&weights, H, W, 2, N, 2);
    let mut ren = Renderer::new(&weights, N, 2, DEFAULT_GRID_CELLS);
    let (mut xp, mut fp) = (vec![[0f32; 3]; N], vec![0f32; N * f]);
    let (mut xl, mut fl) = (vec![[0f32; 3]; N], vec![0f32; N * f]);
    let (mut xn, mut fn_) = (vec![[0f32; 3]; N], vec![0f32; N * f]);
    enc.encode(rt.pool(), &obs, 10, &mut xp, &mut fp).unwrap();
    enc.encode(rt.pool(), &obs, 11, &mut xl, &mut fl).unwrap();
    let input = StepInput {
        x_prev: &xp,
        f_prev: &fp,
        x_last: &xl,
        f_last: &fl,
        skeletons: &sk,
    };
    rt.step(&input, AnchorChoice::Seeded(3), &mut xn, &mut fn_)
        .unwrap();
    let (mut rgb2, mut depth2) = (vec![0f32; 24 * 32 * 3], vec![0f32; 24 * 32]);
    ren.render(rt.pool(), &cam, &xn, &fn_, &mut rgb2, &mut depth2)
        .unwrap();
    let (x, feats) = p.latest();
    assert_eq!(bits(x.as_flattened()), bits(xn.as_flattened()));
    assert_eq!(bits(feats), bits(&fn_));
    assert_eq!(bits(&rgb), bits(&rgb2));
    assert_eq!(bits(&depth), bits(&depth2));
    let (xo, _) = p.observed().unwrap();
    assert_eq!(bits(xo.as_flattened()), bits(xl.as_flattened()));
    // A second plan from the same observations gives the same first step.
    p.clear_prediction();
    p.predict(&sk[2], 3).unwrap();
    assert_eq!(bits(p.latest().0.as_flattened()), bits(xn.as_flattened()));

    // Steady state: observe, predict (a rollout of two), render.
    let before = allocations();
    for i in 0..3 {
        p.observe(&obs, &sk[1], 20 + i).unwrap();
        p.predict(&sk[2], 30 + i).unwrap();
        p.predict(&sk[2], 40 + i).unwrap();
        p.render(&cam, &mut rgb, &mut depth).unwrap();
    }
    assert_eq!(
        allocations() - before,
        0,
        "allocations in 3 control periods"
    );

    let mut bad = sk[2];
    bad[4][1] = f32::NAN;
    assert!(p.predict(&bad, 1).is_err());
    assert!(p.observe(&obs, &bad, 1).is_err());
    p.reset();
    assert!(p.predict(&sk[2], 3).is_err(), "reset forgets the states");
}
