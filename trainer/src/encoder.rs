//! docs/model.md §2: U-Net features per pixel, unprojection of valid depth, workspace filter,
//! seeded subsampling to exactly N particles. Selection (which pixels) is fixed
//! CPU work; features keep their gradient to the U-Net.

use candle_core::{DType, Device, Result, Tensor};
use hdvpd_runtime::rng::{sample_without_replacement, SplitMix64};
use hdvpd_runtime::schema::{self, unet_block_channels};
use hdvpd_runtime::{InputError, ModelConfig};

use crate::data::CameraFrame;
use crate::dynamics::SceneState;
use crate::params::Params;

fn conv(p: &Params, prefix: &str, x: &Tensor, padding: usize) -> Result<Tensor> {
    let w = p.get(&schema::weight(prefix))?;
    let b = p.get(&schema::bias(prefix))?;
    x.conv2d(w, padding, 1, 1, 1)?
        .broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)
}

fn block(p: &Params, prefix: &str, x: &Tensor) -> Result<Tensor> {
    let h = relu(&conv(p, &schema::unet_conv(prefix, 0), x, 1)?)?;
    relu(&conv(p, &schema::unet_conv(prefix, 1), &h, 1)?)
}

/// ReLU with derivative 0 at 0 (PyTorch's convention, and the native engine's):
/// `x · [x > 0]` with the mask a constant. candle's `relu` passes the gradient at 0,
/// which matters here: He init sets the conv biases to 0, so a window of zero inputs
/// gives a pre-activation of exactly 0.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    let mask = x.gt(0.0)?.to_dtype(x.dtype())?;
    x * mask
}

/// 2×2 max pooling, stride 2, with the gradient split evenly among tied maxima.
/// Not candle 0.11's `max_pool2d`, whose backward scales the gradient by 1/4; nor a
/// plain `max` reduction, which gives every tied maximum the full gradient (ties are
/// common: uniform image regions give equal activations).
pub fn max_pool2(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let windows = |t: &Tensor| t.reshape((b, c, h / 2, 2, w / 2, 2));
    let m = windows(&x.detach())?.max(5)?.max(3)?;
    let mask = x.eq(&m.upsample_nearest2d(h, w)?)?.to_dtype(x.dtype())?;
    let count = windows(&mask)?.sum(5)?.sum(3)?;
    windows(&(x * mask)?)?.sum(5)?.sum(3)?.div(&count)
}

fn up2(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    x.upsample_nearest2d(2 * h, 2 * w)
}

/// The U-Net: images [B,3,H,W] in [0,1] → per-pixel features [B,F,H,W].
pub fn unet(p: &Params, img: &Tensor) -> Result<Tensor> {
    let names = unet_block_channels(p.config()).map(|(n, _, _)| n);
    let b0 = block(p, &names[0], img)?;
    let b1 = block(p, &names[1], &max_pool2(&b0)?)?;
    let b2 = block(p, &names[2], &max_pool2(&b1)?)?;
    let b3 = block(p, &names[3], &max_pool2(&b2)?)?;
    let u0 = block(p, &names[4], &b3)?;
    let u1 = block(p, &names[5], &Tensor::cat(&[&up2(&u0)?, &b2], 1)?)?;
    let u2 = block(p, &names[6], &Tensor::cat(&[&up2(&u1)?, &b1], 1)?)?;
    let u3 = block(p, &names[7], &Tensor::cat(&[&up2(&u2)?, &b0], 1)?)?;
    conv(p, schema::ENCODER_OUT, &u3, 0)
}

/// Which pixels become particles, and where they are.
pub struct EncodePlan {
    /// Index into the cameras' pixels concatenated in camera order [N].
    pub pixels: Tensor,
    pub positions: Vec<[f32; 3]>,
}

