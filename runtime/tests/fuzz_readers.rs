//! Fuzz harness of the runtime's readers and of `Dynamics::step` / `Renderer` on
//! arbitrary states (docs/fuzzing.md): every mutated input must give `Ok` or a typed
//! error, never a panic, an abort or a hang.
//!
//! `cargo test --workspace --test fuzz_readers` runs a few hundred cases per target;
//! `HDVPD_FUZZ_SECONDS=300 cargo test --release --workspace --test fuzz_readers --
//! --nocapture --test-threads 1` runs each target for 5 minutes and prints the
//! executions and distinct errors. `HDVPD_FUZZ_DEBUG=1` prints the state and camera
//! of each `step_render` case (with `HDVPD_FUZZ_CASE=I`: one case).

mod fuzz_common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use fuzz_common::{replay_corpus, run, scratch_dir, Mutator, Outcome};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics, Skeleton, StateFile, StepInput};
use hdvpd_runtime::encode::files::{load_observations, read_skeleton_plan, save_observations};
use hdvpd_runtime::encode::{render_view, rig_camera, Camera};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::{Renderer, RgbImage};
use hdvpd_runtime::synthetic::{table_scene, Scene};
use hdvpd_runtime::tensor_file::{serialize_tensors, TensorData, TensorOut};
use hdvpd_runtime::Weights;

const WEIGHTS: &str = "../weights/mujoco-small-interlacer.safetensors";
const CORPUS: &str = "tests/fuzz_corpus";
/// Particles of the states the step and render targets mutate.
const N: usize = 48;
const CAPACITY: usize = 64;
const SIDE: usize = 16;

fn weights_bytes() -> Vec<u8> {
    std::fs::read(WEIGHTS).expect("shipped small weights")
}

fn weights() -> Weights {
    Weights::from_bytes(WEIGHTS, &weights_bytes()).unwrap()
}

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// One step on a runtime of capacity [`CAPACITY`]; Err for a typed error. A step that
/// succeeds must give finite outputs.
fn step(
    rt: &mut Dynamics,
    input: &StepInput<'_>,
    choice: AnchorChoice<'_>,
    f: usize,
) -> Result<(Vec<[f32; 3]>, Vec<f32>), String> {
    let n = input.x_last.len().min(CAPACITY * 4);
    let mut x = vec![[0f32; 3]; n];
    let mut fe = vec![0f32; n * f];
    rt.step(input, choice, &mut x, &mut fe).map_err(err)?;
    assert!(
        x.iter().flatten().chain(&fe).all(|v| v.is_finite()),
        "step returned Ok with non-finite outputs"
    );
    Ok((x, fe))
}

// ---------------------------------------------------------------- weights

fn weights_case(seed: &[u8], m: &mut Mutator) -> Outcome {
    let bytes = m.safetensors(seed);
    let result = Weights::from_bytes("fuzz.safetensors", &bytes)
        .map_err(err)
        .and_then(|w| {
            // A file that loads must build a runtime (or refuse it, typed) and step.
            if m.chance(4) {
                let mut rt = Dynamics::new(&w, CAPACITY, 1).map_err(err)?;
                let s = table_scene(N, w.config().feature_dim, 3);
                step(
                    &mut rt,
                    &s.step_input(),
                    AnchorChoice::Seeded(1),
                    w.config().feature_dim,
                )?;
            }
            Ok(())
        });
    // The input saved is the header only (the corpus replays it over the shipped
    // file's data): the whole file is 0.5 MB.
    let header_len = fuzz_common::split_safetensors(&bytes)
        .map_or(bytes.len().min(64 << 10), |(h, _)| 8 + h.len());
    Outcome {
        result,
        input: bytes[..header_len.min(bytes.len())].to_vec(),
    }
}

#[test]
fn fuzz_weights() {
    run("weights", 1000, weights_bytes, |s, m| weights_case(s, m));
}

// ---------------------------------------------------------------- dynamics input

struct DynState {
    rt: Dynamics,
    f: usize,
    seeds: [Vec<u8>; 2],
}

