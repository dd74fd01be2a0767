//! The `hdvpd-train` binary: a 2-step run from a TOML file writes the JSONL log and a
//! checkpoint with its metadata; eval reads it; bad input prints one line and exits 1.

use std::process::Command;

use hdvpd_trainer::checkpoint::Checkpoint;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hdvpd-train"))
}

#[test]
fn train_then_eval_from_a_run_file() {
    let dir = std::env::temp_dir().join(format!("hdvpd-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = dir.join("model.json");
    let mut c = hdvpd_runtime::ModelConfig::preset(
        hdvpd_runtime::Preset::Small,
        hdvpd_runtime::Variant::PerformerPct,
    );
    c.particles = 128;
    c.renderer.max_samples = 8;
    std::fs::write(&model, c.to_json()).unwrap();
    let run = dir.join("run.toml");
    std::fs::write(
        &run,
        format!(
            r#"name = "cli"
out_dir = "{out}"
seed = 3
steps = 2
batch = 1
predicted = 1
rays = 16
checkpoint_every = 1
[model]
preset = "small"
variant = "performer-pct"
config_json = "{model}"
[data]
kind = "synthetic"
count = 2
width = 16
height = 16
push = 0.01
"#,
            out = dir.display(),
            model = model.display()
        ),
    )
    .unwrap();
    let out = bin()
        .args(["train", "--quiet", "--config"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let log = std::fs::read_to_string(dir.join("cli.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2);
    let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    assert_eq!(first["step"], 1);
    assert!(first["loss"].as_f64().unwrap() > 0.0);
    assert_eq!(first["per_step"].as_array().unwrap().len(), 3);
    let ck = Checkpoint::load(&dir.join("cli-step0000002.safetensors")).unwrap();
    assert_eq!((ck.step, ck.adam_t), (2, 2));
    assert_eq!(ck.config, c);

    let out = bin()
        .args(["eval", "--count", "1", "--first", "5", "--config"])
        .arg(&run)
        .arg("--checkpoint")
        .arg(dir.join("cli-step0000002.safetensors"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3, "one score per timestep");
    assert!(lines[2]["score"]["psnr"].as_f64().unwrap() > 0.0);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_input_is_one_readable_line() {
    let out = bin()
        .args(["train", "--config", "/nonexistent/run.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.starts_with("hdvpd-train: /nonexistent/run.toml"),
        "{err}"
    );
    let dir = std::env::temp_dir().join(format!("hdvpd-cli-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let run = dir.join("bad.toml");
    std::fs::write(&run, "name = \"x\"\nsteps = 0\n").unwrap();
    let out = bin()
        .args(["train", "--config"])
        .arg(&run)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("run config"));
    std::fs::remove_dir_all(&dir).ok();
}
