//! Measured f32 matmul peak on this machine: the yardstick for achieved GFLOP/s.

use faer::Accum;

use super::linear::gemm;
use crate::parallel::{for_each_chunk, ThreadPool};

/// GFLOP/s of `[4096 × 64]·[64 × 64]` tiles (the dynamics' dominant shape), run on
/// every thread of `pool` for about `seconds`.
pub fn matmul_peak_gflops(pool: &ThreadPool, seconds: f64) -> f64 {
    const ROWS: usize = 4096;
    const K: usize = 64;
    let threads = pool.threads();
    let x: Vec<f32> = (0..ROWS * K).map(|i| (i % 7) as f32 * 0.1).collect();
    let w: Vec<f32> = (0..K * K).map(|i| (i % 5) as f32 * 0.1).collect();
    let wm = faer::MatRef::from_row_major_slice(&w, K, K);
    let mut outs: Vec<Vec<f32>> = (0..threads).map(|_| vec![0f32; ROWS * K]).collect();
    let flops_per_call = 2.0 * (ROWS * K * K) as f64;
    let mut reps = 4usize;
    loop {
        let t = std::time::Instant::now();
        // One task per thread, each with its own output buffer.
        for_each_chunk(pool, &mut outs, 1, &|_, out, _| {
            for _ in 0..reps {
                gemm(&x, K, wm, &mut out[0], Accum::Replace);
            }
        });
        let dt = t.elapsed().as_secs_f64();
        if dt > seconds || reps > 1 << 20 {
            return flops_per_call * (reps * threads) as f64 / dt / 1e9;
        }
        reps *= 2;
    }
}
