//! One episode file: memory-mapped, validated at open, then sliced by accessors.

use std::collections::HashMap;
use std::ops::Range;
use std::path::Path;

use hdvpd_format::tensor_file::{parse_bytes, MappedFile};
use hdvpd_format::WeightsError;
use safetensors::tensor::Dtype;

use crate::camera::Camera;
use crate::error::{DataError, Result};
use crate::meta::{EpisodeMeta, METADATA_KEY};

/// Skeleton points per timestep (docs/model.md §3).
pub const SKELETON_POINTS: usize = 26;

/// How depth is stored in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthStorage {
    /// u16 millimetres, 0 = invalid.
    U16Millimetres,
    /// f32 metres, 0 or non-finite = invalid.
    F32Metres,
}

#[derive(Clone, Debug)]
struct TensorInfo {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Range<usize>,
}

/// A validated episode. Dimensions: T steps, C cameras, H x W pixels, O objects.
pub struct Episode {
    file: MappedFile,
    meta: EpisodeMeta,
    tensors: HashMap<String, TensorInfo>,
    steps: usize,
    cameras: usize,
    height: usize,
    width: usize,
    depth: DepthStorage,
    intrinsics: Vec<[[f32; 3]; 3]>,
}

fn map_weights_err(e: WeightsError, path: &str) -> DataError {
    match e {
        WeightsError::Io { source, .. } => DataError::Io {
            path: path.to_string(),
            reason: source.to_string(),
        },
        WeightsError::Corrupt { reason, .. } => DataError::Corrupt {
            path: path.to_string(),
            reason,
        },
        other => DataError::Corrupt {
            path: path.to_string(),
            reason: other.to_string(),
        },
    }
}

fn dtype_name(d: Dtype) -> String {
    format!("{d:?}")
}

impl Episode {
    /// Memory-maps and validates an episode file.
    pub fn open(path: &Path) -> Result<Self> {
        let p = path.display().to_string();
        let file = MappedFile::open(path).map_err(|e| map_weights_err(e, &p))?;
        let base = file.bytes().as_ptr() as usize;
        let (tensors, metadata) = {
            let (st, metadata) =
                parse_bytes(&p, file.bytes()).map_err(|e| map_weights_err(e, &p))?;
            let mut tensors = HashMap::new();
            for (name, view) in st.tensors() {
                let start = view.data().as_ptr() as usize - base;
                let info = TensorInfo {
                    dtype: view.dtype(),
                    shape: view.shape().to_vec(),
                    bytes: start..start + view.data().len(),
                };
                tensors.insert(name, info);
            }
            (tensors, metadata)
        };
        let json = metadata
            .get(METADATA_KEY)
            .ok_or_else(|| DataError::Metadata {
                path: p.clone(),
                reason: format!("no `{METADATA_KEY}` key in the safetensors metadata"),
            })?;
        let meta = EpisodeMeta::parse(json).map_err(|reason| DataError::Metadata {
            path: p.clone(),
            reason,
        })?;
        let mut ep = Episode {
            file,
            meta,
            tensors,
            steps: 0,
            cameras: 0,
            height: 0,
            width: 0,
            depth: DepthStorage::U16Millimetres,
            intrinsics: Vec::new(),
        };
        ep.validate()?;
        Ok(ep)
    }

    fn path(&self) -> String {
        self.file.path().to_string()
    }

    fn info(&self, name: &'static str) -> Result<&TensorInfo> {
        self.tensors.get(name).ok_or(DataError::MissingTensor {
            path: self.path(),
            name,
        })
    }

    fn expect(
        &self,
        name: &str,
        dtypes: &[Dtype],
        expected_dtype: &'static str,
        shape: &[usize],
    ) -> Result<()> {
        let Some(info) = self.tensors.get(name) else {
            return Ok(()); // presence is checked by the caller where required
        };
        if !dtypes.contains(&info.dtype) {
            return Err(DataError::Dtype {
                path: self.path(),
                name: name.to_string(),
                found: dtype_name(info.dtype),
                expected: expected_dtype,
            });
        }
        if info.shape != shape {
            return Err(DataError::Shape {
                path: self.path(),
                name: name.to_string(),
                found: info.shape.clone(),
                expected: format!("{shape:?} (from `rgb` [T,C,H,W,3] and the metadata)"),
            });
        }
        Ok(())
    }

