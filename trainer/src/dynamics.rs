//! The dynamics step of docs/model.md §4 (Interlacer and the `performer-pct` variant):
//! graph building (anchors, kNN — no gradient) is separate from the differentiable
//! forward, so gradient checks can hold the graph fixed.

use candle_core::{DType, Device, Result, Tensor, D};
use hdvpd_runtime::config::{SKELETON_POINTS, SKELETON_STEPS};
use hdvpd_runtime::rng::sample_without_replacement;
use hdvpd_runtime::schema::{
    attention_block_tensors, layer, neighbor_attender_tensors, part, step_prefix,
    trunk_block_prefix, KINEMATIC_BLOCK, KINEMATIC_EMBED, TRUNK_NA,
};
use hdvpd_runtime::{InputError, Variant};

// The state type is part of this module's API (`dynamics_step` takes and returns it).
pub use crate::dynamics_io::SceneState;
use crate::dynamics_io::{head, kinematic_input, merged_points};
use hdvpd_runtime::dynamics::seeds::{anchor_seed, AnchorSet};

use crate::gnn::{gnn_step, GnnPlan};
use crate::knn::{grid, nearest_members};
use crate::native::neighbor_attender::NeighborAttender;
use crate::native::performer::PerformerBlock;
use crate::nn::{layer_norm, linear, mlp_gelu, safe_norm};
use crate::params::Params;

/// The fixed graph of one Neighbor-Attender call over P points.
pub struct NaPlan {
    /// Anchor point indices [r], sorted ascending (as the runtime does).
    pub anchors: Tensor,
    /// Neighbours of each anchor [r·s], row-major, sorted by (distance², index).
    pub neighbors: Tensor,
    /// For every point, the slot (0..r) of its nearest anchor [P].
    pub nearest_anchor: Tensor,
    pub r: usize,
    pub s: usize,
    /// The whole layer by the native fused op (`native::neighbor_attender`) instead of
    /// candle's graph.
    pub native: bool,
}

impl NaPlan {
    /// NA steps 1, 2, 5 (docs/model.md §4.3): r = ⌈P/divisor⌉ anchors drawn without replacement
    /// with `seed`, s-NN of every anchor among all points, nearest anchor of every point.
    pub fn build(
        points: &[[f32; 3]],
        divisor: usize,
        s: usize,
        seed: u64,
    ) -> std::result::Result<Self, InputError> {
        Self::build_with_kinematic(points, divisor, s, seed, 0..0, 0)
    }

    /// [`NaPlan::build`] with each anchor's `k` nearest points of `kinematic` (a range
    /// of point indices) that are not among its s nearest appended to its row, ranked
    /// by the rule of §4.4 (docs/model.md §4.3 step 2, "kinematic neighbours"): rows
    /// of s + k (fewer kinematic points than k: all of them that are not among the s).
    pub fn build_with_kinematic(
        points: &[[f32; 3]],
        divisor: usize,
        s: usize,
        seed: u64,
        kinematic: std::ops::Range<usize>,
        k: usize,
    ) -> std::result::Result<Self, InputError> {
        let p = points.len();
        let points_grid = grid(points)?;
        let r = p.div_ceil(divisor);
        let s = s.min(p);
        let k = k.min(kinematic.len());
        let mut scratch = vec![0u32; p];
        let mut anchors = vec![0u32; r];
        sample_without_replacement(seed, p, &mut scratch, &mut anchors);
        anchors.sort_unstable();
        let row = s + k;
        let mut nbr = vec![0u32; r * row];
        let mut d2 = vec![0f32; s];
        let mut ranked: Vec<(f32, u32)> = Vec::with_capacity(kinematic.len());
        for (i, &a) in anchors.iter().enumerate() {
            let q = points[a as usize];
            let (near, extra) = nbr[i * row..(i + 1) * row].split_at_mut(s);
            points_grid.knn(q, s, near, &mut d2);
            if k == 0 {
                continue;
            }
            ranked.clear();
            ranked.extend(
                kinematic
                    .clone()
                    .filter(|j| !near.contains(&(*j as u32)))
                    .map(|j| (rank_dist2(points[j], q), j as u32)),
            );
            ranked.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            for (slot, &(_, j)) in extra.iter_mut().zip(&ranked) {
                *slot = j;
            }
        }
        let nearest = nearest_members(&points_grid, points, &anchors)?;
        let dev = &Device::Cpu;
        let t = |v: Vec<u32>| Tensor::from_vec(v.clone(), v.len(), dev).expect("u32 tensor");
        Ok(NaPlan {
            anchors: t(anchors),
            neighbors: t(nbr),
            nearest_anchor: t(nearest),
            r,
            s: row,
            native: false,
        })
    }
}

