//! Timing harness for `hdvpd bench --stage render` (see `encode::bench`).

use std::time::Instant;

use super::renderer::{Renderer, DEFAULT_GRID_CELLS};
use crate::encode::bench::{synthetic_views, BenchRow};
use crate::encode::rig_camera;
use crate::encode::{Encoder, Observation};
use crate::error::InputError;
use crate::measure::{percentiles, process_cpu_seconds};
use crate::parallel::ThreadPool;
use crate::weights::Weights;

/// A realistic particle state: `particles` encoded from two synthetic 480×640 views
/// (≈ 390 k candidate pixels, so 131 072 are drawn without replacement).
pub fn encoded_scene(
    pool: &ThreadPool,
    weights: &Weights,
    particles: usize,
) -> Result<(Vec<[f32; 3]>, Vec<f32>), InputError> {
    let (h, w) = (480, 640);
    let views = synthetic_views(2, h, w);
    let obs: Vec<Observation<'_>> = views.iter().map(|v| v.observation()).collect();
    let mut enc = Encoder::new(weights, h, w, 2, particles, pool.threads());
    let mut x = vec![[0f32; 3]; particles];
    let mut f = vec![0f32; particles * enc.feature_dim()];
    enc.encode(pool, &obs, 7, &mut x, &mut f)?;
    Ok((x, f))
}

/// Times `iterations` renders (after one warm-up) of rig camera 0 at `height × width`
/// from `positions`/`features`, with early ray termination at transmittance
/// `cutoff` (0: off, the default renderer).
#[allow(clippy::too_many_arguments)]
pub fn bench_render(
    pool: &ThreadPool,
    weights: &Weights,
    positions: &[[f32; 3]],
    features: &[f32],
    height: usize,
    width: usize,
    iterations: usize,
    cutoff: f32,
    allocations: &dyn Fn() -> u64,
) -> Result<BenchRow, InputError> {
    if iterations == 0 {
        return Err(InputError::TooFew {
            what: "bench iterations",
            count: 0,
            min: 1,
        });
    }
    let n = positions.len();
    let mut r = Renderer::new(weights, n, pool.threads(), DEFAULT_GRID_CELLS);
    r.set_transmittance_cutoff(cutoff)?;
    let cam = rig_camera(0, height, width);
    let mut rgb = vec![0f32; height * width * 3];
    let mut depth = vec![0f32; height * width];
    let stats = r.render(pool, &cam, positions, features, &mut rgb, &mut depth)?;
    let mut times = Vec::with_capacity(iterations);
    let cpu0 = process_cpu_seconds();
    let a0 = allocations();
    for _ in 0..iterations {
        let t = Instant::now();
        r.render(pool, &cam, positions, features, &mut rgb, &mut depth)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let allocs = (allocations() - a0) as f64 / iterations.max(1) as f64;
    let cpu_ms = (process_cpu_seconds() - cpu0) * 1e3 / iterations.max(1) as f64;
    let (p50, p99) = percentiles(&mut times);
    Ok(BenchRow {
        stage: "render",
        cameras: 1,
        height,
        width,
        particles: n,
        threads: pool.threads(),
        precision: "f32",
        iterations,
        p50_ms: p50,
        p99_ms: p99,
        allocs_per_call: allocs,
        cpu_ms_per_call: cpu_ms,
        flops: stats.flops,
        gflops: stats.flops as f64 / (p50 * 1e6),
    })
}
