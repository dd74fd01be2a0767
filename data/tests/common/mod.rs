//! Helpers shared by the tests: the shipped sample, and rewriting an episode with
//! changes (to make broken files on purpose).
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use hdvpd_format::tensor_file::{parse_bytes, write_tensors, TensorData, TensorOut};
use safetensors::tensor::Dtype;

pub fn sample_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("sample")
}

pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("hdvpd-data-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A tensor held in memory for rewriting: U8 stays U8, U16 depth becomes F32 metres,
/// F32 stays F32 (the writer has no U16).
pub enum Owned {
    U8(Vec<u8>),
    F32(Vec<f32>),
}

pub struct EpisodeParts {
    pub tensors: Vec<(String, Vec<usize>, Owned)>,
    pub meta: serde_json::Value,
}

pub fn read_parts(path: &Path) -> EpisodeParts {
    let bytes = std::fs::read(path).unwrap();
    let (st, metadata) = parse_bytes("test", &bytes).unwrap();
    let mut tensors = Vec::new();
    let mut names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
    names.sort();
    for name in names {
        let v = st.tensor(&name).unwrap();
        let data = match v.dtype() {
            Dtype::U8 => Owned::U8(v.data().to_vec()),
            Dtype::U16 => Owned::F32(
                v.data()
                    .chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]) as f32 * 1e-3)
                    .collect(),
            ),
            Dtype::F32 => Owned::F32(
                v.data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
            other => panic!("unexpected dtype {other:?}"),
        };
        tensors.push((name, v.shape().to_vec(), data));
    }
    let meta = serde_json::from_str(&metadata["hdvpd_episode"]).unwrap();
    EpisodeParts { tensors, meta }
}

impl EpisodeParts {
    pub fn write(&self, path: &Path) {
        let mut meta = self.meta.clone();
        if self
            .tensors
            .iter()
            .any(|(n, _, d)| n == "depth" && matches!(d, Owned::F32(_)))
        {
            meta["depth_unit"] = "m".into();
        }
        self.write_raw(path, &serde_json::to_string(&meta).unwrap());
    }

    pub fn write_raw(&self, path: &Path, meta_json: &str) {
        let outs: Vec<TensorOut> = self
            .tensors
            .iter()
            .map(|(n, s, d)| TensorOut {
                name: n.clone(),
                shape: s.clone(),
                data: match d {
                    Owned::U8(v) => TensorData::U8(v),
                    Owned::F32(v) => TensorData::F32(v),
                },
            })
            .collect();
        let meta = HashMap::from([("hdvpd_episode".to_string(), meta_json.to_string())]);
        write_tensors(path, &outs, &meta).unwrap();
    }

    pub fn remove(&mut self, name: &str) {
        self.tensors.retain(|(n, _, _)| n != name);
    }

    pub fn get_mut(&mut self, name: &str) -> (&mut Vec<usize>, &mut Owned) {
        let t = self.tensors.iter_mut().find(|(n, _, _)| n == name).unwrap();
        (&mut t.1, &mut t.2)
    }
}
