//! Criterion benchmarks of the encoder and the renderer (paper-scale config, random
//! weights, synthetic table-top views): `cargo bench --bench vision`.
//! The same measurements with allocation counts: `hdvpd bench --stage encode|render`.

use criterion::{criterion_group, criterion_main, Criterion};

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::bench::synthetic_views;
use hdvpd_runtime::encode::{rig_camera, Encoder, Observation};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::bench::encoded_scene;
use hdvpd_runtime::render::{Renderer, DEFAULT_GRID_CELLS};
use hdvpd_runtime::Weights;

const THREADS: usize = 2;

fn weights() -> Weights {
    Weights::init(
        &ModelConfig::preset(Preset::Paper, Variant::Interlacer),
        1,
        true,
    )
}

fn encode(c: &mut Criterion) {
    let w = weights();
    let pool = ThreadPool::new(THREADS);
    let mut g = c.benchmark_group("encode");
    g.sample_size(10);
    for (h, wd) in [(240, 320), (480, 640)] {
        let views = synthetic_views(2, h, wd);
        let obs: Vec<Observation<'_>> = views.iter().map(|v| v.observation()).collect();
        let n = 65536;
        let mut enc = Encoder::new(&w, h, wd, 2, n, THREADS);
        let mut x = vec![[0f32; 3]; n];
        let mut f = vec![0f32; n * enc.feature_dim()];
        g.bench_function(format!("2cams_{h}x{wd}_n{n}"), |b| {
            b.iter(|| enc.encode(&pool, &obs, 0, &mut x, &mut f).unwrap())
        });
    }
    g.finish();
}

fn render(c: &mut Criterion) {
    let w = weights();
    let pool = ThreadPool::new(THREADS);
    let n = 131072;
    let (x, f) = encoded_scene(&pool, &w, n).unwrap();
    let mut r = Renderer::new(&w, n, THREADS, DEFAULT_GRID_CELLS);
    let mut g = c.benchmark_group("render");
    g.sample_size(10);
    // 480×640 takes tens of seconds per render: measured by `hdvpd bench --stage render`.
    let (h, wd) = (120, 160);
    let cam = rig_camera(0, h, wd);
    let mut rgb = vec![0f32; h * wd * 3];
    let mut depth = vec![0f32; h * wd];
    g.bench_function(format!("{h}x{wd}_n{n}"), |b| {
        b.iter(|| r.render(&pool, &cam, &x, &f, &mut rgb, &mut depth).unwrap())
    });
    g.finish();
}

criterion_group!(benches, encode, render);
criterion_main!(benches);
