//! Encoder pipeline: unprojection (hand example, round trip), validation errors,
//! subsampling rules, determinism, features equal the U-Net at the chosen pixels.

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::unet::UNet;
use hdvpd_runtime::encode::{
    render_view, rig_camera, Camera, Depth, Encoder, Intrinsics, Observation,
};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::{InputError, Weights};

fn small() -> Weights {
    Weights::init(
        &ModelConfig::preset(Preset::Small, Variant::Interlacer),
        9,
        true,
    )
}

#[test]
fn unprojection_matches_hand_computed_pinhole() {
    // Camera at (1, 2, 3), rotated 90° about z: camera x → world y, camera y → −world x.
    let cam = Camera {
        width: 8,
        height: 8,
        intrinsics: Intrinsics {
            fx: 100.0,
            fy: 50.0,
            cx: 3.0,
            cy: 2.0,
        },
        camera_to_world: [
            [0.0, -1.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 2.0],
            [0.0, 0.0, 1.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
    };
    // Pixel (u=5, v=1), depth 2: centre (5.5, 1.5) → camera ((5.5−3)·2/100, (1.5−2)·2/50, 2)
    // = (0.05, −0.02, 2) → world (1 + 0.02, 2 + 0.05, 3 + 2).
    let p = cam.unproject(5, 1, 2.0);
    let want = [1.02f32, 2.05, 5.0];
    for a in 0..3 {
        assert!((p[a] - want[a]).abs() < 1e-6, "{p:?} vs {want:?}");
    }
}

#[test]
fn project_unproject_round_trip() {
    let mut rng = SplitMix64::new(4);
    for c in 0..4 {
        let cam = rig_camera(c, 48, 64);
        for _ in 0..200 {
            let (u, v) = (rng.below(64), rng.below(48));
            let z = 0.2 + 1.7 * rng.next_f64() as f32;
            let w = cam.unproject(u, v, z);
            let (px, depth) = cam.project(w);
            assert!(
                (px[0] - (u as f32 + 0.5)).abs() < 1e-3,
                "{px:?} vs ({u}, {v})"
            );
            assert!((px[1] - (v as f32 + 0.5)).abs() < 1e-3);
            assert!((depth - z).abs() < 1e-5);
        }
    }
}

fn views(h: usize, w: usize) -> Vec<hdvpd_runtime::encode::SyntheticView> {
    (0..2).map(|c| render_view(&rig_camera(c, h, w))).collect()
}

fn obs(v: &[hdvpd_runtime::encode::SyntheticView]) -> Vec<Observation<'_>> {
    v.iter()
        .map(|v| Observation {
            camera: v.camera,
            rgb: &v.rgb,
            depth: Depth::Meters(&v.depth),
        })
        .collect()
}

#[test]
fn validation_errors_are_typed() {
    let weights = small();
    let pool = ThreadPool::new(1);
    let mut enc = Encoder::new(&weights, 48, 64, 2, 512, 2);
    let f = enc.feature_dim();
    let v = views(48, 64);
    let mut x = vec![[0f32; 3]; 512];
    let mut feat = vec![0f32; 512 * f];
    let mut run = |o: &[Observation<'_>]| enc.encode(&pool, o, 1, &mut x, &mut feat).unwrap_err();

    let mut o = obs(&v);
    o[1].rgb = &v[1].rgb[..100];
    assert!(matches!(
        run(&o),
        InputError::ImageSize {
            camera: 1,
            what: "RGB image",
            ..
        }
    ));
    let mut o = obs(&v);
    o[0].depth = Depth::Meters(&v[0].depth[..10]);
    assert!(matches!(
        run(&o),
        InputError::ImageSize {
            camera: 0,
            what: "depth image",
            ..
        }
    ));
    let mut o = obs(&v);
    o[0].camera.width = 60; // not divisible by 8
    assert!(matches!(run(&o), InputError::ImageNotDivisible { .. }));
    let mut o = obs(&v);
    o[0].camera.width = 72;
    assert!(matches!(run(&o), InputError::ImageTooLarge { .. }));
    let mut o = obs(&v);
    o[1].camera.intrinsics.fx = f32::NAN;
    assert!(matches!(run(&o), InputError::Intrinsics { camera: 1, .. }));
    let mut o = obs(&v);
    o[0].camera.camera_to_world[0][0] *= 1.5; // scaled, not rigid
    assert!(matches!(
        run(&o),
        InputError::NonRigidPose { camera: 0, .. }
    ));
    let mut o = obs(&v);
    o[0].camera.camera_to_world[0][0] = -o[0].camera.camera_to_world[0][0];
    o[0].camera.camera_to_world[1][0] = -o[0].camera.camera_to_world[1][0];
    o[0].camera.camera_to_world[2][0] = -o[0].camera.camera_to_world[2][0]; // reflection
    assert!(matches!(run(&o), InputError::NonRigidPose { .. }));
    let far = vec![2.5f32; 48 * 64];
    let mut o = obs(&v);
    o[1].depth = Depth::Meters(&far);
    assert!(matches!(
        run(&o),
        InputError::NoValidDepth { camera: 1, .. }
    ));
    assert!(matches!(run(&[]), InputError::CameraCount { .. }));
    // Valid depth, but all outside the workspace box.
    let high = vec![0.05f32; 48 * 64];
    let mut o = obs(&v);
    o.truncate(1);
    o[0].depth = Depth::Meters(&high);
    assert!(matches!(run(&o), InputError::NoPointsInWorkspace));
    // Every message is one readable line.
    let msg = run(&[]).to_string();
    assert!(!msg.contains('\n') && msg.contains("cameras"), "{msg}");
    let _ = &mut run;
    // Wrong output buffer sizes.
    let o = obs(&v);
    let mut small_f = vec![0f32; 3];
    let e = enc.encode(&pool, &o, 1, &mut x, &mut small_f).unwrap_err();
    assert!(matches!(e, InputError::Length { .. }));
    let mut big = vec![[0f32; 3]; 513];
    let mut big_f = vec![0f32; 513 * f];
    let e = enc.encode(&pool, &o, 1, &mut big, &mut big_f).unwrap_err();
    assert!(matches!(e, InputError::OverCapacity { .. }));
    // A pool larger than the encoder's per-thread scratch.
    let mut one = Encoder::new(&weights, 48, 64, 2, 512, 1);
    let e = one
        .encode(&ThreadPool::new(2), &o, 1, &mut x, &mut feat)
        .unwrap_err();
    assert!(e.to_string().contains("threads"), "{e}");
}

#[test]
fn encode_is_deterministic_subsamples_exactly_and_features_match_unet() {
    let weights = small();
    let f = weights.config().feature_dim;
    let (h, w) = (48, 64);
    let v = views(h, w);
    let o = obs(&v);
    let n = 1000;
    let mut results = Vec::new();
    for threads in [1, 2] {
        let pool = ThreadPool::new(threads);
        let mut enc = Encoder::new(&weights, h, w, 2, 8192, 2);
        let mut x = vec![[0f32; 3]; n];
        let mut feat = vec![0f32; n * f];
        let s = enc.encode(&pool, &o, 42, &mut x, &mut feat).unwrap();
        assert!(!s.with_replacement && s.in_workspace > n && s.particles == n);
        results.push((x, feat));
    }
    assert_eq!(results[0], results[1], "thread count changed the bits");
    let (x, feat) = &results[0];
    // Distinct candidates (without replacement), each inside the workspace box.
    let cfg = &weights.config().encoder;
    let mut keys: Vec<[u32; 3]> = x.iter().map(|p| p.map(f32::to_bits)).collect();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), n);
    assert!(x
        .iter()
        .all(|p| (0..3).all(|a| p[a] >= cfg.workspace_min[a] && p[a] <= cfg.workspace_max[a])));
    // Each particle is the unprojection of a pixel, and its features are the U-Net's
    // output there: find the pixel by brute force.
    let pool = ThreadPool::new(1);
    let mut nets: Vec<UNet> = Vec::new();
    for view in &v {
        let mut net = UNet::new(&weights, h, w, 2);
        net.run(&pool, &view.rgb, h, w);
        nets.push(net);
    }
    let mut out = vec![0f32; f];
    for i in (0..n).step_by(37) {
        let mut found = false;
        'search: for (c, view) in v.iter().enumerate() {
            for p in 0..h * w {
                let z = view.depth[p];
                if z > 0.0 && z <= 2.0 && view.camera.unproject(p % w, p / w, z) == x[i] {
                    nets[c].features_at(p / w, p % w, &mut out);
                    assert_eq!(
                        &feat[i * f..(i + 1) * f],
                        &out[..],
                        "features of particle {i}"
                    );
                    found = true;
                    break 'search;
                }
            }
        }
        assert!(found, "particle {i} is no pixel's unprojection");
    }
    // Another seed gives another sample.
    let mut enc = Encoder::new(&weights, h, w, 2, 8192, 2);
    let mut x2 = vec![[0f32; 3]; n];
    let mut f2 = vec![0f32; n * f];
    enc.encode(&pool, &o, 43, &mut x2, &mut f2).unwrap();
    assert_ne!(&x2, x);
}

