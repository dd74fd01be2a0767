//! End-to-end vision CLI: synth-obs → encode (+ PLY) → render (PNG strip) → rollout;
//! bad inputs give one readable error line and exit code 1.

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::render::RgbImage;
use hdvpd_runtime::tensor_file::{read_f32, MappedFile};
use hdvpd_runtime::{StorageDtype, Weights};

fn hdvpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hdvpd"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hdvpd-cli-vision-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{:?} failed: {}",
        cmd,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn synth_encode_render_rollout() {
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let weights = tmp("small.safetensors");
    Weights::init(&cfg, 4, true)
        .save(&weights, StorageDtype::F32, &HashMap::new())
        .unwrap();
    let (obs0, obs1) = (tmp("obs0"), tmp("obs1"));
    for o in [&obs0, &obs1] {
        ok(hdvpd()
            .args(["synth-obs", "--height", "48", "--width", "64", "--output"])
            .arg(o));
    }
    let state = tmp("s0.safetensors");
    let ply = tmp("s0.ply");
    ok(hdvpd()
        .args([
            "encode",
            "--particles",
            "1500",
            "--threads",
            "2",
            "--weights",
        ])
        .arg(&weights)
        .arg("--obs")
        .arg(&obs0)
        .arg("--output")
        .arg(&state)
        .arg("--ply")
        .arg(&ply));
    let file = MappedFile::open(&state).unwrap();
    let (st, _) = file.parse().unwrap();
    let (sx, x) = read_f32(&st, "x").unwrap();
    let (sf, _) = read_f32(&st, "f").unwrap();
    assert_eq!((sx, sf), (vec![1500, 3], vec![1500, cfg.feature_dim]));
    assert!(x.iter().all(|v| v.is_finite()));
    let ply_text = std::fs::read_to_string(&ply).unwrap();
    assert!(ply_text.starts_with("ply\n") && ply_text.contains("element vertex 1500"));
    assert_eq!(ply_text.lines().count(), 1500 + 7 + cfg.feature_dim + 1);

    let png = tmp("r0.png");
    let out = ok(hdvpd()
        .args(["render", "--camera", "1", "--weights"])
        .arg(&weights)
        .arg("--state")
        .arg(&state)
        .arg("--obs")
        .arg(&obs0)
        .arg("--output")
        .arg(&png));
    assert!(out.contains("PSNR"), "{out}");
    let img = RgbImage::read_png(&png).unwrap();
    assert_eq!((img.width, img.height), (4 * 64 + 3 * 2, 48));

    let plan = tmp("plan.json");
    let sk: Vec<Vec<[f32; 3]>> = (0..4)
        .map(|t| {
            (0..26)
                .map(|j| [0.2 + 0.01 * j as f32, 0.2 + 0.02 * t as f32, 0.3])
                .collect()
        })
        .collect();
    std::fs::write(&plan, format!("{{\"skeletons\": {sk:?}}}")).unwrap();
    let roll = tmp("roll.png");
    ok(hdvpd()
        .args(["rollout", "--particles", "1000", "--weights"])
        .arg(&weights)
        .arg("--obs-prev")
        .arg(&obs0)
        .arg("--obs-last")
        .arg(&obs1)
        .arg("--plan")
        .arg(&plan)
        .arg("--output")
        .arg(&roll));
    let img = RgbImage::read_png(&roll).unwrap();
    // Rows: the last input, then 2 predicted steps; 4 columns on the first row.
    assert_eq!((img.width, img.height), (4 * 64 + 3 * 2, 3 * 48 + 2 * 2));
    assert!(roll.with_extension("ply").exists());

    // Errors: one line, exit code 1.
    let out = hdvpd()
        .args([
            "encode",
            "--obs",
            "/nonexistent-dir",
            "--output",
            "/tmp/x",
            "--weights",
        ])
        .arg(&weights)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.starts_with("hdvpd: error: reading") && err.trim().lines().count() == 1,
        "{err}"
    );
    let out = hdvpd()
        .args(["bench", "--stage", "paint", "--weights"])
        .arg(&weights)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown stage"));
}

/// The README's main job on a shipped sample episode: ground truth / prediction /
/// static rows per camera, a JSONL line per predicted step; bad requests are one line.
#[test]
fn rollout_of_a_sample_episode() {
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let weights = tmp("small-episode.safetensors");
    Weights::init(&cfg, 9, true)
        .save(&weights, StorageDtype::F16, &HashMap::new())
        .unwrap();
    let episode = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/data/sample/episodes/push_00000.safetensors"
    );
    let out_dir = tmp("episode-rollout");
    let stdout = ok(hdvpd()
        .args([
            "rollout",
            "--particles",
            "1024",
            "--horizon",
            "2",
            "--start",
            "3",
        ])
        .args(["--episode", episode, "--weights"])
        .arg(&weights)
        .arg("--output")
        .arg(&out_dir));
    assert!(stdout.contains("t=5: dynamics"), "{stdout}");
    let img = RgbImage::read_png(&out_dir.join("rollout.png")).unwrap();
    // 2 cameras × (truth, prediction, static) rows of 120×160, 2 columns, 2 px gaps.
    assert_eq!((img.width, img.height), (2 * 160 + 2, 6 * 120 + 5 * 2));
    let log = std::fs::read_to_string(out_dir.join("rollout.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    assert_eq!(
        (lines[0]["t"].as_u64(), lines[1]["t"].as_u64()),
        (Some(5), Some(6))
    );
    assert!(lines[0]["psnr"].as_f64().unwrap() > 5.0);

    // The episode has 10 steps: inputs 8, 9 leave nothing to predict.
    let out = hdvpd()
        .args(["rollout", "--start", "8", "--episode", episode, "--weights"])
        .arg(&weights)
        .arg("--output")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("nothing to predict") && err.trim().lines().count() == 1,
        "{err}"
    );
}
