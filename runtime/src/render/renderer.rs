//! Particles → RGB and expected-depth images (docs/model.md §5), on buffers sized at
//! construction.
//!
//! Per call: build the occupancy grid and the kNN grid once, then tasks of
//! [`RAYS_PER_TASK`] consecutive pixels each: place samples by DDA, gather each kept
//! sample's 16-NN kernel features into a packed tile (only kept samples, no padding
//! to S_max), run the NeRF MLP on the tile, composite ray by ray. The 16-NN of a
//! ray's samples, front to back, come from a per-thread [`RayKnn`] (candidate rows
//! of a box along the ray, gathered once, answer proved per sample): exactly
//! `KnnGrid::knn`'s neighbours. Each pixel's result depends only on its ray (the
//! cache changes cost, never answers), so images are the same for any thread count.

use super::composite::Compositor;
use super::features::sample_features;
use super::occupancy::{SampleParams, SamplePlacement};
use crate::encode::Camera;
use crate::error::InputError;
use crate::kernels::{Activation, KernelChoice, Linear};
use crate::neighbors::{KnnGrid, RayKnn, RayKnnStats, DEFAULT_RAY_CANDIDATES};
use crate::parallel::{for_each_row_tile2_with_scratch, ThreadPool};
use crate::schema::{self, nerf_input_dim};
use crate::scratch::{resident_vec, PerThread};
use crate::weights::Weights;

/// Pixels per task.
pub const RAYS_PER_TASK: usize = 32;

/// Samples ahead (in candidate steps) that a rebuilt neighbour-candidate box covers
/// beyond the sample that rebuilt it.
const RAY_SEGMENT_SAMPLES: f32 = 4.0;

/// Samples per ray and wave when early termination is on: the MLP runs on the
/// tile's next samples of every live ray, then rays below the cutoff drop out.
const TERMINATION_WAVE: usize = 8;

/// Default occupancy-grid capacity: 2²⁴ cells (a 5.1 m cube of 2 cm cells; 16 MiB).
pub const DEFAULT_GRID_CELLS: usize = 1 << 24;

/// What one render did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RenderStats {
    /// Rays cast: one per pixel.
    pub rays: usize,
    /// Rays with at least one kept sample.
    pub rays_with_samples: usize,
    /// Kept samples whose features and MLP ran (fewer than kept with a cutoff).
    pub samples: usize,
    /// Rays stopped by the transmittance cutoff.
    pub terminated_rays: usize,
    /// MLP + kernel-feature FLOPs (kNN and grid walk not counted).
    pub flops: u64,
    /// How the samples' neighbour searches were answered.
    pub neighbor_cache: RayKnnStats,
}

struct Tile {
    ks: Vec<u32>,
    counts: [usize; RAYS_PER_TASK],
    x: Vec<f32>,
    h1: Vec<f32>,
    h2: Vec<f32>,
    raw: Vec<f32>,
    weight_sum: Vec<f32>,
    t: Vec<f32>,
    index: Vec<u32>,
    dist2: Vec<f32>,
    /// Candidates of the current ray segment (exact 16-NN per sample from them).
    ray_knn: RayKnn,
    rays_with_samples: usize,
    terminated: usize,
    samples: usize,
}

/// The renderer's default early-termination threshold: each colour channel within
/// 1e-3 of the full composite (a quarter of an 8-bit level), depth within
/// 2ε·far/(1 − ε) (4 mm at 2 m); 1.8× less render time on the shipped model
/// (docs/perf.md, "Renderer"). `set_transmittance_cutoff(0.0)` renders exactly.
pub const DEFAULT_TRANSMITTANCE_CUTOFF: f32 = 1e-3;

/// The Point-NeRF renderer: particles → RGB and expected-depth images, on buffers sized
/// at construction ([`Renderer::try_new`]); a render makes no heap allocation after
/// warm-up.
pub struct Renderer {
    params: SampleParams,
    kernels: Vec<[f32; 2]>,
    neighbors: usize,
    feature_dim: usize,
    sigma_scale: f32,
    in_dim: usize,
    width: usize,
    mlp: [Linear; 3],
    placement: SamplePlacement,
    knn: KnnGrid,
    tiles: PerThread<Tile>,
    threads: usize,
    max_particles: usize,
    /// Early ray termination threshold ε (0: off, the default; docs/model.md).
    transmittance_cutoff: f32,
    /// The kernels this renderer runs (active on its creator's thread at construction).
    kernel_choice: KernelChoice,
}

