//! The `gnn` baseline: a VPD-style hierarchical GNN (docs/model.md §4.8).
//!
//! As in the Neighbor-Attender, the first layer of every MLP over a concatenation is
//! split by block, and means of MLP outputs use `mean(W·g + b) = W·mean(g) + b`, so
//! second layers run once per node instead of once per edge or member.

use faer::{Accum, MatRef};

use crate::config::{KINEMATIC_INPUT, KINEMATIC_PARTICLES};
use crate::error::InputError;
use crate::kernels::activation::{bias_activation, gelu};
use crate::kernels::linear::gemm;
use crate::kernels::{Activation, Linear, MatmulPrecision, TILE};
use crate::neighbors::KnnGrid;
use crate::parallel::{for_each_chunk, for_each_row_tile, for_each_row_tile2, ThreadPool};
use crate::schema::{self, gnn_process_prefix, part};
use crate::scratch::{PerThread, Scratch};
use crate::weights::Weights;

use super::network::linear;

/// Two-layer GELU MLP.
pub struct Mlp {
    pub l0: Linear,
    pub l1: Linear,
}

impl Mlp {
    fn load(w: &Weights, prefix: &str, input: usize, latent: usize) -> Self {
        Mlp {
            l0: linear(w, &schema::mlp_layer(prefix, 0), latent, input),
            l1: linear(w, &schema::mlp_layer(prefix, 1), latent, latent),
        }
    }

    /// `out = MLP(x)` on a tile; `hidden` scratch of `rows × L`.
    fn forward(&self, x: &[f32], hidden: &mut [f32], out: &mut [f32]) {
        self.l0.forward(x, hidden, Activation::Gelu);
        self.l1.forward(hidden, out, Activation::None);
    }

    fn set_precision(&mut self, p: MatmulPrecision) -> bool {
        self.l0.set_precision(p) && self.l1.set_precision(p)
    }

    /// Row block `rows` of the first layer's `[in, L]` matrix.
    fn block(&self, rows: std::ops::Range<usize>) -> MatRef<'_, f32> {
        self.l0.rows(rows)
    }
}

pub struct GnnNetwork {
    pub latent: usize,
    pub abstract_neighbors: usize,
    encode_step: [Mlp; 2],
    encode_kinematic: Mlp,
    to_abstract: Mlp,
    /// (edge MLP over z_i ⊕ z_j ⊕ (x_i−x_j) ⊕ ‖·‖, node MLP over z_i ⊕ m_i).
    process: Vec<(Mlp, Mlp)>,
    from_abstract: Mlp,
}

/// Buffers of the GNN for up to `m` particles and `a` abstract nodes.
pub struct GnnBuffers {
    /// Per-particle hidden messages to the abstract node, `[M, L]`.
    messages: Vec<f32>,
    nearest: Vec<u32>,
    /// Particles grouped by abstract node (counting sort; ascending within a node).
    members: Vec<u32>,
    member_start: Vec<u32>,
    grid: KnnGrid,
    positions: Vec<[f32; 3]>,
    neighbors: Vec<u32>,
    neighbor_d2: Vec<f32>,
    z: Vec<f32>,
    /// Per-node first-layer terms: z·W_i + b and z·W_j (edges), z·W_z (update).
    term_i: Vec<f32>,
    term_j: Vec<f32>,
}

impl GnnBuffers {
    pub fn new(m: usize, a: usize, latent: usize, k: usize) -> Self {
        GnnBuffers {
            messages: vec![0.0; m * latent],
            nearest: vec![0; m],
            members: vec![0; m],
            member_start: vec![0; a + 1],
            grid: KnnGrid::with_occupancy(a, 2.0),
            positions: vec![[0.0; 3]; a],
            neighbors: vec![0; a * k],
            neighbor_d2: vec![0.0; a * k],
            z: vec![0.0; a * latent],
            term_i: vec![0.0; a * latent],
            term_j: vec![0.0; a * latent],
        }
    }
}

