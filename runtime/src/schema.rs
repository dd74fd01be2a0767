//! The tensor schema: every weight's name, shape and initialization rule, derived from
//! a [`ModelConfig`]. Trainer, exporter and runtime all read names from here.
//!
//! Conventions (PyTorch/candle): a linear layer `P` is `P.weight [out, in]` and
//! `P.bias [out]`; a LayerNorm is `P.weight [d]`, `P.bias [d]`; a convolution is
//! `P.weight [out, in, kh, kw]`, `P.bias [out]`.

use crate::config::{
    ModelConfig, Variant, EDGE_GEOMETRY, KINEMATIC_INPUT, SKELETON_POINTS, SKELETON_STEPS,
};

/// How a tensor is initialized (the trainer uses the same rules).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Init {
    /// U(−1/√fan_in, 1/√fan_in) — PyTorch's default for Linear/Conv weight and bias.
    Uniform {
        /// Fan-in: the layer's inputs (× kernel taps for a convolution).
        fan_in: usize,
    },
    /// All zeros.
    Zeros,
    /// All ones.
    Ones,
}

/// One tensor of the schema: its name, shape and initialization.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorSpec {
    /// The tensor's name, e.g. `dynamics.head.linear.weight`.
    pub name: String,
    /// The tensor's shape, row-major (PyTorch layout).
    pub shape: Vec<usize>,
    /// How the trainer initializes it.
    pub init: Init,
}

