mod common;
use candle_core::DType;
use hdvpd_runtime::Variant;
use hdvpd_trainer::data::synthetic_snippet;
use hdvpd_trainer::model::snippet_loss;

/// Same parameters, snippet and seed → the same loss and gradients, bit for bit.
#[test]
fn forward_and_backward_are_deterministic() {
    let c = common::tiny(Variant::Interlacer);
    let p = common::params(&c, DType::F32);
    let sn = synthetic_snippet(3, 32, 24, 0.01, 1);
    let run = || {
        let l = snippet_loss(&p, &sn, 1, 64, 3, true).unwrap().loss;
        let g = l.backward().unwrap();
        let gs: Vec<u32> = p
            .names()
            .iter()
            .flat_map(|n| match g.get(p.get(n).unwrap()) {
                Some(t) => t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                None => vec![],
            })
            .map(f32::to_bits)
            .collect();
        (l.to_scalar::<f32>().unwrap().to_bits(), gs)
    };
    let (a, ga) = run();
    let (b, gb) = run();
    assert_eq!(a, b);
    assert!(ga == gb, "gradients differ between identical passes");
}
