//! Floating-point operation counts of one step as this runtime executes it (after the
//! algebraic splits of `neighbor_attender`), counting a multiply-add as 2 FLOPs and
//! ignoring transcendental functions and comparisons. Used for achieved GFLOP/s.

use crate::config::{ModelConfig, Variant, EDGE_GEOMETRY, KINEMATIC_INPUT, KINEMATIC_PARTICLES};

use super::anchor_count;

/// Per-stage FLOPs, in [`super::STAGES`] order.
pub fn step_flops(c: &ModelConfig, n: usize) -> [u64; 7] {
    if c.dynamics.variant == Variant::Gnn {
        return gnn_flops(c, n);
    }
    let d = &c.dynamics;
    let (w, k, v, h) = (
        d.width as u64,
        d.key_dim as u64,
        d.value_dim as u64,
        d.ffn_dim as u64,
    );
    let n64 = n as u64;
    let m = 2 * n64 + KINEMATIC_PARTICLES as u64;
    let s = d.neighbors as u64;
    let token = c.scene_token_dim() as u64;
    let na = |p: u64, din: u64, dout: u64, s: u64| -> u64 {
        let r = anchor_count(p as usize, d.anchor_divisor) as u64;
        let geo = EDGE_GEOMETRY as u64;
        let point = 2 * p * din * w + 6 * p * w;
        let edges = r * s * (12 * w + 2 * (geo + din));
        let anchor = 2 * r * (geo + din) * w;
        let update = 2 * p * din * w + 8 * p * w + 2 * p * w * dout;
        point + edges + anchor + update
    };
    // Performer with values and output projection folded (attention.rs).
    let performer = |p: u64, update: u64| -> u64 {
        let pass1 = 2 * p * w * 2 * k + 2 * p * k * w;
        let fold = 2 * k * w * w;
        let pass2 = update * (2 * k * w + 2 * k + 4 * w * h);
        pass1 + fold + pass2
    };
    let step_encoder = match d.variant {
        Variant::Interlacer => 2 * na(n64, token, w, s),
        _ => 2 * 2 * n64 * token * w,
    };
    let kin = KINEMATIC_PARTICLES as u64;
    let kinematic = 2 * kin * KINEMATIC_INPUT as u64 * w
        + 2 * kin * w * (2 * k + v)
        + 2 * kin * kin * (k + v)
        + kin * (2 * v * w + 4 * w * h);
    let trunk_na = if d.variant == Variant::Interlacer {
        // Rows of s + k: the kinematic neighbours (docs/model.md §4.3).
        na(m, w, w, s + d.kinematic_neighbors as u64)
    } else {
        0
    };
    let blocks = d.trunk_blocks as u64;
    let trunk = blocks.saturating_sub(1) * performer(m, m) + performer(m, n64);
    let head = 2 * n64 * w * (3 + c.feature_dim as u64);
    [
        0,
        step_encoder,
        2 * performer(n64, n64),
        kinematic,
        trunk_na,
        trunk,
        head,
    ]
}

/// The `gnn` baseline as `dynamics/gnn.rs` executes it.
fn gnn_flops(c: &ModelConfig, n: usize) -> [u64; 7] {
    let g = &c.dynamics.gnn;
    let l = g.latent as u64;
    let n64 = n as u64;
    let kin = KINEMATIC_PARTICLES as u64;
    let m = 2 * n64 + kin;
    let a = anchor_count(m as usize, g.abstract_divisor) as u64;
    let k = (g.abstract_neighbors as u64).min(a);
    let token = c.scene_token_dim() as u64;
    let encode = 2 * 2 * n64 * (token * l + l * l) + 2 * kin * (KINEMATIC_INPUT as u64 * l + l * l);
    let to_abstract = 2 * m * l * l + 6 * m * l + m * l + 2 * a * l * l;
    let step =
        2 * 2 * a * l * l + a * k * 12 * l + 2 * a * l * l + 2 * 2 * a * l * l + 2 * a * l * l;
    let from_abstract = 2 * a * l * l + 2 * n64 * l * l + 8 * n64 * l + 2 * n64 * l * l;
    let trunk = to_abstract + g.message_steps as u64 * step + from_abstract;
    let head = 2 * n64 * l * (3 + c.feature_dim as u64);
    [0, encode, 0, 0, trunk, 0, head]
}