impl Renderer {
    /// As [`Renderer::try_new`].
    ///
    /// # Panics
    /// Where `try_new` returns an error; use `try_new` for sizes that come from a user.
    pub fn new(weights: &Weights, max_particles: usize, threads: usize, max_cells: usize) -> Self {
        match Self::try_new(weights, max_particles, threads, max_cells) {
            Ok(r) => r,
            Err(e) => panic!("{e}"),
        }
    }

    /// Buffers for up to `max_particles` particles, `threads` pool threads and an
    /// occupancy grid of up to `max_cells` cells; sizes are checked against
    /// `crate::limits` and the buffers' estimated size against the memory limit
    /// before anything is allocated. The renderer runs the kernels of the
    /// [`KernelChoice`] active on the calling thread for its whole life.
    pub fn try_new(
        weights: &Weights,
        max_particles: usize,
        threads: usize,
        max_cells: usize,
    ) -> Result<Self, crate::error::Error> {
        use crate::limits::*;
        let cfg = weights.config();
        cfg.validate()?;
        check_max("renderer particles", max_particles, MAX_PARTICLES)?;
        check_max("renderer threads", threads, crate::parallel::MAX_THREADS)?;
        check_max("renderer grid cells", max_cells, 1 << 32)?;
        let rows = (RAYS_PER_TASK * cfg.renderer.max_samples) as f64;
        let per_row = (nerf_input_dim(cfg) + 2 * cfg.renderer.mlp_width + 8) as f64;
        let bytes = threads.max(1) as f64
            * (rows * per_row * 4.0 + 20.0 * DEFAULT_RAY_CANDIDATES as f64)
            + 2.0 * max_cells as f64
            + 64.0 * max_particles as f64;
        check_memory("renderer", bytes)?;
        Ok(Self::build(weights, max_particles, threads, max_cells))
    }

    fn build(weights: &Weights, max_particles: usize, threads: usize, max_cells: usize) -> Self {
        let cfg = weights.config();
        let r = &cfg.renderer;
        let in_dim = nerf_input_dim(cfg);
        let width = r.mlp_width;
        let lin = |i: usize, inp: usize, out: usize| {
            let l = schema::renderer_mlp(i);
            Linear::from_weights(
                weights.get(&schema::weight(&l)),
                weights.get(&schema::bias(&l)),
                out,
                inp,
            )
        };
        let rows = RAYS_PER_TASK * r.max_samples;
        Renderer {
            params: SampleParams {
                near: r.near,
                far: r.far,
                step: r.step,
                offset: 0.5,
                max_samples: r.max_samples,
            },
            kernels: r.kernels.clone(),
            neighbors: r.neighbors,
            feature_dim: cfg.feature_dim,
            sigma_scale: r.sigma_scale,
            in_dim,
            width,
            mlp: [
                lin(0, in_dim, width),
                lin(1, width, width),
                lin(2, width, 4),
            ],
            placement: SamplePlacement::with_capacity(r.cell, max_cells),
            knn: KnnGrid::with_capacity(max_particles),
            tiles: PerThread::new(threads.max(1), || Tile {
                ks: resident_vec(rows),
                counts: [0; RAYS_PER_TASK],
                x: resident_vec(rows * in_dim),
                h1: resident_vec(rows * width),
                h2: resident_vec(rows * width),
                raw: resident_vec(rows * 4),
                weight_sum: resident_vec(rows),
                t: resident_vec(rows),
                index: vec![0; r.neighbors],
                dist2: vec![0.0; r.neighbors],
                ray_knn: RayKnn::with_capacity(DEFAULT_RAY_CANDIDATES),
                rays_with_samples: 0,
                terminated: 0,
                samples: 0,
            }),
            threads: threads.max(1),
            max_particles,
            transmittance_cutoff: DEFAULT_TRANSMITTANCE_CUTOFF,
            kernel_choice: KernelChoice::active(),
        }
    }

    /// Early ray termination: compositing of a ray stops after the first sample that
    /// leaves its transmittance below `cutoff`, and its later samples are not
    /// evaluated. Each colour channel then differs from the full composite by at
    /// most `cutoff` (docs/model.md, "Early ray termination"); the default is
    /// [`DEFAULT_TRANSMITTANCE_CUTOFF`]. 0 turns it off: every kept sample is
    /// composited, as docs/model.md §5.5 and the trainer do (the exact function).
    /// Values outside [0, 1) are an error.
    pub fn set_transmittance_cutoff(&mut self, cutoff: f32) -> Result<(), InputError> {
        if !(0.0..1.0).contains(&cutoff) {
            return Err(InputError::Other(format!(
                "transmittance cutoff {cutoff} outside [0, 1)"
            )));
        }
        self.transmittance_cutoff = cutoff;
        Ok(())
    }

