//! Pinhole cameras (docs/model.md §2.4, §5.1): OpenCV convention (x right, y down, z forward),
//! intrinsics `K` and a camera-to-world rigid transform. Shared by the encoder
//! (unprojection) and the renderer (rays).

use crate::error::InputError;

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x, pixels (> 0).
    pub fx: f32,
    /// Focal length along y, pixels (> 0).
    pub fy: f32,
    /// Principal point x, pixels (pixel u's centre is at u + ½).
    pub cx: f32,
    /// Principal point y, pixels (pixel v's centre is at v + ½).
    pub cy: f32,
}

impl Intrinsics {
    /// From a row-major 3×3 `K` (`[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`; skew must be 0).
    pub fn from_matrix(camera: usize, k: [[f32; 3]; 3]) -> Result<Self, InputError> {
        if k[0][1] != 0.0 || k[1][0] != 0.0 || k[2] != [0.0, 0.0, 1.0] {
            return Err(InputError::Intrinsics {
                camera,
                reason: format!("K = {k:?} is not [[fx,0,cx],[0,fy,cy],[0,0,1]]"),
            });
        }
        let i = Intrinsics {
            fx: k[0][0],
            fy: k[1][1],
            cx: k[0][2],
            cy: k[1][2],
        };
        i.validate(camera)?;
        Ok(i)
    }

    /// Checks that every value is finite and both focal lengths are > 0; `camera` is the index
    /// named in the error ([`InputError::Intrinsics`]).
    pub fn validate(&self, camera: usize) -> Result<(), InputError> {
        let v = [self.fx, self.fy, self.cx, self.cy];
        if v.iter().any(|x| !x.is_finite()) {
            return Err(InputError::Intrinsics {
                camera,
                reason: format!("non-finite value in fx,fy,cx,cy = {v:?}"),
            });
        }
        if !(self.fx > 0.0 && self.fy > 0.0) {
            return Err(InputError::Intrinsics {
                camera,
                reason: format!(
                    "focal lengths must be > 0, got fx {} fy {}",
                    self.fx, self.fy
                ),
            });
        }
        Ok(())
    }
}

/// Camera-to-world transform, row-major 4×4 (`[R t; 0 0 0 1]`).
pub type Pose = [[f32; 4]; 4];

/// Tolerance on `RᵀR = I` and `det R = 1` (f32 poses from simulators and trainers).
const RIGID_TOL: f32 = 1e-3;

/// Checks that `pose` is finite and rigid: orthonormal rotation with det +1 and a last
/// row of (0, 0, 0, 1).
pub fn validate_pose(camera: usize, pose: &Pose) -> Result<(), InputError> {
    let bad = |reason: String| Err(InputError::NonRigidPose { camera, reason });
    if pose.iter().flatten().any(|x| !x.is_finite()) {
        return bad("non-finite entry".into());
    }
    if pose[3] != [0.0, 0.0, 0.0, 1.0] {
        return bad(format!("last row {:?} is not (0, 0, 0, 1)", pose[3]));
    }
    for a in 0..3 {
        for b in 0..3 {
            let dot: f32 = (0..3).map(|r| pose[r][a] * pose[r][b]).sum();
            let want = if a == b { 1.0 } else { 0.0 };
            if (dot - want).abs() > RIGID_TOL {
                return bad(format!(
                    "columns {a},{b} of R have dot product {dot}, expected {want}"
                ));
            }
        }
    }
    let r = |i: usize, j: usize| pose[i][j];
    let det = r(0, 0) * (r(1, 1) * r(2, 2) - r(1, 2) * r(2, 1))
        - r(0, 1) * (r(1, 0) * r(2, 2) - r(1, 2) * r(2, 0))
        + r(0, 2) * (r(1, 0) * r(2, 1) - r(1, 1) * r(2, 0));
    if (det - 1.0).abs() > RIGID_TOL {
        return bad(format!("det R = {det} (a reflection or a scaled rotation)"));
    }
    Ok(())
}

/// `R·v + t` (a point from camera to world).
#[inline]
pub fn transform_point(pose: &Pose, v: [f32; 3]) -> [f32; 3] {
    let mut out = [0.0f32; 3];
    for (r, o) in out.iter_mut().enumerate() {
        *o = pose[r][0] * v[0] + pose[r][1] * v[1] + pose[r][2] * v[2] + pose[r][3];
    }
    out
}

/// `R·v` (a direction from camera to world).
#[inline]
pub fn rotate(pose: &Pose, v: [f32; 3]) -> [f32; 3] {
    let mut out = [0.0f32; 3];
    for (r, o) in out.iter_mut().enumerate() {
        *o = pose[r][0] * v[0] + pose[r][1] * v[1] + pose[r][2] * v[2];
    }
    out
}

/// A camera: image size, intrinsics and pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Image width, in pixels.
    pub width: usize,
    /// Image height, in pixels.
    pub height: usize,
    /// The pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// Camera-to-world rigid transform (camera frame: x right, y down, z forward; metres).
    pub camera_to_world: Pose,
}

impl Camera {
    /// Checks the intrinsics ([`Intrinsics::validate`]) and that the pose is finite and rigid
    /// ([`validate_pose`]); `camera` is the index named in errors. Image size is not checked here.
    pub fn validate(&self, camera: usize) -> Result<(), InputError> {
        self.intrinsics.validate(camera)?;
        validate_pose(camera, &self.camera_to_world)
    }

    /// Unprojects the centre of pixel (u, v) at camera depth z to world coordinates
    /// (docs/model.md §2.4): `((u+½−cx)z/fx, (v+½−cy)z/fy, z)` then `T·p`.
    #[inline]
    pub fn unproject(&self, u: usize, v: usize, z: f32) -> [f32; 3] {
        let k = &self.intrinsics;
        let pc = [
            (u as f32 + 0.5 - k.cx) * z / k.fx,
            (v as f32 + 0.5 - k.cy) * z / k.fy,
            z,
        ];
        transform_point(&self.camera_to_world, pc)
    }

    /// Ray through the centre of pixel (u, v) (docs/model.md §5.1): origin (camera centre) and
    /// `d = R·((u+½−cx)/fx, (v+½−cy)/fy, 1)`, so that the ray parameter is camera depth.
    #[inline]
    pub fn ray(&self, u: usize, v: usize) -> ([f32; 3], [f32; 3]) {
        let k = &self.intrinsics;
        let dc = [
            (u as f32 + 0.5 - k.cx) / k.fx,
            (v as f32 + 0.5 - k.cy) / k.fy,
            1.0,
        ];
        let p = &self.camera_to_world;
        ([p[0][3], p[1][3], p[2][3]], rotate(p, dc))
    }

    /// Projects a world point to continuous pixel coordinates and depth (inverse of
    /// [`Camera::unproject`], with pixel centres at integer + ½).
    pub fn project(&self, w: [f32; 3]) -> ([f32; 2], f32) {
        let p = &self.camera_to_world;
        let d = [w[0] - p[0][3], w[1] - p[1][3], w[2] - p[2][3]];
        // Rᵀ·d
        let c: [f32; 3] = std::array::from_fn(|a| p[0][a] * d[0] + p[1][a] * d[1] + p[2][a] * d[2]);
        let k = &self.intrinsics;
        ([k.fx * c[0] / c[2] + k.cx, k.fy * c[1] / c[2] + k.cy], c[2])
    }
}
