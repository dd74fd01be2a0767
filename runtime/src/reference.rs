//! Naive f64 reference of the dynamics step, written straight from docs/model.md §3–4 with
//! no algebraic rewrites: the test oracle for every optimized kernel and for the
//! trainer. Slow (quadratic kNN); use on small inputs.

use crate::config::{
    Variant, EDGE_GEOMETRY, KINEMATIC_INPUT, KINEMATIC_PARTICLES, SKELETON_POINTS, SKELETON_STEPS,
};
use crate::dynamics::Skeleton;
use crate::schema::{
    bias, gnn_encode_step, gnn_process_prefix, layer, mlp_layer, part, step_prefix,
    trunk_block_prefix, weight, GNN_ENCODE_KINEMATIC, GNN_FROM_ABSTRACT, GNN_TO_ABSTRACT,
    HEAD_LINEAR, HEAD_LN, KINEMATIC_BLOCK, KINEMATIC_EMBED, TRUNK_NA,
};
use crate::weights::Weights;

/// A row-major f64 matrix.
#[derive(Clone, Debug)]
pub struct Mat {
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// The values, row-major: `rows·cols` of them.
    pub data: Vec<f64>,
}

impl Mat {
    /// A `rows × cols` matrix of zeros.
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Mat {
            rows,
            cols,
            data: vec![0.0; rows * cols],
        }
    }
    /// Row `r` (panics when out of range).
    pub fn row(&self, r: usize) -> &[f64] {
        &self.data[r * self.cols..(r + 1) * self.cols]
    }
    /// Row `r`, writable (panics when out of range).
    pub fn row_mut(&mut self, r: usize) -> &mut [f64] {
        &mut self.data[r * self.cols..(r + 1) * self.cols]
    }
}

/// GELU, tanh approximation: `½x(1 + tanh(√(2/π)(x + 0.044715x³)))`.
pub fn gelu(x: f64) -> f64 {
    0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
}

/// `y = x Wᵀ + b` with the file's `weight [out, in]`.
pub fn linear(w: &Weights, prefix: &str, x: &Mat) -> Mat {
    let wt = w.get(&weight(prefix));
    let b = w.get(&bias(prefix));
    let out = b.len();
    assert_eq!(wt.len(), out * x.cols, "{prefix}");
    let mut y = Mat::zeros(x.rows, out);
    for r in 0..x.rows {
        for o in 0..out {
            let mut s = b[o] as f64;
            for i in 0..x.cols {
                s += x.data[r * x.cols + i] * wt[o * x.cols + i] as f64;
            }
            y.data[r * out + o] = s;
        }
    }
    y
}

/// LayerNorm of every row of `x` (ε 1e-5) with the file's `prefix.weight` (γ) and `prefix.bias`
/// (β).
pub fn layer_norm(w: &Weights, prefix: &str, x: &Mat) -> Mat {
    let g = w.get(&weight(prefix));
    let b = w.get(&bias(prefix));
    let mut y = x.clone();
    for r in 0..x.rows {
        let row = x.row(r);
        let mean = row.iter().sum::<f64>() / x.cols as f64;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / x.cols as f64;
        let inv = 1.0 / (var + 1e-5).sqrt();
        for (c, v) in y.row_mut(r).iter_mut().enumerate() {
            *v = (row[c] - mean) * inv * g[c] as f64 + b[c] as f64;
        }
    }
    y
}

/// Two-layer MLP with GELU.
pub fn mlp(w: &Weights, prefix: &str, x: &Mat) -> Mat {
    let mut h = linear(w, &mlp_layer(prefix, 0), x);
    h.data.iter_mut().for_each(|v| *v = gelu(*v));
    linear(w, &mlp_layer(prefix, 1), &h)
}

