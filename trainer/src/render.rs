//! docs/model.md §5: sample placement over the dilated occupancy grid (fixed, no gradient),
//! then differentiable kernel features, NeRF MLP and compositing against white.
//! Kept samples are packed (most rays keep far fewer than S_max); compositing
//! scatters them into a [rays, S_max] layout with `index_add` (correct gradients).

use std::collections::HashSet;

use candle_core::{DType, Device, Result, Tensor, D};
use hdvpd_runtime::neighbors::{RayKnn, DEFAULT_RAY_CANDIDATES};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::schema::{bias, renderer_mlp, weight, RENDERER_MLP_LAYERS};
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

/// Cells (⌊p / cell⌋) holding a particle, dilated by one cell in all 26 directions:
/// a dense byte per cell over the dilated bounding box (one lookup per candidate
/// sample, the hot loop of plan building), or a hash set where the box would exceed
/// [`Occupancy::MAX_DENSE_CELLS`] (particles spread over kilometres).
pub struct Occupancy {
    cell: f32,
    cells: Cells,
}

enum Cells {
    Dense {
        lo: [i64; 3],
        dims: [usize; 3],
        occupied: Vec<bool>,
    },
    Sparse(HashSet<[i64; 3]>),
}

impl Occupancy {
    /// 64 M cells (64 MB): a 2 cm grid over 8 × 8 × 20 m.
    pub const MAX_DENSE_CELLS: usize = 1 << 26;

    pub fn new(points: &[[f32; 3]], cell: f32) -> Self {
        Self::with_dense_limit(points, cell, Self::MAX_DENSE_CELLS)
    }

    fn with_dense_limit(points: &[[f32; 3]], cell: f32, max_dense: usize) -> Self {
        let idx: Vec<[i64; 3]> = points.iter().map(|p| Self::index(p, cell)).collect();
        let (mut lo, mut hi) = ([i64::MAX; 3], [i64::MIN; 3]);
        for c in &idx {
            for a in 0..3 {
                lo[a] = lo[a].min(c[a] - 1);
                hi[a] = hi[a].max(c[a] + 1);
            }
        }
        let dims = [0, 1, 2].map(|a| (hi[a].saturating_sub(lo[a]) + 1).max(0) as usize);
        let total = dims
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .filter(|&t| t <= max_dense && !idx.is_empty());
        let cells = match total {
            Some(total) => {
                let mut occupied = vec![false; total];
                for c in &idx {
                    let base = [0, 1, 2].map(|a| (c[a] - lo[a]) as usize);
                    for x in base[0] - 1..=base[0] + 1 {
                        for y in base[1] - 1..=base[1] + 1 {
                            let row = (x * dims[1] + y) * dims[2];
                            occupied[row + base[2] - 1..=row + base[2] + 1].fill(true);
                        }
                    }
                }
                Cells::Dense { lo, dims, occupied }
            }
            _ => {
                let mut set = HashSet::with_capacity(idx.len() * 4);
                for c in &idx {
                    for dx in -1..=1 {
                        for dy in -1..=1 {
                            for dz in -1..=1 {
                                set.insert([c[0] + dx, c[1] + dy, c[2] + dz]);
                            }
                        }
                    }
                }
                Cells::Sparse(set)
            }
        };
        Occupancy { cell, cells }
    }

    fn index(p: &[f32; 3], cell: f32) -> [i64; 3] {
        // f32 → i64 saturates: positions are bounded (±1e4 m) long before that matters.
        p.map(|v| (v / cell).floor() as i64)
    }

