//! The training objective of docs/model.md §7 on one snippet: encode the two input timesteps,
//! roll the dynamics out K steps, render sampled rays of every timestep from its own
//! particles, mean squared RGB error.

use candle_core::{Device, Result, Tensor};
use hdvpd_runtime::dynamics::seeds::rollout_step_seed;
use hdvpd_runtime::rng::SplitMix64;

use crate::data::{CameraFrame, Snippet};
use crate::dynamics::{dynamics_step, points_of, SceneState, StepPlan};
use crate::encoder::{encode, unproject, EncodePlan};
use crate::params::Params;
use crate::render::{render, Ray, RenderPlan};
use hdvpd_runtime::config::SKELETON_POINTS;
use hdvpd_runtime::encode::depth_is_valid;

fn input_err(e: hdvpd_runtime::InputError) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

/// Seed of a named random choice within the snippet seeded `seed`.
pub fn sub_seed(seed: u64, label: &str) -> u64 {
    SplitMix64::derived(seed, label).next_u64()
}

/// `count` rays drawn uniformly (with replacement) from the pixels of all cameras,
/// with their target colours (white where depth is invalid or beyond max_depth).
pub fn sample_rays(
    frames: &[CameraFrame],
    count: usize,
    max_depth: f32,
    seed: u64,
) -> (Vec<Ray>, Vec<f32>) {
    let total: usize = frames.iter().map(|f| f.width * f.height).sum();
    let mut rng = SplitMix64::new(seed);
    let mut rays = Vec::with_capacity(count);
    let mut target = Vec::with_capacity(3 * count);
    for _ in 0..count {
        let (ray, t) = pixel_ray(frames, rng.below(total), max_depth);
        rays.push(ray);
        target.extend(t);
    }
    (rays, target)
}

/// The ray and target colour of pixel `i`, counted over all cameras in order.
fn pixel_ray(frames: &[CameraFrame], mut i: usize, max_depth: f32) -> (Ray, [f32; 3]) {
    let fr = frames
        .iter()
        .find(|f| {
            let n = f.width * f.height;
            if i < n {
                true
            } else {
                i -= n;
                false
            }
        })
        .expect("pixel index within frames");
    let (dir, origin) = fr.ray(i % fr.width, i / fr.width);
    (Ray { origin, dir }, fr.target(i, max_depth))
}

/// Colour change (max over the channels, targets in [0,1]) above which a pixel of a
/// static camera counts as moving for [`moving_pixels`]: 0.1 ≈ 26/255, well above
/// the renderer-free noise of simulated or compressed images, below any object edge.
pub const MOTION_COLOR_THRESHOLD: f32 = 0.1;

/// Largest difference of a `cam_to_world` entry (metres / rotation entries) at which a
/// camera counts as not having moved between two timesteps.
pub const STATIC_CAMERA_TOLERANCE: f32 = 1e-4;

/// The pixels (indices over all cameras, as [`sample_rays`] counts them) of the cameras
/// that did not move between `reference` and `frames` whose target colour changed by
/// more than [`MOTION_COLOR_THRESHOLD`]. Uses only the images and poses a robot logs.
pub fn moving_pixels(
    frames: &[CameraFrame],
    reference: &[CameraFrame],
    max_depth: f32,
) -> Vec<usize> {
    let mut moving = Vec::new();
    let mut base = 0;
    for (f, r) in frames.iter().zip(reference) {
        let n = f.width * f.height;
        let same_pose = f.width == r.width
            && f.height == r.height
            && f.cam_to_world
                .iter()
                .flatten()
                .zip(r.cam_to_world.iter().flatten())
                .all(|(a, b)| (a - b).abs() <= STATIC_CAMERA_TOLERANCE);
        if same_pose {
            for i in 0..n {
                let (a, b) = (f.target(i, max_depth), r.target(i, max_depth));
                let d = (0..3).map(|c| (a[c] - b[c]).abs()).fold(0.0f32, f32::max);
                if d > MOTION_COLOR_THRESHOLD {
                    moving.push(base + i);
                }
            }
        }
        base += n;
    }
    moving
}

