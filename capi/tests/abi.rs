//! The C ABI called as C would call it: NULL handles and buffers, wrong lengths,
//! bad arguments, a caught panic, and a full load → encode → step → rollout →
//! render round trip on the shipped weights that agrees bit for bit with the Rust
//! API.

mod common;

use std::ffi::{CStr, CString};
use std::ptr;

use common::*;
use hdvpd_capi::*;
use hdvpd_runtime::dynamics::{AnchorChoice, StepInput};
use hdvpd_runtime::encode::{render_view, rig_camera, Encoder};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::{Renderer, DEFAULT_GRID_CELLS};
use hdvpd_runtime::{Dynamics, Weights};

const H: usize = TEST_H;
const W: usize = TEST_W;
const THREADS: usize = TEST_THREADS;

fn runtime(w: *const HdvpdWeights, capacity: usize) -> *mut HdvpdRuntime {
    let mut rt = ptr::null_mut();
    // SAFETY: a live weights handle and a writable out-parameter.
    ok(unsafe { hdvpd_runtime_create(w, capacity, THREADS, HdvpdPrecision::F32 as i32, &mut rt) });
    rt
}

fn renderer(w: *const HdvpdWeights, particles: usize) -> *mut HdvpdRenderer {
    let mut r = ptr::null_mut();
    // SAFETY: as above.
    ok(unsafe { hdvpd_renderer_create(w, particles, THREADS, &mut r) });
    r
}

