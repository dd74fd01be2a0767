//! Evaluation (docs/model.md §8): PSNR and SSIM of full rendered frames against ground truth
//! for the two reconstructions and every predicted step, next to the "static"
//! baseline (the last input particles, not moved). The metrics and the scoring
//! regions — full frame, workspace pixels, moving-object pixels — are
//! `hdvpd_runtime::metrics` (docs/model.md "Metrics"), the same code as `hdvpd
//! rollout` and `hdvpd render`.

use candle_core::DType;
use hdvpd_runtime::metrics::{
    moved_objects, moving_object_mask, region_sums, ssim_map, FrameMasks, RegionSums,
};
use serde::Serialize;

use crate::data::{CameraFrame, Labels, Snippet};
use crate::dynamics::{points_of, SceneState};
use crate::error::Result;
use crate::model::{encode_step, rollout, sub_seed};
use crate::params::Params;
use crate::render::{render, Ray, RenderPlan};

/// Renders a whole camera frame from a state, in chunks of rays; RGB in [0,1].
pub fn render_frame(p: &Params, s: &SceneState, fr: &CameraFrame) -> Result<Vec<f32>> {
    let c = p.config();
    let pts = points_of(&s.x)?;
    let state = SceneState {
        x: s.x.detach(),
        f: s.f.detach(),
    };
    let rays: Vec<Ray> = (0..fr.height * fr.width)
        .map(|i| {
            let (dir, origin) = fr.ray(i % fr.width, i / fr.width);
            Ray { origin, dir }
        })
        .collect();
    let mut out = Vec::with_capacity(rays.len() * 3);
    for chunk in rays.chunks(1024) {
        let plan = RenderPlan::build(c, &pts, chunk, None, p.dtype())?;
        let rgb = render(p, &state, &plan)?
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        out.extend(rgb);
    }
    Ok(out)
}

/// Ground-truth target of a frame (white where masked), RGB in [0,1].
pub fn target_frame(fr: &CameraFrame, max_depth: f32) -> Vec<f32> {
    (0..fr.width * fr.height)
        .flat_map(|i| fr.target(i, max_depth))
        .collect()
}

/// Scores of one timestep, all cameras pooled (docs/model.md "Metrics": one MSE over
/// the region's pixels of every camera; SSIM the mean of the map over them). NaN where
/// a region has no pixels (or, for the moving objects, the snippet has no labels).
#[derive(Clone, Debug, Default, Serialize)]
pub struct StepScore {
    /// 0, 1 = reconstructions of the inputs; ≥ 2 = predictions.
    pub timestep: usize,
    /// Full frame.
    pub psnr: f64,
    pub ssim: f64,
    /// The static baseline (last input state) at predicted steps; equal to the model's
    /// own scores at input steps.
    pub static_psnr: f64,
    pub static_ssim: f64,
    /// Workspace pixels: valid depth unprojecting inside the model's workspace box.
    pub workspace_psnr: f64,
    pub workspace_ssim: f64,
    pub static_workspace_psnr: f64,
    pub static_workspace_ssim: f64,
    pub workspace_pixels: usize,
    /// Moving-object pixels: the objects whose pose changed (> 2 mm or > 1°) between
    /// the last input and this step, in either frame (needs the episode's ids and
    /// poses).
    pub moving_psnr: f64,
    pub moving_ssim: f64,
    pub static_moving_psnr: f64,
    pub static_moving_ssim: f64,
    pub moving_pixels: usize,
    /// Extra regions (PSNR only): pixels whose target differs (> 0.05 in a channel)
    /// from the same camera's last input frame (NaN at input steps), and the robot's
    /// pixels in either frame (needs labels).
    pub changed_psnr: f64,
    pub static_changed_psnr: f64,
    pub changed_pixels: usize,
    pub robot_psnr: f64,
    pub static_robot_psnr: f64,
}

/// Does any object move between steps `a` and `b` of the snippet? False without labels.
pub fn objects_move(sn: &Snippet, a: usize, b: usize) -> bool {
    sn.labels.as_ref().is_some_and(|l| {
        moved_objects(&l.poses[a], &l.poses[b]).is_ok_and(|m| m.iter().any(|&x| x))
    })
}

/// The scoring masks of camera `ci` at step t (reference: the last input, step 1):
/// workspace, moving objects (with labels), robot (with labels).
fn frame_masks(
    c: &hdvpd_runtime::ModelConfig,
    fr: &CameraFrame,
    labels: Option<&Labels>,
    t: usize,
    ci: usize,
) -> Result<(FrameMasks, Option<Vec<bool>>)> {
    let workspace = fr.workspace_mask(ci, &c.encoder)?;
    let (mut moving, mut robot) = (None, None);
    if let Some(l) = labels {
        let moved = moved_objects(&l.poses[1], &l.poses[t])?;
        moving = Some(moving_object_mask(
            &l.ids[t][ci],
            &l.ids[1][ci],
            &moved,
            l.robot_id,
        )?);
        robot = Some(
            l.ids[t][ci]
                .iter()
                .zip(&l.ids[1][ci])
                .map(|(&a, &b)| a == l.robot_id || b == l.robot_id)
                .collect(),
        );
    }
    Ok((
        FrameMasks {
            width: fr.width,
            height: fr.height,
            workspace,
            moving,
        },
        robot,
    ))
}

fn nan(v: Option<f64>) -> f64 {
    v.unwrap_or(f64::NAN)
}

/// Full frames of one camera at one timestep, RGB in [0,1]: ground truth, the model's
/// rendering and the static baseline's.
pub struct FrameTriple {
    pub width: usize,
    pub height: usize,
    pub target: Vec<f32>,
    pub model: Vec<f32>,
    pub baseline: Vec<f32>,
}

