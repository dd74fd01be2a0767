//! Pinhole cameras in the OpenCV convention (x right, y down, z forward) with a
//! camera-to-world transform, and the pixel-centre rule of docs/model.md §2.4: pixel (u, v)
//! covers [u, u+1) x [v, v+1) and its centre is (u + 0.5, v + 0.5).

/// One camera at one timestep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Intrinsics `K` (row-major 3x3).
    pub k: [[f32; 3]; 3],
    /// Camera-to-world transform (row-major 4x4): `p_world = R p_cam + t`.
    pub cam_to_world: [[f32; 4]; 4],
}

impl Camera {
    /// World point of pixel (u, v) (integer indices) at depth `z` (metres along the
    /// camera's z axis).
    pub fn unproject(&self, u: usize, v: usize, z: f32) -> [f32; 3] {
        self.unproject_continuous(u as f32 + 0.5, v as f32 + 0.5, z)
    }

    /// World point at continuous image coordinates (x, y) (pixel centres at +0.5).
    pub fn unproject_continuous(&self, x: f32, y: f32, z: f32) -> [f32; 3] {
        let k = &self.k;
        let pc = [(x - k[0][2]) * z / k[0][0], (y - k[1][2]) * z / k[1][1], z];
        let t = &self.cam_to_world;
        let mut out = [0f32; 3];
        for (i, o) in out.iter_mut().enumerate() {
            *o = t[i][0] * pc[0] + t[i][1] * pc[1] + t[i][2] * pc[2] + t[i][3];
        }
        out
    }

    /// Camera-frame coordinates of a world point (inverse of the rigid transform).
    pub fn world_to_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let t = &self.cam_to_world;
        let d = [p[0] - t[0][3], p[1] - t[1][3], p[2] - t[2][3]];
        // R is orthonormal: R^-1 = R^T.
        let mut out = [0f32; 3];
        for (j, o) in out.iter_mut().enumerate() {
            *o = t[0][j] * d[0] + t[1][j] * d[1] + t[2][j] * d[2];
        }
        out
    }

    /// Continuous image coordinates (x, y) and depth z of a world point; `None`
    /// behind the camera. Pixel (u, v) holds the point when `u = floor(x)`, `v = floor(y)`.
    pub fn project(&self, p: [f32; 3]) -> Option<(f32, f32, f32)> {
        let c = self.world_to_camera(p);
        if c[2] <= 1e-6 {
            return None;
        }
        let k = &self.k;
        Some((
            k[0][0] * c[0] / c[2] + k[0][2],
            k[1][1] * c[1] / c[2] + k[1][2],
            c[2],
        ))
    }
}
