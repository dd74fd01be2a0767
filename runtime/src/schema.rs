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
        self.push(weight(prefix), vec![output, input], u);
        self.push(bias(prefix), vec![output], u);
    }
    /// A linear layer whose weight and bias start at zero (the dynamics head: an
    /// untrained model predicts "static").
    fn linear_zero(&mut self, prefix: &str, input: usize, output: usize) {
        self.push(weight(prefix), vec![output, input], Init::Zeros);
        self.push(bias(prefix), vec![output], Init::Zeros);
    }
    fn layer_norm(&mut self, prefix: &str, d: usize) {
        self.push(weight(prefix), vec![d], Init::Ones);
        self.push(bias(prefix), vec![d], Init::Zeros);
    }
    fn conv(&mut self, prefix: &str, input: usize, output: usize, k: usize) {
        let u = Init::Uniform {
            fan_in: input * k * k,
        };
        self.push(weight(prefix), vec![output, input, k, k], u);
        self.push(bias(prefix), vec![output], u);
    }
    /// Two-layer MLP `P.0: in → hidden`, GELU, `P.1: hidden → out`.
    fn mlp(&mut self, prefix: &str, input: usize, hidden: usize, output: usize) {
        self.linear(&mlp_layer(prefix, 0), input, hidden);
        self.linear(&mlp_layer(prefix, 1), hidden, output);
    }
    /// Pre-LN attention block (Performer or softmax; same tensors).
    fn attention_block(&mut self, prefix: &str, c: &ModelConfig) {
        let d = &c.dynamics;
        let at = |part: &str| layer(prefix, part);
        self.layer_norm(&at(part::LN_ATTN), d.width);
        self.linear(&at(part::ATTN_Q), d.width, d.key_dim);
        self.linear(&at(part::ATTN_K), d.width, d.key_dim);
        self.linear(&at(part::ATTN_V), d.width, d.value_dim);
        self.linear(&at(part::ATTN_O), d.value_dim, d.width);
        self.layer_norm(&at(part::LN_FFN), d.width);
        self.mlp(&at(part::FFN), d.width, d.ffn_dim, d.width);
    }
    /// Neighbor-Attender `NA(Din → Dout)` with hidden width D.
    fn neighbor_attender(&mut self, prefix: &str, din: usize, width: usize, dout: usize) {
        self.mlp(
            &layer(prefix, part::EDGE_MLP),
            EDGE_GEOMETRY + din,
            width,
            1,
        );
        self.mlp(
            &layer(prefix, part::UPDATE_MLP),
            2 * din + EDGE_GEOMETRY + 3,
            width,
            dout,
        );
    }
}

// ---------------------------------------------------------------------------------
// Names: the one spelling of every tensor name. The schema below is built from these,
// and the runtime's loaders, the f64 reference and the trainer read their tensors
// through them, so a renamed layer is one edit and a misspelt one does not compile.

/// Names of the sub-layers inside a layer's prefix (`layer(prefix, part)`).
pub mod part {
    /// An attention block's LayerNorm before the attention.
    pub const LN_ATTN: &str = "ln_attn";
    /// An attention block's query projection.
    pub const ATTN_Q: &str = "attn.q";
    /// An attention block's key projection.
    pub const ATTN_K: &str = "attn.k";
    /// An attention block's value projection.
    pub const ATTN_V: &str = "attn.v";
    /// An attention block's output projection.
    pub const ATTN_O: &str = "attn.o";
    /// An attention block's LayerNorm before the feed-forward MLP.
    pub const LN_FFN: &str = "ln_ffn";
    /// An attention block's feed-forward MLP.
    pub const FFN: &str = "ffn";
    /// A Neighbor-Attender's edge MLP (logit per neighbour).
    pub const EDGE_MLP: &str = "edge_mlp";
    /// A Neighbor-Attender's update MLP.
    pub const UPDATE_MLP: &str = "update_mlp";
    /// An input step's Neighbor-Attender (Interlacer).
    pub const NA: &str = "na";
    /// An input step's token embedding (Performer-PCT).
    pub const EMBED: &str = "embed";
    /// An input step's Performer block.
    pub const BLOCK: &str = "block";
    /// A GNN message-passing step's edge MLP.
    pub const GNN_EDGE: &str = "edge";
    /// A GNN message-passing step's node MLP.
    pub const GNN_NODE: &str = "node";
}

/// `prefix.part`: a sub-layer's name.
pub fn layer(prefix: &str, part: &str) -> String {
    format!("{prefix}.{part}")
}

/// Layer `i` (0 or 1) of the two-layer MLP `mlp`.
pub fn mlp_layer(mlp: &str, i: usize) -> String {
    format!("{mlp}.{i}")
}

/// The weight tensor of layer `layer` (linear, LayerNorm or convolution).
pub fn weight(layer: &str) -> String {
    format!("{layer}.weight")
}

/// The bias tensor of layer `layer`.
pub fn bias(layer: &str) -> String {
    format!("{layer}.bias")
}

/// The kinematic tokens' embedding.
pub const KINEMATIC_EMBED: &str = "dynamics.kinematic_embed";
/// The kinematic tokens' attention block.
pub const KINEMATIC_BLOCK: &str = "dynamics.kinematic_block";
/// The trunk's Neighbor-Attender (Interlacer).
pub const TRUNK_NA: &str = "dynamics.trunk.na";
/// The head's LayerNorm.
pub const HEAD_LN: &str = "dynamics.head.ln";
/// The head's linear layer (zero-initialized: an untrained model predicts "static").
pub const HEAD_LINEAR: &str = "dynamics.head.linear";
/// The GNN's kinematic-node encoder.
pub const GNN_ENCODE_KINEMATIC: &str = "dynamics.gnn.encode_kinematic";
/// The GNN's particle-to-abstract-node MLP.
pub const GNN_TO_ABSTRACT: &str = "dynamics.gnn.to_abstract";
/// The GNN's abstract-node-to-particle MLP.
pub const GNN_FROM_ABSTRACT: &str = "dynamics.gnn.from_abstract";
/// The U-Net's final 1×1 convolution.
pub const ENCODER_OUT: &str = "encoder.out";
/// Layers of the renderer's NeRF MLP.
pub const RENDERER_MLP_LAYERS: usize = 3;

