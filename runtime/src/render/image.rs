//! Images and particle clouds out: PNG (RGB, colour-mapped depth, side-by-side
//! prediction/ground-truth strips) and PLY point clouds of a particle state.

use std::io::Write;
use std::path::Path;

use crate::error::{Error, InputError};

/// An 8-bit RGB image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// The pixels, row-major, R, G, B bytes each: `height·width·3` bytes.
    pub data: Vec<u8>,
}

fn out_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Output {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

fn read_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Read {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

impl RgbImage {
    /// From floats in [0, 1] (clamped), `H·W·3`.
    pub fn from_f32(width: usize, height: usize, rgb: &[f32]) -> Result<Self, InputError> {
        if rgb.len() != width * height * 3 {
            return Err(InputError::Length {
                what: "RGB image",
                expected: width * height * 3,
                found: rgb.len(),
            });
        }
        let data = rgb
            .iter()
            .map(|&v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
            .collect();
        Ok(RgbImage {
            width,
            height,
            data,
        })
    }

    /// As floats in [0, 1] (`v / 255`), the form `crate::metrics` scores.
    pub fn to_f32(&self) -> Vec<f32> {
        self.data.iter().map(|&v| v as f32 / 255.0).collect()
    }

    /// Depth colour-mapped over [lo, hi] metres (near = yellow … far = dark blue);
    /// 0 (nothing hit) is white.
    pub fn from_depth(width: usize, height: usize, depth: &[f32], lo: f32, hi: f32) -> Self {
        const STOPS: [[f32; 3]; 5] = [
            [0.99, 0.91, 0.15],
            [0.35, 0.78, 0.39],
            [0.13, 0.57, 0.55],
            [0.23, 0.32, 0.55],
            [0.27, 0.0, 0.33],
        ];
        let mut data = Vec::with_capacity(width * height * 3);
        for &d in depth {
            if !(d > 0.0 && d.is_finite()) {
                data.extend_from_slice(&[255, 255, 255]);
                continue;
            }
            let s = ((d - lo) / (hi - lo).max(1e-6)).clamp(0.0, 1.0) * 4.0;
            let i = (s.floor() as usize).min(3);
            let f = s - i as f32;
            for (a, b) in STOPS[i].iter().zip(&STOPS[i + 1]) {
                data.push(((a * (1.0 - f) + b * f) * 255.0 + 0.5) as u8);
            }
        }
        RgbImage {
            width,
            height,
            data,
        }
    }

    /// Lays out `rows` of images side by side (each row e.g. [prediction, ground
    /// truth, depth]) with a 2-pixel white gutter; all images must share one size.
    pub fn grid(rows: &[Vec<&RgbImage>]) -> Result<Self, InputError> {
        let first = rows
            .iter()
            .flatten()
            .next()
            .ok_or(InputError::Other("image grid: no images".into()))?;
        let (w, h) = (first.width, first.height);
        if rows.iter().flatten().any(|i| i.width != w || i.height != h) {
            return Err(InputError::Other(
                "image grid: images differ in size".into(),
            ));
        }
        let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
        let gap = 2;
        let (gw, gh) = (cols * (w + gap) - gap, rows.len() * (h + gap) - gap);
        let mut data = vec![255u8; gw * gh * 3];
        for (r, row) in rows.iter().enumerate() {
            for (c, img) in row.iter().enumerate() {
                for y in 0..h {
                    let dst = ((r * (h + gap) + y) * gw + c * (w + gap)) * 3;
                    data[dst..dst + w * 3].copy_from_slice(&img.data[y * w * 3..(y + 1) * w * 3]);
                }
            }
        }
        Ok(RgbImage {
            width: gw,
            height: gh,
            data,
        })
    }

    /// Writes the image as PNG, atomically (a temporary file renamed over `path`, so a
    /// failed write leaves an existing file intact).
    pub fn write_png(&self, path: &Path) -> Result<(), Error> {
        self.prepare_png(path)?
            .commit()
            .map_err(|e| out_err(path, e))
    }

    /// As [`RgbImage::write_png`] up to the final rename.
    pub fn prepare_png(&self, path: &Path) -> Result<crate::atomic_file::Prepared, Error> {
        if self.data.len() != self.width * self.height * 3 || self.width == 0 || self.height == 0 {
            return Err(out_err(
                path,
                format!(
                    "image {}×{} holds {} bytes",
                    self.width,
                    self.height,
                    self.data.len()
                ),
            ));
        }
        crate::atomic_file::prepare(path, |w| {
            let mut enc = png::Encoder::new(w, self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(std::io::Error::other)?;
            writer
                .write_image_data(&self.data)
                .map_err(std::io::Error::other)?;
            writer.finish().map_err(std::io::Error::other)
        })
        .map_err(|e| out_err(path, e))
    }

    /// Reads an 8-bit RGB or RGBA PNG (alpha dropped).
    pub fn read_png(path: &Path) -> Result<Self, Error> {
        let file = std::fs::File::open(path).map_err(|e| read_err(path, e))?;
        let mut dec = png::Decoder::new(std::io::BufReader::new(file));
        dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
        let mut reader = dec.read_info().map_err(|e| read_err(path, e))?;
        check_png_size(path, reader.info())?;
        let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
        let info = reader.next_frame(&mut buf).map_err(|e| read_err(path, e))?;
        let (w, h) = (info.width as usize, info.height as usize);
        let ch = match info.color_type {
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            png::ColorType::Grayscale => 1,
            png::ColorType::GrayscaleAlpha => 2,
            png::ColorType::Indexed => 3,
        };
        let mut data = Vec::with_capacity(w * h * 3);
        for p in buf[..w * h * ch].chunks_exact(ch) {
            if ch < 3 {
                data.extend_from_slice(&[p[0], p[0], p[0]]);
            } else {
                data.extend_from_slice(&p[..3]);
            }
        }
        Ok(RgbImage {
            width: w,
            height: h,
            data,
        })
    }
}

/// Refuses a PNG whose header claims more than `limits::MAX_IMAGE_SIDE` pixels per
/// side or `MAX_IMAGE_PIXELS` pixels, before its buffer is allocated.
pub(crate) fn check_png_size(path: &Path, info: &png::Info<'_>) -> Result<(), Error> {
    use crate::limits::{MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE};
    let (w, h) = (info.width as usize, info.height as usize);
    if w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE || w * h > MAX_IMAGE_PIXELS {
        return Err(read_err(
            path,
            format!("image {w}×{h} exceeds the limit of {MAX_IMAGE_SIDE} pixels per side and {MAX_IMAGE_PIXELS} pixels"),
        ));
    }
    Ok(())
}

/// Writes a particle state as an ASCII PLY: `x y z` and the features `f0 … f{F−1}`,
/// plus `red green blue` when `colors` (`N·3` u8) is given.
pub fn write_ply(
    path: &Path,
    positions: &[[f32; 3]],
    features: &[f32],
    feature_dim: usize,
    colors: Option<&[u8]>,
) -> Result<(), Error> {
    prepare_ply(path, positions, features, feature_dim, colors)?
        .commit()
        .map_err(|e| out_err(path, e))
}

/// As [`write_ply`] up to the final rename.
pub fn prepare_ply(
    path: &Path,
    positions: &[[f32; 3]],
    features: &[f32],
    feature_dim: usize,
    colors: Option<&[u8]>,
) -> Result<crate::atomic_file::Prepared, Error> {
    let n = positions.len();
    if features.len() != n * feature_dim {
        return Err(InputError::Length {
            what: "PLY features",
            expected: n * feature_dim,
            found: features.len(),
        }
        .into());
    }
    if colors.is_some_and(|c| c.len() != n * 3) {
        return Err(InputError::Length {
            what: "PLY colours",
            expected: n * 3,
            found: colors.map_or(0, <[u8]>::len),
        }
        .into());
    }
    let body = |w: &mut dyn Write| -> std::io::Result<()> {
        writeln!(w, "ply\nformat ascii 1.0\ncomment hdvpd particle state")?;
        writeln!(w, "element vertex {n}")?;
        for a in ["x", "y", "z"] {
            writeln!(w, "property float {a}")?;
        }
        for i in 0..feature_dim {
            writeln!(w, "property float f{i}")?;
        }
        if colors.is_some() {
            for a in ["red", "green", "blue"] {
                writeln!(w, "property uchar {a}")?;
            }
        }
        writeln!(w, "end_header")?;
        for (i, p) in positions.iter().enumerate() {
            write!(w, "{} {} {}", p[0], p[1], p[2])?;
            for v in &features[i * feature_dim..(i + 1) * feature_dim] {
                write!(w, " {v}")?;
            }
            if let Some(c) = colors {
                write!(w, " {} {} {}", c[3 * i], c[3 * i + 1], c[3 * i + 2])?;
            }
            writeln!(w)?;
        }
        Ok(())
    };
    crate::atomic_file::prepare(path, body).map_err(|e| out_err(path, e))
}
