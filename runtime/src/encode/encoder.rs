//! Observations → particles (docs/model.md §2): validate, unproject valid depth pixels of
//! every camera, keep those inside the workspace box, subsample to exactly N with a
//! seed, and compute the U-Net features of the chosen pixels only.
//!
//! Candidate order (trainer and runtime must agree): camera by camera, pixels in
//! row-major order. Subsampling (docs/model.md §2.5): with M ≥ N candidates,
//! `rng::sample_without_replacement(seed, M, …)` gives the N chosen in draw order;
//! with 0 < M < N, all M in candidate order, then N − M draws `SplitMix64::new(seed)
//! .below(M)` with replacement.

use super::camera::Camera;
use super::observation::{depth_is_valid, Depth, Observation};
use super::unet::UNet;
use crate::error::{Error, InputError};
use crate::kernels::linear::too_wide;
use crate::kernels::{KernelChoice, MatmulPrecision};
use crate::parallel::{for_each_chunk, ThreadPool};
use crate::rng::{sample_without_replacement, SplitMix64};
use crate::weights::Weights;

/// A valid, in-workspace pixel.
#[derive(Clone, Copy, Debug, Default)]
struct Candidate {
    position: [f32; 3],
    camera: u32,
    pixel: u32,
}

/// What one encode found (for logs and benchmarks).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EncodeStats {
    /// Pixels with valid depth (all cameras).
    pub valid_depth: usize,
    /// Of those, inside the workspace box.
    pub in_workspace: usize,
    /// Particles written (= requested N).
    pub particles: usize,
    /// Whether draws with replacement were needed (fewer candidates than N).
    pub with_replacement: bool,
    /// FLOPs of the U-Net convs plus the sampled 1×1 output conv.
    pub flops: u64,
}

/// Whether a world point lies inside the workspace box `[lo, hi]` (inclusive on both
/// ends): the encoder's particle filter (docs/vision.md).
#[inline]
pub fn in_box(p: [f32; 3], lo: [f32; 3], hi: [f32; 3]) -> bool {
    (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a])
}

/// The pixels the encoder can turn into particles (`H·W`, row-major): valid depth
/// (`depth_is_valid` with `max_depth`) whose unprojection lies inside the workspace box
/// `[lo, hi]` — exactly the encoder's candidate rule. `depth.len()` must be the
/// camera's `H·W`.
pub fn workspace_mask(
    camera: &Camera,
    depth: Depth<'_>,
    max_depth: f32,
    lo: [f32; 3],
    hi: [f32; 3],
) -> Result<Vec<bool>, InputError> {
    let (h, w) = (camera.height, camera.width);
    if depth.len() != h * w {
        return Err(InputError::Length {
            what: "workspace mask: depth image",
            expected: h * w,
            found: depth.len(),
        });
    }
    Ok((0..h * w)
        .map(|pixel| {
            let z = depth.meters(pixel);
            depth_is_valid(z, max_depth)
                && in_box(camera.unproject(pixel % w, pixel / w, z), lo, hi)
        })
        .collect())
}

/// The encoder with every buffer sized at construction.
pub struct Encoder {
    unet: UNet,
    max_h: usize,
    max_w: usize,
    max_cameras: usize,
    max_particles: usize,
    max_depth: f32,
    workspace: ([f32; 3], [f32; 3]),
    candidates: Vec<Candidate>,
    count: usize,
    scratch: Vec<u32>,
    chosen: Vec<u32>,
    /// The kernels this encoder runs (active on its creator's thread at construction).
    kernel_choice: KernelChoice,
}

impl Encoder {
    /// As [`Encoder::try_new`].
    ///
    /// # Panics
    /// Where `try_new` returns an error; use `try_new` for sizes that come from a user.
    pub fn new(
        weights: &Weights,
        max_h: usize,
        max_w: usize,
        max_cameras: usize,
        max_particles: usize,
        threads: usize,
    ) -> Self {
        match Self::try_new(weights, max_h, max_w, max_cameras, max_particles, threads) {
            Ok(e) => e,
            Err(e) => panic!("{e}"),
        }
    }

