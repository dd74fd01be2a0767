//! The shipped trained models still do what docs/results.md says they do: `hdvpd
//! rollout --reconstruct` on a sample episode scores the reconstructions and the first
//! predicted step on workspace pixels (docs/model.md, "Metrics") at least at a floor
//! set 0.7 dB under the value measured when the model shipped (the scores are
//! deterministic; the margin allows for other CPUs' rounding). A broken encoder,
//! dynamics, renderer or weights file falls far below it; a numerical change that
//! costs more than the margin fails too.

use std::path::{Path, PathBuf};
use std::process::Command;

/// (weights, episode, start, measured workspace PSNR at t0, t1, t+1 when shipped).
const SHIPPED: &[(&str, &str, usize, [f64; 3])] = &[
    (
        "weights/mujoco-16k-interlacer.safetensors",
        "data/sample/episodes/push_00001.safetensors",
        0,
        [17.85, 17.83, 22.26],
    ),
    (
        "weights/mujoco-small-interlacer.safetensors",
        "data/sample/episodes/push_00001.safetensors",
        0,
        [15.82, 15.67, 15.59],
    ),
];

/// How far under the shipped value a score may fall.
const MARGIN_DB: f64 = 0.7;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn workspace_psnr(line: &serde_json::Value) -> f64 {
    line["model"]["workspace"]["psnr"]
        .as_f64()
        .expect("workspace PSNR")
}

#[test]
fn shipped_models_reconstruct_and_predict_at_their_measured_quality() {
    for &(weights, episode, start, measured) in SHIPPED {
        let out: PathBuf = std::env::temp_dir().join(format!(
            "hdvpd-shipped-{}-{}",
            std::process::id(),
            Path::new(weights).file_stem().unwrap().to_string_lossy()
        ));
        let status = Command::new(env!("CARGO_BIN_EXE_hdvpd"))
            .args(["rollout", "--reconstruct", "--horizon", "1", "--start"])
            .arg(start.to_string())
            .arg("--weights")
            .arg(root().join(weights))
            .arg("--episode")
            .arg(root().join(episode))
            .arg("--output")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            status.status.success(),
            "{weights}: {}",
            String::from_utf8_lossy(&status.stderr)
        );
        let log = std::fs::read_to_string(out.join("rollout.jsonl")).unwrap();
        let lines: Vec<serde_json::Value> = log
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 3, "{log}");
        for (line, want) in lines.iter().zip(measured) {
            let got = workspace_psnr(line);
            eprintln!(
                "{weights} t={}: workspace {got:.2} dB (shipped {want})",
                line["t"]
            );
            assert!(
                got >= want - MARGIN_DB,
                "{weights}, {episode}, t={}: workspace PSNR {got:.2} dB < {want} − {MARGIN_DB}",
                line["t"]
            );
        }
        let _ = std::fs::remove_dir_all(&out);
    }
}
