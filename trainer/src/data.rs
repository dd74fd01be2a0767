//! What the trainer consumes: snippets of RGB-D frames from calibrated cameras plus
//! the robot skeleton (docs/model.md §2–3, §7). The episode reader (`hdvpd-data`) produces
//! these; [`synthetic_snippet`] makes small analytic scenes for tests.

use hdvpd_runtime::config::SKELETON_POINTS;
use hdvpd_runtime::rng::SplitMix64;

use crate::error::{Result, TrainError};

/// One camera image at one timestep.
#[derive(Clone, Debug)]
pub struct CameraFrame {
    pub width: usize,
    pub height: usize,
    /// Row-major H×W×3.
    pub rgb: Vec<u8>,
    /// Row-major H×W metres along the camera's z axis; 0 or non-finite = invalid.
    pub depth: Vec<f32>,
    /// Pinhole intrinsics, row-major 3×3.
    pub k: [[f32; 3]; 3],
    /// Camera-to-world, row-major 4×4 (OpenCV camera axes).
    pub cam_to_world: [[f32; 4]; 4],
}

impl CameraFrame {
    /// The workspace pixels of this frame as camera `index` (docs/model.md §8: valid
    /// depth that unprojects inside `e`'s workspace box), row-major.
    pub fn workspace_mask(
        &self,
        index: usize,
        e: &hdvpd_runtime::config::EncoderConfig,
    ) -> std::result::Result<Vec<bool>, hdvpd_runtime::InputError> {
        use hdvpd_runtime::encode::{workspace_mask, Camera, Depth, Intrinsics};
        let camera = Camera {
            width: self.width,
            height: self.height,
            intrinsics: Intrinsics::from_matrix(index, self.k)?,
            camera_to_world: self.cam_to_world,
        };
        workspace_mask(
            &camera,
            Depth::Meters(&self.depth),
            e.max_depth,
            e.workspace_min,
            e.workspace_max,
        )
    }

    /// The unnormalized ray direction `R·((u+½−cx)/fx, (v+½−cy)/fy, 1)` of a pixel
    /// (docs/model.md §5.1), and the camera centre.
    pub fn ray(&self, u: usize, v: usize) -> ([f32; 3], [f32; 3]) {
        let c = [
            (u as f32 + 0.5 - self.k[0][2]) / self.k[0][0],
            (v as f32 + 0.5 - self.k[1][2]) / self.k[1][1],
            1.0,
        ];
        let m = &self.cam_to_world;
        let d = [0, 1, 2].map(|r| m[r][0] * c[0] + m[r][1] * c[1] + m[r][2] * c[2]);
        (d, [m[0][3], m[1][3], m[2][3]])
    }

    /// Target colour of a pixel in [0,1]: white where depth is invalid or > max_depth.
    pub fn target(&self, pixel: usize, max_depth: f32) -> [f32; 3] {
        hdvpd_runtime::encode::target_color(&self.rgb, self.depth[pixel], pixel, max_depth)
    }

    pub fn check(&self) -> Result<()> {
        let n = self.width * self.height;
        if self.rgb.len() != 3 * n || self.depth.len() != n {
            return Err(TrainError::Data(format!(
                "frame {}x{}: rgb has {} bytes and depth {} values",
                self.width,
                self.height,
                self.rgb.len(),
                self.depth.len()
            )));
        }
        if !self.width.is_multiple_of(8) || !self.height.is_multiple_of(8) || n == 0 {
            return Err(TrainError::Data(format!(
                "frame {}x{}: width and height must be positive multiples of 8",
                self.width, self.height
            )));
        }
        // The runtime's rule (rollout rejects the same cameras): pinhole K without
        // skew, finite positive focal lengths.
        hdvpd_runtime::encode::Intrinsics::from_matrix(0, self.k)
            .map_err(|e| TrainError::Data(format!("frame {}x{}: {e}", self.width, self.height)))?;
        hdvpd_runtime::encode::validate_pose(0, &self.cam_to_world)
            .map_err(|e| TrainError::Data(format!("frame {}x{}: {e}", self.width, self.height)))?;
        Ok(())
    }
}

/// Consecutive timesteps (500 ms apart): frames[t][camera] and skeleton[t].
#[derive(Clone, Debug)]
pub struct Snippet {
    pub frames: Vec<Vec<CameraFrame>>,
    pub skeleton: Vec<[[f32; 3]; SKELETON_POINTS]>,
    /// Evaluation-only ground truth, where the episode has it.
    pub labels: Option<Labels>,
}

#[derive(Clone, Debug)]
/// Per-pixel ids and object poses of a snippet (docs/data.md `object_ids`,
/// `object_poses`): what the eval needs to score the regions where objects move.
pub struct Labels {
    /// `ids[t][camera]`, `H·W`: 0 background, o + 1 object o, `robot_id` robot.
    pub ids: Vec<Vec<Vec<u8>>>,
    /// `poses[t][object]`: position (m) and quaternion.
    pub poses: Vec<Vec<[f32; 7]>>,
    pub robot_id: u8,
}

impl Snippet {
    pub fn steps(&self) -> usize {
        self.frames.len()
    }