    /// The kernels this renderer runs.
    pub fn kernel_choice(&self) -> KernelChoice {
        self.kernel_choice
    }

    /// The early-termination threshold in use (0: off).
    pub fn transmittance_cutoff(&self) -> f32 {
        self.transmittance_cutoff
    }

    /// The candidate-sample parameters along each ray (from the config; offset ½).
    pub fn sample_params(&self) -> &SampleParams {
        &self.params
    }

    /// The occupancy grid of the last [`Renderer::prepare`] (for tests and tools).
    pub fn placement(&self) -> &SamplePlacement {
        &self.placement
    }

    /// Validates a particle state and indexes it (occupancy and kNN grids).
    pub fn prepare(&mut self, positions: &[[f32; 3]], features: &[f32]) -> Result<(), InputError> {
        let _kernels = self.kernel_choice.enter();
        let n = positions.len();
        if n > self.max_particles {
            return Err(InputError::OverCapacity {
                what: "renderer",
                count: n,
                capacity: self.max_particles,
            });
        }
        if features.len() != n * self.feature_dim {
            return Err(InputError::Length {
                what: "renderer features",
                expected: n * self.feature_dim,
                found: features.len(),
            });
        }
        crate::limits::check_features("renderer features", features, self.feature_dim)?;
        self.placement.build(positions)?;
        self.knn.build(positions)
    }

    /// Renders `camera` from the particles into `rgb` (`H·W·3`, in [0, 1]) and `depth`
    /// (`H·W`, camera depth in metres, 0 = nothing hit).
    pub fn render(
        &mut self,
        pool: &ThreadPool,
        camera: &Camera,
        positions: &[[f32; 3]],
        features: &[f32],
        rgb: &mut [f32],
        depth: &mut [f32],
    ) -> Result<RenderStats, InputError> {
        let _kernels = self.kernel_choice.enter();
        camera.validate(0)?;
        let pixels = camera.width * camera.height;
        for (what, expected, found) in [
            ("render RGB output", pixels * 3, rgb.len()),
            ("render depth output", pixels, depth.len()),
        ] {
            if expected != found {
                return Err(InputError::Length {
                    what,
                    expected,
                    found,
                });
            }
        }
        if pool.threads() > self.tiles_len() {
            return Err(InputError::Other(format!(
                "renderer built for {} threads, pool has {}",
                self.tiles_len(),
                pool.threads()
            )));
        }
        self.prepare(positions, features)?;
        for t in 0..self.tiles_len() {
            // SAFETY: no task is running; each slot is reset by its owner.
            let tile = unsafe { self.tiles.get(t) };
            tile.rays_with_samples = 0;
            tile.samples = 0;
            tile.terminated = 0;
            tile.ray_knn.stats = RayKnnStats::default();
        }
        let this = &*self;
        let (rgb, depth) = ((rgb, 3), (depth, 1));
        for_each_row_tile2_with_scratch(
            pool,
            pixels,
            RAYS_PER_TASK,
            rgb,
            depth,
            &this.tiles,
            &|rays, rgb, depth, tile| {
                this.render_pixels(camera, features, rays.start, rays.end, tile, rgb, depth);
            },
        );
        let mut stats = RenderStats {
            rays: pixels,
            ..Default::default()
        };
        for t in 0..self.tiles_len() {
            // SAFETY: the pool has finished.
            let tile = unsafe { self.tiles.get(t) };
            stats.rays_with_samples += tile.rays_with_samples;
            stats.samples += tile.samples;
            stats.terminated_rays += tile.terminated;
            let (a, b) = (&mut stats.neighbor_cache, tile.ray_knn.stats);
            a.queries += b.queries;
            a.cached += b.cached;
            a.boxes += b.boxes;
            a.gathered += b.gathered;
            a.fallbacks += b.fallbacks;
            a.rows_scanned += b.rows_scanned;
            a.points_scanned += b.points_scanned;
            a.inserted += b.inserted;
        }
        stats.flops = stats.samples as u64 * self.flops_per_sample();
        Ok(stats)
    }

    fn tiles_len(&self) -> usize {
        self.threads
    }

