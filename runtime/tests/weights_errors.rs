//! Bad weights files get a clear typed error naming the problem, never a panic.

use std::collections::HashMap;

use hdvpd_runtime::config::{ModelConfig, Preset, Variant, METADATA_CONFIG_KEY};
use hdvpd_runtime::schema::schema;
use hdvpd_runtime::tensor_file::{serialize_tensors, TensorData, TensorOut};
use hdvpd_runtime::{StorageDtype, Weights, WeightsError};

fn config() -> ModelConfig {
    ModelConfig::preset(Preset::Small, Variant::PerformerPct)
}

/// Serializes the schema's tensors, letting `edit` change name/shape/data first.
fn file_with(
    edit: impl Fn(&str, &mut Vec<usize>, &mut Vec<f32>) -> bool,
    meta: Option<String>,
) -> Vec<u8> {
    let c = config();
    let w = Weights::init(&c, 1, false);
    let mut owned: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    for s in schema(&c) {
        let mut shape = s.shape.clone();
        let mut data = w.get(&s.name).to_vec();
        if edit(&s.name, &mut shape, &mut data) {
            owned.push((s.name.clone(), shape, data));
        }
    }
    let tensors: Vec<TensorOut> = owned
        .iter()
        .map(|(n, s, d)| TensorOut {
            name: n.clone(),
            shape: s.clone(),
            data: TensorData::F16(d),
        })
        .collect();
    let mut m = HashMap::new();
    if let Some(j) = meta.or(Some(c.to_json())) {
        m.insert(METADATA_CONFIG_KEY.to_string(), j);
    }
    serialize_tensors(&tensors, &m).unwrap()
}

const HEAD: &str = "dynamics.head.linear.weight";