/// Layer `i` of the renderer's NeRF MLP.
pub fn renderer_mlp(i: usize) -> String {
    format!("renderer.mlp.{i}")
}

/// Convolution `j` (0 or 1) of U-Net block `block` (a name of [`unet_block_channels`]).
pub fn unet_conv(block: &str, j: usize) -> String {
    format!("{block}.conv{j}")
}

/// The GNN's particle encoder of input timestep `t`.
pub fn gnn_encode_step(t: usize) -> String {
    format!("dynamics.gnn.encode_step{t}")
}

/// The tensors of the attention block `block`, in the schema's order (the trainer's
/// fused Performer op packs them in this order).
pub fn attention_block_tensors(block: &str) -> [String; 16] {
    let mut out: [String; 16] = Default::default();
    let layers = [
        layer(block, part::LN_ATTN),
        layer(block, part::ATTN_Q),
        layer(block, part::ATTN_K),
        layer(block, part::ATTN_V),
        layer(block, part::ATTN_O),
        layer(block, part::LN_FFN),
        mlp_layer(&layer(block, part::FFN), 0),
        mlp_layer(&layer(block, part::FFN), 1),
    ];
    for (i, l) in layers.iter().enumerate() {
        out[2 * i] = weight(l);
        out[2 * i + 1] = bias(l);
    }
    out
}

/// The tensors of the Neighbor-Attender `na`, in the schema's order (the trainer's
/// fused NA op packs them in this order).
pub fn neighbor_attender_tensors(na: &str) -> [String; 8] {
    let mut out: [String; 8] = Default::default();
    let mut i = 0;
    for mlp in [part::EDGE_MLP, part::UPDATE_MLP] {
        for j in 0..2 {
            let l = mlp_layer(&layer(na, mlp), j);
            out[i] = weight(&l);
            out[i + 1] = bias(&l);
            i += 2;
        }
    }
    out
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
        b.conv(&unet_conv(&prefix, 0), cin, cout, 3);
        b.conv(&unet_conv(&prefix, 1), cout, cout, 3);
    }
    b.conv(ENCODER_OUT, c.encoder.channels[7], c.feature_dim, 1);

    b.specs.extend(dynamics_schema(c));

    let w = c.renderer.mlp_width;
    b.linear(&renderer_mlp(0), nerf_input_dim(c), w);
    b.linear(&renderer_mlp(1), w, w);
    b.linear(&renderer_mlp(2), w, 4);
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
            b.linear(KINEMATIC_EMBED, KINEMATIC_INPUT, d.width);
            b.attention_block(KINEMATIC_BLOCK, c);
            for t in 0..2 {
                let p = step_prefix(t);
                if d.variant == Variant::Interlacer {
                    b.neighbor_attender(&layer(&p, part::NA), token, d.width, d.width);
                } else {
                    b.linear(&layer(&p, part::EMBED), token, d.width);
                }
                b.attention_block(&layer(&p, part::BLOCK), c);
            }
            if d.variant == Variant::Interlacer {
                b.neighbor_attender(TRUNK_NA, d.width, d.width, d.width);
            }
            for i in 0..d.trunk_blocks {
                b.attention_block(&trunk_block_prefix(i), c);
            }
        }
        Variant::Gnn => {
            let l = d.gnn.latent;
            for t in 0..2 {
                b.mlp(&gnn_encode_step(t), token, l, l);
            }
            b.mlp(GNN_ENCODE_KINEMATIC, KINEMATIC_INPUT, l, l);
            b.mlp(GNN_TO_ABSTRACT, l + 3, l, l);
            for s in 0..d.gnn.message_steps {
                let p = gnn_process_prefix(s);
                b.mlp(&layer(&p, part::GNN_EDGE), 2 * l + 4, l, l);
                b.mlp(&layer(&p, part::GNN_NODE), 2 * l, l, l);
            }
            b.mlp(GNN_FROM_ABSTRACT, 2 * l + 3, l, l);
        }
    }
    b.layer_norm(HEAD_LN, c.head_width());
    b.linear_zero(HEAD_LINEAR, c.head_width(), 3 + c.feature_dim);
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

    #[test]
    fn packed_tensor_lists_follow_the_schema() {
        let c = ModelConfig::preset(Preset::Paper, Variant::Interlacer);
        let names: Vec<String> = schema(&c).into_iter().map(|t| t.name).collect();
        let under = |prefix: &str| -> Vec<String> {
            let dot = format!("{prefix}.");
            names
                .iter()
                .filter(|n| n.starts_with(&dot))
                .cloned()
                .collect()
        };
        let blocks = [
            KINEMATIC_BLOCK.to_string(),
            layer(&step_prefix(0), part::BLOCK),
            layer(&step_prefix(1), part::BLOCK),
            trunk_block_prefix(0),
        ];
        for b in blocks {
            assert_eq!(under(&b), attention_block_tensors(&b).to_vec(), "{b}");
        }
        for na in [layer(&step_prefix(0), part::NA), TRUNK_NA.to_string()] {
            assert_eq!(under(&na), neighbor_attender_tensors(&na).to_vec(), "{na}");
        }
    }
}