#[test]
fn short_of_candidates_takes_all_then_draws_with_replacement() {
    let weights = small();
    let f = weights.config().feature_dim;
    let (h, w) = (16, 16);
    let v = views(h, w);
    let o = obs(&v);
    let pool = ThreadPool::new(2);
    let mut enc = Encoder::new(&weights, h, w, 2, 4096, 2);
    let n = 1000; // > 2·16·16 pixels
    let mut x = vec![[0f32; 3]; n];
    let mut feat = vec![0f32; n * f];
    let s = enc.encode(&pool, &o, 5, &mut x, &mut feat).unwrap();
    assert!(s.with_replacement);
    let m = s.in_workspace;
    assert!(m > 0 && m < n);
    // The first m are all candidates in order (distinct); the rest repeat them.
    let mut first: Vec<[u32; 3]> = x[..m].iter().map(|p| p.map(f32::to_bits)).collect();
    first.sort();
    first.dedup();
    assert_eq!(first.len(), m);
    for p in &x[m..] {
        assert!(first.binary_search(&p.map(f32::to_bits)).is_ok());
    }
    // u16 millimetre depth gives the same particles as the equivalent metres.
    let mm: Vec<Vec<u16>> = v
        .iter()
        .map(|v| {
            v.depth
                .iter()
                .map(|&z| (z * 1000.0).round() as u16)
                .collect()
        })
        .collect();
    let m_from_mm: Vec<Vec<f32>> = mm
        .iter()
        .map(|d| d.iter().map(|&z| z as f32 * 1e-3).collect())
        .collect();
    let o_mm: Vec<Observation<'_>> = v
        .iter()
        .zip(&mm)
        .map(|(v, d)| Observation {
            camera: v.camera,
            rgb: &v.rgb,
            depth: Depth::Millimeters(d),
        })
        .collect();
    let o_m: Vec<Observation<'_>> = v
        .iter()
        .zip(&m_from_mm)
        .map(|(v, d)| Observation {
            camera: v.camera,
            rgb: &v.rgb,
            depth: Depth::Meters(d),
        })
        .collect();
    let (mut xa, mut fa) = (vec![[0f32; 3]; 300], vec![0f32; 300 * f]);
    let (mut xb, mut fb) = (vec![[0f32; 3]; 300], vec![0f32; 300 * f]);
    enc.encode(&pool, &o_mm, 8, &mut xa, &mut fa).unwrap();
    enc.encode(&pool, &o_m, 8, &mut xb, &mut fb).unwrap();
    assert_eq!((xa, fa), (xb, fb));
}