#[test]
fn version_and_abi() {
    // SAFETY: a static NUL-terminated string.
    let v = unsafe { CStr::from_ptr(hdvpd_version()) };
    assert_eq!(v.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
    assert_eq!(hdvpd_abi_version(), HDVPD_ABI_VERSION);
}

#[test]
fn null_handles_and_pointers_are_errors() {
    let w = load_weights();
    let n = info(w).particles;
    let f = info(w).feature_dim;
    let s = State::zeros(n, f);
    let mut out = State::zeros(n, f);
    let skel = skeletons(1, 3);
    let view = View::new(0, H, W);
    let mut rgb = vec![0f32; H * W * 3];
    let mut depth = vec![0f32; H * W];
    // SAFETY (whole test): every non-NULL pointer is valid for its length.
    unsafe {
        let mut wp = ptr::null_mut();
        fails(
            hdvpd_weights_load(ptr::null(), &mut wp),
            HdvpdStatus::NullPointer,
            "path",
        );
        let path = CString::new(weights_path().to_str().unwrap()).unwrap();
        fails(
            hdvpd_weights_load(path.as_ptr(), ptr::null_mut()),
            HdvpdStatus::NullPointer,
            "out",
        );
        fails(
            hdvpd_weights_info(ptr::null(), &mut HdvpdModelInfo::default()),
            HdvpdStatus::NullPointer,
            "weights",
        );
        fails(
            hdvpd_weights_info(w, ptr::null_mut()),
            HdvpdStatus::NullPointer,
            "out",
        );
        let mut rt = ptr::null_mut();
        fails(
            hdvpd_runtime_create(ptr::null(), n, 1, 0, &mut rt),
            HdvpdStatus::NullPointer,
            "weights",
        );
        assert!(rt.is_null(), "a failed create leaves *out alone");
        let mut e = ptr::null_mut();
        fails(
            hdvpd_encoder_create(ptr::null(), H, W, 2, n, 1, 0, &mut e),
            HdvpdStatus::NullPointer,
            "weights",
        );
        let mut r = ptr::null_mut();
        fails(
            hdvpd_renderer_create(ptr::null(), n, 1, &mut r),
            HdvpdStatus::NullPointer,
            "weights",
        );
        fails(
            hdvpd_runtime_step(
                ptr::null_mut(),
                s.input(),
                s.input(),
                skel.as_ptr(),
                skel.len(),
                0,
                out.output(),
            ),
            HdvpdStatus::NullPointer,
            "runtime",
        );
        fails(
            hdvpd_runtime_rollout(
                ptr::null_mut(),
                s.input(),
                s.input(),
                skel.as_ptr(),
                skel.len(),
                0,
                out.output(),
            ),
            HdvpdStatus::NullPointer,
            "runtime",
        );
        let obs = [view.observation()];
        fails(
            hdvpd_encode(ptr::null_mut(), obs.as_ptr(), 1, 0, out.output()),
            HdvpdStatus::NullPointer,
            "encoder",
        );
        fails(
            hdvpd_render(
                ptr::null_mut(),
                &view.camera,
                s.input(),
                rgb.as_mut_ptr(),
                rgb.len(),
                depth.as_mut_ptr(),
                depth.len(),
            ),
            HdvpdStatus::NullPointer,
            "renderer",
        );
        fails(
            hdvpd_allocation_count(ptr::null_mut()),
            HdvpdStatus::NullPointer,
            "out",
        );

        // NULL buffers with a nonzero length, on live handles.
        let rt = runtime(w, n);
        let mut bad = s.input();
        bad.f = ptr::null();
        fails(
            hdvpd_runtime_step(
                rt,
                s.input(),
                bad,
                skel.as_ptr(),
                skel.len(),
                0,
                out.output(),
            ),
            HdvpdStatus::NullPointer,
            "last.f",
        );
        fails(
            hdvpd_runtime_step(
                rt,
                s.input(),
                s.input(),
                ptr::null(),
                skel.len(),
                0,
                out.output(),
            ),
            HdvpdStatus::NullPointer,
            "skeletons",
        );
        let enc = encoder(w, n);
        fails(
            hdvpd_encode(enc, ptr::null(), 1, 0, out.output()),
            HdvpdStatus::NullPointer,
            "observations",
        );
        let mut o = view.observation();
        o.depth_m = ptr::null();
        fails(
            hdvpd_encode(enc, &o, 1, 0, out.output()),
            HdvpdStatus::NullPointer,
            "depth",
        );
        let ren = renderer(w, n);
        fails(
            hdvpd_render(
                ren,
                ptr::null(),
                s.input(),
                rgb.as_mut_ptr(),
                rgb.len(),
                depth.as_mut_ptr(),
                depth.len(),
            ),
            HdvpdStatus::NullPointer,
            "camera",
        );
        fails(
            hdvpd_render(
                ren,
                &view.camera,
                s.input(),
                ptr::null_mut(),
                rgb.len(),
                depth.as_mut_ptr(),
                depth.len(),
            ),
            HdvpdStatus::NullPointer,
            "rgb",
        );
        // Freeing NULL is a no-op.
        hdvpd_weights_free(ptr::null_mut());
        hdvpd_runtime_free(ptr::null_mut());
        hdvpd_encoder_free(ptr::null_mut());
        hdvpd_renderer_free(ptr::null_mut());
        hdvpd_runtime_free(rt);
        hdvpd_encoder_free(enc);
        hdvpd_renderer_free(ren);
        hdvpd_weights_free(w);
    }
}

#[test]
fn wrong_lengths_and_bad_arguments_are_errors() {
    let w = load_weights();
    let i = info(w);
    let (n, f) = (i.particles, i.feature_dim);
    let rt = runtime(w, n);
    let enc = encoder(w, n);
    let ren = renderer(w, n);
    let s = State::zeros(n, f);
    let mut out = State::zeros(n, f);
    let skel = skeletons(1, 3);
    let view = View::new(0, H, W);
    let mut rgb = vec![0f32; H * W * 3];
    let mut depth = vec![0f32; H * W];
    // SAFETY (whole test): every non-NULL pointer is valid for its length (the
    // lengths passed are at most the buffers' true lengths).
    unsafe {
        let mut short = s.input();
        short.x_len -= 1;
        fails(
            hdvpd_runtime_step(
                rt,
                s.input(),
                short,
                skel.as_ptr(),
                skel.len(),
                0,
                out.output(),
            ),
            HdvpdStatus::Length,
            "multiple of 3",
        );
        let mut short = s.input();
        short.f_len -= 1;
        fails(
            hdvpd_runtime_step(
                rt,
                short,
                s.input(),
                skel.as_ptr(),
                skel.len(),
                0,
                out.output(),
            ),
            HdvpdStatus::Length,
            "f_prev",
        );
        let mut o = out.output();
        o.f_len -= f;
        fails(
            hdvpd_runtime_step(rt, s.input(), s.input(), skel.as_ptr(), skel.len(), 0, o),
            HdvpdStatus::Length,
            "f_next",
        );
        fails(
            hdvpd_runtime_step(
                rt,
                s.input(),
                s.input(),
                skel.as_ptr(),
                skel.len() - 1,
                0,
                out.output(),
            ),
            HdvpdStatus::Length,
            "skeletons",
        );
        fails(
            hdvpd_runtime_step(
                rt,
                s.input(),
                s.input(),
                skel.as_ptr(),
                skel.len() / 3 * 2,
                0,
                out.output(),
            ),
            HdvpdStatus::Length,
            "skeletons",
        );
        // Rollout: 3 skeletons = 1 step, so the output must hold exactly N particles.
        let mut o = out.output();
        o.x_len -= 3;
        fails(
            hdvpd_runtime_rollout(rt, s.input(), s.input(), skel.as_ptr(), skel.len(), 0, o),
            HdvpdStatus::Length,
            "x_out",
        );
        // Over capacity, too few particles.
        let big = State::zeros(n + 1, f);
        let mut big_out = State::zeros(n + 1, f);
        fails(
            hdvpd_runtime_step(
                rt,
                big.input(),
                big.input(),
                skel.as_ptr(),
                skel.len(),
                0,
                big_out.output(),
            ),
            HdvpdStatus::Input,
            "capacity",
        );
        // Outputs overlapping inputs.
        let aliased = HdvpdStateOut {
            x: s.x.as_ptr() as *mut f32,
            x_len: s.x.len(),
            f: out.f.as_mut_ptr(),
            f_len: out.f.len(),
        };
        fails(
            hdvpd_runtime_step(
                rt,
                s.input(),
                s.input(),
                skel.as_ptr(),
                skel.len(),
                0,
                aliased,
            ),
            HdvpdStatus::InvalidArgument,
            "overlaps",
        );
        // Encode: a wrong RGB length, a wrong depth length, both depths set, 0 cameras.
        let mut o = view.observation();
        o.rgb_len -= 3;
        fails(
            hdvpd_encode(enc, &o, 1, 0, out.output()),
            HdvpdStatus::Length,
            "RGB",
        );
        let mut o = view.observation();
        o.depth_len -= 1;
        fails(
            hdvpd_encode(enc, &o, 1, 0, out.output()),
            HdvpdStatus::Length,
            "depth",
        );
        let mm = vec![1000u16; H * W];
        let mut o = view.observation();
        o.depth_mm = mm.as_ptr();
        fails(
            hdvpd_encode(enc, &o, 1, 0, out.output()),
            HdvpdStatus::InvalidArgument,
            "depth_mm",
        );
        let o = view.observation();
        fails(
            hdvpd_encode(enc, &o, 0, 0, out.output()),
            HdvpdStatus::Input,
            "cameras",
        );
        let mut o2 = out.output();
        o2.f_len -= 1;
        fails(
            hdvpd_encode(enc, &o, 1, 0, o2),
            HdvpdStatus::Length,
            "features",
        );
        // A non-rigid camera pose.
        let mut o = view.observation();
        o.camera.camera_to_world[0] = 2.0;
        fails(
            hdvpd_encode(enc, &o, 1, 0, out.output()),
            HdvpdStatus::Input,
            "rigid",
        );
        // Render: wrong output lengths, an overflowing camera size.
        fails(
            hdvpd_render(
                ren,
                &view.camera,
                s.input(),
                rgb.as_mut_ptr(),
                rgb.len() - 1,
                depth.as_mut_ptr(),
                depth.len(),
            ),
            HdvpdStatus::Length,
            "RGB",
        );
        let mut huge = view.camera;
        huge.width = usize::MAX / 2;
        huge.height = 4;
        fails(
            hdvpd_render(
                ren,
                &huge,
                s.input(),
                rgb.as_mut_ptr(),
                rgb.len(),
                depth.as_mut_ptr(),
                depth.len(),
            ),
            HdvpdStatus::InvalidArgument,
            "overflows",
        );
        // Create: unknown precision, bf16 where there is no AMX, too many threads.
        let mut p = ptr::null_mut();
        fails(
            hdvpd_runtime_create(w, n, 1, 7, &mut p),
            HdvpdStatus::InvalidArgument,
            "precision 7",
        );
        if !hdvpd_runtime::kernels::MatmulPrecision::Bf16.available() {
            fails(
                hdvpd_runtime_create(w, n, 1, HdvpdPrecision::Bf16 as i32, &mut p),
                HdvpdStatus::Unsupported,
                "AMX",
            );
        }
        fails(
            hdvpd_runtime_create(w, n, 100_000, 0, &mut p),
            HdvpdStatus::Input,
            "threads",
        );
        let mut e = ptr::null_mut();
        fails(
            hdvpd_encoder_create(w, 12, W, 1, n, 1, 0, &mut e),
            HdvpdStatus::Input,
            "multiple of 8",
        );
        assert!(p.is_null() && e.is_null());
        // Weights: a missing file, a file that is not weights, a path that is not UTF-8.
        let mut wp = ptr::null_mut();
        let missing = CString::new("/nonexistent/weights.safetensors").unwrap();
        fails(
            hdvpd_weights_load(missing.as_ptr(), &mut wp),
            HdvpdStatus::Weights,
            "nonexistent",
        );
        let not_weights = CString::new(concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml")).unwrap();
        fails(
            hdvpd_weights_load(not_weights.as_ptr(), &mut wp),
            HdvpdStatus::Weights,
            "Cargo.toml",
        );
        let latin1 = CString::new(vec![b'/', 0xff, b'x']).unwrap();
        fails(
            hdvpd_weights_load(latin1.as_ptr(), &mut wp),
            HdvpdStatus::InvalidArgument,
            "UTF-8",
        );
        assert!(wp.is_null());
        // Skeleton helper: not a whole number of skeletons.
        let mut sk = vec![0f32; 77];
        fails(
            hdvpd_synthetic_skeletons(0, sk.as_mut_ptr(), sk.len()),
            HdvpdStatus::Length,
            "multiple of 78",
        );
        // The handles still work after all these errors.
        let mut prev = State::zeros(n, f);
        let mut last = State::zeros(n, f);
        let obs = [View::new(0, H, W), View::new(1, H, W)];
        let obs = [obs[0].observation(), obs[1].observation()];
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 1, prev.output()));
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 2, last.output()));
        ok(hdvpd_runtime_step(
            rt,
            prev.input(),
            last.input(),
            skel.as_ptr(),
            skel.len(),
            3,
            out.output(),
        ));
        hdvpd_runtime_free(rt);
        hdvpd_encoder_free(enc);
        hdvpd_renderer_free(ren);
        hdvpd_weights_free(w);
    }
}