    /// Candidate indices `k0..k1` (of `count`, at depths `near + (k + u)·step`,
    /// 0 ≤ u < 1) outside of which no candidate of `ray` lies in an occupied cell:
    /// a slab test against the dense cells' box grown by one more cell, two
    /// candidates wider on each side (f32 rounding of depths and positions is far
    /// below both margins). The sparse grid, or a ray the test cannot bound
    /// (non-finite values), gets every candidate.
    pub fn candidate_span(&self, ray: &Ray, near: f32, step: f32, count: usize) -> (usize, usize) {
        let Cells::Dense { lo, dims, .. } = &self.cells else {
            return (0, count);
        };
        let (mut t0, mut t1) = (f32::NEG_INFINITY, f32::INFINITY);
        for a in 0..3 {
            let lo_w = (lo[a] - 1) as f32 * self.cell;
            let hi_w = (lo[a] + dims[a] as i64 + 1) as f32 * self.cell;
            let (o, d) = (ray.origin[a], ray.dir[a]);
            if d == 0.0 {
                if !(lo_w <= o && o <= hi_w) {
                    // Parallel to the slab and outside it (or NaN): none inside,
                    // unless NaN, which the full range handles as before.
                    return if o.is_nan() { (0, count) } else { (0, 0) };
                }
                continue;
            }
            let (ta, tb) = ((lo_w - o) / d, (hi_w - o) / d);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
        if !(t0.is_finite() || t0 == f32::NEG_INFINITY) || t1.is_nan() {
            return (0, count);
        }
        if t0 > t1 {
            return (0, 0);
        }
        let k0 = ((t0 - near) / step).floor() - 2.0;
        let k1 = ((t1 - near) / step).ceil() + 2.0;
        let clamp = |k: f32| k.clamp(0.0, count as f32) as usize;
        (clamp(k0), clamp(k1 + 1.0))
    }

    pub fn contains(&self, p: &[f32; 3]) -> bool {
        let c = Self::index(p, self.cell);
        match &self.cells {
            Cells::Dense { lo, dims, occupied } => {
                let mut at = 0usize;
                for a in 0..3 {
                    let i = c[a] - lo[a];
                    if i < 0 || i as usize >= dims[a] {
                        return false;
                    }
                    at = at * dims[a] + i as usize;
                }
                occupied[at]
            }
            Cells::Sparse(set) => set.contains(&c),
        }
    }
}

/// Number of candidate samples per ray, the runtime's rule
/// (`render::SampleParams::candidates`): k with near + (k+1)·δ ≤ far, in f64 with
/// 1e-6 slack (380 for the defaults).
pub fn candidate_count(c: &ModelConfig) -> usize {
    let r = &c.renderer;
    ((r.far as f64 - r.near as f64) / r.step as f64 + 1e-6).floor() as usize
}

/// Kept sample depths t of one ray, front to back (docs/model.md §5.2): candidates
/// `near + (k + u_k)·δ`, u_k = ½ without `jitter`, U(0,1) from it otherwise; the first
/// S_max whose point lies in an occupied cell.
pub fn place_samples(
    c: &ModelConfig,
    occ: &Occupancy,
    ray: &Ray,
    jitter: Option<&mut SplitMix64>,
) -> Vec<f32> {
    let mut kept = Vec::with_capacity(c.renderer.max_samples);
    place_samples_into(c, occ, ray, jitter, &mut kept);
    kept
}

/// [`place_samples`] into `kept` (cleared first): one buffer serves every ray of a
/// plan.
pub fn place_samples_into(
    c: &ModelConfig,
    occ: &Occupancy,
    ray: &Ray,
    mut jitter: Option<&mut SplitMix64>,
    kept: &mut Vec<f32>,
) {
    let r = &c.renderer;
    let count = candidate_count(c);
    // Candidates outside the span are never kept; their jitter draws are skipped
    // so that the stream moves on exactly as one draw per candidate.
    let (k0, k1) = occ.candidate_span(ray, r.near, r.step, count);
    if let Some(rng) = jitter.as_deref_mut() {
        rng.skip(k0 as u64);
    }
    kept.clear();
    for k in k0..k1 {
        let u = match jitter.as_deref_mut() {
            Some(rng) => rng.next_f64() as f32,
            None => 0.5,
        };
        let t = r.near + (k as f32 + u) * r.step;
        let p = [0, 1, 2].map(|a| ray.origin[a] + t * ray.dir[a]);
        if occ.contains(&p) {
            kept.push(t);
            if kept.len() == r.max_samples {
                return;
            }
        }
    }
    if let Some(rng) = jitter {
        rng.skip((count - k1) as u64);
    }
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
        // Sized for every slot kept: no regrowth while the rays are walked.
        let most = rays.len() * r.max_samples;
        let (mut pos, mut dir, mut len) = (
            Vec::with_capacity(3 * most),
            Vec::with_capacity(3 * most),
            Vec::with_capacity(most),
        );
        let (mut nbr, mut slot, mut ray_i, mut ts) = (
            Vec::with_capacity(k * most),
            Vec::with_capacity(most),
            Vec::with_capacity(most),
            Vec::with_capacity(most),
        );
        let mut kept = Vec::with_capacity(r.max_samples);
        let mut d2 = vec![0f32; k];
        let mut idx = vec![0u32; k];
        // The samples of a ray front to back: the renderer's ray-coherent exact k-NN
        // (the same neighbours as `grid.knn`, from a cached candidate box).
        let mut ray_knn = RayKnn::with_capacity(DEFAULT_RAY_CANDIDATES);
        for (i, ray) in rays.iter().enumerate() {
            let dn = ray.dir.iter().map(|v| v * v).sum::<f32>().sqrt();
            // A rebuilt candidate box also covers the next 4 candidate steps.
            let ahead = ray.dir.map(|v| v * 4.0 * r.step);
            place_samples_into(c, &occ, ray, jitter.as_deref_mut(), &mut kept);
            for (s, &t) in kept.iter().enumerate() {
                let q = [0, 1, 2].map(|a| ray.origin[a] + t * ray.dir[a]);
                ray_knn.knn(&grid, q, ahead, k, &mut idx, &mut d2);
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
        let u = |v: Vec<u32>| {
            let n = v.len();
            Tensor::from_vec(v, n, dev).expect("u32 tensor")
        };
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
        let positions = crate::dynamics::points_of(&plan.sample_pos)?;
        let op = KernelFeatures {
            kernels: c.renderer.kernels.clone(),
            neighbors: plan.neighbors.to_vec1()?,
            positions,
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
    let o = if plan.native {
        nerf_mlp_native(p, &input)?
    } else {
        let h = linear(p, &renderer_mlp(0), &input)?.relu()?;
        let h = linear(p, &renderer_mlp(1), &h)?.relu()?;
        linear(p, &renderer_mlp(2), &h)?
    };
    let occupancy = (total.neg()?.exp()?.neg()? + 1.0)?;
    let sigma = (softplus(&o.narrow(1, 0, 1)?)? * occupancy)?
        .affine(p.config().renderer.sigma_scale as f64, 0.0)?;
    Ok((sigma, sigmoid(&o.narrow(1, 1, 3)?)?))
}

/// The NeRF MLP (`renderer.mlp.{0,1,2}`, ReLU between) as one fused op
/// (`native::relu_mlp`): the same function as the three candle layers.
fn nerf_mlp_native(p: &Params, input: &Tensor) -> Result<Tensor> {
    let mut parts = Vec::with_capacity(6);
    let mut widths = vec![input.dim(1)?];
    for l in 0..RENDERER_MLP_LAYERS {
        let w = p.get(&weight(&renderer_mlp(l)))?;
        widths.push(w.dim(0)?);
        parts.push(w.flatten_all()?);
        parts.push(p.get(&bias(&renderer_mlp(l)))?.flatten_all()?);
    }
    let op = crate::native::relu_mlp::ReluMlp::new(widths);
    input.contiguous()?.apply_op2(&Tensor::cat(&parts, 0)?, op)
}

/// Rendered colours [rays, 3] (docs/model.md §5.5 compositing against white).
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

#[cfg(test)]
mod tests {
    use super::*;
    use hdvpd_runtime::config::{Preset, Variant};

    /// The dense grid and the hash set hold the same cells: every query of a random
    /// cloud (points near particles, far away, on cell borders) agrees.
    #[test]
    fn dense_and_sparse_occupancy_agree() {
        let mut r = SplitMix64::new(3);
        let mut pts: Vec<[f32; 3]> = (0..300)
            .map(|_| [0, 1, 2].map(|_| (r.next_f64() * 0.6 - 0.2) as f32))
            .collect();
        pts.push([0.04, -0.02, 0.0]); // exactly on cell borders
        let dense = Occupancy::new(&pts, 0.02);
        let sparse = Occupancy::with_dense_limit(&pts, 0.02, 0);
        assert!(matches!(dense.cells, Cells::Dense { .. }));
        assert!(matches!(sparse.cells, Cells::Sparse(_)));
        let mut inside = 0;
        for i in 0..20000 {
            let q = if i % 2 == 0 {
                let p = pts[i % pts.len()];
                p.map(|v| v + (r.next_f64() * 0.1 - 0.05) as f32)
            } else {
                [0, 1, 2].map(|_| (r.next_f64() * 2.0 - 1.0) as f32)
            };
            assert_eq!(dense.contains(&q), sparse.contains(&q), "{q:?}");
            inside += dense.contains(&q) as usize;
        }
        assert!(inside > 1000, "the test probes occupied cells ({inside})");
        assert!(!Occupancy::new(&[], 0.02).contains(&[0.0; 3]));
    }

    /// Every candidate, one draw each (the rule of docs/model.md §5.2 as written).
    fn place_every_candidate(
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

    #[test]
    fn skip_moves_the_stream_as_draws_do() {
        let (mut a, mut b) = (SplitMix64::new(9), SplitMix64::new(9));
        for _ in 0..1000 {
            a.next_u64();
        }
        b.skip(1000);
        assert_eq!(a.next_u64(), b.next_u64());
    }

    /// Placement clipped to the occupied box keeps the same depths and leaves the
    /// jitter stream where one draw per candidate leaves it: rays through the cloud,
    /// beside it, parallel to the axes, from inside it, and with NaN directions.
    #[test]
    fn clipped_placement_matches_every_candidate() {
        let c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
        let mut r = SplitMix64::new(5);
        let pts: Vec<[f32; 3]> = (0..400)
            .map(|_| {
                [
                    (r.next_f64() * 0.5 - 0.25) as f32,
                    (r.next_f64() * 0.5 - 0.25) as f32,
                    (r.next_f64() * 0.1) as f32,
                ]
            })
            .collect();
        let occ = Occupancy::new(&pts, c.renderer.cell);
        let mut rays = Vec::new();
        for i in 0..400 {
            let origin = [0, 1, 2].map(|_| (r.next_f64() * 2.0 - 1.0) as f32);
            let origin = if i % 5 == 0 { [0.0, 0.0, 0.05] } else { origin };
            let target = [0, 1, 2].map(|_| (r.next_f64() * 0.6 - 0.3) as f32);
            let mut dir = [0, 1, 2].map(|a| target[a] - origin[a]);
            if i % 7 == 0 {
                dir[i % 3] = 0.0;
                dir[(i + 1) % 3] = 0.0;
            }
            rays.push(Ray { origin, dir });
        }
        rays.push(Ray {
            origin: [0.0, 0.0, 1.0],
            dir: [f32::NAN, 0.0, -1.0],
        });
        let mut kept = 0;
        let mut a = Vec::new();
        for jitter in [false, true] {
            let (mut ra, mut rb) = (SplitMix64::new(77), SplitMix64::new(77));
            for ray in &rays {
                place_samples_into(&c, &occ, ray, jitter.then_some(&mut ra), &mut a);
                let b = place_every_candidate(&c, &occ, ray, jitter.then_some(&mut rb));
                assert_eq!(a, b, "{ray:?}");
                kept += a.len();
            }
            assert_eq!(ra.next_u64(), rb.next_u64());
        }
        assert!(
            kept > 1000,
            "the rays cross occupied cells ({kept} samples)"
        );
    }
}