/// The ranking distance² of docs/model.md §4.4: f32, `(dx·dx + dy·dy) + dz·dz`, no
/// fused multiply-add.
fn rank_dist2(x: [f32; 3], q: [f32; 3]) -> f32 {
    let (dx, dy, dz) = (x[0] - q[0], x[1] - q[1], x[2] - q[2]);
    (dx * dx + dy * dy) + dz * dz
}

/// The graphs of one dynamics step (Interlacer only; `performer-pct` has none).
pub struct StepPlan {
    pub step: Vec<NaPlan>,
    pub trunk: Option<NaPlan>,
    /// Only for the `gnn` variant.
    pub gnn: Option<GnnPlan>,
    /// Performer blocks by the native fused op (`native::performer`).
    pub native_blocks: bool,
}

impl StepPlan {
    /// Runs the NA edge stages of this step with the native fused op.
    pub fn set_native(&mut self, on: bool) {
        for na in self.step.iter_mut().chain(self.trunk.as_mut()) {
            na.native = on;
        }
    }
}

/// Positions of a tensor [P,3] as f32 triples (for graph building).
pub fn points_of(x: &Tensor) -> Result<Vec<[f32; 3]>> {
    // One flat copy (to_vec2 would allocate a row per point).
    let v = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    if v.len() % 3 != 0 {
        candle_core::bail!("positions must be [P, 3]");
    }
    Ok(v.chunks_exact(3).map(|r| [r[0], r[1], r[2]]).collect())
}

impl StepPlan {
    /// Builds the graphs from the two input states' positions and the 78 kinematic
    /// points (token order of the trunk: T−2 scene, T−1 scene, kinematic).
    pub fn build(
        p: &Params,
        x0: &[[f32; 3]],
        x1: &[[f32; 3]],
        kin: &[[f32; 3]],
        seed: u64,
    ) -> std::result::Result<Self, InputError> {
        let d = &p.config().dynamics;
        match d.variant {
            Variant::Interlacer => {}
            Variant::PerformerPct => {
                return Ok(StepPlan {
                    step: vec![],
                    trunk: None,
                    gnn: None,
                    native_blocks: false,
                })
            }
            Variant::Gnn => {
                return Ok(StepPlan {
                    step: vec![],
                    trunk: None,
                    gnn: Some(GnnPlan::build(p, &merged_points(x0, x1, kin), seed)?),
                    native_blocks: false,
                })
            }
        }
        let na = |pts: &[[f32; 3]], set: AnchorSet| {
            NaPlan::build(pts, d.anchor_divisor, d.neighbors, anchor_seed(seed, set))
        };
        let all = merged_points(x0, x1, kin);
        // The trunk numbering ends with the kinematic points (§4.5).
        let kinematic = all.len() - kin.len()..all.len();
        let trunk = NaPlan::build_with_kinematic(
            &all,
            d.anchor_divisor,
            d.neighbors,
            anchor_seed(seed, AnchorSet::Trunk),
            kinematic,
            d.kinematic_neighbors,
        )?;
        Ok(StepPlan {
            step: vec![na(x0, AnchorSet::Prev)?, na(x1, AnchorSet::Last)?],
            trunk: Some(trunk),
            gnn: None,
            native_blocks: false,
        })
    }
}

