//! `hdvpd plan` on the shipped sample's grasp planning set and `hdvpd bench --stage
//! plan`: outputs written and consistent, deadline and selection options, bad
//! arguments rejected with one line.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::render::RgbImage;
use hdvpd_runtime::{StorageDtype, Weights};
use serde_json::Value;

fn hdvpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hdvpd"))
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hdvpd-plan-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn set() -> PathBuf {
    root().join("data/sample/planning/plan_grasp_000")
}

fn weights() -> PathBuf {
    root().join("weights/mujoco-small-interlacer.safetensors")
}

fn ok(cmd: &mut Command) -> String {
    let out: Output = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fails(cmd: &mut Command, needle: &str) {
    let out: Output = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "{cmd:?}: {err}");
    assert_eq!(err.trim().lines().count(), 1, "{cmd:?}: {err}");
    assert!(
        err.contains(needle),
        "{cmd:?}: expected `{needle}` in {err}"
    );
}

fn plan(out: &Path, extra: &[&str]) -> Command {
    let mut c = hdvpd();
    c.arg("plan")
        .arg("--weights")
        .arg(weights())
        .arg("--set")
        .arg(set())
        .arg("--output")
        .arg(out)
        .args(extra);
    c
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn plan_ranks_every_candidate_and_writes_its_outputs() {
    let d = dir("full");
    let out = d.join("out");
    let stdout = ok(&mut plan(&out, &[]));
    assert!(stdout.contains("Spearman"), "{stdout}");
    let j = read_json(&out.join("plan.json"));
    assert_eq!(j["family"], "grasp");
    assert_eq!(j["candidates"], 7);
    assert_eq!(j["evaluated"], 7);
    assert_eq!(j["horizon"], 9);
    assert!(j["selection"]["particles"].as_u64().unwrap() > 0);
    let rows = j["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 7);
    let mut ranks: Vec<u64> = rows.iter().map(|r| r["rank"].as_u64().unwrap()).collect();
    ranks.sort();
    assert_eq!(ranks, (0..7).collect::<Vec<u64>>());
    // Ranks follow the predicted costs, and the best is rank 0.
    let cost = |k: usize| rows[k]["predicted_cost"].as_f64().unwrap();
    for a in 0..7 {
        for b in 0..7 {
            if rows[a]["rank"].as_u64() < rows[b]["rank"].as_u64() {
                assert!(cost(a) <= cost(b));
            }
        }
    }
    let best = j["best"].as_u64().unwrap() as usize;
    assert_eq!(rows[best]["rank"], 0);
    // Truth from the manifest: the sample's offsets 0-15 mm lift the can, 20-30 mm miss.
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(r["true_success"].as_bool().unwrap(), k < 4, "candidate {k}");
        assert!(r["true_cost"].as_f64().is_some());
    }
    let rho = &j["spearman"];
    assert!(rho.is_null() || rho.as_f64().unwrap().abs() <= 1.0);
    for png in ["plan.png", "best.png", "worst.png"] {
        let img = RgbImage::read_png(&out.join(png)).unwrap();
        assert!(img.width > 0 && img.height > 0);
    }
    for ply in ["best.ply", "worst.ply"] {
        let text = std::fs::read(out.join(ply)).unwrap();
        assert!(text.starts_with(b"ply"));
    }
    // A sphere around the selected can's centroid selects particles too (no ids used).
    let c: Vec<f64> = j["selection"]["centroid"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let sphere = format!("{},{},{},0.08", c[0], c[1], c[2]);
    let out2 = d.join("sphere");
    ok(&mut plan(&out2, &["--select-sphere", &sphere]));
    let j2 = read_json(&out2.join("plan.json"));
    assert!(j2["selection"]["by"].as_str().unwrap().contains("Sphere"));
    assert!(j2["selection"]["particles"].as_u64().unwrap() > 0);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_past_deadline_evaluates_nothing_and_says_so() {
    let d = dir("deadline");
    let out = d.join("out");
    ok(&mut plan(&out, &["--deadline-ms", "0"]));
    let j = read_json(&out.join("plan.json"));
    assert_eq!(j["evaluated"], 0);
    assert_eq!(j["deadline_hit"], true);
    assert!(j["best"].is_null());
    assert!(!out.join("best.png").exists());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bad_plan_arguments_fail_with_one_line() {
    let d = dir("bad");
    let out = d.join("out");
    fails(
        hdvpd()
            .args(["plan", "--weights"])
            .arg(weights())
            .arg("--set")
            .arg(d.join("nothing"))
            .arg("--output")
            .arg(&out),
        "manifest",
    );
    fails(&mut plan(&out, &["--goal", "NaN"]), "--goal");
    fails(&mut plan(&out, &["--deadline-ms=-1"]), "--deadline-ms");
    fails(&mut plan(&out, &["--particles", "1"]), "--particles");
    fails(&mut plan(&out, &["--select-box", "0,0,0,1,1"]), "6 numbers");
    fails(
        &mut plan(&out, &["--select-sphere", "5,5,5,0.01"]),
        "holds none",
    );
    let file = d.join("file");
    std::fs::write(&file, b"x").unwrap();
    fails(&mut plan(&file, &[]), "folder");
    // Nothing was written by the failures.
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bench_plan_stage_reports_candidates_without_allocations() {
    let d = dir("bench");
    let w = d.join("small.safetensors");
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    Weights::init(&cfg, 1, true)
        .save(&w, StorageDtype::F32, &HashMap::new())
        .unwrap();
    let stdout = ok(hdvpd()
        .args([
            "bench",
            "--stage",
            "plan",
            "--particles",
            "1024",
            "--steps",
            "2",
            "--json",
            "--weights",
        ])
        .arg(&w));
    let j: Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(j["stage"], "plan");
    assert_eq!(j["particles"], 1024);
    assert_eq!(j["horizon"], 9);
    assert_eq!(j["allocs_per_candidate"].as_f64(), Some(0.0));
    let p50 = j["p50_ms"].as_f64().unwrap();
    let fit = j["candidates_per_500ms"].as_u64().unwrap();
    assert_eq!(fit, (500.0 / p50).floor() as u64);
    let _ = std::fs::remove_dir_all(&d);
}
