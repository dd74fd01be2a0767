//! The trainer's renderer and the runtime's compute the same image: identical sample
//! placement (the runtime's brute-force definition and its DDA) and colours within f32
//! rounding and the runtime's fast exp (normalized error ≤ 1e-4), for a state of
//! particles encoded from a synthetic scene.

use candle_core::{DType, Device, Tensor};
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::{Camera, Intrinsics};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::{Renderer, SampleParams, SamplePlacement, DEFAULT_GRID_CELLS};
use hdvpd_runtime::Weights;
use hdvpd_trainer::data::synthetic_snippet;
use hdvpd_trainer::dynamics::SceneState;
use hdvpd_trainer::encoder::EncodePlan;
use hdvpd_trainer::eval::render_frame;
use hdvpd_trainer::render::{place_samples, Occupancy, Ray};
use hdvpd_trainer::Params;

#[test]
fn trainer_and_runtime_render_the_same_image() {
    let mut c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    c.particles = 3000;
    let w = Weights::init(&c, 9, false);
    let p = Params::from_weights(&w, DType::F64).unwrap();
    let sn = synthetic_snippet(1, 40, 32, 0.0, 4);
    let plan = EncodePlan::build(&c, &sn.frames[0], c.particles, 1).unwrap();
    let pos = plan.positions.clone();
    let n = pos.len();
    let mut rng = hdvpd_runtime::rng::SplitMix64::new(2);
    let feats: Vec<f32> = (0..n * c.feature_dim)
        .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
        .collect();
    let state = SceneState {
        x: Tensor::from_vec(
            pos.iter().flatten().map(|&v| v as f64).collect::<Vec<_>>(),
            (n, 3),
            &Device::Cpu,
        )
        .unwrap(),
        f: Tensor::from_vec(
            feats.iter().map(|&v| v as f64).collect::<Vec<_>>(),
            (n, c.feature_dim),
            &Device::Cpu,
        )
        .unwrap(),
    };
    let r = &c.renderer;
    let params = SampleParams {
        near: r.near,
        far: r.far,
        step: r.step,
        offset: 0.5,
        max_samples: r.max_samples,
    };
    let mut placement = SamplePlacement::with_capacity(r.cell, DEFAULT_GRID_CELLS);
    placement.build(&pos).unwrap();
    let occ = Occupancy::new(&pos, r.cell);
    let pool = ThreadPool::new(1);
    let mut renderer = Renderer::new(&w, n, 1, DEFAULT_GRID_CELLS);
    // The trainer composites every sample: compare with the runtime's exact path.
    renderer.set_transmittance_cutoff(0.0).unwrap();
    for fr in &sn.frames[0] {
        // Placement: same kept candidates for every pixel's ray.
        let mut kept = vec![0u32; r.max_samples];
        let mut rays_with_samples = 0;
        for v in 0..fr.height {
            for u in 0..fr.width {
                let (dir, origin) = fr.ray(u, v);
                let mine = place_samples(&c, &occ, &Ray { origin, dir }, None);
                let m = placement.place_reference(origin, dir, &params, &mut kept);
                let theirs: Vec<f32> = kept[..m].iter().map(|&k| params.t(k as usize)).collect();
                assert_eq!(mine, theirs, "pixel ({u}, {v})");
                let m2 = placement.place(origin, dir, &params, &mut kept);
                assert_eq!(m, m2);
                rays_with_samples += (m > 0) as usize;
            }
        }
        assert!(rays_with_samples > fr.width * fr.height / 2);
        // Colours.
        let mine = render_frame(&p, &state, fr).unwrap();
        let camera = Camera {
            width: fr.width,
            height: fr.height,
            intrinsics: Intrinsics::from_matrix(0, fr.k).unwrap(),
            camera_to_world: fr.cam_to_world,
        };
        let mut rgb = vec![0f32; fr.width * fr.height * 3];
        let mut depth = vec![0f32; fr.width * fr.height];
        renderer
            .render(&pool, &camera, &pos, &feats, &mut rgb, &mut depth)
            .unwrap();
        let num: f64 = mine
            .iter()
            .zip(&rgb)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum();
        let den: f64 = rgb.iter().map(|b| (*b as f64 - 1.0).powi(2)).sum();
        let e = (num / den.max(1e-30)).sqrt();
        eprintln!("render parity: normalized error {e:.2e} (vs white), {rays_with_samples} rays with samples");
        assert!(den > 1.0, "the image is not just background");
        assert!(e < 1e-4, "trainer vs runtime render: {e:e}");
    }
}
