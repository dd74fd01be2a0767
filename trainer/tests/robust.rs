//! Bad numbers never reach the weights: run files are validated field by field, a
//! non-finite loss or gradient stops the run before the update (the last checkpoint
//! stays), `--resume` refuses a checkpoint holding NaN, and camera frames follow the
//! runtime's rules (no skew; one camera works).

mod common;

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;

use candle_core::{Device, Tensor};
use hdvpd_runtime::tensor_file::{read_f32, write_tensors, MappedFile, TensorData, TensorOut};
use hdvpd_runtime::Variant;
use hdvpd_trainer::data::synthetic_snippet;
use hdvpd_trainer::model::snippet_loss;
use hdvpd_trainer::optim::Schedule;
use hdvpd_trainer::train::{DataChoice, Engine, ModelChoice, Objective, RunConfig, Trainer};
use hdvpd_trainer::TrainError;

fn dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hdvpd-robust-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run_config(tag: &str) -> RunConfig {
    let d = dir(tag);
    let c = common::tiny(Variant::PerformerPct);
    let cfg = d.join("model.json");
    std::fs::write(&cfg, c.to_json()).unwrap();
    RunConfig {
        name: tag.into(),
        out_dir: d,
        seed: 1,
        steps: 3,
        batch: 1,
        predicted: 1,
        rays: 16,
        motion_rays: 0.0,
        workspace_rays: false,
        motion_clearance: 0.0,
        feature_change_penalty: 0.0,
        pose_supervision: 0.0,
        objective: Objective::default(),
        validate_every: None,
        validate_count: 32,
        step_weights: None,
        long_windows: None,
        schedule: Schedule::default(),
        weight_decay: 1e-3,
        grad_clip: 1.0,
        checkpoint_every: 1,
        threads: 1,
        engine: Engine::default(),
        budget_minutes: None,
        model: ModelChoice {
            preset: "small".into(),
            variant: "performer-pct".into(),
            particles: None,
            feature_dim: None,
            max_samples: None,
            workspace_min: None,
            workspace_max: None,
            kinematic_neighbors: None,
            render_kernels: None,
            encoder_channels: None,
            mlp_width: None,
            config_json: Some(cfg),
        },
        data: DataChoice::Synthetic {
            count: 2,
            width: 16,
            height: 16,
            push: 0.01,
        },
    }
}

const BASE: &str = r#"name = "x"
out_dir = "/nonexistent"
seed = 1
steps = 2
[model]
preset = "small"
variant = "interlacer"
[data]
kind = "synthetic"
count = 2
width = 16
height = 16
push = 0.01
"#;

#[test]
fn run_files_with_absurd_values_are_refused_with_the_field() {
    RunConfig::from_toml(BASE).unwrap();
    let with = |top: &str| format!("{top}\n{BASE}");
    let schedule = |rates: &str| {
        format!("[schedule]\nrates = {rates}\nbreakpoints = [10, 100]\nreference_steps = 1000\n")
    };
    let cases = [
        (with("weight_decay = nan"), "weight_decay"),
        (with("weight_decay = -1.0"), "weight_decay"),
        (with("grad_clip = nan"), "grad_clip"),
        (with("grad_clip = -1.0"), "grad_clip"),
        (with("motion_rays = nan"), "motion_rays"),
        (with("motion_rays = 1.5"), "motion_rays"),
        (with("motion_rays = -0.1"), "motion_rays"),
        (with("step_weights = [1.0, 1.0]"), "step_weights"),
        (
            with("step_weights = [1, 1, 1, 1, 1, 1, 1, -1]"),
            "step_weights[7]",
        ),
        (
            with("step_weights = [1, 1, 1, nan, 1, 1, 1, 1]"),
            "step_weights[3]",
        ),
        (
            with("step_weights = [0, 0, 0, 0, 0, 0, 0, 0]"),
            "step_weights",
        ),
        (with("grad_clip = inf"), "grad_clip"),
        (with("rays = 1000000000"), "rays"),
        (with("batch = 1000000000000"), "batch"),
        (with("predicted = 1000000000"), "predicted"),
        (with("threads = 1000000000000"), "threads"),
        (
            format!("{BASE}{}", schedule("[nan, 1e-4, 1e-5]")),
            "rates[0]",
        ),
        (
            format!("{BASE}{}", schedule("[1e-4, inf, 1e-5]")),
            "rates[1]",
        ),
        (
            format!("{BASE}{}", schedule("[1e-4, 1e-4, -1.0]")),
            "rates[2]",
        ),
        (BASE.replace("width = 16", "width = 7"), "multiple of 8"),
        (BASE.replace("push = 0.01", "push = nan"), "push"),
        (
            BASE.replace(
                "variant = \"interlacer\"",
                "variant = \"interlacer\"\nparticles = 1000000000000000",
            ),
            "particles",
        ),
        (
            BASE.replace(
                "variant = \"interlacer\"",
                "variant = \"interlacer\"\nmax_samples = 1000000000000",
            ),
            "max_samples",
        ),
    ];
    for (text, field) in cases {
        let e = RunConfig::from_toml(&text).unwrap_err().to_string();
        assert!(e.contains(field), "{field}: {e}");
    }
}