    /// MLP multiply-adds ×2 plus ~6 FLOPs per neighbour, kernel and feature.
    pub fn flops_per_sample(&self) -> u64 {
        let w = self.width;
        let mlp = 2 * (self.in_dim * w + w * w + w * 4);
        let feat = self.neighbors * self.kernels.len() * (2 * self.feature_dim + 6);
        (mlp + feat) as u64
    }

    #[allow(clippy::too_many_arguments)]
    fn render_pixels(
        &self,
        camera: &Camera,
        features: &[f32],
        start: usize,
        end: usize,
        tile: &mut Tile,
        rgb: &mut [f32],
        depth: &mut [f32],
    ) {
        let s_max = self.params.max_samples;
        let (in_dim, f, w) = (self.in_dim, self.feature_dim, self.width);
        let nr = end - start;
        let mut rays = [([0f32; 3], [0f32; 3]); RAYS_PER_TASK];
        for (r, p) in (start..end).enumerate() {
            let (o, d) = camera.ray(p % camera.width, p / camera.width);
            rays[r] = (o, d);
            let ks = &mut tile.ks[r * s_max..(r + 1) * s_max];
            tile.counts[r] = self.placement.place(o, d, &self.params, ks);
            tile.rays_with_samples += (tile.counts[r] > 0) as usize;
        }
        // Without a cutoff one wave holds every kept sample (the tile as before);
        // with one, waves of TERMINATION_WAVE samples per live ray.
        let wave = if self.transmittance_cutoff > 0.0 {
            TERMINATION_WAVE
        } else {
            s_max
        };
        let mut comp = [Compositor::default(); RAYS_PER_TASK];
        let mut done = [0usize; RAYS_PER_TASK];
        let mut live = [false; RAYS_PER_TASK];
        for r in 0..nr {
            live[r] = tile.counts[r] > 0;
        }
        let mut wave_rows = [0usize; RAYS_PER_TASK];
        loop {
            let mut rows = 0;
            for r in 0..nr {
                wave_rows[r] = 0;
                if !live[r] {
                    continue;
                }
                let (o, d) = rays[r];
                let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                let dir = [d[0] / norm, d[1] / norm, d[2] / norm];
                // A rebuilt candidate box also covers the next few samples' stretch.
                let reach = RAY_SEGMENT_SAMPLES * self.params.step * norm;
                let ahead = dir.map(|v| v * reach);
                let (a, b) = (done[r], (done[r] + wave).min(tile.counts[r]));
                for i in a..b {
                    let k = tile.ks[r * s_max + i];
                    let t = self.params.t(k as usize);
                    let q = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                    let m = tile.ray_knn.knn(
                        &self.knn,
                        q,
                        ahead,
                        self.neighbors,
                        &mut tile.index,
                        &mut tile.dist2,
                    );
                    tile.t[rows] = t;
                    tile.weight_sum[rows] = sample_features(
                        &self.kernels,
                        f,
                        &tile.index[..m],
                        &tile.dist2[..m],
                        features,
                        dir,
                        &mut tile.x[rows * in_dim..(rows + 1) * in_dim],
                    );
                    rows += 1;
                }
                wave_rows[r] = b - a;
            }
            if rows == 0 {
                break;
            }
            tile.samples += rows;
            self.mlp[0].forward(
                &tile.x[..rows * in_dim],
                &mut tile.h1[..rows * w],
                Activation::Relu,
            );
            self.mlp[1].forward(
                &tile.h1[..rows * w],
                &mut tile.h2[..rows * w],
                Activation::Relu,
            );
            self.mlp[2].forward(
                &tile.h2[..rows * w],
                &mut tile.raw[..rows * 4],
                Activation::None,
            );
            let mut row = 0;
            for r in 0..nr {
                let n = wave_rows[r];
                if n == 0 {
                    continue;
                }
                let d = rays[r].1;
                let delta_s = self.params.step * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                for s in row..row + n {
                    comp[r].add(
                        &tile.raw[s * 4..s * 4 + 4],
                        tile.weight_sum[s],
                        tile.t[s],
                        self.sigma_scale,
                        delta_s,
                    );
                    // The termination rule (docs/model.md): stop after the first
                    // sample that leaves transmittance below the cutoff.
                    if comp[r].transmittance < self.transmittance_cutoff {
                        live[r] = false;
                        tile.terminated += 1;
                        break;
                    }
                }
                done[r] += n;
                live[r] &= done[r] < tile.counts[r];
                row += n;
            }
        }
        for r in 0..nr {
            let res = comp[r].finish();
            rgb[r * 3..r * 3 + 3].copy_from_slice(&res.rgb);
            depth[r] = res.depth;
        }
    }
}
