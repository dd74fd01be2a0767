//! End-to-end: weights → `hdvpd dynamics` on a state file → outputs; bad
//! files give one readable error line and exit code 1.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::tensor_file::{
    read_f32, read_indices, write_tensors, MappedFile, TensorData, TensorOut,
};
use hdvpd_runtime::{StorageDtype, Weights};

fn hdvpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hdvpd"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hdvpd-cli-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn write_state(path: &Path, n: usize, f: usize) {
    let s = table_scene(n, f, 3);
    let flat = |x: &[[f32; 3]]| x.iter().flatten().copied().collect::<Vec<f32>>();
    let (xp, xl) = (flat(&s.x_prev), flat(&s.x_last));
    let sk: Vec<f32> = s.skeletons.iter().flatten().flatten().copied().collect();
    let t = vec![
        TensorOut {
            name: "x_prev".into(),
            shape: vec![n, 3],
            data: TensorData::F32(&xp),
        },
        TensorOut {
            name: "f_prev".into(),
            shape: vec![n, f],
            data: TensorData::F32(&s.f_prev),
        },
        TensorOut {
            name: "x_last".into(),
            shape: vec![n, 3],
            data: TensorData::F32(&xl),
        },
        TensorOut {
            name: "f_last".into(),
            shape: vec![n, f],
            data: TensorData::F32(&s.f_last),
        },
        TensorOut {
            name: "skeleton".into(),
            shape: vec![3, 26, 3],
            data: TensorData::F32(&sk),
        },
    ];
    write_tensors(path, &t, &HashMap::new()).unwrap();
}

#[test]
fn init_then_dynamics_writes_outputs() {
    let w = tmp("w.safetensors");
    let config = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    Weights::init(&config, 4, false)
        .save(&w, StorageDtype::F16, &HashMap::new())
        .unwrap();
    let (inp, out) = (tmp("in.safetensors"), tmp("out.safetensors"));
    write_state(&inp, 500, 16);
    let o = hdvpd()
        .args(["dynamics", "--weights"])
        .arg(&w)
        .arg("--input")
        .arg(&inp)
        .arg("--output")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let file = MappedFile::open(&out).unwrap();
    let (st, _) = file.parse().unwrap();
    let (shape, x) = read_f32(&st, "x_next").unwrap();
    assert_eq!(shape, vec![500, 3]);
    assert!(x.iter().all(|v| v.is_finite()));
    assert_eq!(read_f32(&st, "f_next").unwrap().0, vec![500, 16]);
    let (_, trunk) = read_indices(&st, "anchors_trunk").unwrap().unwrap();
    assert_eq!(trunk.len(), (2 * 500 + 78usize).div_ceil(4));

    // Corrupt weights: one line on stderr, exit code 1.
    let bad = tmp("bad.safetensors");
    std::fs::write(&bad, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all").unwrap();
    let o = hdvpd()
        .args(["dynamics", "--weights"])
        .arg(&bad)
        .arg("--input")
        .arg(&inp)
        .arg("--output")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("not a valid safetensors file"), "{err}");
}
