//! Determinism, rollout semantics and input validation of the dynamics runtime.

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics, StepInput};
use hdvpd_runtime::error::{Error, InputError};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::synthetic::{table_scene, Scene};
use hdvpd_runtime::Weights;

fn setup(n: usize) -> (Weights, Scene) {
    let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let w = Weights::init(&c, 21, false);
    let s = table_scene(n, c.feature_dim, 22);
    (w, s)
}

fn input(s: &Scene) -> StepInput<'_> {
    s.step_input()
}

fn run(rt: &mut Dynamics, s: &Scene, choice: AnchorChoice<'_>) -> (Vec<[f32; 3]>, Vec<f32>) {
    let n = s.x_last.len();
    let f = rt.config().feature_dim;
    let mut x = vec![[0f32; 3]; n];
    let mut fe = vec![0f32; n * f];
    rt.step(&input(s), choice, &mut x, &mut fe).unwrap();
    (x, fe)
}

fn bits(x: &[[f32; 3]], f: &[f32]) -> Vec<u32> {
    x.iter().flatten().chain(f).map(|v| v.to_bits()).collect()
}

#[test]
fn same_seed_same_bits_for_any_thread_count() {
    let (w, s) = setup(1200);
    let mut reference = None;
    for threads in [1, 2, 3] {
        let mut rt = Dynamics::new(&w, 1200, threads).unwrap();
        let a = run(&mut rt, &s, AnchorChoice::Seeded(5));
        let b = run(&mut rt, &s, AnchorChoice::Seeded(5));
        assert_eq!(
            bits(&a.0, &a.1),
            bits(&b.0, &b.1),
            "threads {threads}: repeat differs"
        );
        let r = reference.get_or_insert_with(|| bits(&a.0, &a.1));
        assert_eq!(
            *r,
            bits(&a.0, &a.1),
            "threads {threads} differs from 1 thread"
        );
    }
    let mut rt = Dynamics::new(&w, 1200, 2).unwrap();
    let c = run(&mut rt, &s, AnchorChoice::Seeded(6));
    assert_ne!(reference.unwrap(), bits(&c.0, &c.1), "seed has no effect");
}

/// A step's bits do not depend on what the runtime computed before: a runtime that
/// first stepped another scene (other extent, other particle count) gives the bits of
/// a fresh one.
///
/// Guards the neighbour grid's cell size being a function of the current points only
/// (until 2026-12-17 it started from the previous build's cell edge, and 18 170 of
/// 22 800 values here differed by up to 1.0e-6).
#[test]
fn a_step_does_not_depend_on_earlier_steps() {
    let (w, s) = setup(1200);
    let f = w.config().feature_dim;
    let other = table_scene(900, f, 77);
    let mut fresh = Dynamics::new(&w, 1200, 2).unwrap();
    let want = run(&mut fresh, &s, AnchorChoice::Seeded(5));
    let mut used = Dynamics::new(&w, 1200, 2).unwrap();
    let _ = run(&mut used, &other, AnchorChoice::Seeded(9));
    let got = run(&mut used, &s, AnchorChoice::Seeded(5));
    let (a, b) = (bits(&want.0, &want.1), bits(&got.0, &got.1));
    let differ = a.iter().zip(&b).filter(|(x, y)| x != y).count();
    let worst = want
        .0
        .iter()
        .flatten()
        .chain(&want.1)
        .zip(got.0.iter().flatten().chain(&got.1))
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    eprintln!("{differ} values differ, max |Δ| {worst:e}");
    assert_eq!(
        differ,
        0,
        "{differ} of {} values differ after an earlier step",
        a.len()
    );
}

