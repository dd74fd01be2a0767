//! The native U-Net (runtime kernels forward, hand-written backward) against the
//! runtime's encoder (the same bits: same kernels, same order) and against the candle
//! trainer's autodiff in f64 (gradients of every encoder tensor, normalized error
//! ≤ 1e-4; candle's own gradients are checked against finite differences in
//! tests/gradients.rs).

mod common;

use candle_core::{DType, Device, Tensor};
use common::observations;
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::Encoder;
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::Weights;
use hdvpd_trainer::data::synthetic_snippet;
use hdvpd_trainer::encoder::{encode, EncodePlan};
use hdvpd_trainer::native::NativeEncoder;
use hdvpd_trainer::Params;

/// Small-preset weights with lively U-Net activations: He-scaled weights and random
/// (non-zero) biases, so that exact-zero pre-activations, where ReLU's derivative is
/// a convention, do not occur.
fn weights(c: &ModelConfig, seed: u64) -> Weights {
    let p = Params::init(c, seed, false, DType::F32).unwrap();
    p.he_init_encoder().unwrap();
    let mut r = SplitMix64::new(seed + 1);
    for n in p
        .names()
        .iter()
        .filter(|n| n.starts_with("encoder.") && n.ends_with(".bias"))
    {
        let v = p.var(n).unwrap();
        let len = v.as_tensor().elem_count();
        let b: Vec<f32> = (0..len)
            .map(|_| (r.next_f64() * 0.2 - 0.05) as f32)
            .collect();
        v.set(&Tensor::from_vec(b, len, &Device::Cpu).unwrap())
            .unwrap();
    }
    p.to_weights().unwrap()
}

#[test]
fn native_forward_is_the_runtime_encoder_bit_for_bit() {
    let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let w = weights(&c, 5);
    let p = Params::from_weights(&w, DType::F32).unwrap();
    // 80×64: level 3 is 10×8 (Winograd there too); 40×32: 5×4 (direct at level 3).
    for (width, height, threads) in [(80, 64, 2), (40, 32, 1)] {
        let sn = synthetic_snippet(1, width, height, 0.0, 6);
        let frames = &sn.frames[0];
        let n = 700;
        let plan = EncodePlan::build(&c, frames, n, 9).unwrap();
        let mut native = NativeEncoder::new(&p, threads).unwrap();
        let mine = native.encode(frames, &plan).unwrap();
        let mine: Vec<f32> = mine.f.flatten_all().unwrap().to_vec1().unwrap();
        let pool = ThreadPool::new(threads);
        let mut enc = Encoder::new(&w, height, width, frames.len(), n, threads);
        let (mut pos, mut feats) = (vec![[0f32; 3]; n], vec![0f32; n * c.feature_dim]);
        enc.encode(&pool, &observations(frames), 9, &mut pos, &mut feats)
            .unwrap();
        let same = mine
            .iter()
            .zip(&feats)
            .filter(|(a, b)| a.to_bits() == b.to_bits())
            .count();
        assert_eq!(
            same,
            feats.len(),
            "{width}×{height}: features differ from the runtime's"
        );
    }
}

/// max |a − b| / max(max |b|, 1e-3 · largest gradient of the set).
fn normalized(a: &[f64], b: &[f64], largest: f64) -> f64 {
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    let scale = b
        .iter()
        .map(|x| x.abs())
        .fold(0.0, f64::max)
        .max(1e-3 * largest);
    diff / scale
}

#[test]
fn native_gradients_match_candle_autodiff() {
    let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let w = weights(&c, 7);
    let p64 = Params::from_weights(&w, DType::F64).unwrap();
    let p32 = Params::from_weights(&w, DType::F32).unwrap();
    let sn = synthetic_snippet(2, 80, 64, 0.01, 3);
    let n = 1500;
    // Loss Σ_t Σ R_t ⊙ features_t over two timesteps (gradients accumulate over them).
    let mut native = NativeEncoder::new(&p32, 2).unwrap();
    let mut loss64 = Tensor::zeros((), DType::F64, &Device::Cpu).unwrap();
    let mut loss32 = Tensor::zeros((), DType::F32, &Device::Cpu).unwrap();
    for t in 0..2 {
        let frames = &sn.frames[t];
        let plan = EncodePlan::build(&c, frames, n, 40 + t as u64).unwrap();
        let mut r = SplitMix64::new(100 + t as u64);
        let rv: Vec<f64> = (0..n * c.feature_dim).map(|_| r.next_f64() - 0.5).collect();
        let r64 = Tensor::from_vec(rv.clone(), (n, c.feature_dim), &Device::Cpu).unwrap();
        let r32 = r64.to_dtype(DType::F32).unwrap();
        let s64 = encode(&p64, frames, &plan).unwrap();
        loss64 = (loss64 + (s64.f * r64).unwrap().sum_all().unwrap()).unwrap();
        let s32 = native.encode(frames, &plan).unwrap();
        loss32 = (loss32 + (s32.f * r32).unwrap().sum_all().unwrap()).unwrap();
    }
    let g64 = loss64.backward().unwrap();
    let g32 = loss32.backward().unwrap();
    let mine = native.backward(&g32).unwrap();
    let named = native.grad_tensors(&mine).unwrap();
    let reference: Vec<Vec<f64>> = named
        .iter()
        .map(|(name, _)| {
            g64.get(p64.get(name).unwrap())
                .unwrap_or_else(|| panic!("candle has no gradient for {name}"))
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        })
        .collect();
    let largest = reference
        .iter()
        .flatten()
        .map(|x| x.abs())
        .fold(0.0, f64::max);
    let mut worst = (0.0, String::new());
    let mut bad = false;
    for ((name, g), r) in named.iter().zip(&reference) {
        assert_eq!(g.elem_count(), r.len(), "{name}");
        let g: Vec<f64> = g
            .to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let e = normalized(&g, r, largest);
        if e > worst.0 {
            worst = (e, name.clone());
        }
        eprintln!("{name}: {e:.2e}");
        bad |= e > 1e-4;
    }
    assert!(!bad, "gradients differ (see above)");
    eprintln!(
        "native U-Net gradients vs candle f64: worst {:.2e} ({})",
        worst.0, worst.1
    );
    assert_eq!(named.len(), 34);
}

#[test]
fn native_gradients_do_not_depend_on_the_thread_count() {
    let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let w = weights(&c, 8);
    let p = Params::from_weights(&w, DType::F32).unwrap();
    let sn = synthetic_snippet(1, 80, 64, 0.0, 4);
    let frames = &sn.frames[0];
    let plan = EncodePlan::build(&c, frames, 900, 2).unwrap();
    let grads = |threads| {
        let mut native = NativeEncoder::new(&p, threads).unwrap();
        let s = native.encode(frames, &plan).unwrap();
        let loss = s.f.sqr().unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        native.backward(&g).unwrap()
    };
    assert_eq!(grads(1), grads(3));
}
