//! What every dynamics variant shares (`dynamics` for the Interlacer and
//! `performer-pct`, `gnn` for the GNN baseline): the particle state of a timestep, the
//! kinematic tokens' input, the trunk numbering and the head (docs/model.md §4.1–§4.2).

use candle_core::{DType, Device, Result, Tensor};
use hdvpd_runtime::config::{SKELETON_POINTS, SKELETON_STEPS};

use crate::nn::{layer_norm, linear};
use crate::params::Params;

/// Particles of one timestep: positions [N,3] and features [N,F].
#[derive(Clone, Debug)]
pub struct SceneState {
    pub x: Tensor,
    pub f: Tensor,
}

/// Kinematic token inputs [78, 32]: onehot(joint, 26) ⊕ onehot(step, 3) ⊕ x, in
/// order (step, joint) with step 0 = T−2; `kin` holds the 78 points in that order.
pub fn kinematic_input(kin: &[[f32; 3]], dtype: DType) -> Result<Tensor> {
    let width = SKELETON_POINTS + SKELETON_STEPS + 3;
    let mut v = vec![0f32; kin.len() * width];
    for (i, x) in kin.iter().enumerate() {
        let row = &mut v[i * width..(i + 1) * width];
        row[i % SKELETON_POINTS] = 1.0;
        row[SKELETON_POINTS + i / SKELETON_POINTS] = 1.0;
        row[SKELETON_POINTS + SKELETON_STEPS..].copy_from_slice(x);
    }
    Tensor::from_vec(v, (kin.len(), width), &Device::Cpu)?.to_dtype(dtype)
}

/// The trunk numbering `[x0 | x1 | kin]` (docs/model.md §4.5), for graph building.
pub fn merged_points(x0: &[[f32; 3]], x1: &[[f32; 3]], kin: &[[f32; 3]]) -> Vec<[f32; 3]> {
    x0.iter().chain(x1).chain(kin).cloned().collect()
}

/// docs/model.md §4.2 step 5: `y = Linear(LN(h))`, Δx = bound·tanh(y[0:3]), Δf = y[3:].
pub fn head(p: &Params, h: &Tensor, prev: &SceneState) -> Result<SceneState> {
    let c = p.config();
    let y = linear(
        p,
        hdvpd_runtime::schema::HEAD_LINEAR,
        &layer_norm(p, hdvpd_runtime::schema::HEAD_LN, h)?,
    )?;
    let dx = (y.narrow(1, 0, 3)?.tanh()? * c.dynamics.max_displacement as f64)?;
    let df = y.narrow(1, 3, c.feature_dim)?;
    Ok(SceneState {
        x: (&prev.x + dx)?,
        f: (&prev.f + df)?,
    })
}
