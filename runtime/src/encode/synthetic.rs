//! Synthetic RGB-D views of a table-top scene (a checkered table and a box) with
//! analytic depth, for tests, benchmarks and the CLI's demo paths.

use super::camera::{Camera, Intrinsics, Pose};

/// One rendered view: the camera and its images.
pub struct SyntheticView {
    /// The camera the view was rendered from.
    pub camera: Camera,
    /// RGB pixels, row-major `H×W×3`; white where nothing is hit.
    pub rgb: Vec<u8>,
    /// Camera depth in metres, row-major `H×W`; 0 where nothing is hit within 3 m.
    pub depth: Vec<f32>,
}

impl SyntheticView {
    /// The view as an encoder input (depth in metres).
    pub fn observation(&self) -> super::Observation<'_> {
        super::Observation {
            camera: self.camera,
            rgb: &self.rgb,
            depth: super::Depth::Meters(&self.depth),
        }
    }
}

/// Camera-to-world pose of a camera at `eye` looking at `target` (world z up).
pub fn look_at(eye: [f32; 3], target: [f32; 3]) -> Pose {
    let sub = |a: [f32; 3], b: [f32; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let norm = |a: [f32; 3]| {
        let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        [a[0] / n, a[1] / n, a[2] / n]
    };
    let cross = |a: [f32; 3], b: [f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let z = norm(sub(target, eye));
    let x = norm(cross(z, [0.0, 0.0, 1.0]));
    let y = cross(z, x);
    [
        [x[0], y[0], z[0], eye[0]],
        [x[1], y[1], z[1], eye[1]],
        [x[2], y[2], z[2], eye[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// The box on the table: [min, max] corners.
pub const BOX: ([f32; 3], [f32; 3]) = ([0.4, 0.4, 0.0], [0.6, 0.6, 0.12]);

/// Camera `index` of a fixed rig (two views from the front-left and front-right,
/// further indices circle around), `h × w` pixels with a ~60° horizontal field of view.
pub fn rig_camera(index: usize, h: usize, w: usize) -> Camera {
    let a = -2.2 + index as f32 * 1.3;
    let eye = [0.5 + 0.75 * a.cos(), 0.5 + 0.75 * a.sin(), 0.65];
    let f = 0.85 * w as f32;
    Camera {
        width: w,
        height: h,
        intrinsics: Intrinsics {
            fx: f,
            fy: f,
            cx: w as f32 / 2.0,
            cy: h as f32 / 2.0,
        },
        camera_to_world: look_at(eye, [0.5, 0.5, 0.05]),
    }
}

/// Ray-traces the scene for `camera`: depth (camera z; 0 where nothing is hit within
/// 3 m) and a colour (table checkerboard, box faces shaded).
pub fn render_view(camera: &Camera) -> SyntheticView {
    let (h, w) = (camera.height, camera.width);
    let mut rgb = vec![0u8; h * w * 3];
    let mut depth = vec![0.0f32; h * w];
    for v in 0..h {
        for u in 0..w {
            let (o, d) = camera.ray(u, v);
            let mut best = (f32::INFINITY, [255u8, 255, 255]);
            // Table z = 0 over [−0.1, 1.1]².
            if d[2] < 0.0 {
                let t = -o[2] / d[2];
                let p = [o[0] + t * d[0], o[1] + t * d[1]];
                if (-0.1..=1.1).contains(&p[0]) && (-0.1..=1.1).contains(&p[1]) {
                    let check = ((p[0] / 0.1).floor() + (p[1] / 0.1).floor()) as i64 & 1;
                    let c = if check == 0 {
                        [200, 180, 150]
                    } else {
                        [120, 100, 80]
                    };
                    best = (t, c);
                }
            }
            // Box: slab intersection.
            let (lo, hi) = BOX;
            let (mut t0, mut t1, mut axis) = (0.0f32, f32::INFINITY, 0);
            for a in 0..3 {
                let (ta, tb) = ((lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]);
                let (near, far) = (ta.min(tb), ta.max(tb));
                if near > t0 {
                    t0 = near;
                    axis = a;
                }
                t1 = t1.min(far);
            }
            if t0 <= t1 && t0 < best.0 {
                let shade = [[200u8, 40, 40], [170, 30, 30], [230, 60, 60]][axis];
                best = (t0, shade);
            }
            if best.0 < 3.0 {
                depth[v * w + u] = best.0;
                rgb[(v * w + u) * 3..(v * w + u) * 3 + 3].copy_from_slice(&best.1);
            } else {
                rgb[(v * w + u) * 3..(v * w + u) * 3 + 3].copy_from_slice(&[255, 255, 255]);
            }
        }
    }
    SyntheticView {
        camera: *camera,
        rgb,
        depth,
    }
}