fn dynamics_seed(f: usize, anchors: Option<[&[u32]; 3]>) -> Vec<u8> {
    let s = table_scene(N, f, 7);
    let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let (xp, xl) = (flat(&s.x_prev), flat(&s.x_last));
    let sk: Vec<f32> = s.skeletons.iter().flatten().flatten().copied().collect();
    let mut t = vec![
        TensorOut {
            name: "x_prev".into(),
            shape: vec![N, 3],
            data: TensorData::F32(&xp),
        },
        TensorOut {
            name: "f_prev".into(),
            shape: vec![N, f],
            data: TensorData::F32(&s.f_prev),
        },
        TensorOut {
            name: "x_last".into(),
            shape: vec![N, 3],
            data: TensorData::F32(&xl),
        },
        TensorOut {
            name: "f_last".into(),
            shape: vec![N, f],
            data: TensorData::F32(&s.f_last),
        },
        TensorOut {
            name: "skeleton".into(),
            shape: vec![3, 26, 3],
            data: TensorData::F16(&sk),
        },
    ];
    if let Some(a) = anchors {
        for (name, v) in ["anchors_prev", "anchors_last", "anchors_trunk"]
            .iter()
            .zip(a)
        {
            t.push(TensorOut {
                name: name.to_string(),
                shape: vec![v.len()],
                data: TensorData::U32(v),
            });
        }
    }
    serialize_tensors(&t, &HashMap::new()).unwrap()
}

fn dynamics_state() -> DynState {
    let w = weights();
    let f = w.config().feature_dim;
    let mut rt = Dynamics::new(&w, CAPACITY, 1).unwrap();
    let s = table_scene(N, f, 7);
    step(&mut rt, &s.step_input(), AnchorChoice::Seeded(5), f).unwrap();
    let u = rt.used_anchors();
    let (p, l, t) = (u.prev.to_vec(), u.last.to_vec(), u.trunk.to_vec());
    let seeds = [dynamics_seed(f, None), dynamics_seed(f, Some([&p, &l, &t]))];
    DynState { rt, f, seeds }
}

/// The reader of `hdvpd dynamics` (`dynamics::StateFile`, the CLI's), then one step.
fn read_dynamics_input(rt: &mut Dynamics, f: usize, bytes: &[u8]) -> Result<(), String> {
    let state = StateFile::parse("fuzz.safetensors", bytes, f)?;
    step(rt, &state.input(), state.anchor_choice(3), f).map(|_| ())
}

#[test]
fn fuzz_dynamics_input() {
    run("dynamics_input", 3000, dynamics_state, |s, m| {
        let seed = &s.seeds[m.below(2)];
        let bytes = m.safetensors(seed);
        Outcome {
            result: read_dynamics_input(&mut s.rt, s.f, &bytes),
            input: bytes,
        }
    });
}

// ---------------------------------------------------------------- step and render

struct StepState {
    rt: Dynamics,
    renderer: Renderer,
    pool: ThreadPool,
    f: usize,
    anchors: [Vec<u32>; 3],
}

fn step_state() -> StepState {
    let w = weights();
    let f = w.config().feature_dim;
    let mut rt = Dynamics::new(&w, CAPACITY, 1).unwrap();
    let s = table_scene(N, f, 11);
    step(&mut rt, &s.step_input(), AnchorChoice::Seeded(5), f).unwrap();
    let u = rt.used_anchors();
    let anchors = [u.prev.to_vec(), u.last.to_vec(), u.trunk.to_vec()];
    StepState {
        renderer: Renderer::try_new(&w, CAPACITY, 1, 1 << 16).unwrap(),
        pool: ThreadPool::new(1),
        rt,
        f,
        anchors,
    }
}

/// Finite and non-finite, tiny and huge values written into a state.
fn mutate_scene(s: &mut Scene, m: &mut Mutator) {
    for _ in 0..1 + m.below(4) {
        if s.x_prev.is_empty() || s.x_last.is_empty() || s.f_prev.is_empty() || s.f_last.is_empty()
        {
            break;
        }
        match m.below(9) {
            0 => {
                let i = m.below(s.x_prev.len());
                s.x_prev[i][m.below(3)] = m.float();
            }
            1 => {
                let i = m.below(s.x_last.len());
                s.x_last[i][m.below(3)] = m.float();
            }
            2 => {
                let i = m.below(s.f_prev.len());
                s.f_prev[i] = m.float();
            }
            3 => {
                let i = m.below(s.f_last.len());
                s.f_last[i] = m.float();
            }
            4 => {
                let t = m.below(3);
                s.skeletons[t][m.below(26)][m.below(3)] = m.float();
            }
            5 => {
                // Every particle at one point (degenerate neighbourhoods).
                let p = [m.float(), m.float(), m.float()];
                let p = if p.iter().all(|v| v.is_finite()) {
                    p
                } else {
                    [0.5; 3]
                };
                s.x_prev.iter_mut().for_each(|x| *x = p);
                s.x_last.iter_mut().for_each(|x| *x = p);
            }
            6 => {
                // Scaled far out (± the coordinate limit and beyond).
                let k = m.pick(&[1e3f32, 1e4, 2e4, 1e-30, -1.0]);
                for x in s.x_last.iter_mut().chain(s.x_prev.iter_mut()) {
                    x.iter_mut().for_each(|v| *v *= k);
                }
            }
            7 => {
                let f = s.f_last.len() / s.x_last.len().max(1);
                let keep = m.below(s.x_last.len() + 1);
                s.x_last.truncate(keep);
                if m.chance(2) {
                    s.f_last.truncate(keep * f);
                }
            }
            _ => {
                // Features scaled hugely (finite), overflowing activations.
                let k = m.pick(&[1e10f32, 1e30, -1e38, 0.0]);
                s.f_last.iter_mut().for_each(|v| *v *= k);
            }
        }
    }
}

