//! `hdvpd bench --stage plan`: the cost of one planner candidate (an H-step rollout
//! from the shared encoded state + the paper's push cost) on synthetic table scenes,
//! and how many candidates fit a control period of 500 ms.

use std::path::Path;

use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::measure::{peak_rss_mb, percentiles};
use hdvpd_runtime::plan::{Planner, Plans, PushCost, Region};
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

use crate::alloc_counter::allocations;
use crate::state::{check_particles, CliResult};

/// Steps per candidate: the planning sets' horizon (10-step episodes, inputs at 0).
pub const HORIZON: usize = 9;
/// The control period the count of candidates is given for.
pub const PERIOD_MS: f64 = 500.0;
pub const DEFAULT_PARTICLES: [usize; 2] = [16384, 65536];

pub fn run(
    weights: &Path,
    particles: &[usize],
    threads: usize,
    candidates: usize,
    json: bool,
    precision: MatmulPrecision,
) -> CliResult {
    let w = Weights::load(weights)?;
    let c = w.config().clone();
    for &n in particles {
        check_particles(n, c.min_particles())?;
    }
    if !json {
        println!(
            "plan candidates: {} variant, {HORIZON} steps each, {threads} threads, {} matmuls, {candidates} timed candidates (after 1 warm-up)",
            c.dynamics.variant.name(),
            precision.name()
        );
        println!(
            "{:>8} {:>10} {:>10} {:>10} {:>7} {:>16} {:>8}",
            "N", "p50 ms", "p99 ms", "step ms", "allocs", "per 500 ms", "RSS MB"
        );
    }
    for &n in particles {
        let s = table_scene(n, c.feature_dim, 7);
        let mut planner = Planner::new(&w, n, candidates + 1, threads)?;
        planner.set_matmul_precision(precision)?;
        planner.set_state(
            &s.x_prev,
            &s.f_prev,
            &s.x_last,
            &s.f_last,
            [s.skeletons[0], s.skeletons[1]],
        )?;
        // Candidates differ by a gripper offset along y, as a push family would.
        let skeletons: Vec<_> = (0..(candidates + 1) * HORIZON)
            .map(|i| {
                let mut sk = s.skeletons[2];
                for p in sk.iter_mut() {
                    p[1] += 0.005 * (i / HORIZON) as f32;
                }
                sk
            })
            .collect();
        let sel = Region::Box {
            min: [0.4, 0.5, 0.0],
            max: [0.5, 0.6, 0.15],
        }
        .select(planner.initial_x())?;
        let mut cost = PushCost::new(sel, [0.0, 1.0, 0.0], 0.05)?;
        // Warm-up: one candidate.
        let warm = Plans::new(&skeletons[..HORIZON], HORIZON)?;
        planner.evaluate(&warm, &mut cost, None)?;
        let timed = Plans::new(&skeletons[HORIZON..], HORIZON)?;
        let a0 = allocations();
        let ev = planner.evaluate(&timed, &mut cost, None)?;
        let allocs = (allocations() - a0) as f64 / candidates as f64;
        let mut ms: Vec<f64> = ev.candidate_seconds.iter().map(|s| s * 1e3).collect();
        let (p50, p99) = percentiles(&mut ms);
        let fit = (PERIOD_MS / p50).floor() as usize;
        let step = p50 / HORIZON as f64;
        if json {
            println!(
                "{{\"stage\": \"plan\", \"variant\": \"{}\", \"precision\": \"{}\", \"particles\": {n}, \"threads\": {threads}, \"horizon\": {HORIZON}, \"candidates\": {candidates}, \"p50_ms\": {p50:.2}, \"p99_ms\": {p99:.2}, \"step_ms\": {step:.2}, \"allocs_per_candidate\": {allocs}, \"candidates_per_500ms\": {fit}, \"steps_per_500ms\": {}, \"peak_rss_mb\": {:.1}}}",
                c.dynamics.variant.name(),
                precision.name(),
                (PERIOD_MS / step).floor(),
                peak_rss_mb()
            );
        } else {
            println!(
                "{n:>8} {p50:>10.1} {p99:>10.1} {step:>10.1} {allocs:>7} {:>16} {:>8.0}",
                format!("{fit} ({:.0} steps)", (PERIOD_MS / step).floor()),
                peak_rss_mb()
            );
        }
    }
    Ok(())
}
