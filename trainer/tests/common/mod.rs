//! Tiny models and inputs shared by the trainer's tests.
#![allow(dead_code)]

use candle_core::{DType, Device, Tensor, Var};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::{ModelConfig, Preset, Variant};
use hdvpd_trainer::dynamics::SceneState;
use hdvpd_trainer::Params;

/// A model small enough for f64 finite differences on 2 cores.
pub fn tiny(variant: Variant) -> ModelConfig {
    let mut c = ModelConfig::preset(Preset::Small, variant);
    c.feature_dim = 4;
    c.particles = 48;
    c.encoder.channels = [4, 6, 8, 8, 8, 6, 4, 4];
    let d = &mut c.dynamics;
    d.width = 8;
    d.key_dim = 4;
    d.value_dim = 6;
    d.ffn_dim = 12;
    d.trunk_blocks = 1;
    d.neighbors = 6;
    d.gnn.latent = 8;
    c.renderer.mlp_width = 8;
    c.renderer.max_samples = 12;
    c.renderer.neighbors = 6;
    c.validate().unwrap();
    c
}

pub fn params(c: &ModelConfig, dtype: DType) -> Params {
    Params::init(c, 11, false, dtype).unwrap()
}

/// Parameters whose gradient is zero by construction: a constant added to all
/// softmax logits (the edge MLP's output bias, the softmax block's key bias) cancels.
pub const SHIFT_INVARIANT: [&str; 2] = [".edge_mlp.1.bias", "kinematic_block.attn.k.bias"];

/// All parameters whose name starts with `prefix`, as (name, var) for gradcheck
/// (without the shift-invariant ones, which `invariant_vars` returns).
pub fn vars(p: &Params, prefix: &str) -> Vec<(String, Var)> {
    p.names()
        .iter()
        .filter(|n| n.starts_with(prefix) && !SHIFT_INVARIANT.iter().any(|s| n.ends_with(s)))
        .map(|n| (n.clone(), p.var(n).unwrap().clone()))
        .collect()
}

pub fn uniform(rows: usize, cols: usize, lo: f64, hi: f64, seed: u64) -> Vec<f64> {
    let mut r = SplitMix64::new(seed);
    (0..rows * cols)
        .map(|_| lo + (hi - lo) * r.next_f64())
        .collect()
}

pub fn var(rows: usize, cols: usize, lo: f64, hi: f64, seed: u64) -> Var {
    Var::from_tensor(
        &Tensor::from_vec(
            uniform(rows, cols, lo, hi, seed),
            (rows, cols),
            &Device::Cpu,
        )
        .unwrap(),
    )
    .unwrap()
}

/// A random scene state: n points in a 10 cm cube around (0.5, 0.5, 0.1).
pub fn state(n: usize, f: usize, seed: u64) -> (Var, Var) {
    let x: Vec<f64> = uniform(n, 3, -0.05, 0.05, seed)
        .chunks(3)
        .flat_map(|p| [p[0] + 0.5, p[1] + 0.5, p[2] + 0.1])
        .collect();
    let x = Var::from_tensor(&Tensor::from_vec(x, (n, 3), &Device::Cpu).unwrap()).unwrap();
    (x, var(n, f, -1.0, 1.0, seed + 1))
}

pub fn scene(x: &Var, f: &Var) -> SceneState {
    SceneState {
        x: x.as_tensor().clone(),
        f: f.as_tensor().clone(),
    }
}

/// The runtime's observation views of a trainer snippet's frames.
pub fn observations(
    frames: &[hdvpd_trainer::data::CameraFrame],
) -> Vec<hdvpd_runtime::encode::Observation<'_>> {
    use hdvpd_runtime::encode::{Camera, Depth, Intrinsics, Observation};
    frames
        .iter()
        .map(|fr| Observation {
            camera: Camera {
                width: fr.width,
                height: fr.height,
                intrinsics: Intrinsics::from_matrix(0, fr.k).unwrap(),
                camera_to_world: fr.cam_to_world,
            },
            rgb: &fr.rgb,
            depth: Depth::Meters(&fr.depth),
        })
        .collect()
}

/// max |a − b| / max |b|: the error of `a` against the reference `b`.
pub fn normalized(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    diff / b.iter().map(|x| x.abs()).fold(0.0, f64::max).max(1e-12)
}

/// A tensor's values as f64.
pub fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}
