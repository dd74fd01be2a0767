//! Evaluation (SPEC §5): PSNR and SSIM of full rendered frames against ground truth
//! for the two reconstructions and every predicted step, next to the "static"
//! baseline (the last input particles, not moved).

use candle_core::DType;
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

pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let mse = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    10.0 * (1.0 / mse.max(1e-12)).log10()
}

/// SSIM (Wang et al. 2004): 11×11 Gaussian window, σ 1.5, K1 0.01, K2 0.03, data
/// range 1, per channel, averaged over valid window centres and channels.
pub fn ssim(a: &[f32], b: &[f32], width: usize, height: usize) -> f64 {
    const R: usize = 5;
    let g: Vec<f64> = (0..=2 * R)
        .map(|i| (-((i as f64 - R as f64).powi(2)) / (2.0 * 1.5 * 1.5)).exp())
        .collect();
    let gs: f64 = g.iter().sum::<f64>().powi(2);
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let (mut total, mut count) = (0.0, 0usize);
    if width <= 2 * R || height <= 2 * R {
        return f64::NAN;
    }
    for ch in 0..3 {
        for y in R..height - R {
            for x in R..width - R {
                let (mut ma, mut mb, mut aa, mut bb, mut ab) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for dy in 0..=2 * R {
                    for dx in 0..=2 * R {
                        let w = g[dy] * g[dx] / gs;
                        let i = ((y + dy - R) * width + x + dx - R) * 3 + ch;
                        let (va, vb) = (a[i] as f64, b[i] as f64);
                        ma += w * va;
                        mb += w * vb;
                        aa += w * va * va;
                        bb += w * vb * vb;
                        ab += w * va * vb;
                    }
                }
                let (va, vb, cov) = (aa - ma * ma, bb - mb * mb, ab - ma * mb);
                total += ((2.0 * ma * mb + c1) * (2.0 * cov + c2))
                    / ((ma * ma + mb * mb + c1) * (va + vb + c2));
                count += 1;
            }
        }
    }
    total / count as f64
}

/// Scores of one timestep (averaged over cameras).
#[derive(Clone, Debug, Default, Serialize)]
pub struct StepScore {
    /// 0, 1 = reconstructions of the inputs; ≥ 2 = predictions.
    pub timestep: usize,
    pub psnr: f64,
    pub ssim: f64,
    /// The static baseline (last input state) at predicted steps; equal to the model's
    /// own scores at input steps.
    pub static_psnr: f64,
    pub static_ssim: f64,
    /// PSNR over the pixels whose target differs (> 0.05 in a channel) from the same
    /// camera's last input frame: where motion is; NaN at input steps or if none.
    pub changed_psnr: f64,
    pub static_changed_psnr: f64,
    pub changed_pixels: usize,
    /// PSNR over the pixels of objects that moved (> 2 mm or > 1°) between the last
    /// input and this step, in either frame (needs the episode's ids and poses).
    /// NaN at input steps, without labels, or when no object moved.
    pub object_psnr: f64,
    pub static_object_psnr: f64,
    pub object_pixels: usize,
    /// PSNR over the robot's pixels in either frame (same conditions).
    pub robot_psnr: f64,
    pub static_robot_psnr: f64,
}

/// Did object `o` move between poses `a` and `b` (> 2 mm, or > 1° of rotation)?
fn moved(a: &[f32; 7], b: &[f32; 7]) -> bool {
    let dp = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    let dot = (a[3] * b[3] + a[4] * b[4] + a[5] * b[5] + a[6] * b[6])
        .abs()
        .min(1.0);
    let angle = 2.0 * dot.acos();
    dp > 0.002 || angle > 1f32.to_radians()
}

/// Does any object move between steps `a` and `b` of the snippet? False without labels.
pub fn objects_move(sn: &Snippet, a: usize, b: usize) -> bool {
    sn.labels
        .as_ref()
        .is_some_and(|l| l.poses[a].iter().zip(&l.poses[b]).any(|(p, q)| moved(p, q)))
}

/// Pixel masks of step t (all cameras concatenated): moved objects, robot.
fn region_masks(l: &Labels, t: usize) -> (Vec<bool>, Vec<bool>) {
    let moving: Vec<bool> = l.poses[t]
        .iter()
        .zip(&l.poses[1])
        .map(|(a, b)| moved(a, b))
        .collect();
    let is_moving =
        |id: u8| id != 0 && id != l.robot_id && moving.get(id as usize - 1) == Some(&true);
    let (mut obj, mut robot) = (Vec::new(), Vec::new());
    for (now, last) in l.ids[t].iter().zip(&l.ids[1]) {
        for (&a, &b) in now.iter().zip(last) {
            obj.push(is_moving(a) || is_moving(b));
            robot.push(a == l.robot_id || b == l.robot_id);
        }
    }
    (obj, robot)
}

