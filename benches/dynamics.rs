//! Criterion benches of one dynamics step per variant (paper preset, random weights,
//! synthetic table-top scenes). The CLI `hdvpd bench` covers the large N sweep.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::neighbors::KnnGrid;
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

fn step(c: &mut Criterion) {
    let mut g = c.benchmark_group("dynamics_step");
    g.sample_size(10);
    for variant in [Variant::Interlacer, Variant::PerformerPct, Variant::Gnn] {
        let config = ModelConfig::preset(Preset::Paper, variant);
        let w = Weights::init(&config, 0, true);
        for n in [4096usize, 16384] {
            let s = table_scene(n, config.feature_dim, 1);
            let mut rt = Dynamics::new(&w, n, 2).unwrap();
            let input = s.step_input();
            let mut x = vec![[0f32; 3]; n];
            let mut f = vec![0f32; n * config.feature_dim];
            g.bench_with_input(BenchmarkId::new(variant.name(), n), &n, |b, _| {
                b.iter(|| {
                    rt.step(&input, AnchorChoice::Seeded(1), &mut x, &mut f)
                        .unwrap()
                })
            });
        }
    }
    g.finish();
}

fn knn(c: &mut Criterion) {
    let n = 131_072;
    let s = table_scene(n, 1, 2);
    let mut grid = KnnGrid::with_capacity(n);
    c.bench_function("grid_build_131072", |b| {
        b.iter(|| grid.build(&s.x_last).unwrap())
    });
    grid.build(&s.x_last).unwrap();
    let (mut idx, mut d2) = ([0u32; 16], [0f32; 16]);
    c.bench_function("knn16_8192_queries_of_131072", |b| {
        b.iter(|| {
            for q in s.x_last.iter().step_by(16) {
                grid.knn(*q, 16, &mut idx, &mut d2);
            }
        })
    });
}

criterion_group!(benches, step, knn);
criterion_main!(benches);
