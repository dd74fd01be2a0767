//! Zero heap allocations per encode and per render after warm-up (counting global
//! allocator; the pool's worker threads count too).

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::{render_view, rig_camera, Encoder, Observation};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::measure::{allocations, CountingAllocator};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::Renderer;
use hdvpd_runtime::Weights;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn encode_and_render_allocate_nothing_after_warm_up() {
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let weights = Weights::init(&cfg, 3, true);
    let f = cfg.feature_dim;
    let (h, w, n) = (48, 64, 2000);
    let views: Vec<_> = (0..2).map(|c| render_view(&rig_camera(c, h, w))).collect();
    let obs: Vec<Observation<'_>> = views.iter().map(|v| v.observation()).collect();
    let pool = ThreadPool::new(2);
    let mut enc = Encoder::new(&weights, h, w, 2, n, 2);
    let mut x = vec![[0f32; 3]; n];
    let mut feat = vec![0f32; n * f];
    let mut ren = Renderer::new(&weights, n, 2, 1 << 20);
    let cam = rig_camera(1, 24, 32);
    let (mut rgb, mut depth) = (vec![0f32; 24 * 32 * 3], vec![0f32; 24 * 32]);
    // Warm-up (thread start-up, lazy statics).
    enc.encode(&pool, &obs, 0, &mut x, &mut feat).unwrap();
    ren.render(&pool, &cam, &x, &feat, &mut rgb, &mut depth)
        .unwrap();

    let before = allocations();
    for seed in 1..4 {
        enc.encode(&pool, &obs, seed, &mut x, &mut feat).unwrap();
    }
    let after_encode = allocations();
    for _ in 0..3 {
        let s = ren
            .render(&pool, &cam, &x, &feat, &mut rgb, &mut depth)
            .unwrap();
        assert!(s.samples > 0);
    }
    let after_render = allocations();
    if MatmulPrecision::Bf16.available() {
        enc.set_matmul_precision(MatmulPrecision::Bf16).unwrap();
        enc.encode(&pool, &obs, 0, &mut x, &mut feat).unwrap();
        let before_bf16 = allocations();
        for seed in 1..4 {
            enc.encode(&pool, &obs, seed, &mut x, &mut feat).unwrap();
        }
        let after = allocations();
        assert_eq!(after - before_bf16, 0, "allocations in 3 bf16 encodes");
    }
    assert_eq!(after_encode - before, 0, "allocations in 3 encodes");
    assert_eq!(after_render - after_encode, 0, "allocations in 3 renders");
}
