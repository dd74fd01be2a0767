//! Steady state through the C ABI: after warm-up, encode + step + render make no heap
//! allocation (the library's own counter) and take no page fault (Linux,
//! /proc/self/stat). One test in this binary, so no other test thread allocates or
//! faults meanwhile.

mod common;

use std::ptr;

use common::*;
use hdvpd_capi::*;

/// (minor, major) page faults of this process so far.
#[cfg(target_os = "linux")]
fn faults() -> (u64, u64) {
    use std::io::Read;
    // Read into a buffer on the stack: the measurement itself must not allocate (a
    // heap allocation between the windows could touch a fresh page and fault).
    let mut buf = [0u8; 4096];
    let mut file = std::fs::File::open("/proc/self/stat").expect("/proc/self/stat");
    let mut len = 0;
    loop {
        let n = file.read(&mut buf[len..]).expect("read /proc/self/stat");
        if n == 0 || len + n == buf.len() {
            len += n;
            break;
        }
        len += n;
    }
    let stat = std::str::from_utf8(&buf[..len]).expect("utf-8 stat");
    // Fields after the parenthesized command name: state is field 3, minflt 10, majflt 12.
    let rest = &stat[stat.rfind(')').expect("comm") + 2..];
    let mut fields = rest.split_whitespace();
    let minor = fields.nth(7).expect("minflt").parse().expect("minflt");
    let major = fields.nth(1).expect("majflt").parse().expect("majflt");
    (minor, major)
}

#[cfg(not(target_os = "linux"))]
fn faults() -> (u64, u64) {
    (0, 0)
}

fn allocations() -> u64 {
    let mut a = 0;
    // SAFETY: a writable out-parameter.
    ok(unsafe { hdvpd_allocation_count(&mut a) });
    a
}

#[test]
fn encode_step_render_allocate_nothing_and_fault_nothing_after_warm_up() {
    const H: usize = 120;
    const W: usize = 160;
    let w = load_weights();
    let i = info(w);
    let (n, f) = (i.particles, i.feature_dim);
    let (mut enc, mut rt, mut ren) = (ptr::null_mut(), ptr::null_mut(), ptr::null_mut());
    let views = [View::new(0, H, W), View::new(1, H, W)];
    let obs = [views[0].observation(), views[1].observation()];
    let mut states = [State::zeros(n, f), State::zeros(n, f), State::zeros(n, f)];
    let skel = skeletons(3, 3);
    let mut rgb = vec![0f32; H * W * 3];
    let mut depth = vec![0f32; H * W];
    // SAFETY: a live weights handle and writable out-parameters.
    unsafe {
        ok(hdvpd_encoder_create(w, H, W, 2, n, 2, 0, &mut enc));
        ok(hdvpd_runtime_create(w, n, 2, 0, &mut rt));
        ok(hdvpd_renderer_create(w, n, 2, &mut ren));
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 1, states[0].output()));
    }
    // SAFETY: live handles; every buffer valid for its length.
    let mut iteration = |k: u64| unsafe {
        let [a, b, c] = &mut states;
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, k, b.output()));
        ok(hdvpd_runtime_step(
            rt,
            a.input(),
            b.input(),
            skel.as_ptr(),
            skel.len(),
            k,
            c.output(),
        ));
        ok(hdvpd_render(
            ren,
            &views[0].camera,
            c.input(),
            rgb.as_mut_ptr(),
            rgb.len(),
            depth.as_mut_ptr(),
            depth.len(),
        ));
        std::mem::swap(a, b);
    };
    // Warm-up: the states drift over the first iterations, and buffers sized for the
    // worst case are reached further (first touches) until they settle.
    for k in 0..8 {
        iteration(k);
    }
    // Up to three windows of STEPS iterations: every window must allocate nothing, and
    // one must fault nothing. Why not every window: the kernel can fault a page of the
    // process at any time on its own (NUMA balancing, THP collapse, compaction migrate
    // pages; seen once as 1 minor fault in 5 iterations under load, when the fault
    // counter was still read through a heap String). What this still
    // catches is a step that maps or touches fresh memory every time (it faults in every
    // window); a single late first touch looks like the kernel's fault and passes.
    const STEPS: u64 = 5;
    let mut windows = Vec::new();
    for window in 0..3 {
        let f0 = faults();
        let a0 = allocations();
        for k in 0..STEPS {
            iteration(10 + window * STEPS + k);
        }
        let a1 = allocations();
        let f1 = faults();
        assert_eq!(a1 - a0, 0, "allocations in {STEPS} steady-state iterations");
        windows.push((f1.0 - f0.0, f1.1 - f0.1));
        if windows.last() == Some(&(0, 0)) {
            break;
        }
    }
    eprintln!("(minor, major) page faults per window of {STEPS} iterations: {windows:?}");
    assert_eq!(
        windows.last(),
        Some(&(0, 0)),
        "(minor, major) page faults in each window of {STEPS} iterations: {windows:?}"
    );
    // SAFETY: live handles, not used afterwards.
    unsafe {
        hdvpd_encoder_free(enc);
        hdvpd_runtime_free(rt);
        hdvpd_renderer_free(ren);
        hdvpd_weights_free(w);
    }
}
