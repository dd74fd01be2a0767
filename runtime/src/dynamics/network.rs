//! The attention-based dynamics networks (`interlacer`, `performer-pct`): their
//! layers, packed once from validated weights.

use crate::config::{ModelConfig, Variant, KINEMATIC_INPUT};
use crate::kernels::{LayerNorm, Linear, MatmulPrecision};
use crate::schema::{self, part, step_prefix, trunk_block_prefix};
use crate::weights::Weights;

use super::attention::AttentionBlock;
use super::neighbor_attender::NeighborAttender;

/// How the scene tokens of one input timestep become D-wide.
pub enum StepEncoder {
    /// `interlacer`: a Neighbor-Attender `F+3 → D`.
    NeighborAttender(Box<NeighborAttender>),
    /// `performer-pct`: a linear embedding `F+3 → D`.
    Embed(Linear),
}

pub struct StepStage {
    pub encoder: StepEncoder,
    pub block: AttentionBlock,
}

/// LN → Linear(D → 3+F); Δx = bound·tanh(y\[0:3\]), Δf = y\[3:\].
pub struct Head {
    pub ln: LayerNorm,
    pub linear: Linear,
    pub max_displacement: f32,
}

pub struct AttentionNetwork {
    pub kinematic_embed: Linear,
    pub kinematic_block: AttentionBlock,
    pub steps: [StepStage; 2],
    pub trunk_na: Option<NeighborAttender>,
    pub trunk: Vec<AttentionBlock>,
}

pub(crate) fn linear(w: &Weights, prefix: &str, out: usize, inp: usize) -> Linear {
    Linear::from_weights(
        w.get(&schema::weight(prefix)),
        w.get(&schema::bias(prefix)),
        out,
        inp,
    )
}

impl Head {
    pub fn load(w: &Weights) -> Self {
        let c = w.config();
        let width = c.head_width();
        Head {
            ln: LayerNorm::new(
                w.get(&schema::weight(schema::HEAD_LN)),
                w.get(&schema::bias(schema::HEAD_LN)),
            ),
            linear: linear(w, schema::HEAD_LINEAR, 3 + c.feature_dim, width),
            max_displacement: c.dynamics.max_displacement,
        }
    }
}

impl AttentionNetwork {
    pub fn load(w: &Weights) -> Self {
        let c: &ModelConfig = w.config();
        let d = c.dynamics.width;
        let token = c.scene_token_dim();
        let interlacer = c.dynamics.variant == Variant::Interlacer;
        let step = |t: usize| {
            let p = step_prefix(t);
            StepStage {
                encoder: if interlacer {
                    StepEncoder::NeighborAttender(Box::new(NeighborAttender::load(
                        w,
                        &schema::layer(&p, part::NA),
                        token,
                        d,
                    )))
                } else {
                    StepEncoder::Embed(linear(w, &schema::layer(&p, part::EMBED), d, token))
                },
                block: AttentionBlock::load(w, &schema::layer(&p, part::BLOCK)),
            }
        };
        AttentionNetwork {
            kinematic_embed: linear(w, schema::KINEMATIC_EMBED, d, KINEMATIC_INPUT),
            kinematic_block: AttentionBlock::load(w, schema::KINEMATIC_BLOCK),
            steps: [step(0), step(1)],
            trunk_na: interlacer.then(|| {
                NeighborAttender::load(w, schema::TRUNK_NA, d, d)
                    .with_kinematic_neighbors(c.dynamics.kinematic_neighbors)
            }),
            trunk: (0..c.dynamics.trunk_blocks)
                .map(|i| AttentionBlock::load(w, &trunk_block_prefix(i)))
                .collect(),
        }
    }

    /// Every weight matmul in `p`; false where `p` is not available.
    pub fn set_precision(&mut self, p: MatmulPrecision) -> bool {
        let mut ok = self.kinematic_embed.set_precision(p) && self.kinematic_block.set_precision(p);
        for s in &mut self.steps {
            ok &= match &mut s.encoder {
                StepEncoder::NeighborAttender(na) => na.set_precision(p),
                StepEncoder::Embed(l) => l.set_precision(p),
            };
            ok &= s.block.set_precision(p);
        }
        if let Some(na) = &mut self.trunk_na {
            ok &= na.set_precision(p);
        }
        for b in &mut self.trunk {
            ok &= b.set_precision(p);
        }
        ok
    }

    pub fn scratch_floats(&self) -> usize {
        let mut m = self.kinematic_block.scratch_floats();
        for s in &self.steps {
            m = m.max(s.block.scratch_floats());
            if let StepEncoder::NeighborAttender(na) = &s.encoder {
                m = m.max(na.scratch_floats());
            }
        }
        if let Some(na) = &self.trunk_na {
            m = m.max(na.scratch_floats());
        }
        m
    }
}