/// PSNR over the pixels in `mask`.
pub fn masked_psnr(a: &[f32], b: &[f32], mask: &[bool]) -> f64 {
    let (mut se, mut n) = (0.0, 0usize);
    for (i, &m) in mask.iter().enumerate() {
        if m {
            for c in 0..3 {
                se += ((a[3 * i + c] - b[3 * i + c]) as f64).powi(2);
            }
            n += 3;
        }
    }
    if n == 0 {
        return f64::NAN;
    }
    10.0 * (1.0 / (se / n as f64).max(1e-12)).log10()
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
        let mut sc = StepScore {
            timestep: t,
            ..Default::default()
        };
        let cams = sn.frames[t].len() as f64;
        let (mut img_all, mut base_all, mut tgt_all, mut mask_all) =
            (vec![], vec![], vec![], vec![]);
        for (ci, fr) in sn.frames[t].iter().enumerate() {
            let target = target_frame(fr, c.encoder.max_depth);
            let img = render_frame(p, s, fr)?;
            sc.psnr += psnr(&img, &target) / cams;
            sc.ssim += ssim(&img, &target, fr.width, fr.height) / cams;
            let base = if t < 2 {
                img.clone()
            } else {
                render_frame(p, &s1, fr)?
            };
            sc.static_psnr += psnr(&base, &target) / cams;
            sc.static_ssim += ssim(&base, &target, fr.width, fr.height) / cams;
            let last = target_frame(&sn.frames[1][ci], c.encoder.max_depth);
            mask_all.extend((0..fr.width * fr.height).map(|i| {
                t >= 2 && (0..3).any(|k| (target[3 * i + k] - last[3 * i + k]).abs() > 0.05)
            }));
            img_all.extend(&img);
            base_all.extend(&base);
            tgt_all.extend(&target);
            row.push(FrameTriple {
                width: fr.width,
                height: fr.height,
                target,
                model: img,
                baseline: base,
            });
        }
        frames.push(row);
        sc.changed_pixels = mask_all.iter().filter(|&&m| m).count();
        sc.changed_psnr = masked_psnr(&img_all, &tgt_all, &mask_all);
        sc.static_changed_psnr = masked_psnr(&base_all, &tgt_all, &mask_all);
        (sc.object_psnr, sc.static_object_psnr) = (f64::NAN, f64::NAN);
        (sc.robot_psnr, sc.static_robot_psnr) = (f64::NAN, f64::NAN);
        if let (true, Some(l)) = (t >= 2, &sn.labels) {
            let (obj, robot) = region_masks(l, t);
            sc.object_pixels = obj.iter().filter(|&&m| m).count();
            sc.object_psnr = masked_psnr(&img_all, &tgt_all, &obj);
            sc.static_object_psnr = masked_psnr(&base_all, &tgt_all, &obj);
            sc.robot_psnr = masked_psnr(&img_all, &tgt_all, &robot);
            sc.static_robot_psnr = masked_psnr(&base_all, &tgt_all, &robot);
        }
        out.push(sc);
    }
    Ok(SnippetEval {
        scores: out,
        frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_of_identical_and_different_images() {
        let (w, h) = (16, 16);
        let a: Vec<f32> = (0..w * h * 3).map(|i| (i % 7) as f32 / 7.0).collect();
        assert!((ssim(&a, &a, w, h) - 1.0).abs() < 1e-9);
        assert!(psnr(&a, &a) > 100.0);
        let b: Vec<f32> = a.iter().map(|x| (x + 0.1).min(1.0)).collect();
        assert!(ssim(&a, &b, w, h) < 1.0);
        let mse = a
            .iter()
            .zip(&b)
            .map(|(x, y)| ((x - y) as f64).powi(2))
            .sum::<f64>()
            / a.len() as f64;
        assert!((psnr(&a, &b) - (-10.0 * mse.log10())).abs() < 1e-9);
        let all = vec![true; w * h];
        assert!((masked_psnr(&a, &b, &all) - psnr(&a, &b)).abs() < 1e-9);
        assert!(masked_psnr(&a, &b, &vec![false; w * h]).is_nan());
    }

    #[test]
    fn moved_objects_and_robot_masks() {
        let still = [0.5, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0];
        let shifted = [0.503, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0];
        let half = (1f32.to_radians()).sin(); // a 2° turn about z
        let turned = [0.5, 0.5, 0.02, (1.0 - half * half).sqrt(), 0.0, 0.0, half];
        assert!(!moved(&still, &still) && moved(&still, &shifted) && moved(&still, &turned));
        // Step 0 unused; ids at steps 1 (last input) and 2; objects 0 (moves), 1 (still).
        let l = Labels {
            ids: vec![
                vec![vec![0; 4]],
                vec![vec![1, 0, 2, 255]],
                vec![vec![0, 1, 2, 0]],
            ],
            poses: vec![vec![still, still]; 2]
                .into_iter()
                .chain([vec![shifted, still]])
                .collect(),
            robot_id: 255,
        };
        let (obj, robot) = region_masks(&l, 2);
        assert_eq!(obj, vec![true, true, false, false]);
        assert_eq!(robot, vec![false, false, false, true]);
    }
}
