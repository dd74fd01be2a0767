//! `hdvpd bench --stage control`: the robot's control step as one measured unit —
//! encode the two new camera images (2 × 240×320) into the latest particle state,
//! then one dynamics step from the previous and latest states (65536 particles by
//! default; `--particles` lists others). The budget is 500 ms for the pair on 2
//! threads.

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
use crate::state::{check_particles, CliResult, State};

const HEIGHT: usize = 240;
const WIDTH: usize = 320;
/// The particle count when `--particles` is not given.
pub const DEFAULT_PARTICLES: usize = 65536;

pub fn run(
    weights: &Path,
    particles: &[usize],
    threads: usize,
    iterations: usize,
    json: bool,
    precision: MatmulPrecision,
) -> CliResult {
    let w = Weights::load(weights)?;
    if particles.is_empty() {
        return Err("--particles: give at least one particle count".into());
    }
    for &n in particles {
        check_particles(n, w.config().min_particles())?;
    }
    for &n in particles {
        run_one(&w, n, threads, iterations, json, precision)?;
    }
    Ok(())
}

fn run_one(
    w: &Weights,
    particles: usize,
    threads: usize,
    iterations: usize,
    json: bool,
    precision: MatmulPrecision,
) -> CliResult {
    let f = w.config().feature_dim;
    let pool = ThreadPool::try_new(threads)?;
    let views = synthetic_views(2, HEIGHT, WIDTH);
    let obs: Vec<Observation<'_>> = views.iter().map(|v| v.observation()).collect();
    let mut enc = Encoder::new(w, HEIGHT, WIDTH, 2, particles, pool.threads());
    enc.set_matmul_precision(precision)?;
    let mut rt = Dynamics::new(w, particles, threads)?;
    rt.set_matmul_precision(precision)?;
    // Skeletons from the synthetic scene; the previous state starts as an encode.
    let scene = table_scene(16, f, 1);
    let mut prev = State::zeros(particles, f);
    let mut last = State::zeros(particles, f);
    let mut next = State::zeros(particles, f);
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
            "{{\"stage\": \"control\", \"kernel_set\": \"{}\", \"cameras\": 2, \"height\": {HEIGHT}, \"width\": {WIDTH}, \"particles\": {particles}, \"threads\": {threads}, \"precision\": \"{}\", \"iterations\": {iterations}, \"p50_ms\": {p50:.2}, \"p99_ms\": {p99:.2}, \"encode_p50_ms\": {e50:.2}, \"encode_p99_ms\": {e99:.2}, \"dynamics_p50_ms\": {d50:.2}, \"dynamics_p99_ms\": {d99:.2}, \"allocs_per_call\": {allocs}, \"cpu_ms_per_call\": {cpu_ms:.1}, \"budget_ms\": 500}}",
            crate::bench::kernel_set_name(precision),
            precision.name()
        );
    } else {
        println!(
            "control step (encode 2×{HEIGHT}×{WIDTH} + dynamics {particles}, {threads} threads, {} matmuls, kernels {}): \
             p50 {p50:.1} ms, p99 {p99:.1} ms (encode {e50:.1}/{e99:.1}, dynamics {d50:.1}/{d99:.1}), \
             {allocs} allocations, {cpu_ms:.0} ms CPU; budget 500 ms",
            precision.name(),
            crate::bench::kernel_set_name(precision)
        );
    }
    Ok(())
}
