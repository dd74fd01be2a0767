//! Scene editing in 3D (VPD-style): move, rotate, delete or duplicate the selected
//! particles of an encoded state ("what if the box were 5 cm to the left?"), then
//! render the result or roll it forward. Features travel with their particles, so an
//! edited object keeps its appearance.

use crate::error::InputError;
use crate::limits::MAX_PARTICLES;

use super::select::centroid;

/// One edit of the selected particles.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Edit {
    /// Add this offset (m, world) to every selected particle.
    Translate([f32; 3]),
    /// Rotate by `radians` about `axis` (world, need not be unit) through the
    /// selection's centroid (right-hand rule).
    Rotate {
        /// The rotation axis (world frame; non-zero, need not be unit length).
        axis: [f32; 3],
        /// The angle, in radians (right-hand rule about `axis`).
        radians: f32,
    },
    /// Remove the selected particles (the others keep their order).
    Delete,
    /// Append a copy of the selected particles moved by this offset (m).
    Duplicate([f32; 3]),
}

fn finite(what: &str, v: &[f32]) -> Result<(), InputError> {
    if v.iter().any(|a| !a.is_finite()) {
        return Err(InputError::Other(format!("edit: {what} must be finite")));
    }
    Ok(())
}

/// Rotation matrix of `radians` about unit axis `u` (Rodrigues).
fn rotation(u: [f32; 3], radians: f32) -> [[f32; 3]; 3] {
    let (s, c) = radians.sin_cos();
    let t = 1.0 - c;
    let [x, y, z] = u;
    [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]
}

