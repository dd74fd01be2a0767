//! `hdvpd inspect` on faults injected into copies of the sample's generated episodes,
//! the way the paper found real problems: a miscalibrated camera (extrinsics off by
//! 5 cm and 5°), a wrong exposure (one image at half brightness), an object that
//! appears from nowhere (a patch with its own colour and depth from step 8 on).
//!
//! `inspect_scores_faults_and_explains_them` always runs: outputs, threshold and
//! ordering, and the exposure fault raises its snippet's score above its clean
//! original with the darkened frame as the reason. `injected_faults_rank_at_the_top`
//! is the paper's claim — every fault above every clean snippet — and is ignored:
//! both shipped models' own errors are larger than these faults (docs/results.md,
//! "Dataset inspection"); run it with `--ignored` on a better model
//! (`HDVPD_INSPECT_WEIGHTS=PATH`; the default is the small model, for test time).

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{json, Value};

/// The model that inspects (`HDVPD_INSPECT_WEIGHTS` overrides it, relative to the repo).
const WEIGHTS: &str = "weights/mujoco-small-interlacer.safetensors";

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A safetensors file held in memory, with in-place access to a tensor's bytes.
struct Tensors {
    bytes: Vec<u8>,
    header: Value,
    data_start: usize,
}

impl Tensors {
    fn read(p: &Path) -> Self {
        let bytes = std::fs::read(p).unwrap();
        let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: Value = serde_json::from_slice(&bytes[8..8 + len]).unwrap();
        Tensors {
            bytes,
            header,
            data_start: 8 + len,
        }
    }

    fn shape(&self, name: &str) -> Vec<usize> {
        self.header[name]["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect()
    }

    fn dtype(&self, name: &str) -> &str {
        self.header[name]["dtype"].as_str().unwrap()
    }

    fn data(&mut self, name: &str) -> &mut [u8] {
        let off = &self.header[name]["data_offsets"];
        let (a, b) = (
            off[0].as_u64().unwrap() as usize,
            off[1].as_u64().unwrap() as usize,
        );
        &mut self.bytes[self.data_start + a..self.data_start + b]
    }

    fn f32_at(&mut self, name: &str, i: usize) -> f32 {
        f32::from_le_bytes(self.data(name)[4 * i..4 * i + 4].try_into().unwrap())
    }

    fn set_f32(&mut self, name: &str, i: usize, v: f32) {
        self.data(name)[4 * i..4 * i + 4].copy_from_slice(&v.to_le_bytes());
    }
}

/// Camera 0's camera-to-world pose turned 5° about world z and moved 5 cm along x,
/// at every step.
fn miscalibrate(t: &mut Tensors) {
    let [steps, cams, ..] = t.shape("extrinsics")[..] else {
        panic!()
    };
    let (s, c) = 5f32.to_radians().sin_cos();
    for step in 0..steps {
        let base = (step * cams) * 16;
        let m: Vec<f32> = (0..16).map(|i| t.f32_at("extrinsics", base + i)).collect();
        for col in 0..4 {
            let (x, y) = (m[col], m[4 + col]);
            let (nx, ny) = (c * x - s * y, s * x + c * y);
            t.set_f32(
                "extrinsics",
                base + col,
                nx + if col == 3 { 0.05 } else { 0.0 },
            );
            t.set_f32("extrinsics", base + 4 + col, ny);
        }
    }
}

/// Camera 0's image at `step` at half brightness.
fn underexpose(t: &mut Tensors, step: usize) {
    let [_, cams, h, w, _] = t.shape("rgb")[..] else {
        panic!()
    };
    let n = h * w * 3;
    let i = step * cams * n;
    for v in &mut t.data("rgb")[i..i + n] {
        *v /= 2;
    }
}

/// A 24×24 green patch 6 cm in front of the surface in camera 0 from `from` on.
fn apparition(t: &mut Tensors, from: usize) {
    let [steps, cams, h, w, _] = t.shape("rgb")[..] else {
        panic!()
    };
    assert_eq!(t.dtype("depth"), "U16", "the sample stores depth in mm");
    let (u0, v0) = (w / 2 - 12, h / 2 - 12);
    for step in from..steps {
        for v in v0..v0 + 24 {
            for u in u0..u0 + 24 {
                let p = (step * cams) * h * w + v * w + u;
                t.data("rgb")[3 * p..3 * p + 3].copy_from_slice(&[30, 210, 40]);
                let d = &mut t.data("depth")[2 * p..2 * p + 2];
                let mm = u16::from_le_bytes([d[0], d[1]]);
                d.copy_from_slice(&mm.saturating_sub(60).to_le_bytes());
            }
        }
    }
}

/// (copy of, name of the faulty copy, what breaks it)
type Fault = (&'static str, &'static str, fn(&mut Tensors));

/// Builds the faulty copy of the sample, runs `hdvpd inspect` and returns its JSON.
fn inspect_with_faults(tag: &str) -> Value {
    let src = root().join("data/sample");
    let d = std::env::temp_dir().join(format!("hdvpd-inspect-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("episodes")).unwrap();
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("manifest.json")).unwrap()).unwrap();
    let mut entries: Vec<Value> = manifest["episodes"].as_array().unwrap().clone();
    for e in &entries {
        let f = e["file"].as_str().unwrap();
        std::fs::copy(src.join(f), d.join(f)).unwrap();
    }
    let faults: [Fault; 3] = [
        ("push_00000", "fault_extrinsics", miscalibrate),
        ("grasp_00000", "fault_exposure", |t| underexpose(t, 8)),
        ("grasp_00001", "fault_apparition", |t| apparition(t, 8)),
    ];
    for (base, name, inject) in faults {
        let mut t = Tensors::read(&src.join(format!("episodes/{base}.safetensors")));
        inject(&mut t);
        let file = format!("episodes/{name}.safetensors");
        std::fs::write(d.join(&file), &t.bytes).unwrap();
        let mut e = entries
            .iter()
            .find(|e| e["file"].as_str().unwrap().contains(base))
            .unwrap()
            .clone();
        e["file"] = json!(file);
        e.as_object_mut().unwrap().remove("bytes");
        entries.push(e);
    }
    let files: Vec<Value> = entries.iter().map(|e| e["file"].clone()).collect();
    let m = json!({
        "format": "hdvpd-dataset", "format_version": 1,
        "episodes": entries, "splits": {"all": files},
    });
    std::fs::write(d.join("manifest.json"), serde_json::to_string(&m).unwrap()).unwrap();

    let out = d.join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_hdvpd"))
        .args(["inspect", "--weights"])
        .arg(root().join(std::env::var("HDVPD_INSPECT_WEIGHTS").unwrap_or_else(|_| WEIGHTS.into())))
        .arg("--dataset")
        .arg(&d)
        .arg("--output")
        .arg(&out)
        // Windows 0-3 and 6-9: the faults at step 8 are the second's first predicted step.
        .args(["--stride", "6"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    eprintln!("{stdout}");
    let j: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("inspect.json")).unwrap()).unwrap();
    assert!(out.join("histogram.png").is_file());
    let _ = std::fs::remove_dir_all(&d);
    j
}

fn score(s: &Value) -> f64 {
    s["score"].as_f64().unwrap()
}

fn file(s: &Value) -> String {
    s["episode"].as_str().unwrap().to_string()
}

fn snippet<'a>(j: &'a Value, name: &str, start: u64) -> &'a Value {
    j["snippets"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| file(s).contains(name) && s["start"].as_u64() == Some(start))
        .unwrap()
}