    /// Buffers for up to `max_cameras` images of at most `max_h × max_w`, up to
    /// `max_particles` particles per call and pools of up to `threads` threads.
    /// Every size is checked against `crate::limits` (image sides and pixels,
    /// cameras, particles, threads) and the buffers' estimated size against the
    /// memory limit before anything is allocated. The encoder runs the kernels of the
    /// [`KernelChoice`] active on the calling thread for its whole life.
    pub fn try_new(
        weights: &Weights,
        max_h: usize,
        max_w: usize,
        max_cameras: usize,
        max_particles: usize,
        threads: usize,
    ) -> Result<Self, Error> {
        use crate::limits::*;
        check_image_size("encoder", max_h, max_w)?;
        check_max("encoder cameras", max_cameras, MAX_CAMERAS)?;
        check_max("encoder particles", max_particles, MAX_PARTICLES)?;
        check_max("encoder threads", threads, crate::parallel::MAX_THREADS)?;
        let c = &weights.config().encoder.channels;
        let max_c = *c.iter().max().unwrap_or(&1) as f64;
        // Feature maps per U-Net level l (padded, (h >> l + 2)·(w >> l + 2) pixels):
        // RGB, mid, concatenation and pooled maps hold ≤ 3 + 2·(c[l] + c[7 − l])
        // channels; plus candidates and scratch per pixel, chosen indices per
        // particle, per-thread Winograd buffers.
        let maps: f64 = (0..4)
            .map(|l| {
                let px = ((max_h >> l) as f64 + 2.0) * ((max_w >> l) as f64 + 2.0);
                px * (3.0 + 2.0 * (c[l] + c[7 - l]) as f64)
            })
            .sum();
        let pixels = (max_cameras * max_h * max_w) as f64;
        let bytes = 4.0 * maps
            + pixels * 24.0
            + max_particles as f64 * 4.0
            + threads.max(1) as f64 * 4.0 * 16.0 * 64.0 * 2.0 * max_c;
        check_memory("encoder", bytes)?;
        Ok(Self::build(
            weights,
            max_h,
            max_w,
            max_cameras,
            max_particles,
            threads,
        ))
    }

    fn build(
        weights: &Weights,
        max_h: usize,
        max_w: usize,
        max_cameras: usize,
        max_particles: usize,
        threads: usize,
    ) -> Self {
        let cfg = &weights.config().encoder;
        let pixels = max_cameras * max_h * max_w;
        Encoder {
            unet: UNet::new(weights, max_h, max_w, threads),
            max_h,
            max_w,
            max_cameras,
            max_particles,
            max_depth: cfg.max_depth,
            workspace: (cfg.workspace_min, cfg.workspace_max),
            candidates: vec![Candidate::default(); pixels],
            count: 0,
            scratch: vec![0; pixels],
            chosen: vec![0; max_particles],
            kernel_choice: KernelChoice::active(),
        }
    }

    /// F, the features per particle the encoder writes.
    pub fn feature_dim(&self) -> usize {
        self.unet.feature_dim()
    }

    /// The kernels this encoder runs.
    pub fn kernel_choice(&self) -> KernelChoice {
        self.kernel_choice
    }

    /// Arithmetic of the U-Net's Winograd GEMMs (the bulk of its FLOPs; the RGB
    /// layer and the 1×1 output conv stay f32). `Bf16` runs them on AMX tiles and is
    /// an error where the CPU has none. Set-up time only.
    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> Result<(), Error> {
        p.require()?;
        if !self.unet.set_precision(p) {
            self.unet.set_precision(MatmulPrecision::F32);
            return Err(too_wide());
        }
        Ok(())
    }