#[test]
fn a_panic_becomes_a_status_and_poisons_the_handle() {
    let w = load_weights();
    let i = info(w);
    let (n, f) = (i.particles, i.feature_dim);
    let rt = runtime(w, n);
    let s = State::zeros(n, f);
    let mut out = State::zeros(n, f);
    let skel = skeletons(1, 3);
    // SAFETY: a live handle; buffers valid for their lengths.
    unsafe {
        fails(
            hdvpd_debug_panic(rt),
            HdvpdStatus::Panic,
            "hdvpd_debug_panic on a runtime of capacity",
        );
        fails(
            hdvpd_runtime_step(
                rt,
                s.input(),
                s.input(),
                skel.as_ptr(),
                skel.len(),
                0,
                out.output(),
            ),
            HdvpdStatus::Poisoned,
            "panic",
        );
        fails(hdvpd_debug_panic(rt), HdvpdStatus::Poisoned, "runtime");
        hdvpd_runtime_free(rt);
        // Other handles are unaffected.
        let rt2 = runtime(w, n);
        let e = encoder(w, n);
        let views = [View::new(0, H, W), View::new(1, H, W)];
        let obs = [views[0].observation(), views[1].observation()];
        let mut prev = State::zeros(n, f);
        let mut last = State::zeros(n, f);
        ok(hdvpd_encode(e, obs.as_ptr(), 2, 1, prev.output()));
        ok(hdvpd_encode(e, obs.as_ptr(), 2, 2, last.output()));
        ok(hdvpd_runtime_step(
            rt2,
            prev.input(),
            last.input(),
            skel.as_ptr(),
            skel.len(),
            0,
            out.output(),
        ));
        hdvpd_runtime_free(rt2);
        hdvpd_encoder_free(e);
        hdvpd_weights_free(w);
    }
}