    fn validate(&mut self) -> Result<()> {
        let path = self.path();
        let rgb = self.info("rgb")?.clone();
        if rgb.dtype != Dtype::U8 {
            return Err(DataError::Dtype {
                path,
                name: "rgb".into(),
                found: dtype_name(rgb.dtype),
                expected: "U8",
            });
        }
        if rgb.shape.len() != 5 || rgb.shape[4] != 3 || rgb.shape[..4].contains(&0) {
            return Err(DataError::Shape {
                path,
                name: "rgb".into(),
                found: rgb.shape,
                expected: "[T,C,H,W,3] with T, C, H, W > 0".into(),
            });
        }
        let (t, c, h, w) = (rgb.shape[0], rgb.shape[1], rgb.shape[2], rgb.shape[3]);
        if self.meta.cameras.len() != c {
            return Err(DataError::Metadata {
                path,
                reason: format!(
                    "{} camera names for {c} cameras in `rgb`",
                    self.meta.cameras.len()
                ),
            });
        }
        for name in ["depth", "intrinsics", "extrinsics", "skeleton"] {
            if !self.tensors.contains_key(name) {
                return Err(DataError::MissingTensor { path, name });
            }
        }
        let f32s = [Dtype::F32];
        self.expect(
            "depth",
            &[Dtype::U16, Dtype::F32],
            "U16 (mm) or F32 (m)",
            &[t, c, h, w],
        )?;
        self.depth = if self.tensors["depth"].dtype == Dtype::U16 {
            DepthStorage::U16Millimetres
        } else {
            DepthStorage::F32Metres
        };
        let unit_ok = match (self.depth, self.meta.depth_unit.as_deref()) {
            (_, None) => true,
            (DepthStorage::U16Millimetres, Some(u)) => u == "mm",
            (DepthStorage::F32Metres, Some(u)) => u == "m",
        };
        if !unit_ok {
            return Err(DataError::Metadata {
                path,
                reason: format!(
                    "depth_unit `{}` disagrees with the depth dtype ({:?})",
                    self.meta.depth_unit.clone().unwrap_or_default(),
                    self.depth
                ),
            });
        }
        self.expect("intrinsics", &f32s, "F32", &[c, 3, 3])?;
        self.expect("extrinsics", &f32s, "F32", &[t, c, 4, 4])?;
        self.expect("skeleton", &f32s, "F32", &[t, SKELETON_POINTS, 3])?;
        self.expect("skeleton_target", &f32s, "F32", &[t, SKELETON_POINTS, 3])?;
        self.expect("object_ids", &[Dtype::U8], "U8", &[t, c, h, w])?;
        let o = self.meta.objects.len();
        self.expect("object_poses", &f32s, "F32", &[t, o, 7])?;
        if let Some(jp) = self.tensors.get("joint_positions").cloned() {
            if jp.shape.len() != 3 || jp.shape[0] != t {
                return Err(DataError::Shape {
                    path,
                    name: "joint_positions".into(),
                    found: jp.shape,
                    expected: format!("[{t}, arms, joints]"),
                });
            }
            self.expect("joint_positions", &f32s, "F32", &jp.shape)?;
            self.expect("joint_targets", &f32s, "F32", &jp.shape)?;
            self.expect("gripper_opening", &f32s, "F32", &[t, jp.shape[1]])?;
            self.expect("gripper_target", &f32s, "F32", &[t, jp.shape[1]])?;
        } else if let Some(g) = self.tensors.get("gripper_opening").cloned() {
            if g.shape.len() != 2 || g.shape[0] != t {
                return Err(DataError::Shape {
                    path,
                    name: "gripper_opening".into(),
                    found: g.shape,
                    expected: format!("[{t}, arms]"),
                });
            }
            self.expect("gripper_opening", &f32s, "F32", &g.shape)?;
        }
        if let Some(n) = self.meta.extra.get("steps").and_then(|v| v.as_u64()) {
            if n as usize != t {
                return Err(DataError::Metadata {
                    path,
                    reason: format!("metadata says {n} steps, tensors hold {t}"),
                });
            }
        }
        for (key, value) in [("height", h), ("width", w)] {
            if let Some(v) = self.meta.extra.get(key) {
                if v.as_u64() != Some(value as u64) {
                    return Err(DataError::Metadata {
                        path,
                        reason: format!("metadata says {key} {v}, tensors hold {value}"),
                    });
                }
            }
        }
        // docs/data.md: H and W are multiples of 8 (the U-Net pools three times).
        if h == 0 || w == 0 || !h.is_multiple_of(8) || !w.is_multiple_of(8) {
            return Err(DataError::Shape {
                path,
                name: "rgb".into(),
                found: vec![t, c, h, w, 3],
                expected: "[T, C, H, W, 3] with H and W positive multiples of 8".into(),
            });
        }
        self.steps = t;
        self.cameras = c;
        self.height = h;
        self.width = w;
        for name in ["intrinsics", "extrinsics", "skeleton"] {
            let vals = self.floats(name)?;
            if let Some(i) = vals.iter().position(|v| !v.is_finite()) {
                return Err(DataError::NonFinite {
                    path,
                    name: name.into(),
                    index: i,
                });
            }
        }
        let k = self.floats("intrinsics")?;
        self.intrinsics = k
            .chunks_exact(9)
            .map(|m| [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]])
            .collect();
        for (ci, m) in self.intrinsics.iter().enumerate() {
            if !(m[0][0] > 0.0
                && m[1][1] > 0.0
                && m[0][1] == 0.0
                && m[1][0] == 0.0
                && m[2] == [0.0, 0.0, 1.0])
            {
                return Err(DataError::Invalid {
                    path,
                    name: "intrinsics".into(),
                    reason: format!(
                        "camera {ci}: not a pinhole K (fx, fy > 0, no skew, last row 0 0 1): {m:?}"
                    ),
                });
            }
        }
        self.check_rigid(&path)
    }

    fn check_rigid(&self, path: &str) -> Result<()> {
        for t in 0..self.steps {
            for c in 0..self.cameras {
                let m = self.extrinsic(t, c)?;
                let mut worst = 0f32;
                for i in 0..3 {
                    for j in 0..3 {
                        let dot: f32 = (0..3).map(|r| m[r][i] * m[r][j]).sum();
                        worst = worst.max((dot - if i == j { 1.0 } else { 0.0 }).abs());
                    }
                }
                let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                    - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                    + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
                if worst > 1e-3 || det < 0.0 || m[3] != [0.0, 0.0, 0.0, 1.0] {
                    return Err(DataError::Invalid {
                        path: path.to_string(),
                        name: "extrinsics".into(),
                        reason: format!(
                            "step {t} camera {c}: not a rigid camera-to-world transform"
                        ),
                    });
                }
            }
        }
        Ok(())
    }

    fn raw(&self, name: &str) -> &[u8] {
        &self.file.bytes()[self.tensors[name].bytes.clone()]
    }

    /// All values of an F32 tensor (copied: the file gives no alignment guarantee).
    fn floats(&self, name: &str) -> Result<Vec<f32>> {
        Ok(self
            .raw(name)
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    }

    fn floats_range(&self, name: &str, start: usize, len: usize) -> Vec<f32> {
        self.raw(name)[start * 4..(start + len) * 4]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    }

    fn check_tc(&self, t: usize, c: usize) -> Result<()> {
        if t >= self.steps {
            return Err(DataError::OutOfRange {
                what: "step",
                index: t,
                len: self.steps,
            });
        }
        if c >= self.cameras {
            return Err(DataError::OutOfRange {
                what: "camera",
                index: c,
                len: self.cameras,
            });
        }
        Ok(())
    }

    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }
    pub fn steps(&self) -> usize {
        self.steps
    }
    pub fn cameras(&self) -> usize {
        self.cameras
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn width(&self) -> usize {
        self.width
    }
    pub fn depth_storage(&self) -> DepthStorage {
        self.depth
    }
    pub fn has_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// RGB of step t, camera c: `[H, W, 3]` u8, row-major, borrowed from the mapping.
    pub fn rgb(&self, t: usize, c: usize) -> Result<&[u8]> {
        self.check_tc(t, c)?;
        let n = self.height * self.width * 3;
        let i = (t * self.cameras + c) * n;
        Ok(&self.raw("rgb")[i..i + n])
    }

    /// Depth of step t, camera c in metres into `out` (`[H, W]`); invalid pixels
    /// (0 in the file, or non-finite) become 0.
    pub fn depth_m_into(&self, t: usize, c: usize, out: &mut [f32]) -> Result<()> {
        self.check_tc(t, c)?;
        let n = self.height * self.width;
        if out.len() != n {
            return Err(DataError::OutOfRange {
                what: "depth buffer length",
                index: out.len(),
                len: n,
            });
        }
        let i = (t * self.cameras + c) * n;
        match self.depth {
            DepthStorage::U16Millimetres => {
                let b = &self.raw("depth")[i * 2..(i + n) * 2];
                for (o, v) in out.iter_mut().zip(b.chunks_exact(2)) {
                    *o = u16::from_le_bytes([v[0], v[1]]) as f32 * 1e-3;
                }
            }
            DepthStorage::F32Metres => {
                let b = &self.raw("depth")[i * 4..(i + n) * 4];
                for (o, v) in out.iter_mut().zip(b.chunks_exact(4)) {
                    let d = f32::from_le_bytes([v[0], v[1], v[2], v[3]]);
                    *o = if d.is_finite() && d > 0.0 { d } else { 0.0 };
                }
            }
        }
        Ok(())
    }

    /// Depth of step t, camera c in metres (`[H, W]`, 0 = invalid).
    pub fn depth_m(&self, t: usize, c: usize) -> Result<Vec<f32>> {
        let mut out = vec![0f32; self.height * self.width];
        self.depth_m_into(t, c, &mut out)?;
        Ok(out)
    }

    /// Intrinsics K of camera c.
    pub fn intrinsics(&self, c: usize) -> Result<[[f32; 3]; 3]> {
        self.check_tc(0, c)?;
        Ok(self.intrinsics[c])
    }

    /// Camera-to-world transform (OpenCV camera axes) of camera c at step t.
    pub fn extrinsic(&self, t: usize, c: usize) -> Result<[[f32; 4]; 4]> {
        self.check_tc(t, c)?;
        let v = self.floats_range("extrinsics", (t * self.cameras + c) * 16, 16);
        let mut m = [[0f32; 4]; 4];
        for (i, row) in m.iter_mut().enumerate() {
            row.copy_from_slice(&v[i * 4..i * 4 + 4]);
        }
        Ok(m)
    }

    /// Camera c at step t.
    pub fn camera(&self, t: usize, c: usize) -> Result<Camera> {
        Ok(Camera {
            k: self.intrinsics(c)?,
            cam_to_world: self.extrinsic(t, c)?,
        })
    }

    fn points26(&self, name: &str, t: usize) -> Result<[[f32; 3]; SKELETON_POINTS]> {
        self.check_tc(t, 0)?;
        let v = self.floats_range(name, t * SKELETON_POINTS * 3, SKELETON_POINTS * 3);
        let mut out = [[0f32; 3]; SKELETON_POINTS];
        for (j, p) in out.iter_mut().enumerate() {
            p.copy_from_slice(&v[j * 3..j * 3 + 3]);
        }
        Ok(out)
    }

    /// The 26 skeleton points (world, metres) measured at step t.
    pub fn skeleton(&self, t: usize) -> Result<[[f32; 3]; SKELETON_POINTS]> {
        self.points26("skeleton", t)
    }

    /// The commanded skeleton at step t, where the file has one.
    pub fn skeleton_target(&self, t: usize) -> Result<Option<[[f32; 3]; SKELETON_POINTS]>> {
        if !self.has_tensor("skeleton_target") {
            return Ok(None);
        }
        self.points26("skeleton_target", t).map(Some)
    }

    fn per_step(&self, name: &str, t: usize) -> Result<Option<(Vec<usize>, Vec<f32>)>> {
        self.check_tc(t, 0)?;
        let Some(info) = self.tensors.get(name) else {
            return Ok(None);
        };
        let shape = info.shape[1..].to_vec();
        let n: usize = shape.iter().product();
        Ok(Some((shape, self.floats_range(name, t * n, n))))
    }

    /// Joint positions at step t: (`[arms, joints]`, values in radians), if present.
    pub fn joint_positions(&self, t: usize) -> Result<Option<(Vec<usize>, Vec<f32>)>> {
        self.per_step("joint_positions", t)
    }

    /// Gripper opening per arm at step t (metres between the fingers), if present.
    pub fn gripper_opening(&self, t: usize) -> Result<Option<Vec<f32>>> {
        Ok(self.per_step("gripper_opening", t)?.map(|(_, v)| v))
    }

    /// Evaluation only: object poses at step t, `[O]` of (x, y, z, qw, qx, qy, qz).
    pub fn object_poses(&self, t: usize) -> Result<Option<Vec<[f32; 7]>>> {
        Ok(self.per_step("object_poses", t)?.map(|(_, v)| {
            v.chunks_exact(7)
                .map(|c| [c[0], c[1], c[2], c[3], c[4], c[5], c[6]])
                .collect()
        }))
    }

    /// Evaluation only: per-pixel ids `[H, W]` (0 = background, o + 1 = object o,
    /// `meta.robot_id` = robot), if present.
    pub fn object_ids(&self, t: usize, c: usize) -> Result<Option<&[u8]>> {
        self.check_tc(t, c)?;
        if !self.has_tensor("object_ids") {
            return Ok(None);
        }
        let n = self.height * self.width;
        let i = (t * self.cameras + c) * n;
        Ok(Some(&self.raw("object_ids")[i..i + n]))
    }

    /// World points of the valid depth pixels of step t, camera c, with max depth
    /// `max_depth` (metres; docs/model.md §2.2: 2 m). Returns (pixel index, point).
    pub fn unproject(&self, t: usize, c: usize, max_depth: f32) -> Result<Vec<(usize, [f32; 3])>> {
        let cam = self.camera(t, c)?;
        let depth = self.depth_m(t, c)?;
        let w = self.width;
        Ok(depth
            .iter()
            .enumerate()
            .filter(|(_, &z)| z > 0.0 && z <= max_depth)
            .map(|(i, &z)| (i, cam.unproject(i % w, i / w, z)))
            .collect())
    }
}