#[test]
fn inspect_scores_faults_and_explains_them() {
    let j = inspect_with_faults("explain");
    let snippets = j["snippets"].as_array().unwrap();
    // 8 episodes × windows 0-3 and 6-9.
    assert_eq!(snippets.len(), 16);
    for w in snippets.windows(2) {
        assert!(score(&w[0]) >= score(&w[1]), "not sorted by score");
    }
    let th = j["threshold"].as_f64().unwrap();
    assert!(th >= j["median"].as_f64().unwrap());
    let outliers = j["outliers"].as_array().unwrap();
    assert_eq!(
        outliers.len(),
        snippets.iter().filter(|s| score(s) > th).count()
    );
    for s in snippets {
        eprintln!("{:>6.2} {} ({})", score(s), file(s), s["start"]);
    }
    // The darkened frame (camera 0, step 8) is the exposure fault's reason, and it
    // scores above the same window of the clean original.
    let bad = snippet(&j, "fault_exposure", 6);
    let clean = snippet(&j, "grasp_00000", 6);
    assert_eq!(
        (bad["worst_camera"].as_u64(), bad["worst_step"].as_u64()),
        (Some(0), Some(8)),
        "{bad}"
    );
    assert!(score(bad) > score(clean), "{bad} vs {clean}");
}

#[test]
#[ignore = "the shipped model's errors exceed these faults; see docs/results.md"]
fn injected_faults_rank_at_the_top() {
    let j = inspect_with_faults("top");
    let clean_max = j["snippets"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| !file(s).contains("fault_"))
        .map(score)
        .fold(f64::MIN, f64::max);
    for name in ["fault_exposure", "fault_apparition", "fault_extrinsics"] {
        let s = snippet(&j, name, 6);
        assert!(
            score(s) > clean_max,
            "{name}: {} vs clean max {clean_max}",
            score(s)
        );
    }
}