impl GnnNetwork {
    pub fn load(w: &Weights) -> Self {
        let c = w.config();
        let l = c.dynamics.gnn.latent;
        let token = c.scene_token_dim();
        GnnNetwork {
            latent: l,
            abstract_neighbors: c.dynamics.gnn.abstract_neighbors,
            encode_step: [0, 1].map(|t| Mlp::load(w, &schema::gnn_encode_step(t), token, l)),
            encode_kinematic: Mlp::load(w, schema::GNN_ENCODE_KINEMATIC, KINEMATIC_INPUT, l),
            to_abstract: Mlp::load(w, schema::GNN_TO_ABSTRACT, l + 3, l),
            process: (0..c.dynamics.gnn.message_steps)
                .map(|s| {
                    let p = gnn_process_prefix(s);
                    (
                        Mlp::load(w, &schema::layer(&p, part::GNN_EDGE), 2 * l + 4, l),
                        Mlp::load(w, &schema::layer(&p, part::GNN_NODE), 2 * l, l),
                    )
                })
                .collect(),
            from_abstract: Mlp::load(w, schema::GNN_FROM_ABSTRACT, 2 * l + 3, l),
        }
    }

    /// The MLPs' matmuls in `p` (the split first layers of the edge, node and
    /// abstract→particle MLPs, applied by row block, stay f32); false where `p` is not
    /// available.
    pub fn set_precision(&mut self, p: MatmulPrecision) -> bool {
        let mut ok = self.encode_kinematic.set_precision(p) && self.to_abstract.set_precision(p);
        for m in &mut self.encode_step {
            ok &= m.set_precision(p);
        }
        for (e, n) in &mut self.process {
            ok &= e.set_precision(p) && n.set_precision(p);
        }
        ok && self.from_abstract.set_precision(p)
    }

    pub fn scratch_floats(&self) -> usize {
        2 * TILE * self.latent + self.latent
    }

    /// Encodes one input timestep's scene tokens `[n, F+3]` into `out` `[n, L]`.
    pub fn encode_step(
        &self,
        pool: &ThreadPool,
        t: usize,
        tokens: &[f32],
        out: &mut [f32],
        scratch: &PerThread<Scratch>,
    ) {
        let mlp = &self.encode_step[t];
        let (l, tin) = (self.latent, mlp.l0.input);
        let n = out.len() / l;
        for_each_row_tile(pool, n, TILE, (out, l), scratch, &|r, o, s| {
            let x = &tokens[r.start * tin..r.end * tin];
            mlp.forward(x, &mut s.a[..r.len() * l], o);
        });
    }

    pub fn encode_kinematic(&self, kin_in: &[f32], out: &mut [f32], s: &mut Scratch) {
        let l = self.latent;
        self.encode_kinematic
            .forward(kin_in, &mut s.a[..KINEMATIC_PARTICLES * l], out);
    }

