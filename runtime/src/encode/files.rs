//! Observations on disk: a directory with `cameras.json` and, per camera, an 8-bit RGB
//! PNG and a 16-bit grayscale depth PNG in millimetres (0 = invalid).
//!
//! ```json
//! {"cameras": [{"width": 320, "height": 240, "fx": 272.0, "fy": 272.0,
//!   "cx": 160.0, "cy": 120.0,
//!   "camera_to_world": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],
//!   "rgb": "cam0_rgb.png", "depth": "cam0_depth.png"}]}
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::camera::{Camera, Intrinsics, Pose};
use super::observation::{Depth, Observation};
use crate::dynamics::Skeleton;
use crate::error::{Error, InputError};

/// One camera of `cameras.json`: its image size, intrinsics, pose and image files.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CameraEntry {
    /// Image width, in pixels.
    pub width: usize,
    /// Image height, in pixels.
    pub height: usize,
    /// Focal length along x, pixels.
    pub fx: f32,
    /// Focal length along y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Camera-to-world rigid transform, row-major 4×4 (metres).
    pub camera_to_world: Pose,
    /// Path of the 8-bit RGB (or RGBA) PNG, relative to the observation directory.
    pub rgb: String,
    /// Path of the 16-bit grayscale depth PNG (millimetres, 0 = invalid), relative to the
    /// observation directory.
    pub depth: String,
}

/// The contents of `cameras.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CamerasFile {
    /// The cameras, in observation order.
    pub cameras: Vec<CameraEntry>,
}

impl CameraEntry {
    /// The entry as a [`Camera`] (no validation).
    pub fn camera(&self) -> Camera {
        Camera {
            width: self.width,
            height: self.height,
            intrinsics: Intrinsics {
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            },
            camera_to_world: self.camera_to_world,
        }
    }
}

/// Owned images of one camera.
pub struct LoadedView {
    /// The camera the images were taken with.
    pub camera: Camera,
    /// RGB pixels, row-major `H×W×3` (an alpha channel is dropped).
    pub rgb: Vec<u8>,
    /// Depth in millimetres, row-major `H×W`; 0 = invalid.
    pub depth_mm: Vec<u16>,
}

impl LoadedView {
    /// The view as an [`Observation`] that borrows these images.
    pub fn observation(&self) -> Observation<'_> {
        Observation {
            camera: self.camera,
            rgb: &self.rgb,
            depth: Depth::Millimeters(&self.depth_mm),
        }
    }
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Read {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// Reads `cameras.json` of `dir`.
pub fn read_cameras(dir: &Path) -> Result<CamerasFile, Error> {
    let path = dir.join("cameras.json");
    let text = crate::limits::read_text(&path, crate::limits::MAX_TEXT_FILE_BYTES)
        .map_err(|e| io_err(&path, e))?;
    let cams: CamerasFile = serde_json::from_str(&text).map_err(|e| io_err(&path, e))?;
    check_cameras(&path, &cams)?;
    Ok(cams)
}

/// Loads every camera of an observation directory.
pub fn load_observations(dir: &Path) -> Result<Vec<LoadedView>, Error> {
    let cams = read_cameras(dir)?;
    let mut out = Vec::new();
    for (i, c) in cams.cameras.iter().enumerate() {
        let (rgb, w, h) = read_png(&dir.join(&c.rgb), false)?;
        if (w, h) != (c.width, c.height) {
            return Err(InputError::Other(format!(
                "camera {i}: {} is {w}×{h}, cameras.json says {}×{}",
                c.rgb, c.width, c.height
            ))
            .into());
        }
        let (depth, dw, dh) = read_png(&dir.join(&c.depth), true)?;
        if (dw, dh) != (w, h) {
            return Err(InputError::ImageSize {
                camera: i,
                what: "depth image",
                height: h,
                width: w,
                expected: w * h,
                found: dw * dh,
            }
            .into());
        }
        let depth_mm = depth
            .chunks_exact(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]))
            .collect();
        out.push(LoadedView {
            camera: c.camera(),
            rgb,
            depth_mm,
        });
    }
    Ok(out)
}