/// World point of pixel (u, v) at depth z (docs/model.md §2.4).
pub fn unproject(frame: &CameraFrame, u: usize, v: usize, z: f32) -> [f32; 3] {
    let k = &frame.k;
    let c = [
        (u as f32 + 0.5 - k[0][2]) * z / k[0][0],
        (v as f32 + 0.5 - k[1][2]) * z / k[1][1],
        z,
    ];
    let m = &frame.cam_to_world;
    [0, 1, 2].map(|r| m[r][0] * c[0] + m[r][1] * c[1] + m[r][2] * c[2] + m[r][3])
}

impl EncodePlan {
    /// Valid pixels (0 < z ≤ max_depth, finite) inside the workspace box, merged over
    /// cameras in pixel order, subsampled to exactly `n` with `seed`: without
    /// replacement (draw order) when there are ≥ n, else all of them followed by
    /// uniform draws with replacement from `SplitMix64::new(seed)`.
    pub fn build(
        c: &ModelConfig,
        frames: &[CameraFrame],
        n: usize,
        seed: u64,
    ) -> std::result::Result<Self, InputError> {
        let e = &c.encoder;
        let mut cand: Vec<(u32, [f32; 3])> = Vec::new();
        let mut base = 0usize;
        for fr in frames {
            for v in 0..fr.height {
                for u in 0..fr.width {
                    let px = v * fr.width + u;
                    let z = fr.depth[px];
                    if !(z.is_finite() && z > 0.0 && z <= e.max_depth) {
                        continue;
                    }
                    let w = unproject(fr, u, v, z);
                    if hdvpd_runtime::encode::in_box(w, e.workspace_min, e.workspace_max) {
                        cand.push(((base + px) as u32, w));
                    }
                }
            }
            base += fr.width * fr.height;
        }
        let valid = cand.len();
        if valid == 0 {
            return Err(InputError::TooFew {
                what: "valid depth pixels inside the workspace",
                count: 0,
                min: 1,
            });
        }
        let chosen: Vec<u32> = if valid >= n {
            let mut scratch = vec![0u32; valid];
            let mut out = vec![0u32; n];
            sample_without_replacement(seed, valid, &mut scratch, &mut out);
            out
        } else {
            let mut rng = SplitMix64::new(seed);
            (0..valid as u32)
                .chain((valid..n).map(|_| rng.below(valid) as u32))
                .collect()
        };
        let pixels: Vec<u32> = chosen.iter().map(|&i| cand[i as usize].0).collect();
        let positions = chosen.iter().map(|&i| cand[i as usize].1).collect();
        Ok(EncodePlan {
            pixels: Tensor::from_vec(pixels, n, &Device::Cpu).expect("u32 tensor"),
            positions,
        })
    }
}

/// Images of one timestep as [1,3,H,W] tensors in [0,1].
pub fn image_tensor(fr: &CameraFrame, dtype: DType) -> Result<Tensor> {
    let v: Vec<f32> = fr.rgb.iter().map(|&b| b as f32 / 255.0).collect();
    Tensor::from_vec(v, (fr.height, fr.width, 3), &Device::Cpu)?
        .permute((2, 0, 1))?
        .unsqueeze(0)?
        .to_dtype(dtype)
}

/// Encodes one timestep: U-Net per camera, features of the planned pixels.
pub fn encode(p: &Params, frames: &[CameraFrame], plan: &EncodePlan) -> Result<SceneState> {
    let mut feats = Vec::new();
    for fr in frames {
        let f = unet(p, &image_tensor(fr, p.dtype())?)?; // [1,F,H,W]
        let fdim = f.dim(1)?;
        feats.push(f.squeeze(0)?.reshape((fdim, ()))?.t()?); // [H·W, F]
    }
    // Contiguous: with one camera `cat` returns the transposed view itself, and
    // index_select only takes contiguous tensors.
    let all = Tensor::cat(&feats, 0)?.contiguous()?;
    let n = plan.positions.len();
    let flat: Vec<f32> = plan.positions.iter().flatten().cloned().collect();
    Ok(SceneState {
        x: Tensor::from_vec(flat, (n, 3), &Device::Cpu)?.to_dtype(p.dtype())?,
        f: all.index_select(&plan.pixels, 0)?,
    })
}
