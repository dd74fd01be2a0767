//! Image metrics, one convention for every tool (docs/model.md, "Metrics"): PSNR and
//! SSIM of a rendering against its target over a pixel region — the full frame, the
//! **workspace pixels** (valid depth that unprojects inside the encoder's workspace
//! box: what the particles can represent) and the **moving-object pixels** (objects
//! whose pose changed since the last input step, from the evaluation-only ids).
//!
//! Images are RGB in [0, 1], row-major `H·W·3` (8-bit images: `v / 255`). The target is
//! [`crate::encode::target_color`]: the RGB where depth is valid, white elsewhere.
//!
//! - PSNR over a region = `10·log10(1 / MSE)`, MSE over the region's pixels × 3
//!   channels (pooled over cameras when regions of several cameras are merged). MSE is
//!   floored at [`MSE_FLOOR`] so identical images give [`PSNR_MAX_DB`] (120 dB), not ∞.
//! - SSIM (Wang et al. 2004): at every pixel, per channel, the 11×11 Gaussian window
//!   (σ 1.5) truncated to the image and renormalized, K1 0.01, K2 0.03, data range 1;
//!   the SSIM map is the mean of the three channels, and SSIM over a region is the
//!   mean of the map over the region's pixels (the windows see the pixels around them,
//!   in the region or not). Identical images give 1 (within rounding).
//! - A region without pixels has no score (`None`; NaN or null in logs).

use crate::error::InputError;

/// MSE floor of [`psnr_of_mse`]: identical images score 120 dB.
pub const MSE_FLOOR: f64 = 1e-12;
/// PSNR of identical images.
pub const PSNR_MAX_DB: f64 = 120.0;
/// SSIM window radius (11×11) and Gaussian σ.
pub const SSIM_RADIUS: usize = 5;
/// σ of the SSIM window's Gaussian, in pixels.
pub const SSIM_SIGMA: f64 = 1.5;
const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// An object counts as moving when its position changed by more than this (metres)…
pub const MOVED_DISTANCE_M: f32 = 0.002;
/// … or its orientation by more than this (degrees).
pub const MOVED_ANGLE_DEG: f32 = 1.0;

/// `10·log10(1 / max(mse, MSE_FLOOR))`.
pub fn psnr_of_mse(mse: f64) -> f64 {
    10.0 * (1.0 / mse.max(MSE_FLOOR)).log10()
}

fn check_image(
    what: &'static str,
    img: &[f32],
    width: usize,
    height: usize,
) -> Result<(), InputError> {
    if img.len() != width * height * 3 {
        return Err(InputError::Length {
            what,
            expected: width * height * 3,
            found: img.len(),
        });
    }
    Ok(())
}

fn check_mask(mask: &[bool], width: usize, height: usize) -> Result<(), InputError> {
    if mask.len() != width * height {
        return Err(InputError::Length {
            what: "metric mask",
            expected: width * height,
            found: mask.len(),
        });
    }
    Ok(())
}

