//! Rules of docs/model.md §2 and §5 the trainer must keep: subsampling, unprojection, sample
//! placement; and the whole loss reaching every parameter (no silently cut graph).

mod common;

use candle_core::DType;
use common::*;
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::Variant;
use hdvpd_trainer::data::synthetic_snippet;
use hdvpd_trainer::encoder::{unproject, EncodePlan};
use hdvpd_trainer::model::snippet_loss;
use hdvpd_trainer::render::{candidate_count, place_samples, Occupancy, Ray};

#[test]
fn every_parameter_receives_a_gradient_from_the_loss() {
    for v in [Variant::Interlacer, Variant::PerformerPct, Variant::Gnn] {
        let c = tiny(v);
        let p = params(&c, DType::F64);
        p.he_init_encoder().unwrap(); // distinct per-pixel features, as in training
        let sn = synthetic_snippet(3, 16, 16, 0.01, 3);
        let g = snippet_loss(&p, &sn, 1, 32, 5, true)
            .unwrap()
            .loss
            .backward()
            .unwrap();
        for n in p.names() {
            let grad = g
                .get(p.get(n).unwrap())
                .unwrap_or_else(|| panic!("{}: no gradient for {n}", v.name()));
            let m = grad
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            if SHIFT_INVARIANT.iter().any(|s| n.ends_with(s)) {
                assert!(m < 1e-12, "{n}: shift-invariant parameter has gradient {m}");
            } else {
                assert!(m > 0.0, "{}: gradient of {n} is zero", v.name());
            }
        }
    }
}

#[test]
fn subsampling_without_and_with_replacement() {
    let mut c = tiny(Variant::Interlacer);
    let sn = synthetic_snippet(1, 16, 16, 0.0, 1);
    c.particles = 100;
    let plan = EncodePlan::build(&c, &sn.frames[0], 100, 9).unwrap();
    let mut px = plan.pixels.to_vec1::<u32>().unwrap();
    px.sort();
    px.dedup();
    assert_eq!(px.len(), 100, "≥ N valid points: drawn without replacement");
    let again = EncodePlan::build(&c, &sn.frames[0], 100, 9).unwrap();
    assert_eq!(
        again.pixels.to_vec1::<u32>().unwrap(),
        plan.pixels.to_vec1::<u32>().unwrap()
    );
    // More particles than valid pixels: every valid pixel once, then repeats.
    let plan = EncodePlan::build(&c, &sn.frames[0], 2000, 9).unwrap();
    let px = plan.pixels.to_vec1::<u32>().unwrap();
    let mut distinct = px.clone();
    distinct.sort();
    distinct.dedup();
    let valid = sn.frames[0]
        .iter()
        .map(|f| f.depth.iter().filter(|&&z| z > 0.0 && z <= 2.0).count())
        .sum::<usize>();
    assert_eq!(px.len(), 2000);
    assert!(
        distinct.len() <= valid && distinct.len() > valid / 2,
        "{} of {valid}",
        distinct.len()
    );
    assert_eq!(px[..distinct.len()].len(), distinct.len());
    // No valid depth at all is an error, not an empty state.
    let mut empty = sn.frames[0].clone();
    empty.iter_mut().for_each(|f| f.depth.fill(0.0));
    assert!(EncodePlan::build(&c, &empty, 10, 1).is_err());
}

#[test]
fn unprojection_inverts_the_pinhole_projection() {
    let sn = synthetic_snippet(1, 16, 16, 0.0, 1);
    let fr = &sn.frames[0][1];
    let m = fr.cam_to_world;
    for (u, v, z) in [(0usize, 0usize, 0.5f32), (7, 3, 1.2), (15, 15, 1.9)] {
        let w = unproject(fr, u, v, z);
        // world → camera with Rᵀ(w − t), then project.
        let d = [w[0] - m[0][3], w[1] - m[1][3], w[2] - m[2][3]];
        let c: Vec<f32> = (0..3)
            .map(|i| (0..3).map(|r| m[r][i] * d[r]).sum())
            .collect();
        assert!((c[2] - z).abs() < 1e-5);
        assert!((c[0] / c[2] * fr.k[0][0] + fr.k[0][2] - (u as f32 + 0.5)).abs() < 1e-3);
        assert!((c[1] / c[2] * fr.k[1][1] + fr.k[1][2] - (v as f32 + 0.5)).abs() < 1e-3);
        // The renderer's ray through the same pixel passes through the point at t = z.
        let (dir, o) = fr.ray(u, v);
        for a in 0..3 {
            assert!((o[a] + z * dir[a] - w[a]).abs() < 1e-4);
        }
    }
}