/// Neighbor-Attender `NA(x, h; Din → Dout)` of docs/model.md §4.3 over a fixed graph.
pub fn neighbor_attender(
    p: &Params,
    prefix: &str,
    x: &Tensor,
    h: &Tensor,
    plan: &NaPlan,
) -> Result<Tensor> {
    if plan.native {
        return neighbor_attender_native(p, prefix, x, h, plan);
    }
    let din = h.dim(1)?;
    let xi = x.index_select(&plan.anchors, 0)?; // [r,3]
    let agg = edge_aggregate(p, prefix, x, h, &xi, plan)?;
    let fa = agg.index_select(&plan.nearest_anchor, 0)?;
    let xa = xi.index_select(&plan.nearest_anchor, 0)?;
    let u = Tensor::cat(&[h, &fa, &(x - xa)?], 1)?;
    let out = mlp_gelu(p, &layer(prefix, part::UPDATE_MLP), &u)?;
    if out.dim(1)? == din {
        out + h
    } else {
        Ok(out)
    }
}

/// [`neighbor_attender`] by the native fused op, its eight tensors packed as
/// [`NeighborAttender`] reads them.
fn neighbor_attender_native(
    p: &Params,
    prefix: &str,
    x: &Tensor,
    h: &Tensor,
    plan: &NaPlan,
) -> Result<Tensor> {
    let names = neighbor_attender_tensors(prefix);
    let parts = names
        .iter()
        .map(|n| p.get(n)?.flatten_all())
        .collect::<Result<Vec<_>>>()?;
    // The packing order: edge_mlp.0, edge_mlp.1, update_mlp.0, update_mlp.1 (w, b each).
    let rows = |i: usize| p.get(&names[i])?.dim(0);
    let op = NeighborAttender::new(
        plan.anchors.to_vec1()?,
        plan.neighbors.to_vec1()?,
        plan.s,
        plan.nearest_anchor.to_vec1()?,
        rows(0)?,
        rows(4)?,
        rows(6)?,
    );
    x.contiguous()?
        .apply_op3(&h.contiguous()?, &Tensor::cat(&parts, 0)?, op)
}

/// The NA edge stage in candle's graph: `Σ_j softmax_j(edge_mlp(e_ij)) e_ij` per anchor.
fn edge_aggregate(
    p: &Params,
    prefix: &str,
    x: &Tensor,
    h: &Tensor,
    xi: &Tensor,
    plan: &NaPlan,
) -> Result<Tensor> {
    let (r, s) = (plan.r, plan.s);
    let din = h.dim(1)?;
    let xj = x.index_select(&plan.neighbors, 0)?.reshape((r, s, 3))?;
    let xi_b = xi.unsqueeze(1)?.broadcast_as((r, s, 3))?;
    let diff = (&xi_b - &xj)?;
    let dist = safe_norm(&diff)?;
    let hj = h.index_select(&plan.neighbors, 0)?.reshape((r, s, din))?;
    let e = Tensor::cat(&[&xi_b.contiguous()?, &xj, &diff, &dist, &hj], 2)?;
    let logits = mlp_gelu(p, &layer(prefix, part::EDGE_MLP), &e)?; // [r,s,1]
    let w = candle_nn::ops::softmax(&logits, 1)?;
    e.broadcast_mul(&w)?.sum(1) // [r, 10+Din]
}

/// Pre-LN attention block; `softmax` selects quadratic attention, otherwise the
/// Performer's linear attention with φ(z) = ReLU(z) + 1e-3.
pub fn attention_block(p: &Params, prefix: &str, h: &Tensor, softmax: bool) -> Result<Tensor> {
    let u = layer_norm(p, &layer(prefix, part::LN_ATTN), h)?;
    let q = linear(p, &layer(prefix, part::ATTN_Q), &u)?;
    let k = linear(p, &layer(prefix, part::ATTN_K), &u)?;
    let v = linear(p, &layer(prefix, part::ATTN_V), &u)?;
    let a = if softmax {
        let scale = 1.0 / (q.dim(1)? as f64).sqrt();
        let logits = (q.matmul(&k.t()?)? * scale)?;
        candle_nn::ops::softmax(&logits, D::Minus1)?.matmul(&v)?
    } else {
        let phq = (q.relu()? + 1e-3)?;
        let phk = (k.relu()? + 1e-3)?;
        let kv = phk.t()?.matmul(&v)?; // [kd, vd]
        let ksum = phk.sum_keepdim(0)?.t()?; // [kd, 1]
        phq.matmul(&kv)?.broadcast_div(&phq.matmul(&ksum)?)?
    };
    let h = (h + linear(p, &layer(prefix, part::ATTN_O), &a)?)?;
    let f = mlp_gelu(
        p,
        &layer(prefix, part::FFN),
        &layer_norm(p, &layer(prefix, part::LN_FFN), &h)?,
    )?;
    h + f
}

