//! LayerNorm cycles per 64-wide row, one thread: rows resident in L1/L2 (one
//! 256-row tile reused) and rows streamed from memory (a 262144-row buffer, as the
//! Performer's first touch of a token tile). `cargo run --release -p hdvpd-runtime
//! --example ln_probe`
use hdvpd_runtime::kernels::layer_norm_rows;
use std::time::Instant;

fn main() {
    let (d, tile) = (64, 256);
    let (gamma, beta) = (vec![1.0f32; d], vec![0.0f32; d]);
    let mut out = vec![0f32; tile * d];
    for total in [tile, 262144] {
        let x: Vec<f32> = (0..total * d)
            .map(|i| ((i * 7919) % 1000) as f32 * 0.01)
            .collect();
        let tiles = total / tile;
        let calls = 4096;
        let mut check = 0.0;
        let t = Instant::now();
        for c in 0..calls {
            let r0 = (c % tiles) * tile * d;
            layer_norm_rows(&x[r0..r0 + tile * d], &mut out, &gamma, &beta);
            check += out[5];
        }
        let ns = t.elapsed().as_secs_f64() * 1e9 / (calls * tile) as f64;
        println!(
            "{total} rows: {ns:.1} ns per row (≈ {:.0} cycles at 2.6 GHz; check {check})",
            ns * 2.6
        );
    }
}