fn add(a: &mut Mat, b: &Mat) {
    a.data.iter_mut().zip(&b.data).for_each(|(x, y)| *x += y);
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The ranking key of every neighbour search (docs/model.md §4.4): the f32 squared
/// distance `(dx·dx + dy·dy) + dz·dz` of the f32 coordinates, without FMA. Every
/// position the reference ranks is an f32 value held in f64, so the casts are exact.
/// Ranking by the f64 distance instead flips near-ties (relative gaps of 1e-8–1e-10)
/// on real encoded states, where one surface is seen at two timesteps.
fn rank_key(p: [f64; 3], q: [f64; 3]) -> f32 {
    let d = |a: usize| p[a] as f32 - q[a] as f32;
    let (dx, dy, dz) = (d(0), d(1), d(2));
    (dx * dx + dy * dy) + dz * dz
}

/// Indices of the k nearest points to `q`, by (the f32 squared distance `(dx·dx + dy·dy) + dz·dz`, index), as the runtime
/// and the trainer rank them.
pub fn knn(x: &[[f64; 3]], q: [f64; 3], k: usize) -> Vec<usize> {
    let mut all: Vec<(f32, usize)> = x
        .iter()
        .enumerate()
        .map(|(i, p)| (rank_key(*p, q), i))
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    all.into_iter().take(k).map(|(_, i)| i).collect()
}

/// Pre-LN attention block; `softmax` selects quadratic attention, else Performer.
pub fn attention_block(w: &Weights, prefix: &str, h: &Mat, softmax: bool) -> Mat {
    let u = layer_norm(w, &layer(prefix, part::LN_ATTN), h);
    let q = linear(w, &layer(prefix, part::ATTN_Q), &u);
    let k = linear(w, &layer(prefix, part::ATTN_K), &u);
    let v = linear(w, &layer(prefix, part::ATTN_V), &u);
    let (n, kd, vd) = (h.rows, q.cols, v.cols);
    let mut a = Mat::zeros(n, vd);
    if softmax {
        for i in 0..n {
            let logits: Vec<f64> = (0..n)
                .map(|j| {
                    (0..kd).map(|c| q.row(i)[c] * k.row(j)[c]).sum::<f64>() / (kd as f64).sqrt()
                })
                .collect();
            let max = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = logits.iter().map(|l| (l - max).exp()).collect();
            let s: f64 = e.iter().sum();
            for j in 0..n {
                for c in 0..vd {
                    a.row_mut(i)[c] += e[j] / s * v.row(j)[c];
                }
            }
        }
    } else {
        let phi = |z: f64| z.max(0.0) + 1e-3;
        let mut kv = vec![0.0; kd * vd];
        let mut ksum = vec![0.0; kd];
        for j in 0..n {
            for c in 0..kd {
                let pk = phi(k.row(j)[c]);
                ksum[c] += pk;
                for e in 0..vd {
                    kv[c * vd + e] += pk * v.row(j)[e];
                }
            }
        }
        for i in 0..n {
            let pq: Vec<f64> = q.row(i).iter().map(|z| phi(*z)).collect();
            let den: f64 = (0..kd).map(|c| pq[c] * ksum[c]).sum();
            for e in 0..vd {
                a.row_mut(i)[e] = (0..kd).map(|c| pq[c] * kv[c * vd + e]).sum::<f64>() / den;
            }
        }
    }
    let mut out = h.clone();
    add(&mut out, &linear(w, &layer(prefix, part::ATTN_O), &a));
    let u2 = layer_norm(w, &layer(prefix, part::LN_FFN), &out);
    add(&mut out, &mlp(w, &layer(prefix, part::FFN), &u2));
    out
}

/// Neighbor-Attender exactly as docs/model.md §4.3 lists it; `anchors` sorted ascending.
/// `kinematic` = (the kinematic points' index range, k): each anchor's row continues
/// with its k nearest of them that are not among its s nearest (step 2, "kinematic
/// neighbours"); `(0..0, 0)` is the paper's layer.
pub fn neighbor_attender(
    w: &Weights,
    prefix: &str,
    x: &[[f64; 3]],
    h: &Mat,
    anchors: &[usize],
    s: usize,
    kinematic: (std::ops::Range<usize>, usize),
) -> Mat {
    let din = h.cols;
    let mut fprime = Mat::zeros(anchors.len(), EDGE_GEOMETRY + din);
    for (ai, &i) in anchors.iter().enumerate() {
        let mut nb = knn(x, x[i], s);
        let (range, k) = kinematic.clone();
        let mut extra: Vec<(f32, usize)> = range
            .filter(|j| !nb.contains(j))
            .map(|j| (rank_key(x[j], x[i]), j))
            .collect();
        extra.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        nb.extend(extra.into_iter().take(k).map(|(_, j)| j));
        let mut edges = Mat::zeros(nb.len(), EDGE_GEOMETRY + din);
        for (e, &j) in nb.iter().enumerate() {
            let (xi, xj) = (x[i], x[j]);
            let row = edges.row_mut(e);
            row[..3].copy_from_slice(&xi);
            row[3..6].copy_from_slice(&xj);
            for a in 0..3 {
                row[6 + a] = xi[a] - xj[a];
            }
            row[9] = dist(xi, xj);
            row[10..].copy_from_slice(h.row(j));
        }
        let l = mlp(w, &layer(prefix, part::EDGE_MLP), &edges);
        let max = l.data.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let ex: Vec<f64> = l.data.iter().map(|v| (v - max).exp()).collect();
        let sum: f64 = ex.iter().sum();
        for e in 0..nb.len() {
            for c in 0..edges.cols {
                fprime.row_mut(ai)[c] += ex[e] / sum * edges.row(e)[c];
            }
        }
    }
    let ax: Vec<[f64; 3]> = anchors.iter().map(|&a| x[a]).collect();
    let mut u = Mat::zeros(x.len(), 2 * din + EDGE_GEOMETRY + 3);
    for p in 0..x.len() {
        let a = knn(&ax, x[p], 1)[0];
        let row = u.row_mut(p);
        row[..din].copy_from_slice(h.row(p));
        row[din..2 * din + EDGE_GEOMETRY].copy_from_slice(fprime.row(a));
        for c in 0..3 {
            row[2 * din + EDGE_GEOMETRY + c] = x[p][c] - ax[a][c];
        }
    }
    let mut out = mlp(w, &layer(prefix, part::UPDATE_MLP), &u);
    if out.cols == din {
        add(&mut out, h);
    }
    out
}

/// Inputs of one reference step (f32 as the runtime receives them).
pub struct RefInput<'a> {
    /// Positions of state T−2 (metres), `[N]`.
    pub x_prev: &'a [[f32; 3]],
    /// Features of state T−2, row-major `[N, F]`.
    pub f_prev: &'a [f32],
    /// Positions of state T−1 (metres), `[N]`.
    pub x_last: &'a [[f32; 3]],
    /// Features of state T−1, row-major `[N, F]`.
    pub f_last: &'a [f32],
    /// The robot's skeletons at T−2, T−1 and T.
    pub skeletons: &'a [Skeleton; SKELETON_STEPS],
    /// Sorted anchor indices for the T−2 set, the T−1 set and the trunk set.
    pub anchors: [&'a [u32]; 3],
}

/// One dynamics step (interlacer or performer-pct) in f64: returns (x_T, f_T).
pub fn dynamics_step(w: &Weights, inp: &RefInput<'_>) -> (Vec<[f64; 3]>, Mat) {
    let c = w.config();
    let f = c.feature_dim;
    let n = inp.x_last.len();
    let s = c.dynamics.neighbors;
    let interlacer = c.dynamics.variant == Variant::Interlacer;
    if c.dynamics.variant == Variant::Gnn {
        return gnn_step(w, inp);
    }
    let to64 =
        |x: &[[f32; 3]]| -> Vec<[f64; 3]> { x.iter().map(|p| p.map(|v| v as f64)).collect() };
    let states = [
        (to64(inp.x_prev), inp.f_prev),
        (to64(inp.x_last), inp.f_last),
    ];
    let mut parts = Vec::new();
    let mut positions = Vec::new();
    for (t, (x, feats)) in states.iter().enumerate() {
        let mut tok = Mat::zeros(n, f + 3);
        for i in 0..n {
            for j in 0..f {
                tok.row_mut(i)[j] = feats[i * f + j] as f64;
            }
            tok.row_mut(i)[f..].copy_from_slice(&x[i]);
        }
        let p = step_prefix(t);
        let anchors: Vec<usize> = inp.anchors[t].iter().map(|&a| a as usize).collect();
        let h = if interlacer {
            neighbor_attender(w, &layer(&p, part::NA), x, &tok, &anchors, s, (0..0, 0))
        } else {
            linear(w, &layer(&p, part::EMBED), &tok)
        };
        parts.push(attention_block(w, &layer(&p, part::BLOCK), &h, false));
        positions.extend_from_slice(x);
    }
    let mut kin = Mat::zeros(KINEMATIC_PARTICLES, KINEMATIC_INPUT);
    for (st, skel) in inp.skeletons.iter().enumerate() {
        for (j, pt) in skel.iter().enumerate() {
            let i = st * SKELETON_POINTS + j;
            let row = kin.row_mut(i);
            row[j] = 1.0;
            row[SKELETON_POINTS + st] = 1.0;
            for a in 0..3 {
                row[SKELETON_POINTS + SKELETON_STEPS + a] = pt[a] as f64;
            }
            positions.push(pt.map(|v| v as f64));
        }
    }
    let kin_h = linear(w, KINEMATIC_EMBED, &kin);
    parts.push(attention_block(w, KINEMATIC_BLOCK, &kin_h, true));
    let d = parts[0].cols;
    let mut h = Mat::zeros(positions.len(), d);
    let mut r = 0;
    for part in &parts {
        h.data[r * d..(r + part.rows) * d].copy_from_slice(&part.data);
        r += part.rows;
    }
    if interlacer {
        let anchors: Vec<usize> = inp.anchors[2].iter().map(|&a| a as usize).collect();
        let kin = 2 * n..2 * n + KINEMATIC_PARTICLES;
        let k = c.dynamics.kinematic_neighbors;
        h = neighbor_attender(w, TRUNK_NA, &positions, &h, &anchors, s, (kin, k));
    }
    for i in 0..c.dynamics.trunk_blocks {
        h = attention_block(w, &trunk_block_prefix(i), &h, false);
    }
    let mut last = Mat::zeros(n, d);
    last.data.copy_from_slice(&h.data[n * d..2 * n * d]);
    let y = linear(w, HEAD_LINEAR, &layer_norm(w, HEAD_LN, &last));
    let bound = c.dynamics.max_displacement as f64;
    let x_last = &states[1].0;
    let x_next = (0..n)
        .map(|i| [0, 1, 2].map(|a| x_last[i][a] + bound * y.row(i)[a].tanh()))
        .collect();
    let mut f_next = Mat::zeros(n, f);
    for i in 0..n {
        for j in 0..f {
            f_next.row_mut(i)[j] = inp.f_last[i * f + j] as f64 + y.row(i)[3 + j];
        }
    }
    (x_next, f_next)
}

/// The `gnn` baseline (docs/model.md §4.8) in f64; `anchors[2]` are the abstract nodes.
fn gnn_step(w: &Weights, inp: &RefInput<'_>) -> (Vec<[f64; 3]>, Mat) {
    let c = w.config();
    let (f, n) = (c.feature_dim, inp.x_last.len());
    let g = &c.dynamics.gnn;
    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut rows: Vec<Vec<f64>> = Vec::new();
    for (t, (x, feats)) in [(inp.x_prev, inp.f_prev), (inp.x_last, inp.f_last)]
        .iter()
        .enumerate()
    {
        let mut tok = Mat::zeros(n, f + 3);
        for i in 0..n {
            for j in 0..f {
                tok.row_mut(i)[j] = feats[i * f + j] as f64;
            }
            for a in 0..3 {
                tok.row_mut(i)[f + a] = x[i][a] as f64;
            }
            positions.push(x[i].map(|v| v as f64));
        }
        let h = mlp(w, &gnn_encode_step(t), &tok);
        rows.extend((0..n).map(|i| h.row(i).to_vec()));
    }
    let mut kin = Mat::zeros(KINEMATIC_PARTICLES, KINEMATIC_INPUT);
    for (st, skel) in inp.skeletons.iter().enumerate() {
        for (j, pt) in skel.iter().enumerate() {
            let row = kin.row_mut(st * SKELETON_POINTS + j);
            row[j] = 1.0;
            row[SKELETON_POINTS + st] = 1.0;
            for a in 0..3 {
                row[SKELETON_POINTS + SKELETON_STEPS + a] = pt[a] as f64;
            }
            positions.push(pt.map(|v| v as f64));
        }
    }
    let hk = mlp(w, GNN_ENCODE_KINEMATIC, &kin);
    rows.extend((0..KINEMATIC_PARTICLES).map(|i| hk.row(i).to_vec()));
    let l = g.latent;
    let m = positions.len();
    let abs: Vec<usize> = inp.anchors[2].iter().map(|&a| a as usize).collect();
    let apos: Vec<[f64; 3]> = abs.iter().map(|&a| positions[a]).collect();
    let a_count = abs.len();
    let near: Vec<usize> = (0..m).map(|p| knn(&apos, positions[p], 1)[0]).collect();
    let mut z = Mat::zeros(a_count, l);
    for ai in 0..a_count {
        let members: Vec<usize> = (0..m).filter(|&p| near[p] == ai).collect();
        if members.is_empty() {
            continue;
        }
        let mut inp_m = Mat::zeros(members.len(), l + 3);
        for (r, &p) in members.iter().enumerate() {
            inp_m.row_mut(r)[..l].copy_from_slice(&rows[p]);
            for d in 0..3 {
                inp_m.row_mut(r)[l + d] = positions[p][d] - apos[ai][d];
            }
        }
        let msg = mlp(w, GNN_TO_ABSTRACT, &inp_m);
        for r in 0..members.len() {
            for d in 0..l {
                z.row_mut(ai)[d] += msg.row(r)[d] / members.len() as f64;
            }
        }
    }
    let k = g.abstract_neighbors.min(a_count);
    let nbrs: Vec<Vec<usize>> = (0..a_count).map(|i| knn(&apos, apos[i], k)).collect();
    for s in 0..g.message_steps {
        let p = gnn_process_prefix(s);
        let mut node_in = Mat::zeros(a_count, 2 * l);
        for i in 0..a_count {
            let mut e_in = Mat::zeros(k, 2 * l + 4);
            for (e, &j) in nbrs[i].iter().enumerate() {
                let row = e_in.row_mut(e);
                row[..l].copy_from_slice(z.row(i));
                row[l..2 * l].copy_from_slice(z.row(j));
                for d in 0..3 {
                    row[2 * l + d] = apos[i][d] - apos[j][d];
                }
                row[2 * l + 3] = dist(apos[i], apos[j]);
            }
            let e = mlp(w, &layer(&p, part::GNN_EDGE), &e_in);
            node_in.row_mut(i)[..l].copy_from_slice(z.row(i));
            for d in 0..l {
                node_in.row_mut(i)[l + d] = (0..k).map(|r| e.row(r)[d]).sum::<f64>() / k as f64;
            }
        }
        let upd = mlp(w, &layer(&p, part::GNN_NODE), &node_in);
        add(&mut z, &upd);
    }
    let mut last = Mat::zeros(n, l);
    let mut back = Mat::zeros(n, 2 * l + 3);
    for i in 0..n {
        let pidx = n + i;
        let ai = near[pidx];
        let row = back.row_mut(i);
        row[..l].copy_from_slice(&rows[pidx]);
        row[l..2 * l].copy_from_slice(z.row(ai));
        for d in 0..3 {
            row[2 * l + d] = positions[pidx][d] - apos[ai][d];
        }
        last.row_mut(i).copy_from_slice(&rows[pidx]);
    }
    add(&mut last, &mlp(w, GNN_FROM_ABSTRACT, &back));
    let y = linear(w, HEAD_LINEAR, &layer_norm(w, HEAD_LN, &last));
    let bound = c.dynamics.max_displacement as f64;
    let x_next = (0..n)
        .map(|i| [0, 1, 2].map(|a| inp.x_last[i][a] as f64 + bound * y.row(i)[a].tanh()))
        .collect();
    let mut f_next = Mat::zeros(n, f);
    for i in 0..n {
        for j in 0..f {
            f_next.row_mut(i)[j] = inp.f_last[i * f + j] as f64 + y.row(i)[3 + j];
        }
    }
    (x_next, f_next)
}