/// The SSIM map of `a` against `b` (`H·W`, the mean over the three channels), as in
/// the module doc. Separable: the truncated 2-D window's weight sum is the product of
/// the two 1-D sums, so blurring rows then columns, each renormalized, is exact.
pub fn ssim_map(a: &[f32], b: &[f32], width: usize, height: usize) -> Result<Vec<f64>, InputError> {
    check_image("SSIM image", a, width, height)?;
    check_image("SSIM reference", b, width, height)?;
    let r = SSIM_RADIUS as isize;
    let g: Vec<f64> = (-r..=r)
        .map(|d| (-((d * d) as f64) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp())
        .collect();
    // Truncated, renormalized 1-D blur of `src` (w × h) along x then y.
    let blur = |src: &[f64]| -> Vec<f64> {
        let mut tmp = vec![0.0; width * height];
        for y in 0..height {
            for x in 0..width {
                let (mut s, mut ws) = (0.0, 0.0);
                for (k, gk) in g.iter().enumerate() {
                    let xx = x as isize + k as isize - r;
                    if xx >= 0 && (xx as usize) < width {
                        s += gk * src[y * width + xx as usize];
                        ws += gk;
                    }
                }
                tmp[y * width + x] = s / ws;
            }
        }
        let mut out = vec![0.0; width * height];
        for y in 0..height {
            for x in 0..width {
                let (mut s, mut ws) = (0.0, 0.0);
                for (k, gk) in g.iter().enumerate() {
                    let yy = y as isize + k as isize - r;
                    if yy >= 0 && (yy as usize) < height {
                        s += gk * tmp[yy as usize * width + x];
                        ws += gk;
                    }
                }
                out[y * width + x] = s / ws;
            }
        }
        out
    };
    let n = width * height;
    let mut map = vec![0.0; n];
    for ch in 0..3 {
        let va: Vec<f64> = (0..n).map(|i| a[3 * i + ch] as f64).collect();
        let vb: Vec<f64> = (0..n).map(|i| b[3 * i + ch] as f64).collect();
        let prod =
            |p: &[f64], q: &[f64]| -> Vec<f64> { p.iter().zip(q).map(|(x, y)| x * y).collect() };
        let (ma, mb) = (blur(&va), blur(&vb));
        let (aa, bb, ab) = (
            blur(&prod(&va, &va)),
            blur(&prod(&vb, &vb)),
            blur(&prod(&va, &vb)),
        );
        for i in 0..n {
            let (sa, sb, cov) = (
                aa[i] - ma[i] * ma[i],
                bb[i] - mb[i] * mb[i],
                ab[i] - ma[i] * mb[i],
            );
            map[i] += ((2.0 * ma[i] * mb[i] + C1) * (2.0 * cov + C2))
                / ((ma[i] * ma[i] + mb[i] * mb[i] + C1) * (sa + sb + C2))
                / 3.0;
        }
    }
    Ok(map)
}

/// Sums over a region from which PSNR and SSIM follow; regions of several images
/// (cameras) merge by adding them.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RegionSums {
    /// Σ over the region's pixels and 3 channels of (a − b)².
    pub squared_error: f64,
    /// Σ over the region's pixels of the SSIM map.
    pub ssim: f64,
    /// Pixels in the region.
    pub pixels: usize,
}

impl RegionSums {
    /// PSNR over the region (dB, ≤ 120), `None` without pixels.
    pub fn psnr(&self) -> Option<f64> {
        (self.pixels > 0).then(|| psnr_of_mse(self.squared_error / (3 * self.pixels) as f64))
    }

    /// Mean SSIM over the region, `None` without pixels.
    pub fn ssim(&self) -> Option<f64> {
        (self.pixels > 0).then(|| self.ssim / self.pixels as f64)
    }

    /// Adds another region's sums (e.g. the same region of another camera).
    pub fn add(&mut self, o: &RegionSums) {
        self.squared_error += o.squared_error;
        self.ssim += o.ssim;
        self.pixels += o.pixels;
    }
}

/// Region sums of `a` against `b` over `mask` (`H·W`; `None` = every pixel), given
/// the pair's [`ssim_map`].
pub fn region_sums(
    a: &[f32],
    b: &[f32],
    ssim: &[f64],
    mask: Option<&[bool]>,
    width: usize,
    height: usize,
) -> Result<RegionSums, InputError> {
    check_image("metric image", a, width, height)?;
    check_image("metric reference", b, width, height)?;
    if ssim.len() != width * height {
        return Err(InputError::Length {
            what: "SSIM map",
            expected: width * height,
            found: ssim.len(),
        });
    }
    if let Some(m) = mask {
        check_mask(m, width, height)?;
    }
    let mut s = RegionSums::default();
    for i in 0..width * height {
        if mask.is_some_and(|m| !m[i]) {
            continue;
        }
        for c in 0..3 {
            s.squared_error += ((a[3 * i + c] - b[3 * i + c]) as f64).powi(2);
        }
        s.ssim += ssim[i];
        s.pixels += 1;
    }
    Ok(s)
}