    /// Runs particle→abstract, message passing and abstract→particle on the merged
    /// set; updates `h` rows in `update` (the T−1 particles). `abstract_nodes` are
    /// distinct particle indices, in the order of their ids.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        pool: &ThreadPool,
        x: &[[f32; 3]],
        h: &mut [f32],
        abstract_nodes: &[u32],
        update: std::ops::Range<usize>,
        bufs: &mut GnnBuffers,
        scratch: &PerThread<Scratch>,
    ) -> Result<(), InputError> {
        let l = self.latent;
        let m = x.len();
        let a = abstract_nodes.len();
        for (p, &i) in bufs.positions[..a].iter_mut().zip(abstract_nodes) {
            *p = x[i as usize];
        }
        bufs.grid.build(&bufs.positions[..a])?;

        // 1. Particle → abstract: hidden messages g_p = GELU(h_p·W_h + (x_p−x_a)·W_r + b).
        {
            let (grid, apos) = (&bufs.grid, &bufs.positions);
            let msg = (&mut bufs.messages[..m * l], l);
            let near = (&mut bufs.nearest[..m], 1);
            let hs: &[f32] = h;
            let wh = self.to_abstract.block(0..l);
            let wr = &self.to_abstract.l0.w[l * l..];
            for_each_row_tile2(pool, m, TILE, msg, near, &|r, g, nr| {
                gemm(&hs[r.start * l..r.end * l], l, wh, g, Accum::Replace);
                for ((row, xp), n) in g.chunks_exact_mut(l).zip(&x[r]).zip(nr.iter_mut()) {
                    let (ai, _) = grid.nearest(*xp).expect("abstract nodes are non-empty");
                    *n = ai;
                    let xa = apos[ai as usize];
                    add_xw(row, &[xp[0] - xa[0], xp[1] - xa[1], xp[2] - xa[2]], wr);
                }
                self.to_abstract.l0.bias_activation(g, Activation::Gelu);
            });
        }
        // Group particles by abstract node (counting sort, stable in particle index).
        let starts = &mut bufs.member_start[..=a];
        starts.fill(0);
        for &n in &bufs.nearest[..m] {
            starts[n as usize + 1] += 1;
        }
        for i in 0..a {
            starts[i + 1] += starts[i];
        }
        for (p, &n) in bufs.nearest[..m].iter().enumerate() {
            let slot = &mut starts[n as usize];
            bufs.members[*slot as usize] = p as u32;
            *slot += 1;
        }
        for i in (1..=a).rev() {
            starts[i] = starts[i - 1];
        }
        starts[0] = 0;
        // z_a = W2·mean(g) + b2 (0 for a node without members).
        {
            let (msg, members, starts) = (&bufs.messages, &bufs.members, &bufs.member_start);
            let zs = (&mut bufs.z[..a * l], l);
            let l1 = &self.to_abstract.l1;
            for_each_row_tile(pool, a, TILE, zs, scratch, &|r, z, s| {
                let mean = &mut s.a[..r.len() * l];
                mean.fill(0.0);
                for (i, row) in r.clone().zip(mean.chunks_exact_mut(l)) {
                    let (b, e) = (starts[i] as usize, starts[i + 1] as usize);
                    for &p in &members[b..e] {
                        let g = &msg[p as usize * l..(p as usize + 1) * l];
                        row.iter_mut().zip(g).for_each(|(r, v)| *r += v);
                    }
                    if e > b {
                        let inv = 1.0 / (e - b) as f32;
                        row.iter_mut().for_each(|r| *r *= inv);
                    }
                }
                l1.forward(mean, z, Activation::None);
                for (i, row) in r.zip(z.chunks_exact_mut(l)) {
                    if starts[i] == starts[i + 1] {
                        row.fill(0.0);
                    }
                }
            });
        }

        // 2. Abstract ↔ abstract message passing on a kNN graph.
        let k = self.abstract_neighbors.min(a);
        {
            let grid = &bufs.grid;
            let (apos, nb, d2) = (&bufs.positions, &mut bufs.neighbors, &mut bufs.neighbor_d2);
            let (nbs, ds) = ((&mut nb[..a * k], k), (&mut d2[..a * k], k));
            for_each_row_tile2(pool, a, TILE, nbs, ds, &|r, ni, di| {
                for (i, (nr, dr)) in r.zip(ni.chunks_exact_mut(k).zip(di.chunks_exact_mut(k))) {
                    grid.knn(apos[i], k, nr, dr);
                }
            });
        }
        for (edge, node) in &self.process {
            self.message_step(pool, edge, node, a, k, bufs, scratch);
        }

        // 3. Abstract → particle on the rows the head reads.
        {
            let wz = self.from_abstract.block(l..2 * l);
            let zs = &bufs.z;
            for_each_chunk(pool, &mut bufs.term_j[..a * l], TILE * l, &|t, o, _| {
                let a0 = t * TILE;
                gemm(&zs[a0 * l..a0 * l + o.len()], l, wz, o, Accum::Replace);
            });
        }
        let (term, near, apos) = (&bufs.term_j, &bufs.nearest, &bufs.positions);
        let wh = self.from_abstract.block(0..l);
        let wr = &self.from_abstract.l0.w[2 * l * l..];
        let rows = update.len();
        let hs = (&mut h[update.start * l..update.end * l], l);
        for_each_row_tile(pool, rows, TILE, hs, scratch, &|r, hr, s| {
            let hid = &mut s.a[..r.len() * l];
            gemm(hr, l, wh, hid, Accum::Replace);
            for (i, row) in r.zip(hid.chunks_exact_mut(l)) {
                let p = update.start + i;
                let ai = near[p] as usize;
                let xa = apos[ai];
                row.iter_mut()
                    .zip(&term[ai * l..(ai + 1) * l])
                    .for_each(|(o, v)| *o += v);
                let xp = x[p];
                add_xw(row, &[xp[0] - xa[0], xp[1] - xa[1], xp[2] - xa[2]], wr);
            }
            self.from_abstract.l0.bias_activation(hid, Activation::Gelu);
            self.from_abstract.l1.forward_add(hid, hr);
        });
        Ok(())
    }

    /// One message-passing step: `z_i += MLP_node(z_i ⊕ mean_j MLP_edge(...))`.
    #[allow(clippy::too_many_arguments)]
    fn message_step(
        &self,
        pool: &ThreadPool,
        edge: &Mlp,
        node: &Mlp,
        a: usize,
        k: usize,
        bufs: &mut GnnBuffers,
        scratch: &PerThread<Scratch>,
    ) {
        let l = self.latent;
        {
            let zs = &bufs.z;
            let (ti, tj) = (
                (&mut bufs.term_i[..a * l], l),
                (&mut bufs.term_j[..a * l], l),
            );
            for_each_row_tile2(pool, a, TILE, ti, tj, &|r, oi, oj| {
                let z = &zs[r.start * l..r.end * l];
                gemm(z, l, edge.block(0..l), oi, Accum::Replace);
                bias_activation(oi, &edge.l0.b, Activation::None);
                gemm(z, l, edge.block(l..2 * l), oj, Accum::Replace);
            });
        }
        let (ti, tj, apos, nb, d2) = (
            &bufs.term_i,
            &bufs.term_j,
            &bufs.positions,
            &bufs.neighbors,
            &bufs.neighbor_d2,
        );
        let wd = &edge.l0.w[2 * l * l..(2 * l + 3) * l];
        let wn = &edge.l0.w[(2 * l + 3) * l..(2 * l + 4) * l];
        let zs = (&mut bufs.z[..a * l], l);
        // Other tiles read only term_i / term_j (and the positions): each tile's z
        // rows are its own.
        for_each_row_tile(pool, a, TILE, zs, scratch, &|r, z, s| {
            let rows = r.len();
            let (mean, rest) = s.a.split_at_mut(rows * l);
            let hid = &mut rest[..l];
            mean.fill(0.0);
            for (i, mrow) in r.zip(mean.chunks_exact_mut(l)) {
                let xi = apos[i];
                for e in 0..k {
                    let j = nb[i * k + e] as usize;
                    let xj = apos[j];
                    let diff = [xi[0] - xj[0], xi[1] - xj[1], xi[2] - xj[2]];
                    let norm = d2[i * k + e].sqrt();
                    let (a_i, b_j) = (&ti[i * l..(i + 1) * l], &tj[j * l..(j + 1) * l]);
                    for c in 0..l {
                        hid[c] = a_i[c]
                            + b_j[c]
                            + diff[0] * wd[c]
                            + diff[1] * wd[l + c]
                            + diff[2] * wd[2 * l + c]
                            + norm * wn[c];
                    }
                    for (mv, hv) in mrow.iter_mut().zip(hid.iter()) {
                        *mv += gelu(*hv);
                    }
                }
                let inv = 1.0 / k as f32;
                mrow.iter_mut().for_each(|v| *v *= inv);
            }
            // msg = W2e·mean + b2e → node MLP: z += W2n·GELU(z·Wz + msg·Wm + b) + b2n.
            let msg = &mut s.b[..rows * l];
            edge.l1.forward(mean, msg, Activation::None);
            let hidn = &mut s.c[..rows * l];
            gemm(z, l, node.block(0..l), hidn, Accum::Replace);
            gemm(msg, l, node.block(l..2 * l), hidn, Accum::Add);
            bias_activation(hidn, &node.l0.b, Activation::Gelu);
            node.l1.forward_add(hidn, z);
        });
    }
}

fn add_xw(row: &mut [f32], v: &[f32; 3], w: &[f32]) {
    let d = row.len();
    for i in 0..d {
        row[i] += v[0] * w[i] + v[1] * w[d + i] + v[2] * w[2 * d + i];
    }
}