/// A Performer block (as [`attention_block`] with `softmax = false`) by the native fused
/// op, its 16 tensors packed in [`attention_block_tensors`] order.
pub fn performer_block_native(p: &Params, prefix: &str, h: &Tensor) -> Result<Tensor> {
    let names = attention_block_tensors(prefix);
    let parts = names
        .iter()
        .map(|n| p.get(n)?.flatten_all())
        .collect::<Result<Vec<_>>>()?;
    // Rows of attn.q, attn.v and ffn.0's weights (packing order: ln_attn, q, k, v, o,
    // ln_ffn, ffn.0, ffn.1; weight then bias).
    let rows = |i: usize| p.get(&names[i])?.dim(0);
    let op = PerformerBlock::new(h.dim(1)?, rows(2)?, rows(6)?, rows(12)?);
    h.contiguous()?.apply_op2(&Tensor::cat(&parts, 0)?, op)
}

/// A Performer block by the plan's engine.
fn performer(p: &Params, prefix: &str, h: &Tensor, plan: &StepPlan) -> Result<Tensor> {
    if plan.native_blocks {
        performer_block_native(p, prefix, h)
    } else {
        attention_block(p, prefix, h, false)
    }
}

/// One dynamics step: states at T−2 and T−1 and the kinematic points of T−2, T−1, T
/// → state at T (docs/model.md §4.2 steps 1–5).
pub fn dynamics_step(
    p: &Params,
    s0: &SceneState,
    s1: &SceneState,
    kin: &[[f32; 3]],
    plan: &StepPlan,
) -> Result<SceneState> {
    let c = p.config();
    if let Some(g) = &plan.gnn {
        return gnn_step(p, s0, s1, kin, g);
    }
    let n = s1.x.dim(0)?;
    let interlacer = c.dynamics.variant == Variant::Interlacer;
    let mut tokens = Vec::new();
    for (t, s) in [s0, s1].into_iter().enumerate() {
        let pre = step_prefix(t);
        let h0 = Tensor::cat(&[&s.f, &s.x], 1)?;
        let h = if interlacer {
            neighbor_attender(p, &layer(&pre, part::NA), &s.x, &h0, &plan.step[t])?
        } else {
            linear(p, &layer(&pre, part::EMBED), &h0)?
        };
        tokens.push(performer(p, &layer(&pre, part::BLOCK), &h, plan)?);
    }
    let kin_in = kinematic_input(kin, p.dtype())?;
    let hk = linear(p, KINEMATIC_EMBED, &kin_in)?;
    tokens.push(attention_block(p, KINEMATIC_BLOCK, &hk, true)?);
    let mut h = Tensor::cat(&tokens, 0)?;
    if interlacer {
        let kin_x = kin_input_positions(&kin_in)?;
        let x = Tensor::cat(&[&s0.x, &s1.x, &kin_x], 0)?;
        h = neighbor_attender(p, TRUNK_NA, &x, &h, plan.trunk.as_ref().unwrap())?;
    }
    for i in 0..c.dynamics.trunk_blocks {
        h = performer(p, &trunk_block_prefix(i), &h, plan)?;
    }
    head(p, &h.narrow(0, n, n)?, s1)
}

fn kin_input_positions(kin_in: &Tensor) -> Result<Tensor> {
    kin_in.narrow(1, SKELETON_POINTS + SKELETON_STEPS, 3)
}
