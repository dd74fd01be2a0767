//! Absurd arguments and inputs: every one is a clean exit 1 with a one-line error,
//! before anything is allocated, and an existing output is left as it was.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::tensor_file::write_tensors;
use hdvpd_runtime::{StorageDtype, Weights};

fn hdvpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hdvpd"))
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hdvpd-robust-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Exit code 1, one line on stderr containing `needle`.
fn fails(cmd: &mut Command, needle: &str) -> String {
    let out: Output = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "{cmd:?}: {err}");
    assert_eq!(err.trim().lines().count(), 1, "{cmd:?}: {err}");
    assert!(err.starts_with("hdvpd: error: "), "{cmd:?}: {err}");
    assert!(
        err.contains(needle),
        "{cmd:?}: expected `{needle}` in {err}"
    );
    err
}

fn small_weights(d: &Path) -> PathBuf {
    let w = d.join("small.safetensors");
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    Weights::init(&cfg, 1, true)
        .save(&w, StorageDtype::F32, &HashMap::new())
        .unwrap();
    w
}

fn synth(d: &Path, name: &str) -> PathBuf {
    let o = d.join(name);
    let out = hdvpd()
        .args(["synth-obs", "--height", "48", "--width", "64", "--output"])
        .arg(&o)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    o
}

/// A weights file whose metadata holds `config` (no tensors: the config is refused
/// before any tensor is read).
fn weights_with_config(path: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let cfg = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let mut v: serde_json::Value = serde_json::from_str(&cfg.to_json()).unwrap();
    edit(&mut v);
    let meta = HashMap::from([
        ("hdvpd_config".to_string(), v.to_string()),
        ("hdvpd_format".to_string(), "1".to_string()),
    ]);
    write_tensors(path, &[], &meta).unwrap();
}

