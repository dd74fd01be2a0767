//! Particles → RGB and expected-depth images (SPEC.md §4), on buffers sized at
//! construction.
//!
//! Per call: build the occupancy grid and the kNN grid once, then tasks of
//! [`RAYS_PER_TASK`] consecutive pixels each: place samples by DDA, gather each kept
//! sample's 16-NN kernel features into a packed tile (only kept samples, no padding
//! to S_max), run the NeRF MLP on the tile, composite ray by ray. Each pixel's result
//! depends only on its ray, so images are the same for any thread count.

use super::composite::composite;
use super::features::sample_features;
use super::occupancy::{SampleParams, SamplePlacement};
use crate::encode::Camera;
use crate::error::InputError;
use crate::kernels::{Activation, Linear};
use crate::neighbors::{KnnGrid, RayKnn, RayKnnStats, DEFAULT_RAY_CANDIDATES};
use crate::parallel::{SharedMut, ThreadPool};
use crate::schema::nerf_input_dim;
use crate::scratch::PerThread;
use crate::weights::Weights;

/// Pixels per task.
pub const RAYS_PER_TASK: usize = 32;

/// Samples ahead (in candidate steps) that a rebuilt neighbour-candidate box covers
/// beyond the sample that rebuilt it.
const RAY_SEGMENT_SAMPLES: f32 = 4.0;

/// Default occupancy-grid capacity: 2²⁴ cells (a 5.1 m cube of 2 cm cells; 16 MiB).
pub const DEFAULT_GRID_CELLS: usize = 1 << 24;

/// What one render did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RenderStats {
    pub rays: usize,
    pub rays_with_samples: usize,
    pub samples: usize,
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
    samples: usize,
}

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
    segment_samples: f32,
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
    /// before anything is allocated.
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
        let bytes = threads.max(1) as f64 * (rows * per_row * 4.0 + 20.0 * DEFAULT_RAY_CANDIDATES as f64)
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
            let p = format!("renderer.mlp.{i}");
            Linear::from_weights(
                weights.get(&format!("{p}.weight")),
                weights.get(&format!("{p}.bias")),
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
                ks: vec![0; rows],
                counts: [0; RAYS_PER_TASK],
                x: vec![0.0; rows * in_dim],
                h1: vec![0.0; rows * width],
                h2: vec![0.0; rows * width],
                raw: vec![0.0; rows * 4],
                weight_sum: vec![0.0; rows],
                t: vec![0.0; rows],
                index: vec![0; r.neighbors],
                dist2: vec![0.0; r.neighbors],
                ray_knn: RayKnn::with_capacity(DEFAULT_RAY_CANDIDATES),
                rays_with_samples: 0,
                samples: 0,
            }),
            threads: threads.max(1),
            max_particles,
            segment_samples: std::env::var("HDVPD_RAY_AHEAD")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(RAY_SEGMENT_SAMPLES),
        }
    }

    pub fn sample_params(&self) -> &SampleParams {
        &self.params
    }

    /// The occupancy grid of the last [`Renderer::prepare`] (for tests and tools).
    pub fn placement(&self) -> &SamplePlacement {
        &self.placement
    }

    /// Validates a particle state and indexes it (occupancy and kNN grids).
    pub fn prepare(&mut self, positions: &[[f32; 3]], features: &[f32]) -> Result<(), InputError> {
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
            tile.ray_knn.stats = RayKnnStats::default();
        }
        let rgb_out = SharedMut::new(rgb);
        let depth_out = SharedMut::new(depth);
        let this = &*self;
        pool.run(pixels.div_ceil(RAYS_PER_TASK), &|task, thread| {
            let start = task * RAYS_PER_TASK;
            let end = (start + RAYS_PER_TASK).min(pixels);
            // SAFETY: task `task` owns pixels [start, end); `thread` is this task's slot.
            let (rgb, depth, tile) = unsafe {
                (
                    rgb_out.range(start * 3, end * 3),
                    depth_out.range(start, end),
                    this.tiles.get(thread),
                )
            };
            this.render_pixels(camera, features, start, end, tile, rgb, depth);
        });
        let mut stats = RenderStats {
            rays: pixels,
            ..Default::default()
        };
        for t in 0..self.tiles_len() {
            // SAFETY: the pool has finished.
            let tile = unsafe { self.tiles.get(t) };
            stats.rays_with_samples += tile.rays_with_samples;
            stats.samples += tile.samples;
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
        let (in_dim, f) = (self.in_dim, self.feature_dim);
        let mut rows = 0;
        let mut rays = [([0f32; 3], [0f32; 3]); RAYS_PER_TASK];
        for (r, p) in (start..end).enumerate() {
            let (o, d) = camera.ray(p % camera.width, p / camera.width);
            rays[r] = (o, d);
            let ks = &mut tile.ks[r * s_max..(r + 1) * s_max];
            let n = self.placement.place(o, d, &self.params, ks);
            tile.counts[r] = n;
            let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let dir = [d[0] / norm, d[1] / norm, d[2] / norm];
            // A rebuilt candidate box also covers the next few samples' stretch.
            let reach = self.segment_samples * self.params.step * norm;
            let ahead = dir.map(|v| v * reach);
            for &k in &ks[..n] {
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
            tile.rays_with_samples += (n > 0) as usize;
        }
        tile.samples += rows;
        let w = self.width;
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
        for r in 0..end - start {
            let n = tile.counts[r];
            let d = rays[r].1;
            let delta_s = self.params.step * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let res = composite(
                &tile.raw[row * 4..(row + n) * 4],
                &tile.weight_sum[row..row + n],
                &tile.t[row..row + n],
                self.sigma_scale,
                delta_s,
            );
            rgb[r * 3..r * 3 + 3].copy_from_slice(&res.rgb);
            depth[r] = res.depth;
            row += n;
        }
    }
}
