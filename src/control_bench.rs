//! `hdvpd bench --stage control`: the robot's control step as one measured unit —
//! encode the two new camera images (2 × 240×320) into the latest particle state,
//! then one dynamics step from the previous and latest states (65536 particles).
//! The budget of issue 4 is 500 ms for the pair on 2 threads.

use std::path::Path;
use std::time::Instant;

use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::encode::bench::synthetic_views;
use hdvpd_runtime::encode::{Encoder, Observation};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::measure::{percentiles, process_cpu_seconds};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

use crate::alloc_counter::allocations;
use crate::state::{CliResult, State};

const HEIGHT: usize = 240;
const WIDTH: usize = 320;
const PARTICLES: usize = 65536;

pub fn run(
    weights: &Path,
    threads: usize,
    iterations: usize,
    json: bool,
    precision: MatmulPrecision,
) -> CliResult {
    let w = Weights::load(weights)?;
    let f = w.config().feature_dim;
    let pool = ThreadPool::try_new(threads)?;
    let views = synthetic_views(2, HEIGHT, WIDTH);
    let obs: Vec<Observation<'_>> = views.iter().map(|v| v.observation()).collect();
    let mut enc = Encoder::new(&w, HEIGHT, WIDTH, 2, PARTICLES, pool.threads());
    enc.set_matmul_precision(precision)?;
    let mut rt = Dynamics::new(&w, PARTICLES, threads)?;
    rt.set_matmul_precision(precision)?;
    // Skeletons from the synthetic scene; the previous state starts as an encode.
    let scene = table_scene(16, f, 1);
    let mut prev = State::zeros(PARTICLES, f);
    let mut last = State::zeros(PARTICLES, f);
    let mut next = State::zeros(PARTICLES, f);
    enc.encode(&pool, &obs, 0, &mut prev.x, &mut prev.f)?;
    let mut control_step =
        |i: u64, prev: &State, last: &mut State, next: &mut State| -> CliResult<(f64, f64)> {
            let t0 = Instant::now();
            enc.encode(&pool, &obs, i, &mut last.x, &mut last.f)?;
            let t1 = Instant::now();
            let input = State::step_input(prev, last, &scene.skeletons);
            rt.step(&input, AnchorChoice::Seeded(i), &mut next.x, &mut next.f)?;
            Ok((
                (t1 - t0).as_secs_f64() * 1e3,
                t1.elapsed().as_secs_f64() * 1e3,
            ))
        };
    for i in 1..3 {
        control_step(i, &prev, &mut last, &mut next)?;
    }
    let mut total: Vec<f64> = Vec::with_capacity(iterations);
    let mut enc_ms: Vec<f64> = Vec::with_capacity(iterations);
    let mut dyn_ms: Vec<f64> = Vec::with_capacity(iterations);
    let cpu0 = process_cpu_seconds();
    let a0 = allocations();
    for i in 0..iterations as u64 {
        let (e, d) = control_step(10 + i, &prev, &mut last, &mut next)?;
        std::mem::swap(&mut prev, &mut last);
        total.push(e + d);
        enc_ms.push(e);
        dyn_ms.push(d);
    }
    let allocs = (allocations() - a0) as f64 / iterations.max(1) as f64;
    let cpu_ms = (process_cpu_seconds() - cpu0) * 1e3 / iterations.max(1) as f64;
    let (p50, p99) = percentiles(&mut total);
    let (e50, e99) = percentiles(&mut enc_ms);
    let (d50, d99) = percentiles(&mut dyn_ms);
    if json {
        println!(
            "{{\"stage\": \"control\", \"cameras\": 2, \"height\": {HEIGHT}, \"width\": {WIDTH}, \"particles\": {PARTICLES}, \"threads\": {threads}, \"precision\": \"{}\", \"iterations\": {iterations}, \"p50_ms\": {p50:.2}, \"p99_ms\": {p99:.2}, \"encode_p50_ms\": {e50:.2}, \"encode_p99_ms\": {e99:.2}, \"dynamics_p50_ms\": {d50:.2}, \"dynamics_p99_ms\": {d99:.2}, \"allocs_per_call\": {allocs}, \"cpu_ms_per_call\": {cpu_ms:.1}, \"budget_ms\": 500}}",
            precision.name()
        );
    } else {
        println!(
            "control step (encode 2×{HEIGHT}×{WIDTH} + dynamics {PARTICLES}, {threads} threads, {} matmuls): \
             p50 {p50:.1} ms, p99 {p99:.1} ms (encode {e50:.1}/{e99:.1}, dynamics {d50:.1}/{d99:.1}), \
             {allocs} allocations, {cpu_ms:.0} ms CPU; budget 500 ms",
            precision.name()
        );
    }
    Ok(())
}
