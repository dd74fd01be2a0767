//! Object selection in 3D (the paper's "goals in 3D space"): which particles of the
//! input state are "the object" a cost talks about.
//!
//! Two ways:
//! - [`Region`]: the particles inside a box or sphere the user gives, in the world
//!   frame. This is what a robot has: no labels, only geometry.
//! - [`select_by_object_id`]: for evaluation on simulated data, the particles whose
//!   pixels carry the object's id at the input step. The id images (`object_ids` in
//!   docs/data.md) are **evaluation-only**: they choose which particle indices a cost
//!   reads and never enter the encoder, the dynamics or the renderer.

use crate::encode::Camera;
use crate::error::InputError;

/// A region of the world frame (metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Region {
    /// Axis-aligned box, `min ≤ p ≤ max` per axis (inclusive).
    Box {
        /// The low corner (x, y, z), metres.
        min: [f32; 3],
        /// The high corner (x, y, z), metres.
        max: [f32; 3],
    },
    /// Ball, `|p − center| ≤ radius`.
    Sphere {
        /// The centre (x, y, z), metres.
        center: [f32; 3],
        /// The radius, metres.
        radius: f32,
    },
}

impl Region {
    /// Finite bounds, `min ≤ max`, radius > 0.
    pub fn validate(&self) -> Result<(), InputError> {
        let bad = |why: &str| Err(InputError::Other(format!("selection region: {why}")));
        match *self {
            Region::Box { min, max } => {
                if min.iter().chain(&max).any(|v| !v.is_finite()) {
                    return bad("box corners must be finite");
                }
                if (0..3).any(|a| min[a] > max[a]) {
                    return bad("box min must not exceed max on any axis");
                }
            }
            Region::Sphere { center, radius } => {
                if center.iter().any(|v| !v.is_finite()) || !radius.is_finite() {
                    return bad("sphere centre and radius must be finite");
                }
                if radius <= 0.0 {
                    return bad("sphere radius must be > 0");
                }
            }
        }
        Ok(())
    }

    /// Whether point `p` (metres) lies in the region, boundary included.
    pub fn contains(&self, p: [f32; 3]) -> bool {
        match *self {
            Region::Box { min, max } => (0..3).all(|a| p[a] >= min[a] && p[a] <= max[a]),
            Region::Sphere { center, radius } => {
                let d2: f32 = (0..3).map(|a| (p[a] - center[a]).powi(2)).sum();
                d2 <= radius * radius
            }
        }
    }

    /// Indices (ascending) of the particles of `x` inside the region; an error when
    /// the region is invalid or holds no particle (a cost over nothing is meaningless).
    pub fn select(&self, x: &[[f32; 3]]) -> Result<Vec<u32>, InputError> {
        let mut sel = Vec::new();
        self.select_into(x, &mut sel)?;
        Ok(sel)
    }

    /// As [`Self::select`], into `out` (cleared first): no allocation where `out`
    /// already has room for `x.len()` indices (callers that must not allocate per
    /// call, such as the C ABI's planner, size it once). On an error `out` is empty.
    pub fn select_into(&self, x: &[[f32; 3]], out: &mut Vec<u32>) -> Result<(), InputError> {
        out.clear();
        self.validate()?;
        out.extend((0..x.len() as u32).filter(|&i| self.contains(x[i as usize])));
        if out.is_empty() {
            return Err(InputError::Other(format!(
                "selection region {self:?} holds none of the {} particles",
                x.len()
            )));
        }
        Ok(())
    }
}

/// One camera's per-pixel object ids and depth at the input step (evaluation only).
pub struct IdView<'a> {
    /// The camera the ids and depth were seen from.
    pub camera: Camera,
    /// `[H·W]`, the episode's `object_ids` of this camera and step.
    pub ids: &'a [u8],
    /// `[H·W]` metres, 0 = invalid: decides whether the pixel sees the particle or
    /// something in front of it.
    pub depth_m: &'a [f32],
}

