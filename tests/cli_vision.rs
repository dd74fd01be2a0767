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
    // One convention (docs/model.md "Metrics"): workspace and full frame; an
    // observation directory has no object ids, so no moving-object score.
    assert!(out.contains("PSNR / SSIM: workspace "), "{out}");
    assert!(out.contains("moving – (no labels), full "), "{out}");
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
            "--reconstruct",
        ])
        .args(["--episode", episode, "--weights"])
        .arg(&weights)
        .arg("--output")
        .arg(&out_dir));
    assert!(stdout.contains("t=5: dynamics"), "{stdout}");
    assert!(stdout.contains("t=3 (input, reconstruction)"), "{stdout}");
    for region in ["workspace", "moving", "full"] {
        assert!(stdout.contains(&format!("{region:>9}: model")), "{stdout}");
    }
    let img = RgbImage::read_png(&out_dir.join("rollout.png")).unwrap();
    // 2 cameras × (truth, prediction, static) rows of 120×160, 2 columns, 2 px gaps.
    assert_eq!((img.width, img.height), (2 * 160 + 2, 6 * 120 + 5 * 2));
    // Every frame on its own: truth and model for the inputs (reconstruct) and the
    // predicted steps, static for the predicted steps, masks everywhere.
    let frame = |kind: &str, c: usize, t: usize| {
        let p = out_dir.join(format!("frames/{kind}_c{c}_t{t}.png"));
        RgbImage::read_png(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    };
    for c in 0..2 {
        for t in 3..7 {
            for kind in ["truth", "model", "masks"] {
                assert_eq!(
                    (frame(kind, c, t).width, frame(kind, c, t).height),
                    (160, 120)
                );
            }
        }
        for t in [5, 6] {
            // The strip's static row is the same image.
            assert_eq!(frame("static", c, t).width, 160);
        }
        assert!(!out_dir.join(format!("frames/static_c{c}_t3.png")).exists());
    }
    let log = std::fs::read_to_string(out_dir.join("rollout.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // Two reconstructions, then two predicted steps.
    assert_eq!(lines.len(), 4);
    let ts: Vec<_> = lines.iter().map(|l| l["t"].as_u64().unwrap()).collect();
    assert_eq!(ts, vec![3, 4, 5, 6]);
    assert_eq!(lines[0]["kind"], "input");
    assert_eq!(lines[2]["kind"], "predicted");
    let frame_px = 2 * 120 * 160;
    for l in &lines {
        let keys: &[&str] = if l["kind"] == "input" {
            &["model"]
        } else {
            &["model", "static"]
        };
        for who in keys {
            let s = &l[who];
            assert_eq!(s["full"]["pixels"].as_u64(), Some(frame_px), "{l}");
            let ws = s["workspace"]["pixels"].as_u64().unwrap();
            assert!(ws > frame_px / 4 && ws < frame_px, "{l}");
            for region in ["full", "workspace"] {
                let p = s[region]["psnr"].as_f64().unwrap();
                let q = s[region]["ssim"].as_f64().unwrap();
                assert!(p > 0.0 && p < 60.0 && q > -1.0 && q < 1.0, "{l}");
            }
            // The episode has ids and poses: the moving region is always reported
            // (null scores when nothing moved since the last input).
            let mv = &s["moving"];
            assert!(mv.is_object(), "{l}");
            assert_eq!(
                mv["pixels"].as_u64() == Some(0),
                mv["psnr"].is_null(),
                "{l}"
            );
        }
        assert_eq!(l["cameras"].as_array().unwrap().len(), 2, "{l}");
    }
    // push_00000 pushes the box from t=3 on: the last predicted step has moved pixels.
    assert!(
        lines[3]["model"]["moving"]["pixels"].as_u64().unwrap() > 0,
        "{log}"
    );
    // Object motion: every object, its particles picked at the last input (t=4), its
    // true displacement since then from the episode's poses.
    let ep = hdvpd_data::Episode::open(episode.as_ref()).unwrap();
    let (names, ref_poses) = (&ep.meta().objects, ep.object_poses(4).unwrap().unwrap());
    for l in &lines[2..] {
        let t = l["t"].as_u64().unwrap() as usize;
        let poses = ep.object_poses(t).unwrap().unwrap();
        let objects = l["objects"].as_array().unwrap();
        assert_eq!(objects.len(), names.len(), "{l}");
        for (o, (obj, name)) in objects.iter().zip(names).enumerate() {
            assert_eq!(obj["object"].as_str(), Some(name.as_str()), "{l}");
            for a in 0..3 {
                let truth = obj["true_m"][a].as_f64().unwrap();
                let want = (poses[o][a] - ref_poses[o][a]) as f64;
                assert!(
                    (truth - want).abs() < 1e-4,
                    "{name} axis {a}: {truth} vs {want}"
                );
            }
            let n = obj["particles"].as_u64().unwrap();
            assert_eq!(obj["model_m"].is_null(), n == 0, "{l}");
            if name == "box" {
                assert!(n > 0, "the pushed box has particles: {l}");
                let m = &obj["model_m"];
                assert!((0..3).all(|a| m[a].as_f64().unwrap().abs() < 1.0), "{l}");
            }
        }
    }
    let box_index = names.iter().position(|n| n == "box").unwrap();
    let box_true = &lines[3]["objects"][box_index]["true_m"];
    let moved = (0..3)
        .map(|a| box_true[a].as_f64().unwrap().powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(moved > 0.01, "push_00000's box moves > 1 cm by t=6: {log}");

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

/// The object oracle (evaluation-only upper baseline: labelled objects moved rigidly by
/// their true pose change) with the shipped model on a sample push: where the box has
/// moved (9.5 cm by t=7), moving its particles scores better on the overhead camera's
/// moving-object pixels than leaving them (measured +3.2 dB) and on its workspace
/// pixels (+0.5 dB); a wrong pose convention would smear the box instead.
#[test]
fn object_oracle_scores_the_true_object_motion() {
    let root = env!("CARGO_MANIFEST_DIR");
    let weights = format!("{root}/weights/mujoco-16k-interlacer.safetensors");
    let episode = format!("{root}/data/sample/episodes/push_00000.safetensors");
    let out_dir = tmp("object-oracle");
    let stdout = ok(hdvpd()
        .args([
            "rollout",
            "--horizon",
            "3",
            "--start",
            "3",
            "--object-oracle",
        ])
        .args([
            "--particles",
            "4096",
            "--episode",
            &episode,
            "--weights",
            &weights,
        ])
        .arg("--output")
        .arg(&out_dir));
    assert!(stdout.contains("object oracle"), "{stdout}");
    let log = std::fs::read_to_string(out_dir.join("rollout.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3, "{log}");
    // The overhead camera (camera 0) is static: its moving pixels are the box's. (The
    // wrist camera moves with the arm, so all its object pixels count as moving.)
    let last = &lines[2]["cameras"][0];
    let psnr = |who: &str, region: &str| last[who][region]["psnr"].as_f64().unwrap();
    assert!(
        psnr("object_oracle", "moving") > psnr("static", "moving") + 0.5,
        "{last}"
    );
    assert!(
        psnr("object_oracle", "workspace") > psnr("static", "workspace"),
        "{last}"
    );
    assert!(lines[2]["object_oracle"]["moving"]["psnr"].is_number());
    assert!(out_dir.join("frames/oracle_c0_t5.png").exists());
}
