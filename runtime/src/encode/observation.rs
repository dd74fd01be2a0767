//! One camera's observation at one timestep (docs/model.md §2.1): borrowed RGB and depth
//! images plus the camera. Validation turns every malformed input into a typed error.

use super::camera::Camera;
use crate::error::InputError;

/// The U-Net pools three times: image sides must be divisible by this.
pub const SIDE_MULTIPLE: usize = 8;

/// Depth image, row-major `H×W`.
#[derive(Clone, Copy, Debug)]
pub enum Depth<'a> {
    /// Metres; 0 or non-finite = invalid.
    Meters(&'a [f32]),
    /// Millimetres (the common sensor format); 0 = invalid.
    Millimeters(&'a [u16]),
}

impl Depth<'_> {
    /// Number of depth values (`H·W` for a valid image).
    pub fn len(&self) -> usize {
        match self {
            Depth::Meters(d) => d.len(),
            Depth::Millimeters(d) => d.len(),
        }
    }

    /// Whether there is no depth value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Depth of pixel `i` in metres (0 stands for invalid in both encodings).
    #[inline]
    pub fn meters(&self, i: usize) -> f32 {
        match self {
            Depth::Meters(d) => d[i],
            Depth::Millimeters(d) => d[i] as f32 * 1e-3,
        }
    }
}

/// A depth value counts when it is finite, > 0 and ≤ `max_depth` (paper: 2 m).
#[inline]
pub fn depth_is_valid(z: f32, max_depth: f32) -> bool {
    z.is_finite() && z > 0.0 && z <= max_depth
}

/// The colour a rendering of pixel `pixel` is scored against, in [0, 1]: its RGB where
/// the depth is valid, white elsewhere (no particle is made there and the renderer
/// composites against white). Used by the trainer's loss and eval and by the CLI.
#[inline]
pub fn target_color(rgb: &[u8], depth_m: f32, pixel: usize, max_depth: f32) -> [f32; 3] {
    if depth_is_valid(depth_m, max_depth) {
        [0, 1, 2].map(|c| rgb[pixel * 3 + c] as f32 / 255.0)
    } else {
        [1.0; 3]
    }
}

/// One camera's images at one timestep.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// The camera the images were taken with.
    pub camera: Camera,
    /// Row-major `H×W×3` RGB.
    pub rgb: &'a [u8],
    /// The depth image, row-major `H×W`.
    pub depth: Depth<'a>,
}

impl Observation<'_> {
    /// Image height, in pixels (the camera's).
    pub fn height(&self) -> usize {
        self.camera.height
    }

    /// Image width, in pixels (the camera's).
    pub fn width(&self) -> usize {
        self.camera.width
    }

    /// Checks sizes, divisibility, capacity, intrinsics and pose; then that at least
    /// one depth pixel is valid. `index` names the camera in errors.
    pub fn validate(
        &self,
        index: usize,
        max_height: usize,
        max_width: usize,
        max_depth: f32,
    ) -> Result<(), InputError> {
        let (h, w) = (self.height(), self.width());
        if h == 0 || w == 0 || h % SIDE_MULTIPLE != 0 || w % SIDE_MULTIPLE != 0 {
            return Err(InputError::ImageNotDivisible {
                camera: index,
                height: h,
                width: w,
                multiple: SIDE_MULTIPLE,
            });
        }
        if h > max_height || w > max_width {
            return Err(InputError::ImageTooLarge {
                camera: index,
                height: h,
                width: w,
                max_height,
                max_width,
            });
        }
        let size = |what, expected, found| {
            if expected == found {
                Ok(())
            } else {
                Err(InputError::ImageSize {
                    camera: index,
                    what,
                    height: h,
                    width: w,
                    expected,
                    found,
                })
            }
        };
        size("RGB image", h * w * 3, self.rgb.len())?;
        size("depth image", h * w, self.depth.len())?;
        self.camera.validate(index)?;
        if !(0..h * w).any(|i| depth_is_valid(self.depth.meters(i), max_depth)) {
            return Err(InputError::NoValidDepth {
                camera: index,
                max_depth,
            });
        }
        Ok(())
    }
}