#[test]
fn given_anchors_reproduce_seeded_and_order_does_not_matter() {
    let (w, s) = setup(800);
    let mut rt = Dynamics::new(&w, 800, 2).unwrap();
    let a = run(&mut rt, &s, AnchorChoice::Seeded(3));
    let used = rt.used_anchors();
    let mut prev = used.prev.to_vec();
    let last = used.last.to_vec();
    let trunk = used.trunk.to_vec();
    prev.reverse();
    let b = run(
        &mut rt,
        &s,
        AnchorChoice::Given {
            prev: &prev,
            last: &last,
            trunk: &trunk,
        },
    );
    assert_eq!(bits(&a.0, &a.1), bits(&b.0, &b.1));
}

#[test]
fn rollout_equals_chained_steps() {
    let (w, s) = setup(600);
    let f = w.config().feature_dim;
    let n = 600;
    let mut rt = Dynamics::new(&w, n, 2).unwrap();
    let skels = vec![
        s.skeletons[0],
        s.skeletons[1],
        s.skeletons[2],
        s.skeletons[0],
    ];
    let mut xr = vec![[0f32; 3]; 2 * n];
    let mut fr = vec![0f32; 2 * n * f];
    rt.rollout(
        &s.x_prev, &s.f_prev, &s.x_last, &s.f_last, &skels, 77, &mut xr, &mut fr,
    )
    .unwrap();
    // Step 2 from (last, step 1) must equal the rollout's second state given the same
    // anchors: replay it with the anchors the rollout used.
    let used = rt.used_anchors();
    let (prev, last, trunk) = (used.prev.to_vec(), used.last.to_vec(), used.trunk.to_vec());
    let sk: [_; 3] = [skels[1], skels[2], skels[3]];
    let inp = StepInput {
        x_prev: &s.x_last,
        f_prev: &s.f_last,
        x_last: &xr[..n],
        f_last: &fr[..n * f],
        skeletons: &sk,
    };
    let mut x2 = vec![[0f32; 3]; n];
    let mut f2 = vec![0f32; n * f];
    rt.step(
        &inp,
        AnchorChoice::Given {
            prev: &prev,
            last: &last,
            trunk: &trunk,
        },
        &mut x2,
        &mut f2,
    )
    .unwrap();
    assert_eq!(bits(&x2, &f2), bits(&xr[n..], &fr[n * f..]));
    // Displacements respect the 0.15 m bound.
    for (a, b) in xr[..n].iter().zip(&s.x_last) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() <= 0.15 + 1e-6);
        }
    }
}