/// PSNR of `a` against `b` over `mask` (`None` = the full frame); `None` if the mask
/// is empty.
pub fn masked_psnr(
    a: &[f32],
    b: &[f32],
    mask: Option<&[bool]>,
    width: usize,
    height: usize,
) -> Result<Option<f64>, InputError> {
    let zero = vec![0.0; width * height];
    Ok(region_sums(a, b, &zero, mask, width, height)?.psnr())
}

/// SSIM of `a` against `b` over `mask` (`None` = the full frame); `None` if the mask
/// is empty.
pub fn masked_ssim(
    a: &[f32],
    b: &[f32],
    mask: Option<&[bool]>,
    width: usize,
    height: usize,
) -> Result<Option<f64>, InputError> {
    let map = ssim_map(a, b, width, height)?;
    Ok(region_sums(a, b, &map, mask, width, height)?.ssim())
}

/// The three regions of one camera frame. `moving` is `None` where the data has no
/// evaluation-only ids and poses (then the moving-object scores are absent).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameMasks {
    /// Image width, in pixels.
    pub width: usize,
    /// Image height, in pixels.
    pub height: usize,
    /// Workspace pixels, row-major `H·W`: valid depth that unprojects inside the encoder's
    /// workspace box.
    pub workspace: Vec<bool>,
    /// Moving-object pixels, row-major `H·W` (see [`moving_object_mask`]).
    pub moving: Option<Vec<bool>>,
}

/// Full frame, workspace and moving-object sums of one or more frames.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Scores {
    /// Sums over every pixel.
    pub full: RegionSums,
    /// Sums over the workspace pixels.
    pub workspace: RegionSums,
    /// `None` when no frame had moving-object labels.
    pub moving: Option<RegionSums>,
}

impl Scores {
    /// Adds another frame's (camera's) sums: scores of a step pool its cameras.
    pub fn add(&mut self, o: &Scores) {
        self.full.add(&o.full);
        self.workspace.add(&o.workspace);
        if let Some(m) = &o.moving {
            self.moving.get_or_insert_with(RegionSums::default).add(m);
        }
    }

    /// `(name, sums)` for "full", "workspace", "moving" (absent without labels).
    pub fn regions(&self) -> Vec<(&'static str, RegionSums)> {
        let mut v = vec![("full", self.full), ("workspace", self.workspace)];
        if let Some(m) = self.moving {
            v.push(("moving", m));
        }
        v
    }

    /// A JSON object `{"full": {"psnr", "ssim", "pixels"}, "workspace": …, "moving": …}`
    /// (scores without pixels, and a missing moving region, are null).
    pub fn to_json(&self) -> String {
        let num = |v: Option<f64>| match v {
            Some(x) if x.is_finite() => format!("{x:.4}"),
            _ => "null".into(),
        };
        let region = |s: Option<RegionSums>| match s {
            Some(s) => format!(
                "{{\"psnr\":{},\"ssim\":{},\"pixels\":{}}}",
                num(s.psnr()),
                num(s.ssim()),
                s.pixels
            ),
            None => "null".into(),
        };
        format!(
            "{{\"full\":{},\"workspace\":{},\"moving\":{}}}",
            region(Some(self.full)),
            region(Some(self.workspace)),
            region(self.moving)
        )
    }

    /// One line: `full P dB / S, workspace P dB / S, moving P dB / S` (`–` for none).
    pub fn summary(&self) -> String {
        let f = |s: Option<RegionSums>| match s {
            Some(s) if s.pixels > 0 => format!(
                "{:.2} dB / {:.3}",
                s.psnr().unwrap_or(f64::NAN),
                s.ssim().unwrap_or(f64::NAN)
            ),
            Some(_) => "– (no pixels)".into(),
            None => "– (no labels)".into(),
        };
        format!(
            "workspace {}, moving {}, full {}",
            f(Some(self.workspace)),
            f(self.moving),
            f(Some(self.full))
        )
    }
}