/// Applies `edit` to the particles `selection` (indices into `x`, ascending or not,
/// no repeats) of the state `(x, f)` with `feature_dim` features per particle.
/// Errors (state untouched): lengths, indices out of range or repeated, non-finite
/// parameters, a zero rotation axis, a result beyond `MAX_PARTICLES` or empty.
pub fn apply_edit(
    x: &mut Vec<[f32; 3]>,
    f: &mut Vec<f32>,
    feature_dim: usize,
    selection: &[u32],
    edit: &Edit,
) -> Result<(), InputError> {
    let n = x.len();
    if f.len() != n * feature_dim {
        return Err(InputError::Length {
            what: "edit features",
            expected: n * feature_dim,
            found: f.len(),
        });
    }
    if selection.is_empty() {
        return Err(InputError::Other(
            "edit: the selection holds no particle".into(),
        ));
    }
    let mut mark = vec![false; n];
    for &i in selection {
        let i = i as usize;
        if i >= n {
            return Err(InputError::IndexOutOfRange {
                what: "edit selection",
                index: i,
                count: n,
            });
        }
        if std::mem::replace(&mut mark[i], true) {
            return Err(InputError::DuplicateIndex {
                what: "edit selection",
                index: i,
            });
        }
    }
    match *edit {
        Edit::Translate(d) => {
            finite("translation", &d)?;
            for &i in selection {
                let p = &mut x[i as usize];
                for a in 0..3 {
                    p[a] += d[a];
                }
            }
        }
        Edit::Rotate { axis, radians } => {
            finite("rotation axis", &axis)?;
            finite("rotation angle", &[radians])?;
            let len = axis.iter().map(|a| a * a).sum::<f32>().sqrt();
            if len <= 0.0 {
                return Err(InputError::Other("edit: rotation axis is zero".into()));
            }
            let r = rotation(axis.map(|a| a / len), radians);
            let c = centroid(x, selection);
            for &i in selection {
                let p = x[i as usize];
                let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
                x[i as usize] = std::array::from_fn(|a| {
                    c[a] + r[a][0] * d[0] + r[a][1] * d[1] + r[a][2] * d[2]
                });
            }
        }
        Edit::Delete => {
            if selection.len() == n {
                return Err(InputError::Other(
                    "edit: deleting every particle leaves nothing to render".into(),
                ));
            }
            let mut w = 0;
            for r in 0..n {
                if !mark[r] {
                    x[w] = x[r];
                    f.copy_within(r * feature_dim..(r + 1) * feature_dim, w * feature_dim);
                    w += 1;
                }
            }
            x.truncate(w);
            f.truncate(w * feature_dim);
        }
        Edit::Duplicate(d) => {
            finite("duplicate offset", &d)?;
            let total = n + selection.len();
            if total > MAX_PARTICLES {
                return Err(InputError::TooLarge {
                    what: "particles after duplicating",
                    value: total,
                    max: MAX_PARTICLES,
                });
            }
            x.reserve(selection.len());
            f.reserve(selection.len() * feature_dim);
            for &i in selection {
                let i = i as usize;
                let p = x[i];
                x.push([p[0] + d[0], p[1] + d[1], p[2] + d[2]]);
                f.extend_from_within(i * feature_dim..(i + 1) * feature_dim);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> (Vec<[f32; 3]>, Vec<f32>) {
        (
            vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
            vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5],
        )
    }

    #[test]
    fn translate_rotate_delete_duplicate() {
        let (mut x, mut f) = state();
        apply_edit(&mut x, &mut f, 2, &[1], &Edit::Translate([0.0, 0.1, 0.0])).unwrap();
        assert_eq!(x[1], [1.0, 0.1, 0.0]);
        assert_eq!((x[0], x[2]), ([0.0; 3], [2.0, 0.0, 0.0]));

        let (mut x, mut f) = state();
        // Quarter turn about z through the centroid of particles 0 and 2 (1, 0, 0).
        let quarter = Edit::Rotate {
            axis: [0.0, 0.0, 2.0],
            radians: std::f32::consts::FRAC_PI_2,
        };
        apply_edit(&mut x, &mut f, 2, &[0, 2], &quarter).unwrap();
        for (got, want) in [(x[0], [1.0, -1.0, 0.0]), (x[2], [1.0, 1.0, 0.0])] {
            assert!((0..3).all(|a| (got[a] - want[a]).abs() < 1e-6), "{got:?}");
        }

        let (mut x, mut f) = state();
        apply_edit(&mut x, &mut f, 2, &[1], &Edit::Delete).unwrap();
        assert_eq!(x, vec![[0.0; 3], [2.0, 0.0, 0.0]]);
        assert_eq!(f, vec![0.0, 0.5, 2.0, 2.5]);

        let (mut x, mut f) = state();
        apply_edit(&mut x, &mut f, 2, &[2], &Edit::Duplicate([0.0, 0.0, 1.0])).unwrap();
        assert_eq!(x.len(), 4);
        assert_eq!(x[3], [2.0, 0.0, 1.0]);
        assert_eq!(&f[6..], &[2.0, 2.5]);
    }

    #[test]
    fn bad_edits_are_errors_and_leave_the_state() {
        let (mut x, mut f) = state();
        let (x0, f0) = (x.clone(), f.clone());
        let t = Edit::Translate([0.0, 1.0, 0.0]);
        assert!(apply_edit(&mut x, &mut f, 2, &[], &t).is_err());
        assert!(apply_edit(&mut x, &mut f, 2, &[3], &t).is_err());
        assert!(apply_edit(&mut x, &mut f, 2, &[1, 1], &t).is_err());
        assert!(apply_edit(&mut x, &mut f, 3, &[1], &t).is_err());
        assert!(apply_edit(&mut x, &mut f, 2, &[1], &Edit::Translate([f32::NAN; 3])).is_err());
        let zero = Edit::Rotate {
            axis: [0.0; 3],
            radians: 1.0,
        };
        assert!(apply_edit(&mut x, &mut f, 2, &[1], &zero).is_err());
        assert!(apply_edit(&mut x, &mut f, 2, &[0, 1, 2], &Edit::Delete).is_err());
        assert_eq!((x, f), (x0, f0));
    }
}