#[test]
fn no_candidate_within_one_cell_of_a_particle_is_skipped() {
    let c = tiny(Variant::Interlacer);
    let mut rng = SplitMix64::new(4);
    let pts: Vec<[f32; 3]> = (0..200)
        .map(|_| {
            [
                0.4 + 0.2 * rng.next_f64() as f32,
                0.4 + 0.2 * rng.next_f64() as f32,
                0.05 * rng.next_f64() as f32,
            ]
        })
        .collect();
    let occ = Occupancy::new(&pts, c.renderer.cell);
    let mut cfg = c.clone();
    cfg.renderer.max_samples = 10_000; // no cap: compare the whole kept set
    for i in 0..40 {
        let ray = Ray {
            origin: [0.5, -0.3, 0.6],
            dir: [(i as f32 - 20.0) * 0.01, 1.0, -0.7],
        };
        let kept = place_samples(&cfg, &occ, &ray, None);
        for k in 0..candidate_count(&cfg) {
            let t = cfg.renderer.near + (k as f32 + 0.5) * cfg.renderer.step;
            let q = [0, 1, 2].map(|a| ray.origin[a] + t * ray.dir[a]);
            let near = pts.iter().any(|p| {
                (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f32>().sqrt() < cfg.renderer.cell
            });
            if near {
                assert!(
                    kept.contains(&t),
                    "ray {i}: sample at t = {t} within a cell of a particle was skipped"
                );
            }
        }
        // front to back, capped at S_max with the default config
        let capped = place_samples(&c, &occ, &ray, None);
        assert!(capped.len() <= c.renderer.max_samples);
        assert_eq!(&kept[..capped.len()], &capped[..]);
        assert!(kept.windows(2).all(|w| w[0] < w[1]));
    }
    // Jittered samples stay inside their candidate interval.
    let mut jitter = SplitMix64::new(1);
    let ray = Ray {
        origin: [0.5, -0.3, 0.6],
        dir: [0.0, 1.0, -0.7],
    };
    for t in place_samples(&cfg, &occ, &ray, Some(&mut jitter)) {
        let k = ((t - cfg.renderer.near) / cfg.renderer.step).floor();
        assert!(k >= 0.0 && (k as usize) < candidate_count(&cfg));
    }
}

#[test]
fn episodes_of_the_shipped_sample_train() {
    use hdvpd_trainer::data::SnippetSource;
    use hdvpd_trainer::episodes::EpisodeSource;
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/sample");
    let src = EpisodeSource::open(&dir, "train", 3, 4).unwrap();
    assert!(src.len() >= 4);
    let sn = src.get(0).unwrap();
    sn.check(3).unwrap();
    assert_eq!(sn.frames[0].len(), 2, "two cameras");
    let c = tiny(Variant::Interlacer);
    let p = params(&c, DType::F32);
    let out = snippet_loss(&p, &sn, 1, 32, 1, true).unwrap();
    let l = out.loss.to_scalar::<f32>().unwrap();
    assert!(l.is_finite() && l > 0.0 && l < 1.0, "loss {l}");
    assert!(EpisodeSource::open(&dir, "no-such-split", 3, 1).is_err());
    assert!(src.get(10_000).is_err());
}

#[test]
fn motion_rays_come_from_the_moving_pixels_of_static_cameras() {
    use hdvpd_trainer::model::{moving_pixels, sample_rays_from, MOTION_COLOR_THRESHOLD};
    let max_depth = 3.0;
    let moved = synthetic_snippet(3, 32, 24, 0.05, 3);
    let still = synthetic_snippet(3, 32, 24, 0.0, 3);
    assert!(moving_pixels(&still.frames[2], &still.frames[1], max_depth).is_empty());
    let moving = moving_pixels(&moved.frames[2], &moved.frames[1], max_depth);
    assert!(!moving.is_empty(), "a pushed box changes pixels");
    let n = 32 * 24;
    // Brute force over both cameras: exactly the pixels whose target changed.
    let mut expect = Vec::new();
    for (c, (f, r)) in moved.frames[2].iter().zip(&moved.frames[1]).enumerate() {
        for i in 0..n {
            let (a, b) = (f.target(i, max_depth), r.target(i, max_depth));
            if (0..3).any(|k| (a[k] - b[k]).abs() > MOTION_COLOR_THRESHOLD) {
                expect.push(c * n + i);
            }
        }
    }
    assert_eq!(moving, expect);
    // A camera that moved contributes none: its pixels changed because it moved.
    let mut shifted = moved.frames[2].clone();
    shifted[0].cam_to_world[0][3] += 0.01;
    let only_second = moving_pixels(&shifted, &moved.frames[1], max_depth);
    assert!(only_second.iter().all(|&i| i >= n));
    assert_eq!(
        only_second,
        expect
            .iter()
            .copied()
            .filter(|&i| i >= n)
            .collect::<Vec<_>>()
    );

    // Drawn rays are those pixels' rays with their targets; none from an empty set.
    let (rays, target) = sample_rays_from(&moved.frames[2], &moving, 50, max_depth, 9);
    assert_eq!((rays.len(), target.len()), (50, 150));
    for (ray, t) in rays.iter().zip(target.chunks(3)) {
        let hit = moving.iter().any(|&i| {
            let f = &moved.frames[2][i / n];
            let p = i % n;
            let (dir, origin) = f.ray(p % f.width, p / f.width);
            dir == ray.dir && origin == ray.origin && f.target(p, max_depth)[..] == t[..]
        });
        assert!(hit, "ray not from a moving pixel");
    }
    assert!(sample_rays_from(&moved.frames[2], &[], 50, max_depth, 9)
        .0
        .is_empty());
}

#[test]
fn motion_rays_change_only_the_predicted_steps_loss() {
    use hdvpd_trainer::model::{snippet_loss_planned, Plans};
    let p = params(&tiny(Variant::Interlacer), DType::F32);
    let sn = synthetic_snippet(4, 16, 16, 0.05, 2);
    let loss = |motion| {
        let mut plans = Plans {
            motion_rays: motion,
            ..Plans::default()
        };
        snippet_loss_planned(&p, &sn, 2, 24, 7, false, &mut plans)
            .unwrap()
            .per_step
    };
    let (uniform, weighted) = (loss(0), loss(12));
    assert_eq!(
        uniform,
        snippet_loss(&p, &sn, 2, 24, 7, false).unwrap().per_step
    );
    assert_eq!(uniform[..2], weighted[..2], "inputs keep uniform rays");
    assert_ne!(uniform[2..], weighted[2..]);
}

#[test]
fn step_weights_weight_each_timesteps_mse() {
    use hdvpd_trainer::model::{snippet_loss_planned, Plans};
    let p = params(&tiny(Variant::Interlacer), DType::F64);
    let sn = synthetic_snippet(4, 16, 16, 0.05, 2);
    let loss = |w: &[f64]| {
        let mut plans = Plans {
            step_weights: w.to_vec(),
            ..Plans::default()
        };
        let l = snippet_loss_planned(&p, &sn, 2, 24, 7, false, &mut plans).unwrap();
        (l.loss.to_scalar::<f64>().unwrap(), l.per_step)
    };
    let (mean, per_step) = loss(&[]);
    assert!(per_step.iter().all(|&m| m > 0.0));
    let (equal, _) = loss(&[3.0; 4]);
    assert!((mean - equal).abs() < 1e-12 * mean, "{mean} vs {equal}");
    let w = [1.0, 0.5, 2.0, 4.0];
    let (weighted, same_steps) = loss(&w);
    assert_eq!(
        per_step, same_steps,
        "the weights change the loss, not the MSEs"
    );
    let want: f64 = w.iter().zip(&per_step).map(|(w, m)| w * m).sum::<f64>() / 7.5;
    assert!(
        (weighted - want).abs() < 1e-12 * want,
        "{weighted} vs {want}"
    );
    let mut plans = Plans {
        step_weights: vec![1.0; 3],
        ..Plans::default()
    };
    assert!(snippet_loss_planned(&p, &sn, 2, 24, 7, false, &mut plans).is_err());
}

/// Object-motion rays: of the moving pixels, those whose depth changed and whose
/// surface points lie farther than the clearance from the robot's skeleton chain (both
/// timesteps). Checked against f64 distances to the chain's segments, away from the
/// boundary.
#[test]
fn object_motion_pixels_drop_the_moving_pixels_near_the_skeleton_chain() {
    use hdvpd_runtime::config::SKELETON_POINTS;
    use hdvpd_trainer::model::{moving_pixels, object_motion_pixels, MOTION_DEPTH_CHANGE};
    let max_depth = 3.0;
    let sn = synthetic_snippet(3, 32, 24, 0.05, 3);
    let (frames, reference) = (&sn.frames[2], &sn.frames[1]);
    let moving = moving_pixels(frames, reference, max_depth);
    let skeletons = [&sn.skeleton[2], &sn.skeleton[1]];
    // A robot far away explains nothing.
    let far: [[f32; 3]; SKELETON_POINTS] = std::array::from_fn(|j| {
        let p = sn.skeleton[2][j];
        [p[0] + 10.0, p[1], p[2]]
    });
    let all = object_motion_pixels(&moving, frames, reference, [&far, &far], 0.05, max_depth);
    let depth_changed = |pixel: usize| {
        let (c, i) = (pixel / (32 * 24), pixel % (32 * 24));
        let (z, r) = (frames[c].depth[i], reference[c].depth[i]);
        let (vz, vr) = (z > 0.0 && z <= max_depth, r > 0.0 && r <= max_depth);
        if vz && vr {
            (z - r).abs() > MOTION_DEPTH_CHANGE
        } else {
            vz != vr
        }
    };
    let surfaces: Vec<usize> = moving
        .iter()
        .copied()
        .filter(|&p| depth_changed(p))
        .collect();
    assert!(
        !surfaces.is_empty() && surfaces.len() < moving.len(),
        "the box's faces change colour where the depth stays"
    );
    assert_eq!(all, surfaces);

    let clearance = 0.05f32;
    let kept = object_motion_pixels(&moving, frames, reference, skeletons, clearance, max_depth);
    assert!(
        !kept.is_empty() && kept.len() < surfaces.len(),
        "{} of {}",
        kept.len(),
        surfaces.len()
    );
    assert!(kept.windows(2).all(|w| w[0] < w[1]) && kept.iter().all(|i| moving.contains(i)));
    // f64: the pixel's points at both timesteps, their distance to both chains.
    let segments: &[(usize, usize)] = &[
        (0, 1),
        (1, 2),
        (2, 3),
        (3, 4),
        (4, 5),
        (5, 6),
        (6, 7),
        (7, 8),
        (8, 9),
        (8, 10),
        (8, 11),
        (8, 12),
    ];
    let dist = |p: [f64; 3], sk: &[[f32; 3]; SKELETON_POINTS]| -> f64 {
        let mut best = f64::INFINITY;
        for arm in 0..2 {
            for &(i, j) in segments {
                let a = sk[13 * arm + i].map(f64::from);
                let b = sk[13 * arm + j].map(f64::from);
                let ab: Vec<f64> = (0..3).map(|k| b[k] - a[k]).collect();
                let ap: Vec<f64> = (0..3).map(|k| p[k] - a[k]).collect();
                let len2: f64 = ab.iter().map(|v| v * v).sum();
                let t = if len2 > 0.0 {
                    (ap.iter().zip(&ab).map(|(u, v)| u * v).sum::<f64>() / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let d2: f64 = (0..3).map(|k| (ap[k] - t * ab[k]).powi(2)).sum();
                best = best.min(d2.sqrt());
            }
        }
        best
    };
    let n = 32 * 24;
    let mut checked = 0;
    for &pixel in &surfaces {
        let (c, i) = (pixel / n, pixel % n);
        let mut nearest = f64::INFINITY;
        for fr in [&frames[c], &reference[c]] {
            let z = fr.depth[i];
            if z > 0.0 && z <= max_depth {
                let (d, o) = fr.ray(i % fr.width, i / fr.width);
                let p: [f64; 3] = std::array::from_fn(|k| o[k] as f64 + z as f64 * d[k] as f64);
                nearest = nearest.min(dist(p, skeletons[0]).min(dist(p, skeletons[1])));
            }
        }
        if (nearest - clearance as f64).abs() < 1e-4 {
            continue;
        }
        checked += 1;
        assert_eq!(
            kept.contains(&pixel),
            nearest > clearance as f64,
            "pixel {pixel}: {nearest}"
        );
    }
    assert!(checked > surfaces.len() / 2);
    assert!(kept.iter().all(|&p| depth_changed(p)));
}

/// The feature-change penalty: the snippet reports mean(Δf²) of the rollout's feature
/// changes (checked against the states rolled out by hand, in f64), the loss adds
/// exactly λ times it, and the pixel MSEs do not change.
#[test]
fn the_feature_change_penalty_adds_lambda_times_the_mean_squared_feature_change() {
    use hdvpd_trainer::model::{encode_step, rollout, snippet_loss_planned, sub_seed, Plans};
    let p = params(&tiny(Variant::Interlacer), DType::F64);
    p.he_init_encoder().unwrap();
    let sn = synthetic_snippet(4, 16, 16, 0.05, 2);
    let (seed, predicted) = (7, 2);
    let loss = |lambda: f64| {
        let mut plans = Plans {
            feature_change_penalty: lambda,
            ..Plans::default()
        };
        snippet_loss_planned(&p, &sn, predicted, 24, seed, false, &mut plans).unwrap()
    };
    let (plain, penalized) = (loss(0.0), loss(2.5));
    assert_eq!(plain.per_step, penalized.per_step);
    assert_eq!(plain.feature_change, penalized.feature_change);
    let (l0, l1) = (
        plain.loss.to_scalar::<f64>().unwrap(),
        penalized.loss.to_scalar::<f64>().unwrap(),
    );
    let want = l0 + 2.5 * plain.feature_change;
    assert!((l1 - want).abs() <= 1e-12 * want, "{l1} vs {want}");

    // By hand: the same encode and rollout, Δf of each predicted step.
    let s0 = encode_step(&p, &sn, 0, seed).unwrap();
    let s1 = encode_step(&p, &sn, 1, seed).unwrap();
    let kin: Vec<_> = (2..2 + predicted).map(|t| sn.kinematic_points(t)).collect();
    let states = rollout(&p, s0, s1, &kin, sub_seed(seed, "rollout")).unwrap();
    let f = |t: usize| -> Vec<f64> { states[t].f.flatten_all().unwrap().to_vec1::<f64>().unwrap() };
    let mut total = 0.0;
    for t in 2..2 + predicted {
        let (a, b) = (f(t), f(t - 1));
        total += a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64;
    }
    let by_hand = total / predicted as f64;
    assert!(by_hand > 0.0);
    assert!(
        (plain.feature_change - by_hand).abs() <= 1e-12 * by_hand,
        "{} vs {by_hand}",
        plain.feature_change
    );
}

/// The synthetic push snippet with evaluation-only labels: the box's pixels (its
/// colours) carry id 1, everything else 0, and the box's pose moves `push` along +y per
/// step, unrotated.
fn labelled_push(steps: usize, push: f32, seed: u64) -> hdvpd_trainer::data::Snippet {
    use hdvpd_trainer::data::Labels;
    let mut sn = synthetic_snippet(steps, 16, 16, push, seed);
    let ids = sn
        .frames
        .iter()
        .map(|row| {
            row.iter()
                .map(|fr| {
                    fr.rgb
                        .chunks_exact(3)
                        .map(|c| u8::from(c[1] == 40 && c[2] == 30))
                        .collect()
                })
                .collect()
        })
        .collect();
    let poses = (0..steps)
        .map(|t| vec![[0.0, push * t as f32, 0.0, 1.0, 0.0, 0.0, 0.0]])
        .collect();
    sn.labels = Some(Labels {
        ids,
        poses,
        robot_id: 255,
    });
    sn
}

/// Pose supervision: object particles' targets are the last input's positions moved
/// with the object's true pose (here `push` along +y per step), background particles'
/// are where they were; the loss adds exactly μ · mean over the predicted steps of
/// (object mean + background mean of |x − target|²), checked against the rolled-out
/// states by hand in f64; the logged object motion is the RMS error and the RMS true
/// displacement; without labels the option is refused.
#[test]
fn pose_supervision_adds_mu_times_the_particles_squared_distance_to_their_true_motion() {
    use hdvpd_trainer::model::{
        encode_plan, encode_step, rollout, snippet_loss_planned, sub_seed, MotionTargets, Plans,
    };
    let p = params(&tiny(Variant::Interlacer), DType::F64);
    p.he_init_encoder().unwrap();
    let (push, seed, predicted) = (0.03f32, 7, 2);
    let sn = labelled_push(4, push, 2);
    let plan = encode_plan(&p, &sn, 1, seed).unwrap();
    let targets = MotionTargets::build(&sn, &plan, predicted)
        .unwrap()
        .unwrap();
    let pixels = plan.pixels.to_vec1::<u32>().unwrap();
    let labels = sn.labels.as_ref().unwrap();
    let is_box = |q: u32| {
        let (c, i) = (q as usize / 256, q as usize % 256);
        labels.ids[1][c][i] == 1
    };
    let boxes = pixels.iter().filter(|&&q| is_box(q)).count();
    assert!(boxes > 0 && boxes < pixels.len(), "{boxes} box particles");
    for (i, &q) in pixels.iter().enumerate() {
        let (w, x) = (targets.weights[i], plan.positions[i]);
        let n = if is_box(q) {
            boxes
        } else {
            pixels.len() - boxes
        };
        assert!(
            (w - 1.0 / n as f32).abs() < 1e-9,
            "weight {w} of particle {i}"
        );
        for k in 0..predicted {
            let dy = if is_box(q) {
                push * (k + 1) as f32
            } else {
                0.0
            };
            let want = [x[0], x[1] + dy, x[2]];
            let got = targets.targets[k][i];
            assert!(
                (0..3).all(|a| (got[a] - want[a]).abs() < 1e-6),
                "{got:?} vs {want:?}"
            );
        }
    }

    let loss = |mu: f64| {
        let mut plans = Plans {
            pose_supervision: mu,
            ..Plans::default()
        };
        snippet_loss_planned(&p, &sn, predicted, 24, seed, false, &mut plans).unwrap()
    };
    let (plain, supervised) = (loss(0.0), loss(40.0));
    assert_eq!(plain.per_step, supervised.per_step);
    // The run objective `poses`: the same term alone, nothing rendered.
    let alone = {
        let mut plans = Plans {
            pose_supervision: 40.0,
            poses_only: true,
            ..Plans::default()
        };
        snippet_loss_planned(&p, &sn, predicted, 24, seed, false, &mut plans).unwrap()
    };
    assert!(alone.per_step.is_empty());
    let (l_alone, l_plain, l_sup) = (
        alone.loss.to_scalar::<f64>().unwrap(),
        plain.loss.to_scalar::<f64>().unwrap(),
        supervised.loss.to_scalar::<f64>().unwrap(),
    );
    assert!(
        (l_alone - (l_sup - l_plain)).abs() <= 1e-9 * l_alone,
        "{l_alone} vs {l_sup} - {l_plain}"
    );
    assert_eq!(
        format!("{:?}", alone.object_motion),
        format!("{:?}", plain.object_motion)
    );
    let s0 = encode_step(&p, &sn, 0, seed).unwrap();
    let s1 = encode_step(&p, &sn, 1, seed).unwrap();
    let kin: Vec<_> = (2..2 + predicted).map(|t| sn.kinematic_points(t)).collect();
    let states = rollout(&p, s0, s1, &kin, sub_seed(seed, "rollout")).unwrap();
    let (mut term, mut err, mut disp, mut still) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for k in 0..predicted {
        let x = states[2 + k].x.to_vec2::<f64>().unwrap();
        let (mut obj, mut bg) = (0.0, 0.0);
        for (i, &q) in pixels.iter().enumerate() {
            let t = targets.targets[k][i];
            let d: f64 = (0..3).map(|a| (x[i][a] - t[a] as f64).powi(2)).sum();
            if is_box(q) {
                obj += d;
                err += d;
                disp += (push as f64 * (k + 1) as f64).powi(2);
            } else {
                bg += d;
                still += d;
            }
        }
        term += obj / boxes as f64 + bg / (pixels.len() - boxes) as f64;
    }
    term /= predicted as f64;
    assert!(term > 0.0);
    let (l0, l1) = (
        plain.loss.to_scalar::<f64>().unwrap(),
        supervised.loss.to_scalar::<f64>().unwrap(),
    );
    let want = l0 + 40.0 * term;
    assert!((l1 - want).abs() <= 1e-6 * want, "{l1} vs {want}");
    let m = plain
        .object_motion
        .expect("a labelled snippet reports object motion");
    let n = (boxes * predicted) as f64;
    // Positions pass through f32 in the targets: 1e-6 relative.
    assert!(
        (m.error - (err / n).sqrt()).abs() <= 1e-5 * m.error,
        "{m:?}"
    );
    assert!(
        (m.displacement - (disp / n).sqrt()).abs() <= 1e-5 * m.displacement,
        "{m:?}"
    );
    let n_bg = ((pixels.len() - boxes) * predicted) as f64;
    assert!(
        (m.background - (still / n_bg).sqrt()).abs() <= 1e-5 * m.background,
        "{m:?}"
    );

    let mut unlabelled = labelled_push(4, push, 2);
    unlabelled.labels = None;
    let mut plans = Plans {
        pose_supervision: 1.0,
        ..Plans::default()
    };
    let refused = snippet_loss_planned(&p, &unlabelled, predicted, 24, seed, false, &mut plans);
    assert!(refused.is_err_and(|e| e.to_string().contains("labels")));
}

/// Kinematic neighbours (docs/model.md §4.3): each anchor's row is its s nearest
/// points (exactly the paper's graph with the same seed) followed by its k nearest
/// kinematic points that are not among them, ranked by (f32 distance², index);
/// checked against a brute-force ranking.
#[test]
fn kinematic_neighbours_follow_each_anchors_nearest_points() {
    use hdvpd_trainer::dynamics::NaPlan;
    let mut rng = SplitMix64::new(5);
    let mut u = || rng.next_f64() as f32;
    // 200 scene points on a table, 78 kinematic points above part of it.
    let mut points: Vec<[f32; 3]> = (0..200).map(|_| [u(), u(), 0.01 * u()]).collect();
    points.extend((0..78).map(|_| [0.3 * u(), 0.3 * u(), 0.05 + 0.1 * u()]));
    let kinematic = 200..278;
    let (s, k, seed) = (6, 4, 11);
    let plain = NaPlan::build(&points, 4, s, seed).unwrap();
    let plan = NaPlan::build_with_kinematic(&points, 4, s, seed, kinematic.clone(), k).unwrap();
    assert_eq!((plan.r, plan.s), (plain.r, s + k));
    assert_eq!(
        plan.anchors.to_vec1::<u32>().unwrap(),
        plain.anchors.to_vec1::<u32>().unwrap()
    );
    assert_eq!(
        plan.nearest_anchor.to_vec1::<u32>().unwrap(),
        plain.nearest_anchor.to_vec1::<u32>().unwrap()
    );
    let (rows, near) = (
        plan.neighbors.to_vec1::<u32>().unwrap(),
        plain.neighbors.to_vec1::<u32>().unwrap(),
    );
    let mut with_kinematic_among_nearest = 0;
    for (i, &a) in plan.anchors.to_vec1::<u32>().unwrap().iter().enumerate() {
        let row = &rows[i * (s + k)..(i + 1) * (s + k)];
        let nearest = &near[i * s..(i + 1) * s];
        assert_eq!(&row[..s], nearest);
        let q = points[a as usize];
        let key = |j: usize| {
            let p = points[j];
            let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
            (dx * dx + dy * dy) + dz * dz
        };
        let mut want: Vec<u32> = kinematic
            .clone()
            .filter(|&j| !nearest.contains(&(j as u32)))
            .map(|j| j as u32)
            .collect();
        want.sort_by(|&x, &y| key(x as usize).total_cmp(&key(y as usize)).then(x.cmp(&y)));
        assert_eq!(&row[s..], &want[..k], "anchor {a}");
        with_kinematic_among_nearest += usize::from(nearest.iter().any(|&j| j >= 200));
    }
    // The dedup rule is exercised: some anchors have kinematic points among their s.
    assert!(with_kinematic_among_nearest > 0);
}