#[test]
fn rollout_episode_validates_before_touching_the_output() {
    let d = dir("rollout");
    let out = d.join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("rollout.jsonl"), "precious\n").unwrap();
    let weights = root().join("weights/mujoco-small-interlacer.safetensors");
    let episode = root().join("data/sample/episodes/push_00001.safetensors");
    let base = || {
        let mut c = hdvpd();
        c.arg("rollout")
            .arg("--weights")
            .arg(&weights)
            .arg("--episode")
            .arg(&episode)
            .arg("--output")
            .arg(&out);
        c
    };
    fails(base().args(["--particles", "1"]), "--particles 1");
    fails(
        base().args(["--horizon", "18446744073709551615"]),
        "horizon 18446744073709551615",
    );
    fails(
        base().args(["--start", "18446744073709551615"]),
        "leave nothing to predict",
    );
    fails(base().args(["--particles", "1000000000000"]), "--particles");
    fails(base().args(["--threads", "1000000000000"]), "thread count");
    // A file where the output folder should be is refused before any work.
    let file = d.join("file");
    std::fs::write(&file, "mine").unwrap();
    fails(
        hdvpd()
            .arg("rollout")
            .arg("--weights")
            .arg(&weights)
            .arg("--episode")
            .arg(&episode)
            .arg("--output")
            .arg(&file),
        "must be a folder",
    );
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "mine");
    assert_eq!(
        std::fs::read_to_string(out.join("rollout.jsonl")).unwrap(),
        "precious\n"
    );
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 1);
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn encode_keeps_the_old_state_when_an_output_is_bad() {
    let d = dir("encode");
    let w = small_weights(&d);
    let obs = synth(&d, "obs");
    let state = d.join("state.safetensors");
    std::fs::write(&state, b"old state").unwrap();
    let encode_n = |n: &str| {
        let mut c = hdvpd();
        c.args(["encode", "--particles", n, "--weights"])
            .arg(&w)
            .arg("--obs")
            .arg(&obs)
            .arg("--output")
            .arg(&state);
        c
    };
    let encode = || encode_n("256");
    // The PLY cannot be written (missing directory): the state is not replaced.
    fails(
        encode().arg("--ply").arg(d.join("no/such/dir/s.ply")),
        "s.ply",
    );
    // A device node as output is refused, not replaced by a regular file.
    fails(encode().arg("--ply").arg("/dev/null"), "not a regular file");
    assert_eq!(std::fs::read(&state).unwrap(), b"old state");
    for p in ["4611686018427387904", "1000000000000"] {
        fails(&mut encode_n(p), "--particles");
    }
    fails(
        encode().args(["--threads", "1000000000000"]),
        "thread count",
    );
    assert_eq!(std::fs::read(&state).unwrap(), b"old state");
    // No temp file is left behind anywhere.
    let names: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(!names.iter().any(|n| n.ends_with(".tmp")), "{names:?}");
    // A good run replaces both.
    let ply = d.join("s.ply");
    let out = encode().arg("--ply").arg(&ply).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_ne!(std::fs::read(&state).unwrap(), b"old state");
    assert!(std::fs::read_to_string(&ply).unwrap().starts_with("ply"));
    // A memory plan beyond the limit is refused before allocating.
    let rollout_plan = d.join("plan.json");
    let sk = vec![vec![[0.3f32, 0.4, 0.2]; 26]; 3];
    std::fs::write(&rollout_plan, format!("{{\"skeletons\": {sk:?}}}")).unwrap();
    fails(
        hdvpd()
            .env("HDVPD_MEMORY_LIMIT", "64M")
            .args(["rollout", "--particles", "1000000", "--weights"])
            .arg(&w)
            .arg("--obs-prev")
            .arg(&obs)
            .arg("--obs-last")
            .arg(&obs)
            .arg("--plan")
            .arg(&rollout_plan)
            .arg("--output")
            .arg(d.join("r.png")),
        "memory limit",
    );
    // Endless JSON input is read with a bound.
    fails(
        hdvpd()
            .args(["rollout", "--weights"])
            .arg(&w)
            .arg("--obs-prev")
            .arg(&obs)
            .arg("--obs-last")
            .arg(&obs)
            .args(["--plan", "/dev/zero", "--output"])
            .arg(d.join("r.png")),
        "limit of",
    );
    assert!(!d.join("r.png").exists());
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn synth_obs_and_bench_reject_absurd_sizes() {
    let d = dir("synth");
    let o = d.join("obs");
    for (args, needle) in [
        (vec!["--cameras", "0"], "--cameras 0"),
        (vec!["--width", "7"], "multiple of 8"),
        (vec!["--height", "100000", "--width", "100000"], "exceeds"),
    ] {
        fails(
            hdvpd().arg("synth-obs").args(args).arg("--output").arg(&o),
            needle,
        );
    }
    assert!(!o.exists());
    let w = root().join("weights/mujoco-small-interlacer.safetensors");
    fails(
        hdvpd().args(["bench", "--steps", "0", "--weights"]).arg(&w),
        "--steps 0",
    );
    // Weights that are not a regular file (a FIFO would block forever on open).
    let fifo = d.join("fifo");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    for p in [Path::new("/dev/zero"), fifo.as_path()] {
        fails(
            hdvpd().args(["bench", "--weights"]).arg(p),
            "not a regular file",
        );
    }
    fails(
        hdvpd()
            .args(["bench", "--particles", "1000000000000", "--weights"])
            .arg(&w),
        "--particles",
    );
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn absurd_configs_and_images_are_refused() {
    let d = dir("configs");
    let obs = synth(&d, "obs");
    let state = d.join("s.safetensors");
    let bad = d.join("bad.safetensors");
    type Edit = fn(&mut serde_json::Value);
    let cases: [(Edit, &str); 6] = [
        (
            |v| v["dynamics"]["trunk_blocks"] = 1_000_000_000.into(),
            "trunk_blocks",
        ),
        (
            |v| v["renderer"]["max_samples"] = 1_000_000_000_000u64.into(),
            "max_samples",
        ),
        (
            |v| v["particles"] = 1_000_000_000_000_000u64.into(),
            "particles",
        ),
        (|v| v["renderer"]["step"] = 1e-30.into(), "renderer.step"),
        (|v| v["renderer"]["cell"] = 1e-30.into(), "renderer.cell"),
        (
            |v| v["renderer"]["sigma_scale"] = (-100.0).into(),
            "sigma_scale",
        ),
    ];
    for (edit, needle) in cases {
        weights_with_config(&bad, edit);
        fails(
            hdvpd()
                .args(["encode", "--particles", "64", "--weights"])
                .arg(&bad)
                .arg("--obs")
                .arg(&obs)
                .arg("--output")
                .arg(&state),
            needle,
        );
    }
    // A PNG header claiming 60000×60000 is refused before its buffer is allocated.
    let w = small_weights(&d);
    let rgb = obs.join("cam0_rgb.png");
    let mut png = std::fs::read(&rgb).unwrap();
    // IHDR: 8-byte signature, length, "IHDR", width, height, …, CRC over type + data.
    png[16..20].copy_from_slice(&60000u32.to_be_bytes());
    png[20..24].copy_from_slice(&60000u32.to_be_bytes());
    let crc = crc32(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    std::fs::write(&rgb, &png).unwrap();
    fails(
        hdvpd()
            .args(["encode", "--weights"])
            .arg(&w)
            .arg("--obs")
            .arg(&obs)
            .arg("--output")
            .arg(&state),
        "60000×60000 exceeds",
    );
    // cameras.json that never ends.
    let obs2 = d.join("obs2");
    std::fs::create_dir_all(&obs2).unwrap();
    std::os::unix::fs::symlink("/dev/zero", obs2.join("cameras.json")).unwrap();
    fails(
        hdvpd()
            .args(["encode", "--weights"])
            .arg(&w)
            .arg("--obs")
            .arg(&obs2)
            .arg("--output")
            .arg(&state),
        "limit of",
    );
    assert!(!state.exists());
    std::fs::remove_dir_all(&d).ok();
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xEDB8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}