fn step_render_case(st: &mut StepState, m: &mut Mutator) -> Outcome {
    let f = st.f;
    let n = if m.chance(8) {
        m.pick(&[0usize, 1, 2, CAPACITY, CAPACITY + 1])
    } else {
        N
    };
    let mut s = table_scene(n, f, m.rng.next_u64());
    if n > 0 {
        mutate_scene(&mut s, m);
    }
    let mut anchors = st.anchors.clone();
    let given = n == N && m.chance(3);
    if given {
        let a = &mut anchors[m.below(3)];
        match m.below(4) {
            0 if !a.is_empty() => {
                let i = m.below(a.len());
                a[i] = m.pick(&[u32::MAX, N as u32, 2 * N as u32 + 78, 0]);
            }
            1 if a.len() > 1 => a[1] = a[0],
            2 => a.truncate(m.below(a.len() + 1)),
            _ => a.push(m.rng.next_u64() as u32 % 300),
        }
    }
    let choice = if given {
        AnchorChoice::Given {
            prev: &anchors[0],
            last: &anchors[1],
            trunk: &anchors[2],
        }
    } else {
        AnchorChoice::Seeded(m.rng.next_u64())
    };
    let debug = std::env::var_os("HDVPD_FUZZ_DEBUG").is_some();
    if debug {
        eprintln!(
            "n {n} given {given} x_prev {:?} x_last {:?} skel {:?} anchors {:?}",
            s.x_prev, s.x_last, s.skeletons, anchors
        );
    }
    let mut result = step(&mut st.rt, &s.step_input(), choice, f).map(|_| ());
    if debug {
        eprintln!("step: {result:?}");
    }
    // Render the (mutated) state, from a camera that is sometimes broken too.
    if result.is_ok() || m.chance(2) {
        let mut cam: Camera = rig_camera(m.below(2), SIDE, SIDE);
        if m.chance(4) {
            match m.below(4) {
                0 => cam.intrinsics.fx = m.float(),
                1 => cam.intrinsics.cx = m.float(),
                2 => cam.camera_to_world[m.below(4)][m.below(4)] = m.float(),
                _ => cam.width = m.pick(&[0usize, 7, 9, 24]),
            }
        }
        if debug {
            eprintln!("render camera {cam:?}");
        }
        let (px, ft) = (&s.x_last, &s.f_last);
        let pixels = cam.width * cam.height;
        let mut rgb = vec![0f32; pixels * 3];
        let mut depth = vec![0f32; pixels];
        let r = st
            .renderer
            .prepare(px, ft)
            .and_then(|_| {
                st.renderer
                    .render(&st.pool, &cam, px, ft, &mut rgb, &mut depth)
            })
            .map(|_| ())
            .map_err(err);
        if r.is_ok() {
            assert!(
                rgb.iter().chain(&depth).all(|v| v.is_finite()),
                "render returned Ok with non-finite pixels: camera {cam:?}, |x| ≤ {:e}, |f| ≤ {:e}",
                px.iter().flatten().fold(0f32, |a, v| a.max(v.abs())),
                ft.iter().fold(0f32, |a, v| a.max(v.abs())),
            );
        }
        result = result.and(r);
    }
    Outcome {
        result,
        input: Vec::new(),
    }
}

#[test]
fn fuzz_step_render() {
    run("step_render", 3000, step_state, step_render_case);
}

// ---------------------------------------------------------------- observation folder

struct ObsState {
    seed_dir: PathBuf,
    case_dir: PathBuf,
    files: [(String, Vec<u8>); 3],
}

