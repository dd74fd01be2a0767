//! AMX bf16 vs faer f32 on the dynamics' matmul shapes, one thread (probe).
//! x86-64 with AMX only; elsewhere it says so and exits.

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("amx_probe: x86-64 only (AMX)");
}

#[cfg(target_arch = "x86_64")]
fn main() {
    use hdvpd_runtime::kernels::amx::{self, PackedBf16};
    use hdvpd_runtime::kernels::linear::gemm;
    use std::time::Instant;

    if !amx::available() {
        println!("amx_probe: needs AMX-BF16 (this CPU or OS lacks it)");
        return;
    }
    for &(rows, k, n) in &[
        (16, 32, 32),
        (16, 64, 64),
        (16, 256, 256),
        (256, 64, 128),
        (256, 128, 64),
        (256, 64, 32),
        (256, 16, 64),
        (64, 74, 64),
        (256, 64, 64),
    ] {
        let x: Vec<f32> = (0..rows * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let w: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut out = vec![0f32; rows * n];
        let wm = faer::MatRef::from_row_major_slice(&w, k, n);
        let p = PackedBf16::pack(&w, k, n);
        let reps = 20000;
        let flop = 2.0 * (rows * k * n) as f64 * reps as f64;
        let t = Instant::now();
        for _ in 0..reps {
            gemm(&x, k, wm, &mut out, faer::Accum::Replace);
        }
        let f = flop / t.elapsed().as_secs_f64() / 1e9;
        let t = Instant::now();
        for _ in 0..reps {
            amx::matmul(&x, &p, &mut out, false);
        }
        let a = flop / t.elapsed().as_secs_f64() / 1e9;
        let t = Instant::now();
        for _ in 0..reps {
            amx::matmul(&x, &p, &mut out, true);
        }
        let a2 = flop / t.elapsed().as_secs_f64() / 1e9;
        println!("{rows}x{k}x{n}: faer {f:.0} GFLOP/s, amx {a:.0}, amx += {a2:.0}");
    }
}
