//! The trainer's encoder and the runtime's choose the same pixels from the same seed
//! (positions within 1e-5 m) and compute the same U-Net features (normalized error
//! ≤ 1e-4: f32 Winograd convolutions vs the trainer's f64), with and without
//! subsampling by replacement.

mod common;

use candle_core::DType;
use common::observations;
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::Encoder;
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::Weights;
use hdvpd_trainer::data::synthetic_snippet;
use hdvpd_trainer::encoder::{encode, EncodePlan};
use hdvpd_trainer::Params;

#[test]
fn trainer_and_runtime_encode_the_same_particles() {
    let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    let mut w = Weights::init(&c, 21, false);
    w.round_to_f16();
    let p = Params::from_weights(&w, DType::F64).unwrap();
    p.he_init_encoder().unwrap();
    let w = p.to_weights().unwrap(); // the runtime sees the same (He-scaled) weights
    let sn = synthetic_snippet(1, 40, 32, 0.0, 6);
    let frames = &sn.frames[0];
    let obs = observations(frames);
    let pool = ThreadPool::new(1);
    let mut enc = Encoder::new(&w, 32, 40, 2, 4000, 1);
    for (n, seed) in [(500usize, 3u64), (4000, 4)] {
        let plan = EncodePlan::build(&c, frames, n, seed).unwrap();
        let mine = encode(&p, frames, &plan).unwrap();
        let (mut pos, mut feats) = (vec![[0f32; 3]; n], vec![0f32; n * c.feature_dim]);
        let stats = enc.encode(&pool, &obs, seed, &mut pos, &mut feats).unwrap();
        assert_eq!(stats.with_replacement, n == 4000, "{stats:?}");
        for (i, (a, b)) in plan.positions.iter().zip(&pos).enumerate() {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-5, "particle {i}: {a:?} vs {b:?}");
            }
        }
        let f = mine.f.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let num: f64 = f
            .iter()
            .zip(&feats)
            .map(|(a, &b)| (a - b as f64).powi(2))
            .sum();
        let den: f64 = f.iter().map(|a| a * a).sum();
        let e = (num / den).sqrt();
        eprintln!("encoder parity N {n}: feature normalized error {e:.2e}");
        assert!(e < 1e-4, "features: {e:e}");
    }
}
