//! Evaluation (SPEC §5): PSNR and SSIM of full rendered frames against ground truth
//! for the two reconstructions and every predicted step, next to the "static"
//! baseline (the last input particles, not moved).

use candle_core::DType;
use serde::Serialize;

use crate::data::{CameraFrame, Snippet};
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

/// Scores of one snippet with `predicted` steps, seeded like training (no jitter).
pub fn evaluate_snippet(
    p: &Params,
    sn: &Snippet,
    predicted: usize,
    seed: u64,
) -> Result<Vec<StepScore>> {
    let c = p.config();
    let s0 = encode_step(p, sn, 0, seed)?;
    let s1 = encode_step(p, sn, 1, seed)?;
    let kin: Vec<Vec<[f32; 3]>> = (2..2 + predicted).map(|t| sn.kinematic_points(t)).collect();
    let states = rollout(p, s0, s1.clone(), &kin, sub_seed(seed, "eval"))?;
    let mut out = Vec::new();
    for (t, s) in states.iter().enumerate() {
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
            img_all.extend(img);
            base_all.extend(base);
            tgt_all.extend(target);
        }
        sc.changed_pixels = mask_all.iter().filter(|&&m| m).count();
        sc.changed_psnr = masked_psnr(&img_all, &tgt_all, &mask_all);
        sc.static_changed_psnr = masked_psnr(&base_all, &tgt_all, &mask_all);
        out.push(sc);
    }
    Ok(out)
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
}
