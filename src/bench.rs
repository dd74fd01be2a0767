//! `hdvpd bench`: dynamics step latency on synthetic table-top scenes, with
//! allocations per step, peak RSS, FLOPs and achieved GFLOP/s against the measured
//! matmul peak.

use std::path::Path;
use std::time::Instant;

use hdvpd_runtime::dynamics::flops::step_flops;
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics, STAGES};
use hdvpd_runtime::kernels::peak::matmul_peak_gflops;
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::measure::{peak_rss_mb, percentiles, process_cpu_seconds};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

use crate::alloc_counter::allocations;

/// Most timed steps per measurement.
pub const MAX_STEPS: usize = 1_000_000;

pub fn run(
    weights: &Path,
    particles: &[usize],
    threads: usize,
    steps: usize,
    json: bool,
    precision: MatmulPrecision,
) -> Result<(), Box<dyn std::error::Error>> {
    let w = Weights::load(weights)?;
    let c = w.config().clone();
    if particles.is_empty() {
        return Err("--particles: give at least one particle count".into());
    }
    for &n in particles {
        crate::state::check_particles(n, c.min_particles())?;
    }
    if steps == 0 {
        return Err("--steps 0: need at least one timed step".into());
    }
    let peak = matmul_peak_gflops(&ThreadPool::try_new(threads)?, 0.5);
    let variant = c.dynamics.variant.name();
    if !json {
        println!(
            "variant {variant}, D {}, threads {threads}, matmuls {}, kernels {}, f32 matmul peak {peak:.0} GFLOP/s",
            c.dynamics.width,
            precision.name(),
            kernel_set_name(precision)
        );
        println!(
            "{:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>8} {:>7} {:>6}",
            "N", "p50 ms", "p99 ms", "max ms", "cpu ms", "allocs", "RSS MB", "GFLOP", "% peak"
        );
    }
    for &n in particles {
        let s = table_scene(n, c.feature_dim, 7);
        let mut rt = Dynamics::new(&w, n, threads)?;
        rt.set_matmul_precision(precision)?;
        let input = s.step_input();
        let mut x_next = vec![[0f32; 3]; n];
        let mut f_next = vec![0f32; n * c.feature_dim];
        for i in 0..2 {
            rt.step(&input, AnchorChoice::Seeded(i), &mut x_next, &mut f_next)?;
        }
        let mut times = Vec::with_capacity(steps);
        let mut stage_sum = [0f64; 7];
        let cpu0 = process_cpu_seconds();
        let a0 = allocations();
        for i in 0..steps {
            let t = Instant::now();
            rt.step(
                &input,
                AnchorChoice::Seeded(100 + i as u64),
                &mut x_next,
                &mut f_next,
            )?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            for (acc, s) in stage_sum.iter_mut().zip(rt.stage_seconds()) {
                *acc += s;
            }
        }
        let allocs = (allocations() - a0) as f64 / steps as f64;
        // (reading CPU time allocates: after the allocation count)
        let cpu_ms = (process_cpu_seconds() - cpu0) * 1e3 / steps as f64;
        let (p50, p99) = percentiles(&mut times);
        let max = times[times.len() - 1];
        let flops: u64 = step_flops(&c, n).iter().sum();
        let gflops = flops as f64 / (p50 * 1e-3) / 1e9;
        let stage_ms: Vec<String> = STAGES
            .iter()
            .zip(stage_sum)
            .map(|(name, s)| format!("\"{name}\": {:.2}", s * 1e3 / steps as f64))
            .collect();
        if json {
            println!(
                "{{\"kernel_set\": \"{}\", \"variant\": \"{variant}\", \"precision\": \"{}\", \"particles\": {n}, \"threads\": {threads}, \"p50_ms\": {p50:.2}, \"p99_ms\": {p99:.2}, \"max_ms\": {max:.2}, \"allocs_per_step\": {allocs}, \"peak_rss_mb\": {:.1}, \"flops_per_step\": {flops}, \"gflops\": {gflops:.1}, \"matmul_peak_gflops\": {peak:.1}, \"cpu_ms_per_step\": {cpu_ms:.1}, \"stage_ms\": {{{}}}}}",
                kernel_set_name(precision),
                precision.name(),
                peak_rss_mb(),
                stage_ms.join(", ")
            );
        } else {
            println!(
                "{n:>8} {p50:>8.1} {p99:>8.1} {max:>8.1} {cpu_ms:>8.1} {allocs:>7} {:>8.0} {:>7.1} {:>5.0}%",
                peak_rss_mb(),
                flops as f64 / 1e9,
                100.0 * gflops / peak
            );
            println!(
                "         stages (mean ms): {}",
                stage_ms.join(", ").replace('"', "")
            );
        }
    }
    Ok(())
}

/// The kernel set the runtime's element-wise, neighbour and convolution kernels use
/// now (`avx512`, `avx2`, `portable`; `--kernel-set` caps it), with `-amx` where the
/// matmuls run on AMX tiles (bf16).
pub fn kernel_set_name(precision: MatmulPrecision) -> String {
    let set = hdvpd_runtime::kernels::KernelSet::best().name();
    match precision {
        MatmulPrecision::F32 => set.to_string(),
        MatmulPrecision::Bf16 => format!("{set}-amx"),
    }
}