#[test]
fn non_finite_and_far_depth_pixels_are_skipped_not_errors() {
    let weights = small();
    let f = weights.config().feature_dim;
    let (h, w) = (16, 16);
    let mut v = views(h, w);
    for (i, z) in v[0].depth.iter_mut().enumerate() {
        *z = match i % 4 {
            0 => f32::NAN,
            1 => f32::INFINITY,
            2 => 2.5, // beyond the 2 m mask
            _ => *z,
        };
    }
    let o = obs(&v);
    let pool = ThreadPool::new(1);
    let mut enc = Encoder::new(&weights, h, w, 2, 256, 1);
    let (mut x, mut feat) = (vec![[0f32; 3]; 256], vec![0f32; 256 * f]);
    let s = enc.encode(&pool, &o, 3, &mut x, &mut feat).unwrap();
    let valid_cam1 = v[1].depth.iter().filter(|&&z| z > 0.0 && z <= 2.0).count();
    let valid_cam0 = v[0].depth.iter().filter(|&&z| z > 0.0 && z <= 2.0).count();
    assert!(valid_cam0 <= h * w / 4);
    assert_eq!(s.valid_depth, valid_cam0 + valid_cam1);
    assert!(x.iter().flatten().chain(&feat).all(|v| v.is_finite()));
}
