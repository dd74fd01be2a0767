//! AMX tile schedules on bf16 inputs (probe): cycles per tdpbf16ps, and the
//! throughput of tile loads and stores on aligned and misaligned rows
//! (`OFF=8` puts the micro-test's buffers 16 bytes off a cache line).
//!
//! x86-64 only (AMX); on other architectures it says so and exits.

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("amx_sched: x86-64 only (AMX)");
}

#[cfg(target_arch = "x86_64")]
fn main() {
    x86::main()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use hdvpd_runtime::aligned::AlignedVec;
    use hdvpd_runtime::kernels::amx;
    use std::arch::asm;
    use std::time::Instant;

    #[repr(C, align(64))]
    struct Cfg([u8; 64]);

    /// Loads the 8-tile configuration (16 rows × 64 bytes each) on this thread.
    ///
    /// # Safety
    /// The CPU runs AMX and the OS granted this process the tile state
    /// (`amx::available()` returned true).
    unsafe fn config() {
        let mut c = [0u8; 64];
        c[0] = 1;
        for t in 0..8 {
            c[16 + 2 * t] = 64;
            c[48 + t] = 16;
        }
        let c = Cfg(c);
        asm!("ldtilecfg [{0}]", in(reg) c.0.as_ptr(), options(nostack));
    }

    /// B tiles: tile(ct, ks) at (ct*ksteps + ks)*512 u16.
    struct W {
        data: AlignedVec<u16>,
        ksteps: usize,
        n: usize,
    }
    impl W {
        /// The address of B tile (ct, ks); the tile loads check nothing, so the
        /// schedules keep (ct, ks) inside the n / 16 × ksteps tiles.
        fn tile(&self, ct: usize, ks: usize) -> *const u16 {
            self.data
                .as_ptr()
                .wrapping_add((ct * self.ksteps + ks) * 512)
        }
    }

    macro_rules! ld { ($t:literal, $p:expr, $s:expr) => { asm!(concat!("tileloadd tmm", $t, ", [{p} + {s}*1]"), p = in(reg) $p, s = in(reg) $s, options(nostack, readonly)) } }
    macro_rules! st { ($t:literal, $p:expr, $s:expr) => { asm!(concat!("tilestored [{p} + {s}*1], tmm", $t), p = in(reg) $p, s = in(reg) $s, options(nostack)) } }
    macro_rules! dp {
        ($c:literal, $a:literal, $b:literal) => {
            asm!(
                concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b),
                options(nostack, nomem)
            )
        };
    }
    macro_rules! zero {
        ($c:literal) => {
            asm!(concat!("tilezero tmm", $c), options(nostack, nomem))
        };
    }

    // The schedules below compute `out (rows × n) = a (rows × kp, bf16) · W`.
    // Safety (each): `config` ran on this thread; `a` holds rows × kp values, `out`
    // rows × n; `rows` is a multiple of 32 (16 for v4), n of 32 (64 for v4), kp of 32 and
    // `w` holds n / 16 × kp / 32 tiles.

    // current: 32x32 blocks
    unsafe fn v1(a: &[u16], kp: usize, w: &W, out: &mut [f32], rows: usize) {
        let n = w.n;
        let (sa, sc) = (kp * 2, n * 4);
        for r0 in (0..rows).step_by(32) {
            for c0 in (0..n).step_by(32) {
                zero!(0);
                zero!(1);
                zero!(2);
                zero!(3);
                for ks in 0..w.ksteps {
                    let a0 = a.as_ptr().add(r0 * kp + ks * 32);
                    ld!(4, a0, sa);
                    ld!(5, a0.add(16 * kp), sa);
                    ld!(6, w.tile(c0 / 16, ks), 64usize);
                    ld!(7, w.tile(c0 / 16 + 1, ks), 64usize);
                    dp!(0, 4, 6);
                    dp!(1, 4, 7);
                    dp!(2, 5, 6);
                    dp!(3, 5, 7);
                }
                let c = out.as_mut_ptr().add(r0 * n + c0);
                st!(0, c, sc);
                st!(1, c.add(16), sc);
                st!(2, c.add(16 * n), sc);
                st!(3, c.add(16 * n + 16), sc);
            }
        }
    }

    // 32x16 blocks, alternate register sets per k step
    unsafe fn v2(a: &[u16], kp: usize, w: &W, out: &mut [f32], rows: usize) {
        let n = w.n;
        let (sa, sc) = (kp * 2, n * 4);
        for r0 in (0..rows).step_by(32) {
            for ct in 0..n / 16 {
                zero!(0);
                zero!(1);
                for ks in 0..w.ksteps {
                    let a0 = a.as_ptr().add(r0 * kp + ks * 32);
                    if ks % 2 == 0 {
                        ld!(2, a0, sa);
                        ld!(3, a0.add(16 * kp), sa);
                        ld!(4, w.tile(ct, ks), 64usize);
                        dp!(0, 2, 4);
                        dp!(1, 3, 4);
                    } else {
                        ld!(5, a0, sa);
                        ld!(6, a0.add(16 * kp), sa);
                        ld!(7, w.tile(ct, ks), 64usize);
                        dp!(0, 5, 7);
                        dp!(1, 6, 7);
                    }
                }
                let c = out.as_mut_ptr().add(r0 * n + ct * 16);
                st!(0, c, sc);
                st!(1, c.add(16 * n), sc);
            }
        }
    }

    // 16 rows x 64 cols: C 0-3, A 4/5 alternating per ks, B 6/7 alternating
    unsafe fn v4(a: &[u16], kp: usize, w: &W, out: &mut [f32], rows: usize) {
        let n = w.n;
        let (sa, sc) = (kp * 2, n * 4);
        for r0 in (0..rows).step_by(16) {
            for c0 in (0..n).step_by(64) {
                let ct = c0 / 16;
                zero!(0);
                zero!(1);
                zero!(2);
                zero!(3);
                for ks in 0..w.ksteps {
                    let a0 = a.as_ptr().add(r0 * kp + ks * 32);
                    if ks % 2 == 0 {
                        ld!(4, a0, sa);
                        ld!(6, w.tile(ct, ks), 64usize);
                        dp!(0, 4, 6);
                        ld!(7, w.tile(ct + 1, ks), 64usize);
                        dp!(1, 4, 7);
                        ld!(6, w.tile(ct + 2, ks), 64usize);
                        dp!(2, 4, 6);
                        ld!(7, w.tile(ct + 3, ks), 64usize);
                        dp!(3, 4, 7);
                    } else {
                        ld!(5, a0, sa);
                        ld!(6, w.tile(ct, ks), 64usize);
                        dp!(0, 5, 6);
                        ld!(7, w.tile(ct + 1, ks), 64usize);
                        dp!(1, 5, 7);
                        ld!(6, w.tile(ct + 2, ks), 64usize);
                        dp!(2, 5, 6);
                        ld!(7, w.tile(ct + 3, ks), 64usize);
                        dp!(3, 5, 7);
                    }
                }
                let c = out.as_mut_ptr().add(r0 * n + c0);
                st!(0, c, sc);
                st!(1, c.add(16), sc);
                st!(2, c.add(32), sc);
                st!(3, c.add(48), sc);
            }
        }
    }

    // 32x32 blocks computed as two 16x32 halves with their own A tile (C0, C1 + A4;
    // C2, C3 + A5), so the first half's results are ready while the second computes.
    unsafe fn v5(a: &[u16], kp: usize, w: &W, out: &mut [f32], rows: usize) {
        let n = w.n;
        let (sa, sc) = (kp * 2, n * 4);
        for r0 in (0..rows).step_by(32) {
            for c0 in (0..n).step_by(32) {
                let ct = c0 / 16;
                zero!(0);
                zero!(1);
                for ks in 0..w.ksteps {
                    let a0 = a.as_ptr().add(r0 * kp + ks * 32);
                    ld!(4, a0, sa);
                    ld!(6, w.tile(ct, ks), 64usize);
                    ld!(7, w.tile(ct + 1, ks), 64usize);
                    dp!(0, 4, 6);
                    dp!(1, 4, 7);
                }
                zero!(2);
                zero!(3);
                for ks in 0..w.ksteps {
                    let a1 = a.as_ptr().add((r0 + 16) * kp + ks * 32);
                    ld!(5, a1, sa);
                    ld!(6, w.tile(ct, ks), 64usize);
                    ld!(7, w.tile(ct + 1, ks), 64usize);
                    dp!(2, 5, 6);
                    dp!(3, 5, 7);
                }
                let c = out.as_mut_ptr().add(r0 * n + c0);
                st!(0, c, sc);
                st!(1, c.add(16), sc);
                st!(2, c.add(16 * n), sc);
                st!(3, c.add(16 * n + 16), sc);
            }
        }
    }

    /// Cycle counts of single tile instructions on 64-byte rows of two small buffers.
    ///
    /// # Safety
    /// `config` ran on this thread.
    unsafe fn micro() {
        #[repr(C, align(64))]
        struct A64([u16; 16 * 32 * 8 + 32]);
        #[repr(C, align(64))]
        struct F64([f32; 16 * 16 * 4 + 16]);
        let buf = Box::new(A64([0; 16 * 32 * 8 + 32]));
        let mut outb = Box::new(F64([0.0; 16 * 16 * 4 + 16]));
        let off: usize = std::env::var("OFF").map_or(0, |s| s.parse().unwrap());
        // The tile loads below reach 2048 u16 past `p` (of 4128) and the stores 1024 f32
        // past `o` = start + off / 2 (of 1040): the store buffer's slack bounds `off`.
        assert!(off <= 32, "OFF is at most 32 (the buffers' slack)");
        let p = buf.0.as_ptr().wrapping_add(off);
        println!("buf addr % 64 = {}", p as usize % 64);
        let iters = 1_000_000usize;
        ld!(4, p, 64usize);
        ld!(5, p, 64usize);
        ld!(6, p, 64usize);
        ld!(7, p, 64usize);
        zero!(0);
        zero!(1);
        zero!(2);
        zero!(3);
        // Cycles per `per` of `iters` runs of `body` (2.6 GHz nominal).
        let time = |what: &str, per: usize, body: &mut dyn FnMut()| {
            let t = Instant::now();
            for _ in 0..iters {
                body();
            }
            let c = t.elapsed().as_secs_f64() * 2.6e9 / (per * iters) as f64;
            println!("{what}: {c:.1} cycles");
        };
        let o = outb.0.as_mut_ptr().wrapping_add(off / 2);
        time("tdp only, per tdp", 4, &mut || {
            dp!(0, 4, 6);
            dp!(1, 4, 7);
            dp!(2, 5, 6);
            dp!(3, 5, 7);
        });
        time("tileloadd only, each", 4, &mut || {
            ld!(4, p, 64usize);
            ld!(5, p.add(512), 64usize);
            ld!(6, p.add(1024), 64usize);
            ld!(7, p.add(1536), 64usize);
        });
        time("tilestored only, each", 4, &mut || {
            st!(0, o, 64usize);
            st!(1, o.add(256), 64usize);
            st!(2, o.add(512), 64usize);
            st!(3, o.add(768), 64usize);
        });
        time("load A, B + 1 tdp chain, per iteration", 1, &mut || {
            ld!(4, p, 64usize);
            ld!(6, p.add(1024), 64usize);
            dp!(0, 4, 6);
        });
        time("zero, tdp, store, per iteration", 1, &mut || {
            zero!(0);
            dp!(0, 4, 6);
            st!(0, o, 64usize);
        });
        std::hint::black_box(&outb);
    }

    pub fn main() {
        if !amx::available() {
            println!("amx_sched: needs AMX-BF16 (this CPU or OS lacks it)");
            return;
        }
        // SAFETY: AMX is available and the tile state granted (checked just above).
        unsafe { config() };
        // SAFETY: `config` ran on this thread.
        unsafe { micro() };
        for &(rows, k, n) in &[
            (256usize, 64usize, 64usize),
            (256, 64, 128),
            (256, 128, 64),
            (4096, 64, 64),
        ] {
            let kp = k.div_ceil(32) * 32;
            let ksteps = kp / 32;
            let a: Vec<u16> = (0..rows * kp)
                .map(|i| amx::to_bf16((i % 7) as f32 * 0.1))
                .collect();
            let a = AlignedVec::from_slice(&a);
            let wf: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
            let mut data = AlignedVec::<u16>::zeroed(kp * n);
            for ct in 0..n / 16 {
                for ks in 0..ksteps {
                    for r in 0..16 {
                        for c in 0..16 {
                            for p in 0..2 {
                                let kk = ks * 32 + 2 * r + p;
                                data[(ct * ksteps + ks) * 512 + r * 32 + c * 2 + p] =
                                    amx::to_bf16(wf[kk * n + ct * 16 + c]);
                            }
                        }
                    }
                }
            }
            let w = W { data, ksteps, n };
            let reps = 20000usize * 256 / rows;
            let tdps = (rows / 16 * n / 16 * ksteps * reps) as f64;
            let mut reference = AlignedVec::<f32>::zeroed(rows * n);
            // SAFETY: `config` ran on this thread; rows ∈ {256, 4096} and n ∈ {64, 128}
            // are multiples of 64, kp of 32; `a`, `reference` and `w` are sized above.
            unsafe { v1(&a, kp, &w, &mut reference, rows) };
            let mut line = format!("{rows}x{k}x{n}:");
            type F = unsafe fn(&[u16], usize, &W, &mut [f32], usize);
            for (name, f) in [
                ("v1", v1 as F),
                ("v2", v2 as F),
                ("v4", v4 as F),
                ("v5", v5 as F),
                ("v1", v1 as F),
            ] {
                let mut out = AlignedVec::<f32>::zeroed(rows * n);
                let mut best = f64::INFINITY;
                for _ in 0..3 {
                    let t = Instant::now();
                    for _ in 0..reps {
                        // SAFETY: as for `v1` above (every schedule has that contract).
                        unsafe { f(&a, kp, &w, &mut out, rows) };
                    }
                    best = best.min(t.elapsed().as_secs_f64() * 2.6e9 / tdps);
                }
                assert_eq!(&out[..], &reference[..], "{name}");
                line += &format!(" {name} {best:.1}");
            }
            println!("{line}");
        }
    }
}
