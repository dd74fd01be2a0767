//! The encoder on the native U-Net inside a candle training step.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::ModelConfig;

use super::unet::{GradMaps, ImageTape, NativeUnet, UnetGrads};
use crate::data::CameraFrame;
use crate::dynamics::SceneState;
use crate::encoder::EncodePlan;
use crate::error::{Result, TrainError};
use crate::params::Params;

/// The U-Net of `p`'s current encoder tensors (f32 parameters only).
fn pack(p: &Params, threads: usize) -> Result<NativeUnet> {
    if p.dtype() != DType::F32 {
        return Err(TrainError::RunConfig(
            "the native engine trains f32 parameters only".into(),
        ));
    }
    let mut values = std::collections::HashMap::new();
    for n in p.names().iter().filter(|n| n.starts_with("encoder.")) {
        let v: Vec<f32> = p.get(n)?.flatten_all()?.to_vec1()?;
        values.insert(n.clone(), v);
    }
    Ok(NativeUnet::new(p.config(), threads, |n| &values[n][..]))
}

/// One encoded timestep: the forward tapes of its cameras, which pixels became
/// particles, and the candle leaf that carries their features.
struct Encoded {
    tapes: Vec<ImageTape>,
    /// `(camera, y·w + x)` per particle.
    pixels: Vec<(usize, usize)>,
    features: Var,
}

/// Encodes timesteps with the native U-Net (parameters packed once, at construction)
/// and turns the gradients of their features into U-Net parameter gradients.
pub struct NativeEncoder {
    config: ModelConfig,
    unet: NativeUnet,
    pool: ThreadPool,
    steps: Vec<Encoded>,
    work: Option<GradMaps>,
    /// Tapes of earlier steps, reused by the next encodes.
    spare: Vec<ImageTape>,
    threads: usize,
}

impl NativeEncoder {
    /// Packs the current values of `p`'s encoder tensors (f32 parameters only).
    pub fn new(p: &Params, threads: usize) -> Result<Self> {
        let config = p.config().clone();
        let unet = pack(p, threads)?;
        let pool = ThreadPool::try_new(threads)
            .map_err(|e| TrainError::RunConfig(format!("native engine threads: {e}")))?;
        Ok(NativeEncoder {
            config,
            unet,
            pool,
            steps: Vec::new(),
            work: None,
            spare: Vec::new(),
            threads,
        })
    }

    /// Repacks the current values of `p` (same model config) for the next step; the
    /// pool, tapes and gradient maps are kept.
    pub fn reload(&mut self, p: &Params) -> Result<()> {
        if p.config() != &self.config {
            return Err(TrainError::RunConfig(
                "native encoder: reload with another model config".into(),
            ));
        }
        self.unet = pack(p, self.threads)?;
        self.spare
            .extend(self.steps.drain(..).flat_map(|s| s.tapes));
        Ok(())
    }

    /// The U-Net on every camera, then the features of the planned pixels as a candle
    /// leaf (gradients are taken by [`NativeEncoder::backward`]).
    pub fn encode(&mut self, frames: &[CameraFrame], plan: &EncodePlan) -> Result<SceneState> {
        let mut tapes = Vec::with_capacity(frames.len());
        for (i, fr) in frames.iter().enumerate() {
            if !(fr.height.is_multiple_of(8) && fr.width.is_multiple_of(8))
                || fr.height == 0
                || fr.rgb.len() != fr.height * fr.width * 3
            {
                return Err(TrainError::Data(format!(
                    "camera {i}: a {}×{} image with {} RGB bytes (the U-Net needs sides divisible by 8 and 3 bytes per pixel)",
                    fr.width,
                    fr.height,
                    fr.rgb.len()
                )));
            }
        }
        for fr in frames {
            let mut tape = match self.spare.iter().position(|t| t.fits(fr.height, fr.width)) {
                Some(i) => self.spare.swap_remove(i),
                None => ImageTape::new(&self.config, fr.height, fr.width),
            };
            self.unet
                .forward(&self.pool, &fr.rgb, fr.height, fr.width, &mut tape);
            tapes.push(tape);
        }
        let f = self.unet.feature_dim();
        let chosen: Vec<u32> = plan.pixels.to_vec1()?;
        let mut pixels = Vec::with_capacity(chosen.len());
        let mut feats = vec![0.0f32; chosen.len() * f];
        for (i, &g) in chosen.iter().enumerate() {
            let (mut cam, mut px) = (0, g as usize);
            while px >= frames[cam].width * frames[cam].height {
                px -= frames[cam].width * frames[cam].height;
                cam += 1;
            }
            let w = frames[cam].width;
            self.unet
                .features_at(&tapes[cam], px / w, px % w, &mut feats[i * f..(i + 1) * f]);
            pixels.push((cam, px));
        }
        let n = chosen.len();
        let features = Var::from_tensor(&Tensor::from_vec(feats, (n, f), &Device::Cpu)?)?;
        let flat: Vec<f32> = plan.positions.iter().flatten().copied().collect();
        let state = SceneState {
            x: Tensor::from_vec(flat, (n, 3), &Device::Cpu)?,
            f: features.as_tensor().clone(),
        };
        self.steps.push(Encoded {
            tapes,
            pixels,
            features,
        });
        Ok(state)
    }

    /// The U-Net gradients of the loss whose candle gradients are `grads`, summed over
    /// every timestep encoded so far (timesteps in order, cameras in order).
    pub fn backward(&mut self, grads: &GradStore) -> Result<UnetGrads> {
        let mut out = self.unet.zero_grads();
        let f = self.unet.feature_dim();
        for step in &self.steps {
            let Some(g) = grads.get(step.features.as_tensor()) else {
                continue;
            };
            let g: Vec<f32> = g.flatten_all()?.to_vec1()?;
            for (cam, tape) in step.tapes.iter().enumerate() {
                let mut pixels = Vec::new();
                let mut gf = Vec::new();
                for (i, &(c, px)) in step.pixels.iter().enumerate() {
                    if c == cam {
                        pixels.push(px);
                        gf.extend_from_slice(&g[i * f..(i + 1) * f]);
                    }
                }
                let work = self.work.get_or_insert_with(|| {
                    GradMaps::new(&self.config, tape.height(), tape.width())
                });
                if !work.fits(tape) {
                    *work = GradMaps::new(&self.config, tape.height(), tape.width());
                }
                self.unet
                    .backward(&self.pool, tape, &pixels, &gf, &mut out, work);
            }
        }
        Ok(out)
    }

    /// Named candle tensors of `grads` (schema names and shapes).
    pub fn grad_tensors(&self, grads: &UnetGrads) -> Result<Vec<(String, Tensor)>> {
        grads
            .named(&self.config)
            .into_iter()
            .map(|(name, shape, v)| {
                Ok((name, Tensor::from_slice(v, shape.as_slice(), &Device::Cpu)?))
            })
            .collect()
    }
}
