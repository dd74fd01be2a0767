//! Floating-point operation counts of one step as this runtime executes it (after the
//! algebraic splits of `neighbor_attender`), counting a multiply-add as 2 FLOPs and
//! ignoring transcendental functions and comparisons. Used for achieved GFLOP/s.

use crate::config::{ModelConfig, Variant, EDGE_GEOMETRY, KINEMATIC_INPUT, KINEMATIC_PARTICLES};

use super::anchor_count;

/// Per-stage FLOPs, in [`super::STAGES`] order.
pub fn step_flops(c: &ModelConfig, n: usize) -> [u64; 7] {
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
    let na = |p: u64, din: u64, dout: u64| -> u64 {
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
        Variant::Interlacer => 2 * na(n64, token, w),
        _ => 2 * 2 * n64 * token * w,
    };
    let kin = KINEMATIC_PARTICLES as u64;
    let kinematic = 2 * kin * KINEMATIC_INPUT as u64 * w
        + 2 * kin * w * (2 * k + v)
        + 2 * kin * kin * (k + v)
        + kin * (2 * v * w + 4 * w * h);
    let trunk_na = if d.variant == Variant::Interlacer {
        na(m, w, w)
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