    pub fn check(&self, needed_steps: usize) -> Result<()> {
        if self.frames.len() < needed_steps || self.skeleton.len() != self.frames.len() {
            return Err(TrainError::Data(format!(
                "snippet has {} frame steps and {} skeletons, need {} of each",
                self.frames.len(),
                self.skeleton.len(),
                needed_steps
            )));
        }
        for f in self.frames.iter().flatten() {
            f.check()?;
        }
        Ok(())
    }

    /// The 78 kinematic points of the step predicting `t`: skeletons t−2, t−1, t.
    pub fn kinematic_points(&self, t: usize) -> Vec<[f32; 3]> {
        (t - 2..=t).flat_map(|s| self.skeleton[s]).collect()
    }
}

/// A source of training snippets.
pub trait SnippetSource {
    fn len(&self) -> usize;
    fn get(&self, index: usize) -> Result<Snippet>;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A camera at `eye` looking at `target` (OpenCV axes, world z up).
pub fn look_at(eye: [f32; 3], target: [f32; 3]) -> [[f32; 4]; 4] {
    let norm = |v: [f32; 3]| {
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        v.map(|x| x / l)
    };
    let cross = |a: [f32; 3], b: [f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let f = norm([0, 1, 2].map(|i| target[i] - eye[i]));
    let r = norm(cross(f, [0.0, 0.0, 1.0]));
    let d = cross(f, r);
    let mut m = [[0f32; 4]; 4];
    for i in 0..3 {
        m[i] = [r[i], d[i], f[i], eye[i]];
    }
    m[3] = [0.0, 0.0, 0.0, 1.0];
    m
}

/// An analytic push scene: a checkered table (z = 0 over [0,1]²), a red box that
/// moves `push` metres along +y per step, and a skeleton that moves with it; two fixed
/// cameras, `width`×`height` pixels. Deterministic in `seed` (box start).
pub fn synthetic_snippet(
    steps: usize,
    width: usize,
    height: usize,
    push: f32,
    seed: u64,
) -> Snippet {
    let mut rng = SplitMix64::new(seed);
    let bx = 0.35 + 0.2 * rng.next_f64() as f32;
    let by = 0.3 + 0.1 * rng.next_f64() as f32;
    let f = width as f32 * 0.9;
    let k = [
        [f, 0.0, width as f32 / 2.0],
        [0.0, f, height as f32 / 2.0],
        [0.0, 0.0, 1.0],
    ];
    let cams = [
        look_at([0.5, -0.5, 0.8], [0.5, 0.45, 0.0]),
        look_at([1.4, 0.5, 0.7], [0.5, 0.5, 0.0]),
    ];
    let mut frames = Vec::new();
    let mut skeleton = Vec::new();
    for t in 0..steps {
        let y0 = by + push * t as f32;
        let lo = [bx, y0, 0.0];
        let hi = [bx + 0.15, y0 + 0.15, 0.12];
        let mut row = Vec::new();
        for cam in cams {
            let mut fr = CameraFrame {
                width,
                height,
                rgb: vec![255; width * height * 3],
                depth: vec![0.0; width * height],
                k,
                cam_to_world: cam,
            };
            for v in 0..height {
                for u in 0..width {
                    let (d, o) = fr.ray(u, v);
                    let (t_hit, col) = cast(o, d, lo, hi);
                    if let Some(t_hit) = t_hit {
                        let px = v * width + u;
                        fr.depth[px] = t_hit;
                        fr.rgb[px * 3..px * 3 + 3].copy_from_slice(&col);
                    }
                }
            }
            row.push(fr);
        }
        frames.push(row);
        let mut sk = [[0f32; 3]; SKELETON_POINTS];
        for (j, p) in sk.iter_mut().enumerate() {
            *p = [bx + 0.006 * j as f32, y0 - 0.03, 0.05 + 0.004 * j as f32];
        }
        skeleton.push(sk);
    }
    Snippet {
        frames,
        skeleton,
        labels: None,
    }
}

/// Ray (parameter = camera-z depth, since d has camera-z component 1) against the box
/// and the table; returns depth and colour.
fn cast(o: [f32; 3], d: [f32; 3], lo: [f32; 3], hi: [f32; 3]) -> (Option<f32>, [u8; 3]) {
    let (mut t0, mut t1) = (0.0f32, f32::INFINITY);
    for a in 0..3 {
        let inv = 1.0 / d[a];
        let (mut ta, mut tb) = ((lo[a] - o[a]) * inv, (hi[a] - o[a]) * inv);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
    }
    if t0 <= t1 && t0 > 0.0 {
        let p = [0, 1, 2].map(|a| o[a] + t0 * d[a]);
        let shade = if p[2] > hi[2] - 1e-4 { 230 } else { 170 };
        return (Some(t0), [shade, 40, 30]);
    }
    if d[2] < 0.0 {
        let t = -o[2] / d[2];
        let p = [o[0] + t * d[0], o[1] + t * d[1]];
        if (0.0..=1.0).contains(&p[0]) && (0.0..=1.0).contains(&p[1]) {
            let checker = ((p[0] / 0.1).floor() + (p[1] / 0.1).floor()) as i64 % 2 == 0;
            return (
                Some(t),
                if checker {
                    [90, 120, 200]
                } else {
                    [200, 200, 170]
                },
            );
        }
    }
    (None, [255; 3])
}
