//! convert: a trainer checkpoint becomes a runtime weights file that validates,
//! with exact f32 values and f16 rounding error within half an ulp.

use candle_core::DType;
use hdvpd_export::convert::convert;
use hdvpd_runtime::{ModelConfig, Preset, StorageDtype, Variant, Weights};
use hdvpd_trainer::checkpoint;
use hdvpd_trainer::optim::AdamW;
use hdvpd_trainer::Params;

#[test]
fn checkpoint_converts_to_valid_weights_in_f32_and_f16() {
    let dir = std::env::temp_dir().join(format!("hdvpd-convert-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for v in [Variant::Interlacer, Variant::PerformerPct] {
        let c = ModelConfig::preset(Preset::Small, v);
        let p = Params::init(&c, 4, false, DType::F32).unwrap();
        let opt = AdamW::new(&p, 1e-3).unwrap();
        let ck = dir.join(format!("{}.ckpt.safetensors", v.name()));
        checkpoint::save(&ck, &p, &opt, 42, "{}").unwrap();
        let original = p.to_weights().unwrap();

        let out32 = dir.join("w32.safetensors");
        let r = convert(&ck, &out32, StorageDtype::F32).unwrap();
        assert_eq!(r.max_error(), 0.0);
        assert_eq!(r.params(), hdvpd_runtime::schema::parameter_count(&c));
        assert_eq!(r.step.as_deref(), Some("42"));
        let w = Weights::load(&out32).unwrap();
        assert_eq!(w.config(), &c);
        assert_eq!(w.metadata.get("hdvpd_step").map(String::as_str), Some("42"));
        // The runtime accepts what the exporter wrote.
        hdvpd_runtime::Dynamics::new(&w, 64, 1).unwrap();

        let out16 = dir.join("w16.safetensors");
        let r = convert(&ck, &out16, StorageDtype::F16).unwrap();
        assert_eq!(r.bytes(), 2 * r.params());
        for t in &r.tensors {
            let max_abs = original
                .get(&t.name)
                .iter()
                .fold(0f32, |m, x| m.max(x.abs()));
            assert!(
                t.max_error <= max_abs * 2f32.powi(-11) + 1e-7,
                "{}: {} vs |max| {}",
                t.name,
                t.max_error,
                max_abs
            );
        }
        assert!(
            r.max_error() > 0.0,
            "f16 rounding must show up in the report"
        );
    }
    // A file without a config is refused with a reason.
    let bad = dir.join("bad.safetensors");
    hdvpd_runtime::tensor_file::write_tensors(&bad, &[], &Default::default()).unwrap();
    let e = convert(&bad, &dir.join("x.safetensors"), StorageDtype::F32)
        .unwrap_err()
        .to_string();
    assert!(e.contains("hdvpd_config"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