#[test]
fn round_trip_agrees_exactly_with_the_rust_api() {
    let w = load_weights();
    let i = info(w);
    let (n, f) = (i.particles, i.feature_dim);
    let rust_w = Weights::load(&weights_path()).unwrap();
    assert_eq!(f, rust_w.config().feature_dim);
    assert_eq!(n, rust_w.config().particles);
    assert_eq!(i.min_particles, rust_w.config().min_particles());

    // The C helper draws the same views as the runtime's synthetic rig.
    let views = [View::new(0, H, W), View::new(1, H, W)];
    for (c, v) in views.iter().enumerate() {
        let r = render_view(&rig_camera(c, H, W));
        assert_eq!(v.rgb, r.rgb);
        assert_eq!(v.depth, r.depth);
    }
    let obs = [views[0].observation(), views[1].observation()];
    let skel = skeletons(7, 5); // one step uses the first 3; the rollout all 5 (H = 3)
    let step_skel = &skel[..SKELETON_FLOATS];

    // Through the C ABI.
    let enc = encoder(w, n);
    let rt = runtime(w, n);
    let ren = renderer(w, n);
    let mut prev = State::zeros(n, f);
    let mut last = State::zeros(n, f);
    let mut next = State::zeros(n, f);
    let mut roll = State::zeros(3 * n, f);
    let mut rgb = vec![0f32; H * W * 3];
    let mut depth = vec![0f32; H * W];
    // SAFETY: live handles; every buffer valid for its length.
    unsafe {
        hdvpd_weights_free(w); // the handles keep what they need
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 11, prev.output()));
        ok(hdvpd_encode(enc, obs.as_ptr(), 2, 12, last.output()));
        ok(hdvpd_runtime_step(
            rt,
            prev.input(),
            last.input(),
            step_skel.as_ptr(),
            step_skel.len(),
            13,
            next.output(),
        ));
        ok(hdvpd_runtime_rollout(
            rt,
            prev.input(),
            last.input(),
            skel.as_ptr(),
            skel.len(),
            14,
            roll.output(),
        ));
        ok(hdvpd_render(
            ren,
            &views[0].camera,
            next.input(),
            rgb.as_mut_ptr(),
            rgb.len(),
            depth.as_mut_ptr(),
            depth.len(),
        ));
        hdvpd_encoder_free(enc);
        hdvpd_runtime_free(rt);
        hdvpd_renderer_free(ren);
    }

    // Through the Rust API.
    let pool = ThreadPool::try_new(THREADS).unwrap();
    let mut r_enc = Encoder::try_new(&rust_w, H, W, 2, n, pool.threads()).unwrap();
    let r_views = [
        render_view(&rig_camera(0, H, W)),
        render_view(&rig_camera(1, H, W)),
    ];
    let r_obs = [r_views[0].observation(), r_views[1].observation()];
    let mut xp = vec![[0f32; 3]; n];
    let mut fp = vec![0f32; n * f];
    let mut xl = vec![[0f32; 3]; n];
    let mut fl = vec![0f32; n * f];
    r_enc.encode(&pool, &r_obs, 11, &mut xp, &mut fp).unwrap();
    r_enc.encode(&pool, &r_obs, 12, &mut xl, &mut fl).unwrap();
    assert_eq!(prev.points(), xp);
    assert_eq!(prev.f, fp);
    assert_eq!(last.points(), xl);
    assert_eq!(last.f, fl);
    let skeletons = skeleton_array(&skel);
    let mut r_rt = Dynamics::new(&rust_w, n, THREADS).unwrap();
    let mut xn = vec![[0f32; 3]; n];
    let mut fnx = vec![0f32; n * f];
    let input = StepInput {
        x_prev: &xp,
        f_prev: &fp,
        x_last: &xl,
        f_last: &fl,
        skeletons: skeletons[..3].try_into().unwrap(),
    };
    r_rt.step(&input, AnchorChoice::Seeded(13), &mut xn, &mut fnx)
        .unwrap();
    assert_eq!(next.points(), xn);
    assert_eq!(next.f, fnx);
    assert_ne!(next.x, last.x, "the step moved something");
    let mut xr = vec![[0f32; 3]; 3 * n];
    let mut fr = vec![0f32; 3 * n * f];
    r_rt.rollout(&xp, &fp, &xl, &fl, &skeletons, 14, &mut xr, &mut fr)
        .unwrap();
    assert_eq!(roll.points(), xr);
    assert_eq!(roll.f, fr);
    let mut r_ren = Renderer::try_new(&rust_w, n, pool.threads(), DEFAULT_GRID_CELLS).unwrap();
    let mut r_rgb = vec![0f32; H * W * 3];
    let mut r_depth = vec![0f32; H * W];
    r_ren
        .render(
            &pool,
            &r_views[0].camera,
            &xn,
            &fnx,
            &mut r_rgb,
            &mut r_depth,
        )
        .unwrap();
    assert_eq!(rgb, r_rgb);
    assert_eq!(depth, r_depth);
    assert!(depth.iter().any(|&d| d > 0.0), "the render hit particles");
}