    /// Encodes one timestep's observations into `positions[..n]` and
    /// `features[..n·F]` (n = `positions.len()`), deterministically for a seed.
    pub fn encode(
        &mut self,
        pool: &ThreadPool,
        observations: &[Observation<'_>],
        seed: u64,
        positions: &mut [[f32; 3]],
        features: &mut [f32],
    ) -> Result<EncodeStats, InputError> {
        let _kernels = self.kernel_choice.enter();
        let n = positions.len();
        let f = self.feature_dim();
        if pool.threads() > self.unet.max_threads() {
            return Err(InputError::Other(format!(
                "encoder built for {} threads, pool has {}",
                self.unet.max_threads(),
                pool.threads()
            )));
        }
        self.check_call(observations, n, features.len())?;
        let mut stats = EncodeStats {
            particles: n,
            ..Default::default()
        };
        stats.valid_depth = self.unproject_all(observations);
        let m = self.count;
        stats.in_workspace = m;
        if m == 0 {
            return Err(InputError::NoPointsInWorkspace);
        }
        stats.with_replacement = self.subsample(seed, n);
        for (i, p) in positions.iter_mut().enumerate() {
            *p = self.candidates[self.chosen[i] as usize].position;
        }
        for (cam, obs) in observations.iter().enumerate() {
            let (h, w) = (obs.height(), obs.width());
            if !self.chosen[..n]
                .iter()
                .any(|&c| self.candidates[c as usize].camera == cam as u32)
            {
                continue; // no particle from this camera: its U-Net pass is not needed
            }
            self.unet.run(pool, obs.rgb, h, w);
            stats.flops += self.unet.flops(h, w);
            let (unet, cands, chosen) = (&self.unet, &self.candidates, &self.chosen);
            const CHUNK: usize = 2048;
            for_each_chunk(pool, &mut features[..n * f], CHUNK * f, &|t, out, _| {
                for (k, o) in out.chunks_exact_mut(f).enumerate() {
                    let c = cands[chosen[t * CHUNK + k] as usize];
                    if c.camera == cam as u32 {
                        let (y, x) = (c.pixel as usize / w, c.pixel as usize % w);
                        unet.features_at(y, x, o);
                    }
                }
            });
        }
        stats.flops += 2 * (n * f * self.unet.out_cin()) as u64;
        Ok(stats)
    }

    fn check_call(
        &self,
        observations: &[Observation<'_>],
        n: usize,
        features_len: usize,
    ) -> Result<(), InputError> {
        if observations.is_empty() || observations.len() > self.max_cameras {
            return Err(InputError::CameraCount {
                what: "encoder",
                found: observations.len(),
                max: self.max_cameras,
            });
        }
        if n == 0 {
            return Err(InputError::TooFew {
                what: "encoder particles",
                count: 0,
                min: 1,
            });
        }
        if n > self.max_particles {
            return Err(InputError::OverCapacity {
                what: "encoder",
                count: n,
                capacity: self.max_particles,
            });
        }
        let f = self.feature_dim();
        if features_len != n * f {
            return Err(InputError::Length {
                what: "encoder features buffer",
                expected: n * f,
                found: features_len,
            });
        }
        for (i, o) in observations.iter().enumerate() {
            o.validate(i, self.max_h, self.max_w, self.max_depth)?;
        }
        Ok(())
    }

    /// Fills `candidates[..count]`; returns the number of valid-depth pixels.
    fn unproject_all(&mut self, observations: &[Observation<'_>]) -> usize {
        let (lo, hi) = self.workspace;
        let mut valid = 0;
        let mut count = 0;
        for (cam, obs) in observations.iter().enumerate() {
            let w = obs.width();
            for pixel in 0..obs.height() * w {
                let z = obs.depth.meters(pixel);
                if !depth_is_valid(z, self.max_depth) {
                    continue;
                }
                valid += 1;
                let p = obs.camera.unproject(pixel % w, pixel / w, z);
                if in_box(p, lo, hi) {
                    self.candidates[count] = Candidate {
                        position: p,
                        camera: cam as u32,
                        pixel: pixel as u32,
                    };
                    count += 1;
                }
            }
        }
        self.count = count;
        valid
    }

    /// Chooses `chosen[..n]` among `count` candidates; true if with replacement.
    fn subsample(&mut self, seed: u64, n: usize) -> bool {
        let m = self.count;
        if m >= n {
            sample_without_replacement(seed, m, &mut self.scratch, &mut self.chosen[..n]);
            false
        } else {
            for (i, c) in self.chosen[..m].iter_mut().enumerate() {
                *c = i as u32;
            }
            let mut rng = SplitMix64::new(seed);
            for c in self.chosen[m..n].iter_mut() {
                *c = rng.below(m) as u32;
            }
            true
        }
    }
}
