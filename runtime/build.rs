//! Which instruction-set extensions the build host has, as `cfg`s for the tests: a
//! test of a fast path is `#[cfg_attr(not(hdvpd_host_…), ignore = "…")]`, so on a CPU
//! without the extension it is reported as *ignored* by name instead of passing
//! without running, and where the CPU has it, it runs and must pass (a fast path the
//! runtime then refuses to use — e.g. the OS denies AMX tile state — is a failure).
//! Only when the build targets the host; cross builds get none (their tests cannot
//! run here anyway). The library's own dispatch is decided at run time, not here.

fn main() {
    println!("cargo::rerun-if-changed=build.rs");
    for name in ["avx2", "avx512", "avx512fp16", "avx512bf16", "amx_bf16"] {
        println!("cargo::rustc-check-cfg=cfg(hdvpd_host_{name})");
    }
    let host = std::env::var("HOST").unwrap_or_default();
    let target = std::env::var("TARGET").unwrap_or_default();
    if host != target {
        return;
    }
    for name in host_features() {
        println!("cargo::rustc-cfg=hdvpd_host_{name}");
    }
}

#[cfg(target_arch = "x86_64")]
fn host_features() -> Vec<&'static str> {
    use std::arch::is_x86_feature_detected as has;
    let mut out = Vec::new();
    // The AVX2 kernels' set (kernels::avx2_fma_available, the kNN's POPCNT).
    if has!("avx2") && has!("fma") && has!("popcnt") {
        out.push("avx2");
    }
    // The subsets the runtime's AVX-512 kernels need (kernels::avx512_available).
    let avx512 = has!("avx512f") && has!("avx512bw") && has!("avx512vl") && has!("avx512dq");
    if avx512 {
        out.push("avx512");
        if has!("avx512fp16") {
            out.push("avx512fp16");
        }
        if has!("avx512bf16") {
            out.push("avx512bf16");
            // cpuid leaf 7 exists on every x86-64 CPU with AVX-512.
            let leaf7 = std::arch::x86_64::__cpuid_count(7, 0);
            if leaf7.edx >> 22 & 1 == 1 && leaf7.edx >> 24 & 1 == 1 {
                out.push("amx_bf16");
            }
        }
    }
    out
}

#[cfg(not(target_arch = "x86_64"))]
fn host_features() -> Vec<&'static str> {
    Vec::new()
}