impl TensorSpec {
    /// Number of elements: the product of the shape.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Builds the list of tensors; small helpers keep the naming in one place.
#[derive(Default)]
struct Builder {
    specs: Vec<TensorSpec>,
}

impl Builder {
    fn push(&mut self, name: String, shape: Vec<usize>, init: Init) {
        self.specs.push(TensorSpec { name, shape, init });
    }
    fn linear(&mut self, prefix: &str, input: usize, output: usize) {
        let u = Init::Uniform { fan_in: input };
        self.push(format!("{prefix}.weight"), vec![output, input], u);
        self.push(format!("{prefix}.bias"), vec![output], u);
    }
    /// A linear layer whose weight and bias start at zero (the dynamics head: an
    /// untrained model predicts "static").
    fn linear_zero(&mut self, prefix: &str, input: usize, output: usize) {
        self.push(format!("{prefix}.weight"), vec![output, input], Init::Zeros);
        self.push(format!("{prefix}.bias"), vec![output], Init::Zeros);
    }
    fn layer_norm(&mut self, prefix: &str, d: usize) {
        self.push(format!("{prefix}.weight"), vec![d], Init::Ones);
        self.push(format!("{prefix}.bias"), vec![d], Init::Zeros);
    }
    fn conv(&mut self, prefix: &str, input: usize, output: usize, k: usize) {
        let u = Init::Uniform {
            fan_in: input * k * k,
        };
        self.push(format!("{prefix}.weight"), vec![output, input, k, k], u);
        self.push(format!("{prefix}.bias"), vec![output], u);
    }
    /// Two-layer MLP `P.0: in → hidden`, GELU, `P.1: hidden → out`.
    fn mlp(&mut self, prefix: &str, input: usize, hidden: usize, output: usize) {
        self.linear(&format!("{prefix}.0"), input, hidden);
        self.linear(&format!("{prefix}.1"), hidden, output);
    }
    /// Pre-LN attention block (Performer or softmax; same tensors).
    fn attention_block(&mut self, prefix: &str, c: &ModelConfig) {
        let d = &c.dynamics;
        self.layer_norm(&format!("{prefix}.ln_attn"), d.width);
        self.linear(&format!("{prefix}.attn.q"), d.width, d.key_dim);
        self.linear(&format!("{prefix}.attn.k"), d.width, d.key_dim);
        self.linear(&format!("{prefix}.attn.v"), d.width, d.value_dim);
        self.linear(&format!("{prefix}.attn.o"), d.value_dim, d.width);
        self.layer_norm(&format!("{prefix}.ln_ffn"), d.width);
        self.mlp(&format!("{prefix}.ffn"), d.width, d.ffn_dim, d.width);
    }
    /// Neighbor-Attender `NA(Din → Dout)` with hidden width D.
    fn neighbor_attender(&mut self, prefix: &str, din: usize, width: usize, dout: usize) {
        self.mlp(&format!("{prefix}.edge_mlp"), EDGE_GEOMETRY + din, width, 1);
        self.mlp(
            &format!("{prefix}.update_mlp"),
            2 * din + EDGE_GEOMETRY + 3,
            width,
            dout,
        );
    }
}

/// Names of the Neighbor-Attender / block of input timestep `t` (0 = T−2, 1 = T−1).
pub fn step_prefix(t: usize) -> String {
    format!("dynamics.step{t}")
}

/// Name of trunk Performer block `i`.
pub fn trunk_block_prefix(i: usize) -> String {
    format!("dynamics.trunk.block{i}")
}

/// Name of GNN message-passing step `s`.
pub fn gnn_process_prefix(s: usize) -> String {
    format!("dynamics.gnn.process{s}")
}

/// Encoder U-Net conv names: `down{0..4}` and `up{0..4}` blocks, then `out`.
pub fn unet_block_channels(c: &ModelConfig) -> [(String, usize, usize); 8] {
    let ch = c.encoder.channels;
    [
        ("encoder.down0".to_string(), 3, ch[0]),
        ("encoder.down1".to_string(), ch[0], ch[1]),
        ("encoder.down2".to_string(), ch[1], ch[2]),
        ("encoder.down3".to_string(), ch[2], ch[3]),
        ("encoder.up0".to_string(), ch[3], ch[4]),
        ("encoder.up1".to_string(), ch[4] + ch[2], ch[5]),
        ("encoder.up2".to_string(), ch[5] + ch[1], ch[6]),
        ("encoder.up3".to_string(), ch[6] + ch[0], ch[7]),
    ]
}

/// Input width of the NeRF MLP: ⊕_m (g_m ⊕ log(1+s_m)) ⊕ direction.
pub fn nerf_input_dim(c: &ModelConfig) -> usize {
    c.renderer.kernels.len() * (c.feature_dim + 1) + 3
}

/// The full schema of a model: encoder, dynamics (per variant), renderer.
pub fn schema(c: &ModelConfig) -> Vec<TensorSpec> {
    let mut b = Builder::default();
    for (prefix, cin, cout) in unet_block_channels(c) {
        b.conv(&format!("{prefix}.conv0"), cin, cout, 3);
        b.conv(&format!("{prefix}.conv1"), cout, cout, 3);
    }
    b.conv("encoder.out", c.encoder.channels[7], c.feature_dim, 1);

    b.specs.extend(dynamics_schema(c));

    let w = c.renderer.mlp_width;
    b.linear("renderer.mlp.0", nerf_input_dim(c), w);
    b.linear("renderer.mlp.1", w, w);
    b.linear("renderer.mlp.2", w, 4);
    b.specs
}

/// The dynamics part of the schema (names start with `dynamics.`).
pub fn dynamics_schema(c: &ModelConfig) -> Vec<TensorSpec> {
    let mut b = Builder::default();
    let d = &c.dynamics;
    let token = c.scene_token_dim();
    debug_assert_eq!(KINEMATIC_INPUT, SKELETON_POINTS + SKELETON_STEPS + 3);
    match d.variant {
        Variant::Interlacer | Variant::PerformerPct => {
            b.linear("dynamics.kinematic_embed", KINEMATIC_INPUT, d.width);
            b.attention_block("dynamics.kinematic_block", c);
            for t in 0..2 {
                let p = step_prefix(t);
                if d.variant == Variant::Interlacer {
                    b.neighbor_attender(&format!("{p}.na"), token, d.width, d.width);
                } else {
                    b.linear(&format!("{p}.embed"), token, d.width);
                }
                b.attention_block(&format!("{p}.block"), c);
            }
            if d.variant == Variant::Interlacer {
                b.neighbor_attender("dynamics.trunk.na", d.width, d.width, d.width);
            }
            for i in 0..d.trunk_blocks {
                b.attention_block(&trunk_block_prefix(i), c);
            }
        }
        Variant::Gnn => {
            let l = d.gnn.latent;
            for t in 0..2 {
                b.mlp(&format!("dynamics.gnn.encode_step{t}"), token, l, l);
            }
            b.mlp("dynamics.gnn.encode_kinematic", KINEMATIC_INPUT, l, l);
            b.mlp("dynamics.gnn.to_abstract", l + 3, l, l);
            for s in 0..d.gnn.message_steps {
                let p = gnn_process_prefix(s);
                b.mlp(&format!("{p}.edge"), 2 * l + 4, l, l);
                b.mlp(&format!("{p}.node"), 2 * l, l, l);
            }
            b.mlp("dynamics.gnn.from_abstract", 2 * l + 3, l, l);
        }
    }
    b.layer_norm("dynamics.head.ln", c.head_width());
    b.linear_zero("dynamics.head.linear", c.head_width(), 3 + c.feature_dim);
    b.specs
}

/// Total parameter count.
pub fn parameter_count(c: &ModelConfig) -> usize {
    schema(c).iter().map(TensorSpec::numel).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;

    #[test]
    fn names_are_unique_and_variants_differ() {
        for v in [Variant::Interlacer, Variant::PerformerPct, Variant::Gnn] {
            let c = ModelConfig::preset(Preset::Paper, v);
            let s = schema(&c);
            let mut names: Vec<_> = s.iter().map(|t| t.name.clone()).collect();
            names.sort();
            let n = names.len();
            names.dedup();
            assert_eq!(n, names.len(), "duplicate tensor names for {v:?}");
            assert!(s.iter().all(|t| t.numel() > 0));
        }
        let i = schema(&ModelConfig::preset(Preset::Paper, Variant::Interlacer));
        assert!(i
            .iter()
            .any(|t| t.name == "dynamics.trunk.na.edge_mlp.0.weight" && t.shape == vec![64, 74]));
        let p = schema(&ModelConfig::preset(Preset::Paper, Variant::PerformerPct));
        assert!(p.iter().all(|t| !t.name.contains(".na.")));
    }
}