fn expect_input_error(r: Result<(), Error>, what: &str) {
    match r {
        Err(Error::Input(e)) => {
            let msg = e.to_string();
            assert!(msg.contains(what), "`{msg}` should mention `{what}`");
        }
        other => panic!("expected an input error about {what}, got {other:?}"),
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let (w, s) = setup(300);
    let f = w.config().feature_dim;
    let mut rt = Dynamics::new(&w, 300, 2).unwrap();
    let mut x = vec![[0f32; 3]; 300];
    let mut fe = vec![0f32; 300 * f];
    let seeded = AnchorChoice::Seeded(0);

    let mut bad = s.x_last.clone();
    bad[17][1] = f32::NAN;
    let inp = StepInput {
        x_last: &bad,
        ..input(&s)
    };
    expect_input_error(rt.step(&inp, seeded, &mut x, &mut fe), "x_last");
    match rt.step(&inp, seeded, &mut x, &mut fe) {
        Err(Error::Input(InputError::NonFinite { index: 17, .. })) => {}
        other => panic!("{other:?}"),
    }
    let mut bad_f = s.f_prev.clone();
    bad_f[5] = f32::INFINITY;
    let inp = StepInput {
        f_prev: &bad_f,
        ..input(&s)
    };
    expect_input_error(rt.step(&inp, seeded, &mut x, &mut fe), "f_prev");

    let inp = StepInput {
        x_prev: &s.x_prev[..299],
        ..input(&s)
    };
    expect_input_error(rt.step(&inp, seeded, &mut x, &mut fe), "x_prev");
    expect_input_error(rt.step(&input(&s), seeded, &mut x[..10], &mut fe), "x_next");

    let mut small = Dynamics::new(&w, 100, 1).unwrap();
    expect_input_error(small.step(&input(&s), seeded, &mut x, &mut fe), "capacity");
    let tiny = StepInput {
        x_prev: &s.x_prev[..5],
        f_prev: &s.f_prev[..5 * f],
        x_last: &s.x_last[..5],
        f_last: &s.f_last[..5 * f],
        skeletons: &s.skeletons,
    };
    expect_input_error(
        rt.step(&tiny, seeded, &mut x[..5], &mut fe[..5 * f]),
        "at least",
    );

    let mut sk = s.skeletons;
    sk[2][3][0] = f32::NAN;
    let inp = StepInput {
        skeletons: &sk,
        ..input(&s)
    };
    expect_input_error(rt.step(&inp, seeded, &mut x, &mut fe), "skeleton");

    rt.step(&input(&s), seeded, &mut x, &mut fe).unwrap();
    let u = rt.used_anchors();
    let (p, l, t) = (u.prev.to_vec(), u.last.to_vec(), u.trunk.to_vec());
    let mut dup = p.clone();
    dup[1] = dup[0];
    let c = AnchorChoice::Given {
        prev: &dup,
        last: &l,
        trunk: &t,
    };
    expect_input_error(rt.step(&input(&s), c, &mut x, &mut fe), "repeated");
    let mut oob = l.clone();
    oob[0] = 300;
    let c = AnchorChoice::Given {
        prev: &p,
        last: &oob,
        trunk: &t,
    };
    expect_input_error(rt.step(&input(&s), c, &mut x, &mut fe), "out of range");
    let c = AnchorChoice::Given {
        prev: &p,
        last: &l,
        trunk: &t[1..],
    };
    expect_input_error(rt.step(&input(&s), c, &mut x, &mut fe), "anchors_trunk");
}

#[test]
fn earlier_steps_on_other_clouds_do_not_change_the_bits() {
    // The runtime keeps buffers (and its grids their last cell size) between steps;
    // none of that may leak into the results: a warm runtime that has just stepped
    // a denser and a sparser cloud gives the fresh runtime's bits.
    let (w, s) = setup(1200);
    let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let dense = table_scene(1200, c.feature_dim, 5);
    let mut sparse = table_scene(600, c.feature_dim, 6);
    for p in sparse.x_prev.iter_mut().chain(sparse.x_last.iter_mut()) {
        *p = [p[0] * 3.0, p[1] * 3.0, p[2]];
    }
    let squeeze = |v: &mut Vec<[f32; 3]>| {
        v.iter_mut()
            .for_each(|p| *p = [p[0] * 0.2, p[1] * 0.2, p[2]])
    };
    let mut dense = dense;
    squeeze(&mut dense.x_prev);
    squeeze(&mut dense.x_last);
    for precision in [MatmulPrecision::F32, MatmulPrecision::Bf16] {
        if !precision.available() {
            // Where the CPU has it (build.rs cfg), unavailable is a failure.
            #[cfg(hdvpd_host_amx_bf16)]
            panic!("the CPU has AMX-BF16 but {precision:?} is unavailable");
            eprintln!("skipped: the {precision:?} half of this test (this CPU lacks AMX-BF16)");
            continue;
        }
        let mut fresh = Dynamics::new(&w, 1200, 2).unwrap();
        fresh.set_matmul_precision(precision).unwrap();
        let want = run(&mut fresh, &s, AnchorChoice::Seeded(9));
        let mut warm = Dynamics::new(&w, 1200, 2).unwrap();
        warm.set_matmul_precision(precision).unwrap();
        run(&mut warm, &dense, AnchorChoice::Seeded(1));
        run(&mut warm, &sparse, AnchorChoice::Seeded(2));
        let got = run(&mut warm, &s, AnchorChoice::Seeded(9));
        assert_eq!(
            bits(&got.0, &got.1),
            bits(&want.0, &want.1),
            "{precision:?}"
        );
    }
}
