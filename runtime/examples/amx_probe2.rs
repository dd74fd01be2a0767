//! AMX: f32 input (converted per call) vs bf16 input, cycles per tdpbf16ps (probe).
use hdvpd_runtime::aligned::AlignedVec;
use hdvpd_runtime::kernels::amx::{self, PackedBf16, Start};
use std::time::Instant;

fn main() {
    for &(rows, k, n) in &[
        (256, 64, 64),
        (256, 64, 128),
        (256, 128, 64),
        (256, 64, 32),
        (4096, 64, 64),
    ] {
        let x: Vec<f32> = (0..rows * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let w: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut out = AlignedVec::<f32>::zeroed(rows * n);
        let p = PackedBf16::pack(&w, k, n);
        let kp = p.padded_k();
        let xb: Vec<u16> = (0..rows * kp)
            .map(|i| amx::to_bf16(x[(i / kp) * k + (i % kp).min(k - 1)]))
            .collect();
        let xb = AlignedVec::from_slice(&xb);
        let reps = 20000usize * 256 / rows;
        let tdps = (rows / 16 * n / 16 * kp / 32 * reps) as f64;
        let ghz = 2.6;
        let t = Instant::now();
        for _ in 0..reps {
            amx::matmul(&x, &p, &mut out, false);
        }
        let a = t.elapsed().as_secs_f64() * ghz * 1e9 / tdps;
        let t = Instant::now();
        for _ in 0..reps {
            amx::matmul_bf16_input(&xb, &p, &mut out, Start::Zero);
        }
        let b = t.elapsed().as_secs_f64() * ghz * 1e9 / tdps;
        let t = Instant::now();
        for _ in 0..reps {
            amx::matmul_bf16_input(&xb, &p, &mut out, Start::Out);
        }
        let c = t.elapsed().as_secs_f64() * ghz * 1e9 / tdps;
        println!(
            "{rows}x{k}x{n}: cycles per tdp: f32 in {a:.1}, bf16 in {b:.1}, bf16 in += {c:.1}"
        );
    }
}