/// Threads of this process named `name` whose allowed CPU list is exactly `cpus`
/// (Linux, /proc/self/task/*/status).
#[cfg(target_os = "linux")]
fn threads_allowed_on(name: &str, cpus: &str) -> usize {
    let mut count = 0;
    for task in std::fs::read_dir("/proc/self/task").unwrap().flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        let status = std::fs::read_to_string(task.path().join("status")).unwrap_or_default();
        let allowed = status
            .lines()
            .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
            .map(str::trim);
        if comm.trim() == name && allowed == Some(cpus) {
            count += 1;
        }
    }
    count
}

#[cfg(target_os = "linux")]
#[test]
fn workers_can_be_pinned() {
    let w = load_weights();
    let n = info(w).particles;
    let rt = runtime(w, n);
    let ren = renderer(w, n);
    let cpu_count = std::thread::available_parallelism().map_or(1, |c| c.get());
    // SAFETY: live handles; buffers valid for their lengths.
    unsafe {
        fails(
            hdvpd_runtime_pin_workers(ptr::null_mut(), ptr::null(), 0),
            HdvpdStatus::NullPointer,
            "runtime",
        );
        fails(
            hdvpd_runtime_pin_workers(rt, ptr::null(), 1),
            HdvpdStatus::NullPointer,
            "cpus",
        );
        let far = [1usize << 20];
        fails(
            hdvpd_runtime_pin_workers(rt, far.as_ptr(), 1),
            HdvpdStatus::InvalidArgument,
            "CPU 1048576",
        );
        // Only this test pins: with several CPUs no worker is confined to CPU 0 yet
        // (other tests' pools may be alive, unpinned).
        let before = threads_allowed_on("hdvpd-worker-1", "0");
        if cpu_count > 1 {
            assert_eq!(before, 0);
        }
        let zero = [0usize];
        ok(hdvpd_runtime_pin_workers(rt, zero.as_ptr(), 1));
        ok(hdvpd_renderer_pin_workers(ren, zero.as_ptr(), 1));
        if cpu_count > 1 {
            assert_eq!(threads_allowed_on("hdvpd-worker-1", "0"), 2);
        }
        // Default placement (worker k on CPU k mod the CPUs online) succeeds here.
        ok(hdvpd_runtime_pin_workers(rt, ptr::null(), 0));
        hdvpd_runtime_free(rt);
        hdvpd_renderer_free(ren);
        hdvpd_weights_free(w);
    }
}