#[test]
fn valid_file_round_trips_in_f16_and_f32() {
    let c = config();
    let mut w = Weights::init(&c, 5, false);
    let dir = std::env::temp_dir().join(format!("hdvpd-w-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for dtype in [StorageDtype::F16, StorageDtype::F32] {
        let p = dir.join(format!("{dtype:?}.safetensors"));
        w.save(&p, dtype, &HashMap::new()).unwrap();
        let back = Weights::load(&p).unwrap();
        if dtype == StorageDtype::F16 {
            w.round_to_f16();
        }
        assert_eq!(back.get(HEAD), w.get(HEAD));
        // Every tensor is 64-byte aligned in the file.
        let bytes = std::fs::read(&p).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let base = bytes.as_ptr() as usize;
        for (name, view) in st
            .tensors()
            .into_iter()
            .filter(|(n, _)| !n.starts_with("__pad"))
        {
            assert_eq!(
                (view.data().as_ptr() as usize - base) % 64,
                0,
                "{name} unaligned"
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn each_defect_has_its_own_error() {
    let ok = file_with(|_, _, _| true, None);
    assert!(Weights::from_bytes("ok", &ok).is_ok());

    let e = Weights::from_bytes("t", &ok[..ok.len() / 2]).unwrap_err();
    assert!(matches!(e, WeightsError::Corrupt { .. }), "truncated: {e}");
    let mut garbage = ok.clone();
    garbage[8..40].copy_from_slice(&[b'#'; 32]);
    assert!(matches!(
        Weights::from_bytes("g", &garbage).unwrap_err(),
        WeightsError::Corrupt { .. }
    ));
    assert!(matches!(
        Weights::from_bytes("e", &[]).unwrap_err(),
        WeightsError::Corrupt { .. }
    ));

    let missing = file_with(|n, _, _| n != HEAD, None);
    let e = Weights::from_bytes("m", &missing).unwrap_err();
    assert!(
        matches!(&e, WeightsError::MissingTensor { name } if name == HEAD),
        "{e}"
    );

    let shaped = file_with(
        |n, s, d| {
            if n == HEAD {
                s[1] += 1;
                d.extend(std::iter::repeat_n(0.0, s[0]));
            }
            true
        },
        None,
    );
    let e = Weights::from_bytes("s", &shaped).unwrap_err();
    assert!(
        matches!(&e, WeightsError::Shape { name, .. } if name == HEAD),
        "{e}"
    );
    assert!(e.to_string().contains(HEAD));

    let nan = file_with(
        |n, _, d| {
            if n == HEAD {
                d[3] = f32::NAN;
            }
            true
        },
        None,
    );
    let e = Weights::from_bytes("n", &nan).unwrap_err();
    assert!(
        matches!(&e, WeightsError::NonFinite { name, index: 3 } if name == HEAD),
        "{e}"
    );

    let no_config = {
        let t = vec![TensorOut {
            name: "x".into(),
            shape: vec![1],
            data: TensorData::F32(&[1.0]),
        }];
        serialize_tensors(&t, &HashMap::new()).unwrap()
    };
    assert!(matches!(
        Weights::from_bytes("c", &no_config).unwrap_err(),
        WeightsError::MissingConfig { .. }
    ));

    let mut bad_cfg = config();
    bad_cfg.dynamics.width = 0;
    let f = file_with(|_, _, _| true, Some(bad_cfg.to_json()));
    assert!(matches!(
        Weights::from_bytes("b", &f).unwrap_err(),
        WeightsError::Config { .. }
    ));
    let f = file_with(|_, _, _| true, Some("{\"feature_dim\": 3".into()));
    assert!(matches!(
        Weights::from_bytes("j", &f).unwrap_err(),
        WeightsError::Config { .. }
    ));

    // A tensor of the interlacer in a performer-pct file is not silently ignored.
    let extra = {
        let mut owned = Vec::new();
        let c = config();
        let w = Weights::init(&c, 1, false);
        for s in schema(&c) {
            owned.push((s.name.clone(), s.shape.clone(), w.get(&s.name).to_vec()));
        }
        owned.push((
            "dynamics.trunk.na.edge_mlp.0.bias".into(),
            vec![2],
            vec![0.0, 0.0],
        ));
        let t: Vec<TensorOut> = owned
            .iter()
            .map(|(n, s, d)| TensorOut {
                name: n.clone(),
                shape: s.clone(),
                data: TensorData::F32(d),
            })
            .collect();
        let mut m = HashMap::new();
        m.insert(METADATA_CONFIG_KEY.to_string(), c.to_json());
        serialize_tensors(&t, &m).unwrap()
    };
    assert!(matches!(
        Weights::from_bytes("x", &extra).unwrap_err(),
        WeightsError::UnexpectedTensor { .. }
    ));

    // Wrong dtype (integers where floats belong).
    let ints = {
        let c = config();
        let w = Weights::init(&c, 1, false);
        let specs = schema(&c);
        let zeros: Vec<u32> = vec![0; specs.iter().find(|s| s.name == HEAD).unwrap().numel()];
        let datas: Vec<Vec<f32>> = specs.iter().map(|s| w.get(&s.name).to_vec()).collect();
        let t: Vec<TensorOut> = specs
            .iter()
            .zip(&datas)
            .map(|(s, d)| TensorOut {
                name: s.name.clone(),
                shape: s.shape.clone(),
                data: if s.name == HEAD {
                    TensorData::U32(&zeros)
                } else {
                    TensorData::F32(d)
                },
            })
            .collect();
        let mut m = HashMap::new();
        m.insert(METADATA_CONFIG_KEY.to_string(), c.to_json());
        serialize_tensors(&t, &m).unwrap()
    };
    let e = Weights::from_bytes("d", &ints).unwrap_err();
    assert!(
        matches!(&e, WeightsError::Dtype { name, .. } if name == HEAD),
        "{e}"
    );

    let io = Weights::load(std::path::Path::new("/nonexistent/w.safetensors")).unwrap_err();
    assert!(matches!(io, WeightsError::Io { .. }));
}
