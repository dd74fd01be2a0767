//! The runtime's dynamics step against the naive f64 reference on a *real encoded
//! state* (the shipped model encoding a sample episode), not only on random inputs:
//! there the same surface is seen at T−2 and T−1, neighbour distances nearly tie, and
//! the two agree only because both rank neighbours by the same rule (docs/model.md
//! §4.4: f32 `(dx·dx + dy·dy) + dz·dz`, then index). Bound as the random-input tests:
//! normalized error of Δx and Δf ≤ 1e-5 (measured 1.0e-6 / 2.6e-7; with the reference
//! ranking by f64 distance instead, 8.2e-4 / 3.8e-4 at these 4096 particles — it fails).

use std::path::Path;

use hdvpd_data::Episode;
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics, StepInput};
use hdvpd_runtime::encode::{Camera, Depth, Encoder, Intrinsics, Observation};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::reference::{dynamics_step, RefInput};
use hdvpd_runtime::Weights;

fn normalized_error(got: &[f64], want: &[f64]) -> f64 {
    let num: f64 = got.iter().zip(want).map(|(a, b)| (a - b).powi(2)).sum();
    let den: f64 = want.iter().map(|b| b * b).sum();
    (num / den.max(1e-300)).sqrt()
}

#[test]
fn step_on_an_encoded_state_matches_the_reference() {
    let root = env!("CARGO_MANIFEST_DIR");
    let w = Weights::load(Path::new(&format!(
        "{root}/weights/mujoco-small-interlacer.safetensors"
    )))
    .unwrap();
    let ep = Episode::open(Path::new(&format!(
        "{root}/data/sample/episodes/push_00001.safetensors"
    )))
    .unwrap();
    let (n, f) = (4096, w.config().feature_dim);
    let pool = ThreadPool::new(2);
    let mut enc = Encoder::new(&w, ep.height(), ep.width(), ep.cameras(), n, 2);
    // Steps 3, 4: the arm moves (the box starts moving at step 5).
    let mut states = Vec::new();
    for t in [3usize, 4] {
        let frames: Vec<(Camera, Vec<u8>, Vec<f32>)> = (0..ep.cameras())
            .map(|c| {
                let cam = ep.camera(t, c).unwrap();
                let camera = Camera {
                    width: ep.width(),
                    height: ep.height(),
                    intrinsics: Intrinsics::from_matrix(c, cam.k).unwrap(),
                    camera_to_world: cam.cam_to_world,
                };
                (
                    camera,
                    ep.rgb(t, c).unwrap().to_vec(),
                    ep.depth_m(t, c).unwrap(),
                )
            })
            .collect();
        let obs: Vec<Observation> = frames
            .iter()
            .map(|(camera, rgb, depth)| Observation {
                camera: *camera,
                rgb,
                depth: Depth::Meters(depth),
            })
            .collect();
        let (mut x, mut feat) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
        enc.encode(&pool, &obs, 7 + t as u64, &mut x, &mut feat)
            .unwrap();
        states.push((x, feat));
    }
    let skeletons = [
        ep.skeleton(3).unwrap(),
        ep.skeleton(4).unwrap(),
        ep.skeleton(5).unwrap(),
    ];
    let input = StepInput {
        x_prev: &states[0].0,
        f_prev: &states[0].1,
        x_last: &states[1].0,
        f_last: &states[1].1,
        skeletons: &skeletons,
    };
    let mut rt = Dynamics::new(&w, n, 2).unwrap();
    let (mut x_next, mut f_next) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
    rt.step(&input, AnchorChoice::Seeded(5), &mut x_next, &mut f_next)
        .unwrap();
    let used = rt.used_anchors();
    let (rx, rf) = dynamics_step(
        &w,
        &RefInput {
            x_prev: input.x_prev,
            f_prev: input.f_prev,
            x_last: input.x_last,
            f_last: input.f_last,
            skeletons: &skeletons,
            anchors: [used.prev, used.last, used.trunk],
        },
    );
    let last = input.x_last;
    let dx_got: Vec<f64> = (0..n * 3)
        .map(|i| x_next[i / 3][i % 3] as f64 - last[i / 3][i % 3] as f64)
        .collect();
    let dx_ref: Vec<f64> = (0..n * 3)
        .map(|i| rx[i / 3][i % 3] - last[i / 3][i % 3] as f64)
        .collect();
    let df_got: Vec<f64> = (0..n * f)
        .map(|i| f_next[i] as f64 - input.f_last[i] as f64)
        .collect();
    let df_ref: Vec<f64> = (0..n * f)
        .map(|i| rf.data[i] - input.f_last[i] as f64)
        .collect();
    let (ex, ef) = (
        normalized_error(&dx_got, &dx_ref),
        normalized_error(&df_got, &df_ref),
    );
    eprintln!("encoded state, n {n}: Δx err {ex:.2e}, Δf err {ef:.2e}");
    assert!(
        dx_ref.iter().any(|v| v.abs() > 1e-4),
        "reference predicts no motion"
    );
    assert!(ex < 1e-5 && ef < 1e-5, "Δx err {ex:e}, Δf err {ef:e}");
}
