//! Timing harness for `hdvpd bench --stage encode|render`: runs a stage on synthetic
//! inputs and reports latency percentiles, allocations per call and GFLOP/s. The
//! binary owns the counting allocator and passes its counter in.

use crate::measure::{percentiles, process_cpu_seconds};
use std::time::Instant;

use serde::Serialize;

use super::encoder::Encoder;
use super::observation::Observation;
use super::synthetic::{render_view, rig_camera, SyntheticView};
use crate::error::{Error, InputError};
use crate::kernels::MatmulPrecision;
use crate::parallel::ThreadPool;
use crate::weights::Weights;

/// One line of the benchmark table (`--json` prints it as an object).
#[derive(Clone, Debug, Serialize)]
pub struct BenchRow {
    /// The stage timed: `encode` or `render`.
    pub stage: &'static str,
    /// Cameras per call.
    pub cameras: usize,
    /// Image height, in pixels.
    pub height: usize,
    /// Image width, in pixels.
    pub width: usize,
    /// Particles per state (encoder output or renderer input).
    pub particles: usize,
    /// Threads of the pool, the caller's included.
    pub threads: usize,
    /// Arithmetic of the stage's matmuls (`f32` or `bf16`).
    pub precision: &'static str,
    /// Timed calls (after one untimed warm-up call).
    pub iterations: usize,
    /// Median wall time per call, in milliseconds.
    pub p50_ms: f64,
    /// 99th-percentile wall time per call, in milliseconds.
    pub p99_ms: f64,
    /// Heap allocations per timed call, from the counter the caller passed in.
    pub allocs_per_call: f64,
    /// CPU time of all threads per call (ms): on a shared machine, cpu_ms / threads
    /// estimates the unloaded latency better than wall time.
    pub cpu_ms_per_call: f64,
    /// FLOPs of one call, as the stage counts them.
    pub flops: u64,
    /// FLOPs / p50 wall time.
    pub gflops: f64,
}

impl BenchRow {
    /// The row as one JSON object.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("bench row serializes")
    }
}

/// Synthetic views of the fixed rig.
pub fn synthetic_views(cameras: usize, height: usize, width: usize) -> Vec<SyntheticView> {
    (0..cameras)
        .map(|c| render_view(&rig_camera(c, height, width)))
        .collect()
}

/// Times `iterations` encodes (after one warm-up) of `cameras` synthetic views.
#[allow(clippy::too_many_arguments)]
pub fn bench_encode(
    pool: &ThreadPool,
    weights: &Weights,
    cameras: usize,
    height: usize,
    width: usize,
    particles: usize,
    iterations: usize,
    precision: MatmulPrecision,
    allocations: &dyn Fn() -> u64,
) -> Result<BenchRow, Error> {
    if iterations == 0 {
        return Err(InputError::TooFew {
            what: "bench iterations",
            count: 0,
            min: 1,
        }
        .into());
    }
    let mut enc = Encoder::try_new(weights, height, width, cameras, particles, pool.threads())?;
    let views = synthetic_views(cameras, height, width);
    let obs: Vec<Observation<'_>> = views.iter().map(|v| v.observation()).collect();
    enc.set_matmul_precision(precision)?;
    let f = enc.feature_dim();
    let mut x = vec![[0f32; 3]; particles];
    let mut feat = vec![0f32; particles * f];
    let stats = enc.encode(pool, &obs, 0, &mut x, &mut feat)?;
    let mut times = Vec::with_capacity(iterations);
    let cpu0 = process_cpu_seconds();
    let a0 = allocations();
    for i in 0..iterations {
        let t = Instant::now();
        enc.encode(pool, &obs, i as u64, &mut x, &mut feat)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let allocs = (allocations() - a0) as f64 / iterations.max(1) as f64;
    let cpu_ms = (process_cpu_seconds() - cpu0) * 1e3 / iterations.max(1) as f64;
    let (p50, p99) = percentiles(&mut times);
    Ok(BenchRow {
        stage: "encode",
        cameras,
        height,
        width,
        particles,
        threads: pool.threads(),
        precision: precision.name(),
        iterations,
        p50_ms: p50,
        p99_ms: p99,
        allocs_per_call: allocs,
        cpu_ms_per_call: cpu_ms,
        flops: stats.flops,
        gflops: stats.flops as f64 / (p50 * 1e6),
    })
}
