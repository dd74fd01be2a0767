//! SPEC §4: sample placement over the dilated occupancy grid (fixed, no gradient),
//! then differentiable kernel features, NeRF MLP and compositing against white.
//! Kept samples are packed (most rays keep far fewer than S_max); compositing
//! scatters them into a [rays, S_max] layout with `index_add` (correct gradients).

use std::collections::HashSet;

use candle_core::{DType, Device, Result, Tensor, D};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::{InputError, ModelConfig};

use crate::dynamics::SceneState;
use crate::knn::grid;
use crate::native::render_features::KernelFeatures;
use crate::nn::{linear, safe_norm, sigmoid, softplus};
use crate::params::Params;

/// A ray `p(t) = origin + t·dir`, t = depth along the camera's z axis.
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub origin: [f32; 3],
    pub dir: [f32; 3],
}

/// Cells (⌊p / cell⌋) holding a particle, dilated by one cell in all 26 directions.
pub struct Occupancy {
    cell: f32,
    cells: HashSet<[i32; 3]>,
}

impl Occupancy {
    pub fn new(points: &[[f32; 3]], cell: f32) -> Self {
        let mut cells = HashSet::with_capacity(points.len() * 4);
        for p in points {
            let c = Self::index(p, cell);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        cells.insert([c[0] + dx, c[1] + dy, c[2] + dz]);
                    }
                }
            }
        }
        Occupancy { cell, cells }
    }

    fn index(p: &[f32; 3], cell: f32) -> [i32; 3] {
        p.map(|v| (v / cell).floor() as i32)
    }

    pub fn contains(&self, p: &[f32; 3]) -> bool {
        self.cells.contains(&Self::index(p, self.cell))
    }
}

/// Number of candidate samples per ray, the runtime's rule
/// (`render::SampleParams::candidates`): k with near + (k+1)·δ ≤ far, in f64 with
/// 1e-6 slack (380 for the defaults).
pub fn candidate_count(c: &ModelConfig) -> usize {
    let r = &c.renderer;
    ((r.far as f64 - r.near as f64) / r.step as f64 + 1e-6).floor() as usize
}

/// Kept sample depths t of one ray, front to back (SPEC §4): candidates
/// `near + (k + u_k)·δ`, u_k = ½ without `jitter`, U(0,1) from it otherwise; the first
/// S_max whose point lies in an occupied cell.
pub fn place_samples(
    c: &ModelConfig,
    occ: &Occupancy,
    ray: &Ray,
    mut jitter: Option<&mut SplitMix64>,
) -> Vec<f32> {
    let r = &c.renderer;
    let mut kept = Vec::new();
    for k in 0..candidate_count(c) {
        let u = match jitter.as_deref_mut() {
            Some(rng) => rng.next_f64() as f32,
            None => 0.5,
        };
        let t = r.near + (k as f32 + u) * r.step;
        let p = [0, 1, 2].map(|a| ray.origin[a] + t * ray.dir[a]);
        if occ.contains(&p) {
            kept.push(t);
            if kept.len() == r.max_samples {
                break;
            }
        }
    }
    kept
}

/// The fixed part of rendering a set of rays against one particle state.
pub struct RenderPlan {
    pub rays: usize,
    pub slots: usize,
    /// Kept samples, packed ray after ray.
    pub samples: usize,
    pub sample_pos: Tensor,
    pub sample_dir: Tensor,
    /// δ·‖d‖ per sample [Q,1].
    pub sample_len: Tensor,
    pub neighbors: Tensor,
    pub slot_index: Tensor,
    pub ray_index: Tensor,
    pub sample_t: Vec<f32>,
    pub k: usize,
    /// Kernel features by the native fused op (f32) instead of candle's graph.
    pub native: bool,
}