/// Scores of rendering `a` against target `b` on one frame's three regions.
pub fn score_frame(a: &[f32], b: &[f32], masks: &FrameMasks) -> Result<Scores, InputError> {
    let (w, h) = (masks.width, masks.height);
    let map = ssim_map(a, b, w, h)?;
    Ok(Scores {
        full: region_sums(a, b, &map, None, w, h)?,
        workspace: region_sums(a, b, &map, Some(&masks.workspace), w, h)?,
        moving: match &masks.moving {
            Some(m) => Some(region_sums(a, b, &map, Some(m), w, h)?),
            None => None,
        },
    })
}

/// Did an object move between poses `a` and `b` (position x, y, z and quaternion
/// w, x, y, z): by more than [`MOVED_DISTANCE_M`] or [`MOVED_ANGLE_DEG`]?
pub fn pose_changed(a: &[f32; 7], b: &[f32; 7]) -> bool {
    let dp = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    let na = (a[3..].iter().map(|v| v * v).sum::<f32>()).sqrt();
    let nb = (b[3..].iter().map(|v| v * v).sum::<f32>()).sqrt();
    let dot = (a[3] * b[3] + a[4] * b[4] + a[5] * b[5] + a[6] * b[6]) / (na * nb).max(1e-12);
    let angle = 2.0 * dot.abs().min(1.0).acos();
    dp > MOVED_DISTANCE_M || angle > MOVED_ANGLE_DEG.to_radians()
}

/// Moving-object pixels of one camera (`H·W`): pixels whose id — in the scored frame
/// `ids_now` or in the same camera's last input frame `ids_ref` — is an object
/// `o` (id `o + 1`) with `moved[o]`. Ids 0 (background) and `robot_id` never count;
/// ids beyond `moved` are an error.
pub fn moving_object_mask(
    ids_now: &[u8],
    ids_ref: &[u8],
    moved: &[bool],
    robot_id: u8,
) -> Result<Vec<bool>, InputError> {
    if ids_now.len() != ids_ref.len() {
        return Err(InputError::Length {
            what: "moving-object mask: reference ids",
            expected: ids_now.len(),
            found: ids_ref.len(),
        });
    }
    let is_moving = |id: u8| -> Result<bool, InputError> {
        if id == 0 || id == robot_id {
            return Ok(false);
        }
        moved.get(id as usize - 1).copied().ok_or_else(|| {
            InputError::Other(format!(
                "moving-object mask: object id {id} but {} objects have poses",
                moved.len()
            ))
        })
    };
    ids_now
        .iter()
        .zip(ids_ref)
        .map(|(&a, &b)| Ok(is_moving(a)? || is_moving(b)?))
        .collect()
}