/// Indices (ascending) of the particles of `x` that the views label `id`: a particle
/// is projected into every view; a view *sees* it when the pixel's depth is within
/// `depth_tolerance` metres of the particle's camera depth (otherwise the pixel shows
/// something in front of or behind it). The particle is selected when more of the
/// views that see it say `id` than say something else. Empty where no particle is
/// seen with `id` (an occluded or absent object): callers that need particles (the
/// costs, an edit) refuse an empty selection. Reads evaluation-only labels: see the
/// module docs.
pub fn select_by_object_id(
    x: &[[f32; 3]],
    views: &[IdView<'_>],
    id: u8,
    depth_tolerance: f32,
) -> Result<Vec<u32>, InputError> {
    if !(depth_tolerance.is_finite() && depth_tolerance > 0.0) {
        return Err(InputError::Other(format!(
            "object-id selection: depth tolerance {depth_tolerance} must be finite and > 0"
        )));
    }
    for (c, v) in views.iter().enumerate() {
        v.camera.validate(c)?;
        let px = v.camera.width * v.camera.height;
        for (what, len) in [("object ids", v.ids.len()), ("depth", v.depth_m.len())] {
            if len != px {
                return Err(InputError::ImageSize {
                    camera: c,
                    what,
                    height: v.camera.height,
                    width: v.camera.width,
                    expected: px,
                    found: len,
                });
            }
        }
    }
    let mut sel = Vec::new();
    for (i, &p) in x.iter().enumerate() {
        let (mut yes, mut no) = (0u32, 0u32);
        for v in views {
            let ([u, w], z) = v.camera.project(p);
            if !(z > 0.0 && u >= 0.0 && w >= 0.0) {
                continue;
            }
            let (u, w) = (u as usize, w as usize);
            if u >= v.camera.width || w >= v.camera.height {
                continue;
            }
            let pix = w * v.camera.width + u;
            let d = v.depth_m[pix];
            // NaN depth fails `d > 0.0` too: an invalid pixel sees nothing.
            if d.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
                || (d - z).abs() > depth_tolerance
            {
                continue;
            }
            if v.ids[pix] == id {
                yes += 1;
            } else {
                no += 1;
            }
        }
        if yes > no {
            sel.push(i as u32);
        }
    }
    Ok(sel)
}

/// Centroid of the selected particles.
pub fn centroid(x: &[[f32; 3]], selection: &[u32]) -> [f32; 3] {
    let mut s = [0f64; 3];
    for &i in selection {
        for a in 0..3 {
            s[a] += x[i as usize][a] as f64;
        }
    }
    let n = selection.len().max(1) as f64;
    s.map(|v| (v / n) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encode::Intrinsics;

    #[test]
    fn box_and_sphere_select_what_they_contain() {
        let x = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5]];
        let b = Region::Box {
            min: [0.4; 3],
            max: [1.0; 3],
        };
        assert_eq!(b.select(&x).unwrap(), vec![1, 2]);
        let s = Region::Sphere {
            center: [0.0; 3],
            radius: 0.9,
        };
        assert_eq!(s.select(&x).unwrap(), vec![0, 2]);
        let empty = Region::Sphere {
            center: [5.0; 3],
            radius: 0.1,
        };
        assert!(empty.select(&x).is_err());
        let inverted = Region::Box {
            min: [1.0; 3],
            max: [0.0; 3],
        };
        assert!(inverted.select(&x).is_err());
        let nan = Region::Sphere {
            center: [f32::NAN; 3],
            radius: 1.0,
        };
        assert!(nan.select(&x).is_err());
    }

    #[test]
    fn object_ids_select_seen_particles_and_respect_occlusion() {
        // A camera at the origin looking along +z (identity pose), 4×4 pixels.
        let camera = Camera {
            width: 4,
            height: 4,
            intrinsics: Intrinsics {
                fx: 4.0,
                fy: 4.0,
                cx: 2.0,
                cy: 2.0,
            },
            camera_to_world: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
        };
        let mut ids = vec![0u8; 16];
        let mut depth = vec![1.0f32; 16];
        // Pixel (2, 2) sees object 3 at depth 1 m.
        ids[2 * 4 + 2] = 3;
        // Pixel (3, 3) says object 3 too, but at 0.5 m: a point at 1 m behind it is hidden.
        ids[3 * 4 + 3] = 3;
        depth[3 * 4 + 3] = 0.5;
        let p_visible = camera.unproject(2, 2, 1.0);
        let p_hidden = camera.unproject(3, 3, 1.0);
        let p_table = camera.unproject(0, 0, 1.0);
        let views = [IdView {
            camera,
            ids: &ids,
            depth_m: &depth,
        }];
        let x = [p_table, p_visible, p_hidden];
        assert_eq!(select_by_object_id(&x, &views, 3, 0.02).unwrap(), vec![1]);
        assert!(select_by_object_id(&x, &views, 7, 0.02).unwrap().is_empty());
        assert!(select_by_object_id(&x, &views, 3, f32::NAN).is_err());
        let short = [IdView {
            camera,
            ids: &ids[..3],
            depth_m: &depth,
        }];
        assert!(select_by_object_id(&x, &short, 3, 0.02).is_err());
    }
}
