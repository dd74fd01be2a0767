//! Memory bandwidth of this machine for the three access kinds the dynamics step
//! makes over its token buffers: streaming reads, normal stores (each line read in
//! first: write-allocate) and non-temporal stores, on 1 and 2 threads. Why: on a
//! host with little bandwidth per core the passes over 67 MB token buffers are
//! bound by it, and which stores to use follows from these figures (docs/perf.md).
//! Args: `[MiB=256]`. x86-64 with AVX-512 only; elsewhere it says so and exits.

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("mem_bandwidth: x86-64 only (AVX-512)");
}

#[cfg(target_arch = "x86_64")]
fn main() {
    x86::main()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;
    use std::time::Instant;

    use hdvpd_runtime::aligned::AlignedVec;

    #[derive(Clone, Copy, PartialEq)]
    enum Kind {
        Read,
        Write,
        Stream,
    }

    #[target_feature(enable = "avx512f")]
    fn pass(buf: &mut [f32], kind: Kind) -> f32 {
        let p = buf.as_mut_ptr();
        let mut acc = _mm512_setzero_ps();
        let one = _mm512_set1_ps(1.0);
        // SAFETY: every access is a whole 16-value vector inside `buf` (its length is a
        // multiple of 16; it starts on a line).
        unsafe {
            for i in (0..buf.len()).step_by(16) {
                match kind {
                    Kind::Read => acc = _mm512_add_ps(acc, _mm512_load_ps(p.add(i))),
                    Kind::Write => _mm512_store_ps(p.add(i), one),
                    Kind::Stream => _mm512_stream_ps(p.add(i), one),
                }
            }
            _mm_sfence();
        }
        _mm512_reduce_add_ps(acc)
    }

    pub fn main() {
        if !hdvpd_runtime::kernels::avx512_available() {
            eprintln!("needs AVX-512");
            return;
        }
        let mib: usize = std::env::args().nth(1).map_or(256, |s| s.parse().unwrap());
        let len = mib << 18; // f32 values
        let mut buf = AlignedVec::<f32>::zeroed(len);
        buf.iter_mut().for_each(|v| *v = 0.5);
        for threads in [1usize, 2] {
            for (kind, name) in [
                (Kind::Read, "read"),
                (Kind::Write, "write"),
                (Kind::Stream, "non-temporal write"),
            ] {
                let mut best = f64::INFINITY;
                for _ in 0..3 {
                    let chunk = len / threads / 16 * 16;
                    let t = Instant::now();
                    std::thread::scope(|s| {
                        for part in buf.chunks_mut(chunk).take(threads) {
                            // SAFETY: the CPU has AVX-512 F (checked above).
                            s.spawn(move || std::hint::black_box(unsafe { pass(part, kind) }));
                        }
                    });
                    best = best.min(t.elapsed().as_secs_f64());
                }
                let gb = (len / threads * threads * 4) as f64 / 1e9;
                println!("{threads} thread(s) {name}: {:.1} GB/s", gb / best);
            }
        }
    }
}