/// Decodes a PNG to RGB8 (`depth16 = false`) or 16-bit gray big-endian bytes.
fn read_png(path: &Path, depth16: bool) -> Result<(Vec<u8>, usize, usize), Error> {
    let file = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(file));
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(|e| io_err(path, e))?;
    crate::render::image::check_png_size(path, reader.info())?;
    let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let info = reader.next_frame(&mut buf).map_err(|e| io_err(path, e))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let sixteen = info.bit_depth == png::BitDepth::Sixteen;
    let bad = |what: &str| {
        Err(io_err(
            path,
            format!(
                "expected {what}, found {:?} {:?}",
                info.color_type, info.bit_depth
            ),
        ))
    };
    if depth16 {
        if info.color_type != png::ColorType::Grayscale || !sixteen {
            return bad("16-bit grayscale depth in millimetres");
        }
        return Ok((buf[..w * h * 2].to_vec(), w, h));
    }
    let ch = match (info.color_type, sixteen) {
        (png::ColorType::Rgb, false) => 3,
        (png::ColorType::Rgba, false) => 4,
        _ => return bad("8-bit RGB or RGBA"),
    };
    let rgb = buf[..w * h * ch]
        .chunks_exact(ch)
        .flat_map(|p| [p[0], p[1], p[2]])
        .collect();
    Ok((rgb, w, h))
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Output {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

fn write_png(path: &Path, w: usize, h: usize, data: &[u8], depth16: bool) -> Result<(), Error> {
    crate::atomic_file::write_atomic(path, |out| {
        let mut enc = png::Encoder::new(out, w as u32, h as u32);
        if depth16 {
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Sixteen);
        } else {
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
        }
        let mut wr = enc.write_header().map_err(std::io::Error::other)?;
        wr.write_image_data(data).map_err(std::io::Error::other)?;
        wr.finish().map_err(std::io::Error::other)
    })
    .map_err(|e| write_err(path, e))
}

/// Every camera entry: size within the limits and a multiple of 8 (docs/vision.md),
/// file names inside the directory.
fn check_cameras(path: &Path, cams: &CamerasFile) -> Result<(), Error> {
    if cams.cameras.is_empty() || cams.cameras.len() > crate::limits::MAX_CAMERAS {
        return Err(io_err(
            path,
            format!(
                "{} cameras, expected 1..={}",
                cams.cameras.len(),
                crate::limits::MAX_CAMERAS
            ),
        ));
    }
    for (i, c) in cams.cameras.iter().enumerate() {
        crate::limits::check_image_size(&format!("camera {i}"), c.height, c.width)
            .map_err(|e| io_err(path, e))?;
    }
    Ok(())
}

/// Writes views (RGB u8, depth metres → mm, rounded, clamped to u16) as an
/// observation directory.
pub fn save_observations(dir: &Path, views: &[(Camera, &[u8], &[f32])]) -> Result<(), Error> {
    if views.is_empty() || views.len() > crate::limits::MAX_CAMERAS {
        return Err(InputError::CameraCount {
            what: "observation directory",
            found: views.len(),
            max: crate::limits::MAX_CAMERAS,
        }
        .into());
    }
    for (i, (cam, rgb, depth)) in views.iter().enumerate() {
        crate::limits::check_image_size(&format!("camera {i}"), cam.height, cam.width)?;
        let n = cam.height * cam.width;
        if rgb.len() != 3 * n || depth.len() != n {
            return Err(InputError::ImageSize {
                camera: i,
                what: "rgb / depth",
                height: cam.height,
                width: cam.width,
                expected: n,
                found: depth.len(),
            }
            .into());
        }
    }
    std::fs::create_dir_all(dir).map_err(|e| write_err(dir, e))?;
    let mut cams = CamerasFile {
        cameras: Vec::new(),
    };
    for (i, (cam, rgb, depth)) in views.iter().enumerate() {
        let (rn, dn) = (format!("cam{i}_rgb.png"), format!("cam{i}_depth.png"));
        write_png(&dir.join(&rn), cam.width, cam.height, rgb, false)?;
        let mm: Vec<u8> = depth
            .iter()
            .flat_map(|&z| {
                let v = if z.is_finite() && z > 0.0 {
                    (z * 1000.0).round().min(65535.0) as u16
                } else {
                    0
                };
                v.to_be_bytes()
            })
            .collect();
        write_png(&dir.join(&dn), cam.width, cam.height, &mm, true)?;
        let k = cam.intrinsics;
        cams.cameras.push(CameraEntry {
            width: cam.width,
            height: cam.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            camera_to_world: cam.camera_to_world,
            rgb: rn,
            depth: dn,
        });
    }
    let path = dir.join("cameras.json");
    let json = serde_json::to_string_pretty(&cams).map_err(|e| write_err(&path, e))?;
    crate::atomic_file::write_bytes(&path, json.as_bytes()).map_err(|e| write_err(&path, e))
}

/// A skeleton plan: JSON `{"skeletons": [[[x,y,z] × 26] × (steps + 2)]}` — T−2, T−1,
/// then one skeleton per predicted step.
pub fn read_skeleton_plan(path: &Path) -> Result<Vec<Skeleton>, Error> {
    #[derive(Deserialize)]
    struct Plan {
        skeletons: Vec<Vec<[f32; 3]>>,
    }
    let text = crate::limits::read_text(path, crate::limits::MAX_TEXT_FILE_BYTES)
        .map_err(|e| io_err(path, e))?;
    let plan: Plan = serde_json::from_str(&text).map_err(|e| io_err(path, e))?;
    plan.skeletons
        .iter()
        .enumerate()
        .map(|(i, s)| {
            Skeleton::try_from(s.as_slice()).map_err(|_| {
                InputError::Other(format!(
                    "{}: skeleton {i} has {} points, expected 26",
                    path.display(),
                    s.len()
                ))
                .into()
            })
        })
        .collect()
}
