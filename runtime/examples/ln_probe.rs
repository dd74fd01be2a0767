use hdvpd_runtime::kernels::layer_norm_rows;
use std::time::Instant;
fn main() {
    let d = 64;
    for rows_total in [256usize, 262144] {
        let x: Vec<f32> = (0..rows_total * d)
            .map(|i| ((i * 7919) % 1000) as f32 * 0.01)
            .collect();
        let mut out = vec![0f32; 256 * d];
        let g = vec![1.0f32; d];
        let b = vec![0.0f32; d];
        let reps = 4096 * 256 / rows_total.max(256) * (rows_total / 256).max(1);
        let t = Instant::now();
        let mut acc = 0.0;
        for r in 0..reps {
            let tile = (r % (rows_total / 256)) * 256 * d;
            layer_norm_rows(&x[tile..tile + 256 * d], &mut out, &g, &b);
            acc += out[5];
        }
        let ns = t.elapsed().as_secs_f64() * 1e9 / (reps * 256) as f64;
        println!(
            "{rows_total} rows: {ns:.1} ns per row ({:.0} cycles at 2.6 GHz) {acc}",
            ns * 2.6
        );
    }
}