/// One arm's skeleton chain as segments between its 13 points (docs/data.md "The
/// 26-point skeleton"): base → j1 … j7 → gripper base, then the gripper base to each
/// fingertip, the closed tip and the wrist-side point. The left arm is the same at +13.
const ARM_SEGMENTS: [(usize, usize); 12] = [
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

/// Squared distance from `p` to the segment `a`–`b`.
fn segment_dist2(p: [f32; 3], a: [f32; 3], b: [f32; 3]) -> f32 {
    let ab: [f32; 3] = std::array::from_fn(|i| b[i] - a[i]);
    let ap: [f32; 3] = std::array::from_fn(|i| p[i] - a[i]);
    let len2: f32 = ab.iter().map(|v| v * v).sum();
    let t = if len2 > 0.0 {
        (ap.iter().zip(&ab).map(|(u, v)| u * v).sum::<f32>() / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (0..3).map(|i| (ap[i] - t * ab[i]).powi(2)).sum()
}

/// Whether `p` lies within `clearance` of a skeleton's chain (both arms).
fn near_robot(p: [f32; 3], skeleton: &[[f32; 3]; SKELETON_POINTS], clearance: f32) -> bool {
    let c2 = clearance * clearance;
    (0..SKELETON_POINTS / 13).any(|arm| {
        ARM_SEGMENTS
            .iter()
            .any(|&(i, j)| segment_dist2(p, skeleton[13 * arm + i], skeleton[13 * arm + j]) <= c2)
    })
}

/// Depth change (m) above which a moving pixel's surface moved for
/// [`object_motion_pixels`] (a shadow or a lighting change keeps the depth).
pub const MOTION_DEPTH_CHANGE: f32 = 0.01;

/// Of `moving` (pixel indices over all cameras, as [`moving_pixels`] returns them), the
/// pixels whose depth changed by more than [`MOTION_DEPTH_CHANGE`] (or became valid or
/// invalid) and whose surface points — at this timestep (`frames`) and at the
/// reference, wherever the depth is valid — all lie farther than `clearance` from the
/// robot's skeleton chain at both timesteps: the surfaces that moved that the robot's
/// own body does not explain, i.e. the objects it moves (the robot's pixels are ~80 %
/// of the moving pixels of a push, shadows most of the rest, the objects ~4 %:
/// docs/results.md). Uses only what a robot logs (images, depth, cameras, its own
/// joint positions); no object labels.
pub fn object_motion_pixels(
    moving: &[usize],
    frames: &[CameraFrame],
    reference: &[CameraFrame],
    skeletons: [&[[f32; 3]; SKELETON_POINTS]; 2],
    clearance: f32,
    max_depth: f32,
) -> Vec<usize> {
    let valid = |z: f32| depth_is_valid(z, max_depth);
    let point = |fr: &CameraFrame, i: usize| -> Option<[f32; 3]> {
        let z = fr.depth[i];
        valid(z).then(|| unproject(fr, i % fr.width, i / fr.width, z))
    };
    let mut out = Vec::with_capacity(moving.len());
    let mut base = 0;
    let mut camera = 0;
    for &pixel in moving {
        while pixel >= base + frames[camera].width * frames[camera].height {
            base += frames[camera].width * frames[camera].height;
            camera += 1;
        }
        let i = pixel - base;
        let (z, z_ref) = (frames[camera].depth[i], reference[camera].depth[i]);
        let surface_moved = match (valid(z), valid(z_ref)) {
            (true, true) => (z - z_ref).abs() > MOTION_DEPTH_CHANGE,
            (a, b) => a != b,
        };
        if !surface_moved {
            continue;
        }
        let explained = [point(&frames[camera], i), point(&reference[camera], i)]
            .into_iter()
            .flatten()
            .any(|p| skeletons.iter().any(|s| near_robot(p, s, clearance)));
        if !explained {
            out.push(pixel);
        }
    }
    out
}

/// `count` rays drawn uniformly (with replacement) from `pixels` (indices over all
/// cameras of `frames`), with their targets; none if `pixels` is empty.
pub fn sample_rays_from(
    frames: &[CameraFrame],
    pixels: &[usize],
    count: usize,
    max_depth: f32,
    seed: u64,
) -> (Vec<Ray>, Vec<f32>) {
    let mut rng = SplitMix64::new(seed);
    let count = if pixels.is_empty() { 0 } else { count };
    let mut rays = Vec::with_capacity(count);
    let mut target = Vec::with_capacity(3 * count);
    for _ in 0..count {
        let (ray, t) = pixel_ray(frames, pixels[rng.below(pixels.len())], max_depth);
        rays.push(ray);
        target.extend(t);
    }
    (rays, target)
}

/// The workspace pixels of one timestep's cameras (valid depth that unprojects inside
/// the workspace box, the metrics' rule), as indices counted over all cameras in order
/// (as [`sample_rays_from`] takes them).
pub fn workspace_pixels(
    c: &hdvpd_runtime::ModelConfig,
    frames: &[CameraFrame],
) -> Result<Vec<usize>> {
    let mut out = Vec::new();
    let mut offset = 0;
    for (ci, fr) in frames.iter().enumerate() {
        let mask = fr.workspace_mask(ci, &c.encoder).map_err(input_err)?;
        out.extend((0..mask.len()).filter(|&i| mask[i]).map(|i| offset + i));
        offset += fr.width * fr.height;
    }
    Ok(out)
}

/// Encodes timestep `t` of a snippet with the seed rule of the trainer.
pub fn encode_step(p: &Params, sn: &Snippet, t: usize, seed: u64) -> Result<SceneState> {
    let plan = encode_plan(p, sn, t, seed)?;
    encode(p, &sn.frames[t], &plan)
}

/// The fixed (non-differentiable) choices of a forward pass: dynamics graphs and ray
/// samples. Normally rebuilt every pass; gradient checks freeze them, because sample
/// placement and neighbour sets are piecewise constant in the positions and a finite
/// difference across one of their jumps measures the jump, not the gradient.
#[derive(Default)]
pub struct Plans {
    pub steps: Vec<StepPlan>,
    pub renders: Vec<RenderPlan>,
    /// Reuse the stored plans instead of building new ones.
    pub frozen: bool,
    /// Native fused ops (`native::render_features`, `native::na_edges`) in the plans
    /// built here.
    pub native: bool,
    /// With `native`: the NA edge stages too (off only for A/B runs).
    pub native_na: bool,
    /// With `native`: the Performer blocks (`native::performer`; off only for A/B runs).
    pub native_blocks: bool,
    /// Of the rays of every predicted timestep, this many are drawn from its moving
    /// pixels ([`moving_pixels`] against the last input) instead of all pixels
    /// (docs/model.md §7, "motion rays"; 0 = all uniform, the paper's rule).
    pub motion_rays: usize,
    /// Weight of every timestep's MSE in the loss (inputs first, `2 + K` of them):
    /// loss = Σ w_t·MSE_t / Σ w_t. Empty (the default) = all equal, the mean of
    /// docs/model.md §7.
    pub step_weights: Vec<f64>,
    /// Draw the uniform rays from the workspace pixels only (valid depth that
    /// unprojects inside the workspace box: docs/model.md §8, the pixels particles can
    /// represent and the headline metrics score) instead of every pixel; a timestep
    /// without workspace pixels falls back to every pixel.
    pub workspace_rays: bool,
    /// With motion rays: draw them only from the moving pixels farther than this (m)
    /// from the robot's skeleton chain whose depth changed ([`object_motion_pixels`]:
    /// the objects the robot moves rather than the robot itself or shadows); 0 = from
    /// every moving pixel.
    pub motion_clearance: f32,
    /// Weight λ of the feature-change penalty added to the loss by
    /// [`snippet_loss_from_states`]: λ · mean over the predicted steps of mean(Δf²),
    /// Δf the dynamics' feature change of that step (docs/model.md §7, "Feature-change
    /// penalty"); 0 = none, the paper's pixel loss.
    pub feature_change_penalty: f64,
    /// Weight μ of the simulator-only pose supervision added to the loss by
    /// [`snippet_loss_from_states`] (docs/model.md §7, "Pose supervision"): μ · mean
    /// over the predicted steps of (mean squared distance (m²) of the object particles
    /// to where their object's true rigid motion takes them + the same for the
    /// background particles to where they were). Needs the snippet's evaluation-only
    /// labels; 0 = none, the paper's pixel loss.
    pub pose_supervision: f64,
    /// The loss is the pose term alone: no state is rendered and `per_step` stays
    /// empty (the run objective `poses`).
    pub poses_only: bool,
}

/// Rolls the dynamics from two states over the kinematic points of each predicted
/// step; `kin[i]` holds the 78 points of the step predicting the i-th new state.
/// Step i draws its anchors from `rollout_step_seed(seed, i)`, as `Dynamics::rollout`
/// does with the same seed.
pub fn rollout(
    p: &Params,
    s0: SceneState,
    s1: SceneState,
    kin: &[Vec<[f32; 3]>],
    seed: u64,
) -> Result<Vec<SceneState>> {
    rollout_planned(p, s0, s1, kin, seed, &mut Plans::default())
}

pub fn rollout_planned(
    p: &Params,
    s0: SceneState,
    s1: SceneState,
    kin: &[Vec<[f32; 3]>],
    seed: u64,
    plans: &mut Plans,
) -> Result<Vec<SceneState>> {
    let mut states = vec![s0, s1];
    if !plans.frozen {
        plans.steps.clear();
    }
    for (i, k) in kin.iter().enumerate() {
        let n = states.len();
        if !plans.frozen {
            let plan = StepPlan::build(
                p,
                &points_of(&states[n - 2].x)?,
                &points_of(&states[n - 1].x)?,
                k,
                rollout_step_seed(seed, i),
            )
            .map_err(input_err)?;
            let mut plan = plan;
            plan.set_native(plans.native && plans.native_na);
            plan.native_blocks = plans.native && plans.native_blocks;
            plans.steps.push(plan);
        }
        let next = dynamics_step(p, &states[n - 2], &states[n - 1], k, &plans.steps[i])?;
        states.push(next);
    }
    Ok(states)
}

/// Loss of one snippet and the MSE of every timestep (inputs first).
pub struct SnippetLoss {
    pub loss: Tensor,
    pub per_step: Vec<f64>,
    /// Mean over the predicted steps of mean(Δf²), the dynamics' feature change (0
    /// where nothing is predicted, or from [`render_loss`] alone).
    pub feature_change: f64,
    /// Where the snippet has labels: how far the predicted object particles are from
    /// their true positions, against how far those moved (what pose supervision
    /// weights; measured whether or not it is on).
    pub object_motion: Option<ObjectMotion>,
}

/// Object particles' motion in one snippet, root mean square over the object
/// particles and the predicted steps (m).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct ObjectMotion {
    /// Distance from the predicted to the true position.
    pub error: f64,
    /// Distance the true motion moves them (the error of leaving them in place).
    pub displacement: f64,
    /// The background particles' distance from where they were (they do not move).
    pub background: f64,
}

impl ObjectMotion {
    /// The field-wise mean over snippets (None for none: no labelled snippet).
    pub fn mean(all: &[ObjectMotion]) -> Option<ObjectMotion> {
        let n = all.len() as f64;
        (!all.is_empty()).then(|| ObjectMotion {
            error: all.iter().map(|m| m.error).sum::<f64>() / n,
            displacement: all.iter().map(|m| m.displacement).sum::<f64>() / n,
            background: all.iter().map(|m| m.background).sum::<f64>() / n,
        })
    }
}

/// The simulator's truth of how the last input's particles move (docs/model.md §7,
/// "Pose supervision"): particles whose pixel carries an object's id move rigidly with
/// that object's pose; background particles (id 0) stay; robot particles are not
/// supervised (their motion is the skeleton's, which the pixel loss already sees).
pub struct MotionTargets {
    /// Per particle: 1 / (object particles) for an object's, 1 / (background
    /// particles) for the background's, 0 for the robot's.
    pub weights: Vec<f32>,
    pub object: Vec<bool>,
    pub background: Vec<bool>,
    /// `targets[k][i]`: particle i's true position at predicted step k.
    pub targets: Vec<Vec<[f32; 3]>>,
}

impl MotionTargets {
    /// From the last input's encode plan (its particles' pixels and positions) and the
    /// snippet's labels; None without labels or without object particles.
    pub fn build(sn: &Snippet, plan: &EncodePlan, predicted: usize) -> Result<Option<Self>> {
        let Some(labels) = sn.labels.as_ref() else {
            return Ok(None);
        };
        let t_ref = 1;
        let pixels = plan.pixels.to_vec1::<u32>()?;
        let frames = &sn.frames[t_ref];
        let mut object_of = Vec::with_capacity(pixels.len());
        for &q in &pixels {
            let (mut cam, mut px) = (0, q as usize);
            while cam < frames.len() && px >= frames[cam].width * frames[cam].height {
                px -= frames[cam].width * frames[cam].height;
                cam += 1;
            }
            let id = labels
                .ids
                .get(t_ref)
                .and_then(|c| c.get(cam))
                .and_then(|ids| ids.get(px))
                .copied()
                .ok_or_else(|| candle_core::Error::Msg(format!("no object id for pixel {q}")))?;
            // 0 background, o + 1 object o, anything else (the robot) unsupervised.
            let objects = labels.poses[t_ref].len();
            object_of.push(match id {
                0 => Some(None),
                i if (i as usize) <= objects && i != labels.robot_id => Some(Some(i as usize - 1)),
                _ => None,
            });
        }
        let n_obj = object_of
            .iter()
            .filter(|o| matches!(o, Some(Some(_))))
            .count();
        let n_bg = object_of.iter().filter(|o| matches!(o, Some(None))).count();
        if n_obj == 0 || labels.poses.len() < 2 + predicted {
            return Ok(None);
        }
        let weights = object_of
            .iter()
            .map(|o| match o {
                Some(Some(_)) => 1.0 / n_obj as f32,
                Some(None) => 1.0 / n_bg as f32,
                None => 0.0,
            })
            .collect();
        let targets = (2..2 + predicted)
            .map(|t| {
                object_of
                    .iter()
                    .zip(&plan.positions)
                    .map(|(o, &x)| match o {
                        Some(Some(k)) => hdvpd_data::pose::move_with(
                            labels.poses[t_ref][*k],
                            labels.poses[t][*k],
                            x,
                        ),
                        _ => x,
                    })
                    .collect()
            })
            .collect();
        Ok(Some(MotionTargets {
            weights,
            object: object_of
                .iter()
                .map(|o| matches!(o, Some(Some(_))))
                .collect(),
            background: object_of.iter().map(|o| matches!(o, Some(None))).collect(),
            targets,
        }))
    }

    /// Σ_i w_i |x_i − target_i|² of predicted step k (a scalar tensor in x's graph).
    pub fn loss(&self, k: usize, x: &Tensor) -> Result<Tensor> {
        let n = self.weights.len();
        let flat: Vec<f32> = self.targets[k].iter().flatten().copied().collect();
        let target = Tensor::from_vec(flat, (n, 3), x.device())?.to_dtype(x.dtype())?;
        let w = Tensor::from_vec(self.weights.clone(), n, x.device())?.to_dtype(x.dtype())?;
        ((x - target)?.sqr()?.sum(1)? * w)?.sum_all()
    }

    /// The object particles' error and true displacement over the predicted states.
    pub fn object_motion(
        &self,
        predicted: &[Vec<[f32; 3]>],
        reference: &[[f32; 3]],
    ) -> ObjectMotion {
        let d = |a: [f32; 3], b: [f32; 3]| -> f64 {
            (0..3).map(|j| ((a[j] - b[j]) as f64).powi(2)).sum()
        };
        let (mut err, mut disp, mut n) = (0f64, 0f64, 0usize);
        let (mut bg, mut n_bg) = (0f64, 0usize);
        for (x, target) in predicted.iter().zip(&self.targets) {
            for i in 0..x.len() {
                if self.object[i] {
                    err += d(x[i], target[i]);
                    disp += d(reference[i], target[i]);
                    n += 1;
                } else if self.background[i] {
                    bg += d(x[i], reference[i]);
                    n_bg += 1;
                }
            }
        }
        let rms = |s: f64, n: usize| (s / n.max(1) as f64).sqrt();
        ObjectMotion {
            error: rms(err, n),
            displacement: rms(disp, n),
            background: rms(bg, n_bg),
        }
    }
}

/// Mean squared RGB error of rendered rays vs targets over states[t] and frames[t].
pub fn render_loss(
    p: &Params,
    states: &[SceneState],
    frames: &[Vec<CameraFrame>],
    rays: usize,
    seed: u64,
    jitter: bool,
) -> Result<SnippetLoss> {
    render_loss_planned(
        p,
        states,
        frames,
        &[],
        rays,
        seed,
        jitter,
        &mut Plans::default(),
    )
}

/// [`render_loss`] with stored plans; `skeletons[t]` is timestep t's robot skeleton,
/// needed only with `plans.motion_clearance` (may be empty otherwise).
#[allow(clippy::too_many_arguments)]
pub fn render_loss_planned(
    p: &Params,
    states: &[SceneState],
    frames: &[Vec<CameraFrame>],
    skeletons: &[[[f32; 3]; SKELETON_POINTS]],
    rays: usize,
    seed: u64,
    jitter: bool,
    plans: &mut Plans,
) -> Result<SnippetLoss> {
    let c = p.config();
    if !plans.frozen {
        plans.renders.clear();
    }
    let mut losses = Vec::new();
    let mut per_step = Vec::new();
    let max_depth = c.encoder.max_depth;
    for (t, (s, fr)) in states.iter().zip(frames).enumerate() {
        let motion = if t >= 2 {
            plans.motion_rays.min(rays)
        } else {
            0
        };
        let mut moving = if motion > 0 {
            moving_pixels(fr, &frames[1], max_depth)
        } else {
            Vec::new()
        };
        if plans.motion_clearance > 0.0 && !moving.is_empty() {
            if skeletons.len() <= t {
                return Err(candle_core::Error::Msg(format!(
                    "motion_clearance needs the skeleton of timestep {t} ({} given)",
                    skeletons.len()
                )));
            }
            moving = object_motion_pixels(
                &moving,
                fr,
                &frames[1],
                [&skeletons[t], &skeletons[1]],
                plans.motion_clearance,
                max_depth,
            );
        }
        // Without moving pixels the step's rays are all uniform (same count).
        let motion = if moving.is_empty() { 0 } else { motion };
        let ray_seed = sub_seed(seed, &format!("rays{t}"));
        let workspace = if plans.workspace_rays {
            workspace_pixels(c, fr)?
        } else {
            Vec::new()
        };
        let (mut ray, mut target) = if workspace.is_empty() {
            sample_rays(fr, rays - motion, max_depth, ray_seed)
        } else {
            sample_rays_from(fr, &workspace, rays - motion, max_depth, ray_seed)
        };
        let (mray, mtarget) = sample_rays_from(
            fr,
            &moving,
            motion,
            max_depth,
            sub_seed(seed, &format!("motion_rays{t}")),
        );
        ray.extend(mray);
        target.extend(mtarget);
        if !plans.frozen {
            let mut rng = SplitMix64::new(sub_seed(seed, &format!("jitter{t}")));
            let plan = RenderPlan::build(
                c,
                &points_of(&s.x)?,
                &ray,
                jitter.then_some(&mut rng),
                p.dtype(),
            )
            .map_err(input_err)?;
            let mut plan = plan;
            plan.native = plans.native;
            plans.renders.push(plan);
        }
        let rgb = render(p, s, &plans.renders[t])?;
        let target = Tensor::from_vec(target, (rays, 3), &Device::Cpu)?.to_dtype(p.dtype())?;
        let mse = (rgb - target)?.sqr()?.mean_all()?;
        per_step.push(mse.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?);
        losses.push(mse);
    }
    let stacked = Tensor::stack(&losses, 0)?;
    let loss = if plans.step_weights.is_empty() {
        stacked.mean_all()?
    } else {
        if plans.step_weights.len() != losses.len() {
            return Err(candle_core::Error::Msg(format!(
                "{} step weights for {} timesteps",
                plans.step_weights.len(),
                losses.len()
            )));
        }
        let total: f64 = plans.step_weights.iter().sum();
        let w: Vec<f64> = plans.step_weights.iter().map(|w| w / total).collect();
        let w = Tensor::from_vec(w, losses.len(), &Device::Cpu)?.to_dtype(stacked.dtype())?;
        (stacked * w)?.sum_all()?
    };
    Ok(SnippetLoss {
        loss,
        per_step,
        feature_change: 0.0,
        object_motion: None,
    })
}

/// docs/model.md §7 on one snippet: 2 input + `predicted` steps, `rays` rays per timestep.
pub fn snippet_loss(
    p: &Params,
    sn: &Snippet,
    predicted: usize,
    rays: usize,
    seed: u64,
    jitter: bool,
) -> Result<SnippetLoss> {
    snippet_loss_planned(p, sn, predicted, rays, seed, jitter, &mut Plans::default())
}

#[allow(clippy::too_many_arguments)]
pub fn snippet_loss_planned(
    p: &Params,
    sn: &Snippet,
    predicted: usize,
    rays: usize,
    seed: u64,
    jitter: bool,
    plans: &mut Plans,
) -> Result<SnippetLoss> {
    let s0 = encode_step(p, sn, 0, seed)?;
    let s1 = encode_step(p, sn, 1, seed)?;
    snippet_loss_from_states(p, sn, predicted, rays, seed, jitter, plans, s0, s1)
}

/// The plan of [`encode_step`]: which pixels of timestep `t` become particles.
pub fn encode_plan(p: &Params, sn: &Snippet, t: usize, seed: u64) -> Result<EncodePlan> {
    let c = p.config();
    EncodePlan::build(
        c,
        &sn.frames[t],
        c.particles,
        sub_seed(seed, &format!("encode{t}")),
    )
    .map_err(input_err)
}

/// [`snippet_loss_planned`] from the two encoded input states (encoded elsewhere, e.g.
/// by the native engine from [`encode_plan`]'s plans).
#[allow(clippy::too_many_arguments)]
pub fn snippet_loss_from_states(
    p: &Params,
    sn: &Snippet,
    predicted: usize,
    rays: usize,
    seed: u64,
    jitter: bool,
    plans: &mut Plans,
    s0: SceneState,
    s1: SceneState,
) -> Result<SnippetLoss> {
    let steps = 2 + predicted;
    let kin: Vec<Vec<[f32; 3]>> = (2..steps).map(|t| sn.kinematic_points(t)).collect();
    let states = rollout_planned(p, s0, s1, &kin, sub_seed(seed, "rollout"), plans)?;
    let mut out = if plans.poses_only {
        SnippetLoss {
            loss: Tensor::zeros((), p.dtype(), &Device::Cpu)?,
            per_step: Vec::new(),
            feature_change: 0.0,
            object_motion: None,
        }
    } else {
        render_loss_planned(
            p,
            &states,
            &sn.frames[..steps],
            &sn.skeleton[..steps],
            rays,
            seed,
            jitter,
            plans,
        )?
    };
    if predicted > 0 {
        let mut change = Vec::with_capacity(predicted);
        for t in 2..steps {
            change.push((&states[t].f - &states[t - 1].f)?.sqr()?.mean_all()?);
        }
        let change = Tensor::stack(&change, 0)?.mean_all()?;
        out.feature_change = change
            .to_dtype(candle_core::DType::F64)?
            .to_scalar::<f64>()?;
        if plans.feature_change_penalty > 0.0 {
            out.loss = (out.loss + (change * plans.feature_change_penalty)?)?;
        }
        // The particles' correspondence: every state has the last input's particles,
        // in its encode plan's order (the dynamics moves them, never reorders them).
        if sn.labels.is_some() {
            let plan = encode_plan(p, sn, 1, seed)?;
            if let Some(targets) = MotionTargets::build(sn, &plan, predicted)? {
                let xs = states[2..steps]
                    .iter()
                    .map(|s| points_of(&s.x))
                    .collect::<Result<Vec<_>>>()?;
                out.object_motion = Some(targets.object_motion(&xs, &plan.positions));
                if plans.pose_supervision > 0.0 {
                    let terms = (0..predicted)
                        .map(|k| targets.loss(k, &states[2 + k].x))
                        .collect::<Result<Vec<_>>>()?;
                    let term = Tensor::stack(&terms, 0)?.mean_all()?;
                    out.loss = (out.loss + (term * plans.pose_supervision)?)?;
                }
            }
        } else if plans.pose_supervision > 0.0 {
            return Err(candle_core::Error::Msg(
                "pose_supervision needs the episodes' evaluation-only labels (object_ids, object_poses)".into(),
            ));
        }
    }
    Ok(out)
}