/// Scores per timestep and the frames they were computed from (`frames[t][camera]`).
pub struct SnippetEval {
    pub scores: Vec<StepScore>,
    pub frames: Vec<Vec<FrameTriple>>,
}

/// Scores of one snippet with `predicted` steps, seeded like training (no jitter).
pub fn evaluate_snippet(
    p: &Params,
    sn: &Snippet,
    predicted: usize,
    seed: u64,
) -> Result<SnippetEval> {
    let c = p.config();
    let s0 = encode_step(p, sn, 0, seed)?;
    let s1 = encode_step(p, sn, 1, seed)?;
    let kin: Vec<Vec<[f32; 3]>> = (2..2 + predicted).map(|t| sn.kinematic_points(t)).collect();
    let states = rollout(p, s0, s1.clone(), &kin, sub_seed(seed, "eval"))?;
    let mut out = Vec::new();
    let mut frames = Vec::new();
    for (t, s) in states.iter().enumerate() {
        let mut row = Vec::new();
        // Per region, model and static: full, workspace, moving, changed, robot.
        let mut sums = [[RegionSums::default(); 2]; 5];
        let mut labelled = false;
        for (ci, fr) in sn.frames[t].iter().enumerate() {
            let (w, h) = (fr.width, fr.height);
            let target = target_frame(fr, c.encoder.max_depth);
            let img = render_frame(p, s, fr)?;
            let base = if t < 2 {
                img.clone()
            } else {
                render_frame(p, &s1, fr)?
            };
            let (masks, robot) = frame_masks(c, fr, sn.labels.as_ref(), t, ci)?;
            labelled |= masks.moving.is_some();
            let last = target_frame(&sn.frames[1][ci], c.encoder.max_depth);
            let changed: Vec<bool> = (0..w * h)
                .map(|i| {
                    t >= 2 && (0..3).any(|k| (target[3 * i + k] - last[3 * i + k]).abs() > 0.05)
                })
                .collect();
            for (k, frame) in [&img, &base].into_iter().enumerate() {
                let map = ssim_map(frame, &target, w, h)?;
                let regions = [
                    None,
                    Some(&masks.workspace[..]),
                    masks.moving.as_deref(),
                    Some(&changed[..]),
                    robot.as_deref(),
                ];
                for (r, mask) in regions.into_iter().enumerate() {
                    if r == 0 || mask.is_some() {
                        sums[r][k].add(&region_sums(frame, &target, &map, mask, w, h)?);
                    }
                }
            }
            row.push(FrameTriple {
                width: w,
                height: h,
                target,
                model: img,
                baseline: base,
            });
        }
        frames.push(row);
        let [full, ws, mv, ch, rb] = sums;
        let (p_, s_) = (
            |r: &RegionSums| nan(r.psnr()),
            |r: &RegionSums| nan(r.ssim()),
        );
        let none = |v: f64| if labelled { v } else { f64::NAN };
        out.push(StepScore {
            timestep: t,
            psnr: p_(&full[0]),
            ssim: s_(&full[0]),
            static_psnr: p_(&full[1]),
            static_ssim: s_(&full[1]),
            workspace_psnr: p_(&ws[0]),
            workspace_ssim: s_(&ws[0]),
            static_workspace_psnr: p_(&ws[1]),
            static_workspace_ssim: s_(&ws[1]),
            workspace_pixels: ws[0].pixels,
            moving_psnr: none(p_(&mv[0])),
            moving_ssim: none(s_(&mv[0])),
            static_moving_psnr: none(p_(&mv[1])),
            static_moving_ssim: none(s_(&mv[1])),
            moving_pixels: mv[0].pixels,
            changed_psnr: p_(&ch[0]),
            static_changed_psnr: p_(&ch[1]),
            changed_pixels: ch[0].pixels,
            robot_psnr: none(p_(&rb[0])),
            static_robot_psnr: none(p_(&rb[1])),
        });
    }
    Ok(SnippetEval {
        scores: out,
        frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::synthetic_snippet;
    use hdvpd_runtime::config::{ModelConfig, Preset, Variant};

    #[test]
    fn masks_of_a_labelled_frame() {
        let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
        let sn = synthetic_snippet(3, 16, 8, 0.01, 1);
        let fr = &sn.frames[2][0];
        let still = [0.5, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0];
        let shifted = [0.503, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0];
        // Object 0 moves between step 1 (last input) and 2, object 1 does not.
        let ids = |v: u8| vec![vec![v; 16 * 8]];
        let mut now = ids(0);
        now[0][..4].copy_from_slice(&[1, 2, 255, 0]);
        let mut last = ids(0);
        last[0][..4].copy_from_slice(&[0, 0, 0, 1]);
        let l = Labels {
            ids: vec![ids(0), last, now],
            poses: vec![vec![still, still], vec![still, still], vec![shifted, still]],
            robot_id: 255,
        };
        let (m, robot) = frame_masks(&c, fr, Some(&l), 2, 0).unwrap();
        assert_eq!(&m.moving.unwrap()[..5], &[true, false, false, true, false]);
        assert_eq!(&robot.unwrap()[..4], &[false, false, true, false]);
        // Workspace: exactly the valid-depth pixels inside the preset's box (the
        // synthetic table and box lie inside it; the background has no depth).
        let inside: Vec<bool> = fr.depth.iter().map(|&z| z > 0.0).collect();
        assert_eq!(m.workspace, inside);
        assert!(inside.iter().any(|&b| b) && inside.iter().any(|&b| !b));
        let (m, robot) = frame_masks(&c, fr, None, 2, 0).unwrap();
        assert!(m.moving.is_none() && robot.is_none());
    }
}