impl RenderPlan {
    pub fn build(
        c: &ModelConfig,
        points: &[[f32; 3]],
        rays: &[Ray],
        mut jitter: Option<&mut SplitMix64>,
        dtype: DType,
    ) -> std::result::Result<Self, InputError> {
        let r = &c.renderer;
        let occ = Occupancy::new(points, r.cell);
        let grid = grid(points)?;
        let k = r.neighbors.min(points.len());
        let (mut pos, mut dir, mut len, mut nbr, mut slot, mut ray_i, mut ts) =
            (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        let mut d2 = vec![0f32; k];
        let mut idx = vec![0u32; k];
        for (i, ray) in rays.iter().enumerate() {
            let dn = ray.dir.iter().map(|v| v * v).sum::<f32>().sqrt();
            for (s, t) in place_samples(c, &occ, ray, jitter.as_deref_mut())
                .into_iter()
                .enumerate()
            {
                let q = [0, 1, 2].map(|a| ray.origin[a] + t * ray.dir[a]);
                grid.knn(q, k, &mut idx, &mut d2);
                nbr.extend_from_slice(&idx);
                pos.extend_from_slice(&q);
                dir.extend(ray.dir.map(|v| v / dn));
                len.push(r.step * dn);
                slot.push((i * r.max_samples + s) as u32);
                ray_i.push(i as u32);
                ts.push(t);
            }
        }
        let q = ts.len();
        let dev = &Device::Cpu;
        let f = |v: Vec<f32>, cols: usize| {
            Tensor::from_vec(v, (q, cols), dev)
                .and_then(|t| t.to_dtype(dtype))
                .expect("sample tensor")
        };
        let u = |v: Vec<u32>| Tensor::from_vec(v.clone(), v.len(), dev).expect("u32 tensor");
        Ok(RenderPlan {
            rays: rays.len(),
            slots: r.max_samples,
            samples: q,
            sample_pos: f(pos, 3),
            sample_dir: f(dir, 3),
            sample_len: f(len, 1),
            neighbors: u(nbr),
            slot_index: u(slot),
            ray_index: u(ray_i),
            sample_t: ts,
            k,
            native: false,
        })
    }
}

/// NeRF MLP input at every kept sample: ⊕_m (g_m ⊕ log(1+s_m)) ⊕ direction, and Σ_m s_m.
pub fn sample_features(
    p: &Params,
    state: &SceneState,
    plan: &RenderPlan,
) -> Result<(Tensor, Tensor)> {
    let c = p.config();
    let (q, k, fd) = (plan.samples, plan.k, c.feature_dim);
    if plan.native && p.dtype() == DType::F32 {
        let positions = plan.sample_pos.to_vec2::<f32>()?;
        let op = KernelFeatures {
            kernels: c.renderer.kernels.clone(),
            neighbors: plan.neighbors.to_vec1()?,
            positions: positions.iter().map(|r| [r[0], r[1], r[2]]).collect(),
            k,
        };
        let out = state
            .x
            .contiguous()?
            .apply_op2(&state.f.contiguous()?, op)?;
        let width = c.renderer.kernels.len() * (fd + 1);
        let feats = out.narrow(1, 0, width)?;
        let total = out.narrow(1, width, 1)?;
        return Ok((Tensor::cat(&[&feats, &plan.sample_dir], 1)?, total));
    }
    let xj = state
        .x
        .index_select(&plan.neighbors, 0)?
        .reshape((q, k, 3))?;
    let fj = state
        .f
        .index_select(&plan.neighbors, 0)?
        .reshape((q, k, fd))?;
    let d = safe_norm(&plan.sample_pos.unsqueeze(1)?.broadcast_sub(&xj)?)?; // [Q,k,1]
    let mut parts = Vec::new();
    let mut total = None;
    for &[radius, width] in &c.renderer.kernels {
        let w = ((&d - radius as f64)? / width as f64)?
            .sqr()?
            .neg()?
            .exp()?;
        let s = w.sum(1)?; // [Q,1]
        let g = fj.broadcast_mul(&w)?.sum(1)?.broadcast_div(&(&s + 1e-6)?)?;
        parts.push(g);
        parts.push((&s + 1.0)?.log()?);
        total = Some(match total {
            None => s,
            Some(t) => (t + s)?,
        });
    }
    parts.push(plan.sample_dir.clone());
    Ok((Tensor::cat(&parts, 1)?, total.expect("≥ 1 kernel")))
}

/// Per-sample density σ [Q,1] and colour [Q,3].
pub fn sample_fields(
    p: &Params,
    state: &SceneState,
    plan: &RenderPlan,
) -> Result<(Tensor, Tensor)> {
    let (input, total) = sample_features(p, state, plan)?;
    let h = linear(p, "renderer.mlp.0", &input)?.relu()?;
    let h = linear(p, "renderer.mlp.1", &h)?.relu()?;
    let o = linear(p, "renderer.mlp.2", &h)?;
    let occupancy = (total.neg()?.exp()?.neg()? + 1.0)?;
    let sigma = (softplus(&o.narrow(1, 0, 1)?)? * occupancy)?
        .affine(p.config().renderer.sigma_scale as f64, 0.0)?;
    Ok((sigma, sigmoid(&o.narrow(1, 1, 3)?)?))
}

/// Rendered colours [rays, 3] (SPEC §4 compositing against white).
pub fn render(p: &Params, state: &SceneState, plan: &RenderPlan) -> Result<Tensor> {
    let dt = p.dtype();
    let dev = &Device::Cpu;
    let (r, s) = (plan.rays, plan.slots);
    let white = Tensor::ones((r, 3), dt, dev)?;
    if plan.samples == 0 {
        return Ok(white);
    }
    let (sigma, color) = sample_fields(p, state, plan)?;
    let tau = (sigma * &plan.sample_len)?.squeeze(1)?; // optical depth per sample
    let padded = Tensor::zeros(r * s, dt, dev)?
        .index_add(&plan.slot_index, &tau, 0)?
        .reshape((r, s))?;
    // exclusive prefix sum along the ray: Σ_{s'<s} τ_s' = padded · U, U[s', s] = [s' < s]
    let tri: Vec<f32> = (0..s * s)
        .map(|i| ((i / s) < (i % s)) as u8 as f32)
        .collect();
    let upper = Tensor::from_vec(tri, (s, s), dev)?.to_dtype(dt)?;
    let trans = padded.matmul(&upper)?.neg()?.exp()?;
    let alpha = (padded.neg()?.exp()?.neg()? + 1.0)?;
    let weight = (trans * alpha)?
        .flatten_all()?
        .index_select(&plan.slot_index, 0)?;
    let rgb = Tensor::zeros((r, 3), dt, dev)?.index_add(
        &plan.ray_index,
        &color.broadcast_mul(&weight.unsqueeze(1)?)?,
        0,
    )?;
    let t_end = padded.sum_keepdim(D::Minus1)?.neg()?.exp()?;
    rgb + white.broadcast_mul(&t_end)?
}