/// Which objects moved between the reference poses (last input step) and the scored
/// step's poses.
pub fn moved_objects(
    poses_ref: &[[f32; 7]],
    poses_now: &[[f32; 7]],
) -> Result<Vec<bool>, InputError> {
    if poses_ref.len() != poses_now.len() {
        return Err(InputError::Length {
            what: "object poses",
            expected: poses_ref.len(),
            found: poses_now.len(),
        });
    }
    Ok(poses_ref
        .iter()
        .zip(poses_now)
        .map(|(a, b)| pose_changed(a, b))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Naive f64 SSIM map: the 2-D window summed directly.
    fn naive_ssim_map(a: &[f32], b: &[f32], w: usize, h: usize) -> Vec<f64> {
        let r = SSIM_RADIUS as isize;
        let mut map = vec![0.0; w * h];
        for y in 0..h as isize {
            for x in 0..w as isize {
                for ch in 0..3 {
                    let (mut ws, mut ma, mut mb, mut aa, mut bb, mut ab) =
                        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
                    for dy in -r..=r {
                        for dx in -r..=r {
                            let (xx, yy) = (x + dx, y + dy);
                            if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                                continue;
                            }
                            let g = (-((dx * dx + dy * dy) as f64) / (2.0 * 1.5 * 1.5)).exp();
                            let i = (yy as usize * w + xx as usize) * 3 + ch;
                            let (p, q) = (a[i] as f64, b[i] as f64);
                            ws += g;
                            ma += g * p;
                            mb += g * q;
                            aa += g * p * p;
                            bb += g * q * q;
                            ab += g * p * q;
                        }
                    }
                    let (ma, mb, aa, bb, ab) = (ma / ws, mb / ws, aa / ws, bb / ws, ab / ws);
                    let (c1, c2) = (1e-4, 9e-4);
                    map[y as usize * w + x as usize] += ((2.0 * ma * mb + c1)
                        * (2.0 * (ab - ma * mb) + c2))
                        / ((ma * ma + mb * mb + c1) * (aa - ma * ma + bb - mb * mb + c2))
                        / 3.0;
                }
            }
        }
        map
    }

    fn image(w: usize, h: usize, seed: u64) -> Vec<f32> {
        let mut rng = crate::rng::SplitMix64::new(seed);
        (0..w * h * 3).map(|_| rng.next_f64() as f32).collect()
    }

    #[test]
    fn psnr_of_a_known_mse_and_of_identical_images() {
        let (w, h) = (6, 4);
        let a = vec![0.5f32; w * h * 3];
        // Every channel of every pixel off by 0.1: MSE 0.01 → 20 dB.
        let b: Vec<f32> = a.iter().map(|v| v + 0.1).collect();
        let p = masked_psnr(&a, &b, None, w, h).unwrap().unwrap();
        assert!((p - 20.0).abs() < 1e-5, "{p}");
        assert_eq!(masked_psnr(&a, &a, None, w, h).unwrap(), Some(PSNR_MAX_DB));
        // One pixel off by 1 in one channel: MSE 1 / 72 over the frame.
        let mut c = a.clone();
        c[7] = 1.5;
        let p = masked_psnr(&a, &c, None, w, h).unwrap().unwrap();
        assert!((p - 10.0 * 72f64.log10()).abs() < 1e-9, "{p}");
        // A mask that excludes that pixel (index 2) scores identical images…
        let mut m = vec![true; w * h];
        m[2] = false;
        assert_eq!(
            masked_psnr(&a, &c, Some(&m), w, h).unwrap(),
            Some(PSNR_MAX_DB)
        );
        // … one with only it gives MSE 1/3; an empty mask gives none.
        let only: Vec<bool> = (0..w * h).map(|i| i == 2).collect();
        let p = masked_psnr(&a, &c, Some(&only), w, h).unwrap().unwrap();
        assert!((p - 10.0 * 3f64.log10()).abs() < 1e-9, "{p}");
        assert_eq!(
            masked_psnr(&a, &c, Some(&vec![false; w * h]), w, h).unwrap(),
            None
        );
        assert!(masked_psnr(&a, &c, Some(&m[1..]), w, h).is_err());
        assert!(masked_psnr(&a[3..], &c, None, w, h).is_err());
    }

    #[test]
    fn ssim_matches_the_naive_window_sum() {
        for (w, h) in [(23, 17), (8, 8), (3, 30)] {
            let a = image(w, h, 1);
            let b: Vec<f32> = image(w, h, 2)
                .iter()
                .zip(&a)
                .map(|(n, x)| 0.7 * x + 0.3 * n)
                .collect();
            let fast = ssim_map(&a, &b, w, h).unwrap();
            let naive = naive_ssim_map(&a, &b, w, h);
            for (f, n) in fast.iter().zip(&naive) {
                assert!((f - n).abs() < 1e-9, "{w}x{h}: {f} vs {n}");
            }
            let mean = naive.iter().sum::<f64>() / naive.len() as f64;
            let s = masked_ssim(&a, &b, None, w, h).unwrap().unwrap();
            assert!((s - mean).abs() < 1e-9 && s < 0.99, "{s} {mean}");
        }
    }

    #[test]
    fn ssim_of_identical_images_and_masks() {
        let (w, h) = (20, 12);
        let a = image(w, h, 3);
        assert!((masked_ssim(&a, &a, None, w, h).unwrap().unwrap() - 1.0).abs() < 1e-12);
        // Change the left 5 columns; pixels ≥ 6 columns away from them (the window's
        // reach is 5) keep SSIM 1, the changed ones do not.
        let mut b = a.clone();
        for y in 0..h {
            for x in 0..5 {
                for c in 0..3 {
                    b[(y * w + x) * 3 + c] = 1.0 - a[(y * w + x) * 3 + c];
                }
            }
        }
        let far: Vec<bool> = (0..w * h).map(|i| i % w >= 10).collect();
        let near: Vec<bool> = (0..w * h).map(|i| i % w < 5).collect();
        assert!((masked_ssim(&a, &b, Some(&far), w, h).unwrap().unwrap() - 1.0).abs() < 1e-12);
        assert!(masked_ssim(&a, &b, Some(&near), w, h).unwrap().unwrap() < 0.5);
        assert_eq!(
            masked_ssim(&a, &b, Some(&vec![false; w * h]), w, h).unwrap(),
            None
        );
    }

    #[test]
    fn scores_pool_cameras_and_regions() {
        let (w, h) = (12, 12);
        let a = vec![0.2f32; w * h * 3];
        let mut b = a.clone();
        for v in &mut b[..w * 3] {
            *v = 0.7; // the first row differs by 0.5
        }
        let masks = FrameMasks {
            width: w,
            height: h,
            workspace: (0..w * h).map(|i| i >= w).collect(), // all but the first row
            moving: Some((0..w * h).map(|i| i < 2 * w).collect()), // the first two rows
        };
        let s = score_frame(&a, &b, &masks).unwrap();
        assert_eq!(s.workspace.psnr(), Some(PSNR_MAX_DB));
        assert_eq!((s.full.pixels, s.workspace.pixels), (144, 132));
        let m = s.moving.unwrap();
        assert!((m.psnr().unwrap() - psnr_of_mse(0.25 * 12.0 / 24.0)).abs() < 1e-9);
        assert!((s.full.psnr().unwrap() - psnr_of_mse(0.25 / 12.0)).abs() < 1e-9);
        // Pooling two cameras: the MSE of all their pixels, not the mean of PSNRs.
        let mut both = s;
        let no_labels = Scores {
            moving: None,
            ..score_frame(&a, &a, &masks).unwrap()
        };
        both.add(&no_labels);
        assert!((both.full.psnr().unwrap() - psnr_of_mse(0.25 / 24.0)).abs() < 1e-9);
        assert_eq!(both.moving.unwrap().pixels, 24);
        let j: serde_json::Value = serde_json::from_str(&no_labels.to_json()).unwrap();
        assert!(j["moving"].is_null() && j["workspace"]["pixels"] == 132);
        assert_eq!(j["full"]["psnr"].as_f64(), Some(PSNR_MAX_DB));
    }

    #[test]
    fn moved_objects_and_their_pixels() {
        let still = [0.5, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0];
        let shifted = [0.503, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0];
        let nudged = [0.501, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0];
        let half = 1f32.to_radians().sin(); // a 2° turn about z
        let turned = [0.5, 0.5, 0.02, (1.0 - half * half).sqrt(), 0.0, 0.0, half];
        let flipped = [0.5, 0.5, 0.02, -1.0, 0.0, 0.0, 0.0]; // the same rotation
        assert!(!pose_changed(&still, &still) && !pose_changed(&still, &nudged));
        assert!(!pose_changed(&still, &flipped));
        assert!(pose_changed(&still, &shifted) && pose_changed(&still, &turned));
        let moved = moved_objects(&[still, still], &[shifted, still]).unwrap();
        assert_eq!(moved, vec![true, false]);
        // Object 0 (id 1) moved: its pixels in either frame; object 1, table and robot not.
        let mask = moving_object_mask(&[0, 1, 2, 0, 255], &[1, 0, 2, 255, 0], &moved, 255).unwrap();
        assert_eq!(mask, vec![true, true, false, false, false]);
        assert!(moving_object_mask(&[3], &[0], &moved, 255).is_err());
        assert!(moving_object_mask(&[0, 0], &[0], &moved, 255).is_err());
        assert!(moved_objects(&[still], &[]).is_err());
    }
}