fn obs_state(name: &str) -> ObsState {
    let root = scratch_dir(name);
    let seed_dir = root.join("seed");
    let views: Vec<_> = (0..2)
        .map(|i| render_view(&rig_camera(i, SIDE, SIDE)))
        .collect();
    let v: Vec<(Camera, &[u8], &[f32])> = views
        .iter()
        .map(|v| (v.camera, &v.rgb[..], &v.depth[..]))
        .collect();
    save_observations(&seed_dir, &v).unwrap();
    let read = |n: &str| (n.to_string(), std::fs::read(seed_dir.join(n)).unwrap());
    ObsState {
        case_dir: root.join("case"),
        files: [
            read("cameras.json"),
            read("cam0_rgb.png"),
            read("cam1_depth.png"),
        ],
        seed_dir,
    }
}

fn copy_dir(from: &Path, to: &Path) {
    let _ = std::fs::remove_dir_all(to);
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

fn load_and_validate(dir: &Path) -> Result<(), String> {
    let views = load_observations(dir).map_err(err)?;
    for (i, v) in views.iter().enumerate() {
        v.observation().validate(i, SIDE, SIDE, 2.0).map_err(err)?;
    }
    Ok(())
}

#[test]
fn fuzz_observations() {
    run(
        "observations",
        800,
        || obs_state("observations"),
        |s, m| {
            copy_dir(&s.seed_dir, &s.case_dir);
            let which = m.below(3);
            let (name, seed) = &s.files[which];
            let bytes = if which == 0 {
                m.json_text(std::str::from_utf8(seed).unwrap())
            } else {
                m.png(seed)
            };
            std::fs::write(s.case_dir.join(name), &bytes).unwrap();
            Outcome {
                result: load_and_validate(&s.case_dir),
                input: bytes,
            }
        },
    );
}

// ---------------------------------------------------------------- PNG

fn png_read(path: &Path, bytes: &[u8]) -> Result<(), String> {
    std::fs::write(path, bytes).unwrap();
    let img = RgbImage::read_png(path).map_err(err)?;
    assert_eq!(img.data.len(), img.width * img.height * 3);
    Ok(())
}

#[test]
fn fuzz_png() {
    let make = || {
        let s = obs_state("png");
        let path = s.case_dir.with_file_name("fuzz.png");
        (s, path)
    };
    run("png", 1500, make, |(s, path), m| {
        let seed = &s.files[1 + m.below(2)].1;
        let bytes = m.png(seed);
        Outcome {
            result: png_read(path, &bytes),
            input: bytes,
        }
    });
}

// ---------------------------------------------------------------- skeleton plan

struct PlanState {
    path: PathBuf,
    seed: String,
    rt: Dynamics,
    f: usize,
}

fn plan_state() -> PlanState {
    let w = weights();
    let f = w.config().feature_dim;
    let s = table_scene(4, f, 2);
    let plan: Vec<Skeleton> = s
        .skeletons
        .iter()
        .chain(&s.skeletons[..2])
        .copied()
        .collect();
    let json = serde_json::json!({ "skeletons": plan }).to_string();
    PlanState {
        path: scratch_dir("plan").join("plan.json"),
        seed: json,
        rt: Dynamics::new(&w, CAPACITY, 1).unwrap(),
        f,
    }
}

fn plan_read(st: &mut PlanState, bytes: &[u8], run_step: bool) -> Result<(), String> {
    std::fs::write(&st.path, bytes).unwrap();
    let plan = read_skeleton_plan(&st.path).map_err(err)?;
    if run_step && plan.len() >= 3 {
        let mut s = table_scene(N, st.f, 4);
        s.skeletons = [plan[0], plan[1], plan[2]];
        step(&mut st.rt, &s.step_input(), AnchorChoice::Seeded(2), st.f)?;
    }
    Ok(())
}

#[test]
fn fuzz_skeleton_plan() {
    run("skeleton_plan", 1500, plan_state, |st, m| {
        let bytes = m.json_text(&st.seed.clone());
        let run_step = m.chance(4);
        Outcome {
            result: plan_read(st, &bytes, run_step),
            input: bytes,
        }
    });
}

// ---------------------------------------------------------------- corpus

/// The committed inputs (`tests/fuzz_corpus/`): earlier findings and the first input
/// of each error class of the recorded campaign, replayed through their readers.
#[test]
fn fuzz_corpus_replays() {
    let dir = Path::new(CORPUS);
    let mut dyn_state = dynamics_state();
    let n = replay_corpus(dir, "dynamics_input-", |b| {
        let _ = read_dynamics_input(&mut dyn_state.rt, dyn_state.f, b);
    });
    let tmp = scratch_dir("corpus");
    let png = tmp.join("c.png");
    let n2 = replay_corpus(dir, "png-", |b| {
        let _ = png_read(&png, b);
    });
    let mut plan = plan_state();
    let n3 = replay_corpus(dir, "skeleton_plan-", |b| {
        let _ = plan_read(&mut plan, b, true);
    });
    let obs = obs_state("corpus-observations");
    let n4 = replay_corpus(dir, "cameras-", |b| {
        copy_dir(&obs.seed_dir, &obs.case_dir);
        std::fs::write(obs.case_dir.join("cameras.json"), b).unwrap();
        let _ = load_and_validate(&obs.case_dir);
    });
    let w = weights_bytes();
    let n5 = replay_corpus(dir, "weights-header-", |b| {
        // Header-only entries: a mutated header over the shipped file's data.
        let (_, data) = fuzz_common::split_safetensors(&w).unwrap();
        let mut f = b.to_vec();
        f.extend_from_slice(data);
        let _ = Weights::from_bytes("corpus", &f);
    });
    eprintln!("corpus: {n} dynamics inputs, {n2} PNGs, {n3} plans, {n4} cameras.json, {n5} weights headers");
}

/// Finding of the recorded campaign (step_render, case 229): finite features of 1e38
/// rendered NaN pixels; now `Dynamics::step` and `Renderer::prepare` refuse features
/// beyond `limits::MAX_ABS_FEATURE` with a typed error naming the particle.
#[test]
fn fuzz_regression_huge_features_are_refused() {
    use hdvpd_runtime::limits::MAX_ABS_FEATURE;
    use hdvpd_runtime::InputError;
    let mut st = step_state();
    let f = st.f;
    let mut s = table_scene(N, f, 11);
    s.f_last[5 * f + 1] = 9.996e37;
    let e = step(&mut st.rt, &s.step_input(), AnchorChoice::Seeded(1), f).unwrap_err();
    assert!(e.contains("f_last: particle 5 has feature"), "{e}");
    let r = st.renderer.prepare(&s.x_last, &s.f_last);
    assert!(
        matches!(r, Err(InputError::FeatureOutOfRange { index: 5, .. })),
        "{r:?}"
    );
    // At the limit both still give finite outputs.
    s.f_last[5 * f + 1] = MAX_ABS_FEATURE;
    s.f_prev[3] = -MAX_ABS_FEATURE;
    step(&mut st.rt, &s.step_input(), AnchorChoice::Seeded(1), f).unwrap();
    st.renderer.prepare(&s.x_last, &s.f_last).unwrap();
    let cam = rig_camera(0, SIDE, SIDE);
    let (mut rgb, mut depth) = (vec![0f32; SIDE * SIDE * 3], vec![0f32; SIDE * SIDE]);
    st.renderer
        .render(&st.pool, &cam, &s.x_last, &s.f_last, &mut rgb, &mut depth)
        .unwrap();
    assert!(rgb.iter().chain(&depth).all(|v| v.is_finite()));
}

/// Finding of the recorded campaign (step_render, case 3967, a hang): 63 particles at
/// the origin and one at y = 1e-45 (a subnormal extent) made the neighbour grid's
/// cell search loop for ever (`cell * 1.01 == cell`). Run under the watchdog.
#[test]
fn fuzz_regression_subnormal_extent_does_not_hang() {
    run("regression_subnormal_extent", 1, step_state, |st, _| {
        let f = st.f;
        let mut s = table_scene(CAPACITY, f, 1);
        for x in s.x_prev.iter_mut().chain(s.x_last.iter_mut()) {
            *x = [0.0; 3];
        }
        s.x_last[48][1] = 1e-45;
        let mut knn = hdvpd_runtime::neighbors::KnnGrid::with_capacity(CAPACITY);
        knn.build(&s.x_last).unwrap();
        step(&mut st.rt, &s.step_input(), AnchorChoice::Seeded(1), f).unwrap();
        st.renderer.prepare(&s.x_last, &s.f_last).unwrap();
        let cam = rig_camera(0, SIDE, SIDE);
        let (mut rgb, mut depth) = (vec![0f32; SIDE * SIDE * 3], vec![0f32; SIDE * SIDE]);
        let r = st
            .renderer
            .render(&st.pool, &cam, &s.x_last, &s.f_last, &mut rgb, &mut depth);
        assert!(r.is_ok(), "{r:?}");
        Outcome {
            result: Ok(()),
            input: Vec::new(),
        }
    });
}