#[test]
fn endless_run_files_are_read_with_a_bound() {
    let out = Command::new(env!("CARGO_BIN_EXE_hdvpd-train"))
        .args(["train", "--config", "/dev/zero"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("limit of"), "{err}");
}

#[test]
fn a_training_run_beyond_the_memory_limit_is_refused_up_front() {
    let run = run_config("memory");
    let path = run.out_dir.join("run.toml");
    let model = run.model.config_json.clone().unwrap();
    std::fs::write(
        &path,
        BASE.replace(
            "out_dir = \"/nonexistent\"",
            &format!("out_dir = {:?}", run.out_dir),
        )
        .replace(
            "variant = \"interlacer\"",
            &format!("variant = \"performer-pct\"\nconfig_json = {model:?}"),
        ),
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_hdvpd-train"))
        .env("HDVPD_MEMORY_LIMIT", "1k")
        .args(["train", "--quiet", "--config"])
        .arg(&path)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("training run would need"), "{err}");
    assert!(!run.checkpoint_path(1).exists());
    std::fs::remove_dir_all(&run.out_dir).ok();
}

#[test]
fn a_non_finite_loss_stops_the_run_and_keeps_the_last_checkpoint() {
    let run = run_config("nan-loss");
    let out_dir = run.out_dir.clone();
    let mut t = Trainer::new(run.clone()).unwrap();
    t.train_step().unwrap();
    let good = run.checkpoint_path(1);
    t.save(&good).unwrap();
    let good_bytes = std::fs::read(&good).unwrap();

    // A parameter turned NaN (as a diverging run does) makes the loss NaN.
    let name = "renderer.mlp.2.bias";
    let var = t.params.var(name).unwrap();
    let shape = var.as_tensor().dims().to_vec();
    var.set(&Tensor::full(f32::NAN, shape, &Device::Cpu).unwrap())
        .unwrap();
    let e = t.run(true).unwrap_err();
    assert!(matches!(e, TrainError::NonFinite { step: 2, .. }), "{e}");
    assert!(e.to_string().contains("loss"), "{e}");
    assert_eq!(t.step, 1, "no update after a non-finite loss");
    // A checkpoint with NaN is never written.
    let e = t.save(&run.checkpoint_path(9)).unwrap_err();
    assert!(e.to_string().contains(name), "{e}");
    assert!(!run.checkpoint_path(2).exists());
    assert!(!run.checkpoint_path(9).exists());
    assert_eq!(std::fs::read(&good).unwrap(), good_bytes);

    // --resume from a checkpoint whose Adam moment holds NaN is refused.
    let file = MappedFile::open(&good).unwrap();
    let (st, meta) = file.parse().unwrap();
    let mut owned: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    let mut names: Vec<String> = st
        .names()
        .into_iter()
        .filter(|n| !n.starts_with("__pad"))
        .map(|n| n.to_string())
        .collect();
    names.sort();
    for n in names {
        let (shape, mut v) = read_f32(&st, &n).unwrap();
        if n == format!("adam.m.{name}") {
            v[0] = f32::NAN;
        }
        owned.push((n, shape, v));
    }
    let tensors: Vec<TensorOut> = owned
        .iter()
        .map(|(n, s, v)| TensorOut {
            name: n.clone(),
            shape: s.clone(),
            data: TensorData::F32(v),
        })
        .collect();
    let bad = out_dir.join("bad.safetensors");
    let meta: HashMap<String, String> = meta;
    write_tensors(&bad, &tensors, &meta).unwrap();
    let e = Trainer::resume(run.clone(), &bad)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains(&format!("adam.m.{name}")), "{e}");
    // The good checkpoint resumes.
    let r = Trainer::resume(run, &good).unwrap();
    assert_eq!(r.step, 1);
    std::fs::remove_dir_all(&out_dir).ok();
}

#[test]
fn one_camera_snippets_train_and_skewed_cameras_are_refused() {
    let c = common::tiny(Variant::Interlacer);
    let p = common::params(&c, candle_core::DType::F32);
    let mut sn = synthetic_snippet(3, 16, 16, 0.01, 0);
    for f in &mut sn.frames {
        f.truncate(1);
    }
    sn.check(3).unwrap();
    let out = snippet_loss(&p, &sn, 1, 16, 0, true).unwrap();
    assert!(out.loss.to_scalar::<f32>().unwrap().is_finite());
    sn.frames[0][0].k[0][1] = 0.1;
    let e = sn.check(3).unwrap_err().to_string();
    assert!(e.contains("camera 0") || e.contains("K ="), "{e}");
}
