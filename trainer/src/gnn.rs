//! The `gnn` baseline of docs/model.md §4.8 (encode → particle→abstract mean →
//! abstract↔abstract message passing → abstract→particle → shared head), over a
//! fixed graph like the Interlacer's.

use candle_core::{Device, Result, Tensor};
use hdvpd_runtime::rng::sample_without_replacement;
use hdvpd_runtime::schema::{self, gnn_process_prefix};
use hdvpd_runtime::InputError;

use hdvpd_runtime::dynamics::seeds::{anchor_seed, AnchorSet};

use crate::dynamics_io::{head, kinematic_input, SceneState};
use crate::knn::grid;
use crate::nn::{mlp_gelu, safe_norm};
use crate::params::Params;

/// Abstract nodes, memberships and the abstract kNN graph of one step.
pub struct GnnPlan {
    /// Abstract node indices into the merged set [A], sorted ascending.
    pub nodes: Tensor,
    /// Slot (0..A) of every merged point's nearest abstract node [M].
    pub nearest: Tensor,
    /// 1 / (members of each abstract node), 0 for none [A, 1].
    pub inv_members: Vec<f32>,
    /// k nearest abstract nodes of each abstract node (self included) [A·k].
    pub neighbors: Tensor,
    pub a: usize,
    pub k: usize,
}

impl GnnPlan {
    /// Abstract nodes: ⌈M / abstract_divisor⌉ of the merged points, drawn with the
    /// `anchors_trunk` stream of the step seed (as the runtime does).
    pub fn build(
        p: &Params,
        merged: &[[f32; 3]],
        seed: u64,
    ) -> std::result::Result<Self, InputError> {
        let g = &p.config().dynamics.gnn;
        let m = merged.len();
        let a = m.div_ceil(g.abstract_divisor);
        let mut scratch = vec![0u32; m];
        let mut nodes = vec![0u32; a];
        sample_without_replacement(
            anchor_seed(seed, AnchorSet::Trunk),
            m,
            &mut scratch,
            &mut nodes,
        );
        nodes.sort_unstable();
        let apos: Vec<[f32; 3]> = nodes.iter().map(|&i| merged[i as usize]).collect();
        let agrid = grid(&apos)?;
        let nearest: Vec<u32> = merged
            .iter()
            .map(|&q| agrid.nearest(q).map_or(0, |(i, _)| i))
            .collect();
        let mut members = vec![0usize; a];
        nearest.iter().for_each(|&s| members[s as usize] += 1);
        let k = g.abstract_neighbors.min(a);
        let mut nbr = vec![0u32; a * k];
        let mut d2 = vec![0f32; k];
        for (i, q) in apos.iter().enumerate() {
            agrid.knn(*q, k, &mut nbr[i * k..(i + 1) * k], &mut d2);
        }
        let t =
            |v: Vec<u32>| Tensor::from_vec(v.clone(), v.len(), &Device::Cpu).expect("u32 tensor");
        Ok(GnnPlan {
            nodes: t(nodes),
            nearest: t(nearest),
            inv_members: members
                .iter()
                .map(|&c| if c == 0 { 0.0 } else { 1.0 / c as f32 })
                .collect(),
            neighbors: t(nbr),
            a,
            k,
        })
    }
}

/// One `gnn` dynamics step.
pub fn gnn_step(
    p: &Params,
    s0: &SceneState,
    s1: &SceneState,
    kin: &[[f32; 3]],
    plan: &GnnPlan,
) -> Result<SceneState> {
    let c = p.config();
    let (n, l) = (s1.x.dim(0)?, c.dynamics.gnn.latent);
    let dt = p.dtype();
    let mut tokens = Vec::new();
    for (t, s) in [s0, s1].into_iter().enumerate() {
        tokens.push(mlp_gelu(
            p,
            &schema::gnn_encode_step(t),
            &Tensor::cat(&[&s.f, &s.x], 1)?,
        )?);
    }
    let kin_in = kinematic_input(kin, dt)?;
    tokens.push(mlp_gelu(p, schema::GNN_ENCODE_KINEMATIC, &kin_in)?);
    let h = Tensor::cat(&tokens, 0)?; // [M, L]
    let kin_x = kin_in.narrow(1, kin_in.dim(1)? - 3, 3)?;
    let x = Tensor::cat(&[&s0.x, &s1.x, &kin_x], 0)?;
    let (a, k) = (plan.a, plan.k);
    let xa = x.index_select(&plan.nodes, 0)?; // [A,3]
                                              // particle → abstract: mean of messages over members
    let rel = (&x - xa.index_select(&plan.nearest, 0)?)?;
    let msg = mlp_gelu(p, schema::GNN_TO_ABSTRACT, &Tensor::cat(&[&h, &rel], 1)?)?;
    let inv = Tensor::from_slice(&plan.inv_members, (a, 1), &Device::Cpu)?.to_dtype(dt)?;
    let mut z = Tensor::zeros((a, l), dt, &Device::Cpu)?
        .index_add(&plan.nearest, &msg, 0)?
        .broadcast_mul(&inv)?;
    // abstract ↔ abstract
    let xi = xa.unsqueeze(1)?.broadcast_as((a, k, 3))?;
    let xj = xa.index_select(&plan.neighbors, 0)?.reshape((a, k, 3))?;
    let diff = (&xi - &xj)?;
    let geo = Tensor::cat(&[&diff, &safe_norm(&diff)?], 2)?;
    for s in 0..c.dynamics.gnn.message_steps {
        let pre = gnn_process_prefix(s);
        let zi = z.unsqueeze(1)?.broadcast_as((a, k, l))?;
        let zj = z.index_select(&plan.neighbors, 0)?.reshape((a, k, l))?;
        let e = mlp_gelu(
            p,
            &schema::layer(&pre, schema::part::GNN_EDGE),
            &Tensor::cat(&[&zi.contiguous()?, &zj, &geo], 2)?,
        )?;
        let upd = mlp_gelu(
            p,
            &schema::layer(&pre, schema::part::GNN_NODE),
            &Tensor::cat(&[&z, &e.mean(1)?], 1)?,
        )?;
        z = (z + upd)?;
    }
    // abstract → particle, T−1 tokens only (the head reads nothing else)
    let last = h.narrow(0, n, n)?;
    let near_last = plan.nearest.narrow(0, n, n)?;
    let back = Tensor::cat(
        &[
            &last,
            &z.index_select(&near_last, 0)?,
            &rel.narrow(0, n, n)?,
        ],
        1,
    )?;
    let hl = (&last + mlp_gelu(p, schema::GNN_FROM_ABSTRACT, &back)?)?;
    head(p, &hl, s1)
}
