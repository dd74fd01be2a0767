//! The model description: one source of truth for trainer, exporter and runtime.
//!
//! A [`ModelConfig`] is serialized as JSON under the key `hdvpd_config` in a
//! safetensors file's `__metadata__`; the tensor schema ([`crate::schema`]) is derived
//! from it, so a weights file is self-describing. See `docs/model.md`.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Metadata key that carries the JSON config in a weights/checkpoint file.
pub const METADATA_CONFIG_KEY: &str = "hdvpd_config";
/// Metadata key that carries the format version.
pub const METADATA_FORMAT_KEY: &str = "hdvpd_format";
/// Current format version written by this crate.
pub const FORMAT_VERSION: &str = "1";

/// Number of skeleton points per timestep (paper appendix "Action space").
pub const SKELETON_POINTS: usize = 26;
/// Skeleton timesteps seen by one dynamics step (T−2, T−1, T).
pub const SKELETON_STEPS: usize = 3;
/// Kinematic particles per dynamics step.
pub const KINEMATIC_PARTICLES: usize = SKELETON_POINTS * SKELETON_STEPS;
/// Input width of the kinematic embedding: onehot(joint) ⊕ onehot(step) ⊕ x.
pub const KINEMATIC_INPUT: usize = SKELETON_POINTS + SKELETON_STEPS + 3;
/// Width of the geometric part of a Neighbor-Attender edge feature:
/// x_i ⊕ x_j ⊕ (x_i − x_j) ⊕ ‖x_i − x_j‖.
pub const EDGE_GEOMETRY: usize = 10;

/// Which dynamics network a weights file holds (SPEC.md §3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Neighbor-Attender + Performer interlaced (the paper's model).
    Interlacer,
    /// Performer-PCT only: NA layers replaced by per-timestep linear embeddings.
    PerformerPct,
    /// VPD-style hierarchical GNN baseline (docs/model.md §gnn).
    Gnn,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::Interlacer => "interlacer",
            Variant::PerformerPct => "performer-pct",
            Variant::Gnn => "gnn",
        }
    }
}

impl std::str::FromStr for Variant {
    type Err = ConfigError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "interlacer" => Ok(Variant::Interlacer),
            "performer-pct" => Ok(Variant::PerformerPct),
            "gnn" => Ok(Variant::Gnn),
            other => Err(ConfigError::Invalid(format!(
                "unknown variant `{other}` (expected interlacer, performer-pct or gnn)"
            ))),
        }
    }
}

/// Dynamics network hyper-parameters (SPEC.md §3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicsConfig {
    pub variant: Variant,
    /// Token width D.
    pub width: usize,
    /// Performer key dimension (paper: 16).
    pub key_dim: usize,
    /// Performer value dimension (paper: 64).
    pub value_dim: usize,
    /// Hidden width of the Performer feed-forward network (SPEC: 2·D).
    pub ffn_dim: usize,
    /// Performer blocks after the trunk NA (paper: 3).
    pub trunk_blocks: usize,
    /// Anchors are ⌈P / anchor_divisor⌉ of P points (paper: 4).
    pub anchor_divisor: usize,
    /// Neighbours per anchor, s (paper: 16).
    pub neighbors: usize,
    /// Bound on |Δx| per axis and step, metres (paper: 0.15).
    pub max_displacement: f32,
    /// Only for `gnn`: the hierarchical GNN's shape.
    pub gnn: GnnConfig,
}

/// The `gnn` baseline (docs/model.md): encode → particle→abstract →
/// abstract↔abstract message passing → abstract→particle → shared head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GnnConfig {
    /// Latent width L (GNS: 128).
    pub latent: usize,
    /// Abstract nodes are ⌈M / abstract_divisor⌉ of the M merged particles.
    pub abstract_divisor: usize,
    /// kNN degree of the abstract graph.
    pub abstract_neighbors: usize,
    /// Message-passing steps on the abstract graph.
    pub message_steps: usize,
}

/// U-Net encoder and unprojection (SPEC.md §1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderConfig {
    /// The eight channel widths [b0, b1, b2, b3, u0, u1, u2, u3].
    pub channels: [usize; 8],
    /// Depths beyond this (metres) are invalid (paper: 2 m).
    pub max_depth: f32,
    /// Workspace box, world frame: [xmin, ymin, zmin].
    pub workspace_min: [f32; 3],
    /// Workspace box, world frame: [xmax, ymax, zmax].
    pub workspace_max: [f32; 3],
}

/// Point-NeRF renderer (SPEC.md §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RendererConfig {
    pub near: f32,
    pub far: f32,
    /// Candidate sample spacing δ along camera z, metres.
    pub step: f32,
    /// Kept samples per ray, S_max.
    pub max_samples: usize,
    /// Occupancy grid cell, metres.
    pub cell: f32,
    /// Neighbours per sample (paper: 16).
    pub neighbors: usize,
    /// Annular kernels (radius, bandwidth).
    pub kernels: Vec<[f32; 2]>,
    /// Hidden width of the NeRF MLP.
    pub mlp_width: usize,
    /// σ scale, 1/m.
    pub sigma_scale: f32,
}

/// The whole model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Particle feature dimension F (paper: 16).
    pub feature_dim: usize,
    /// Particles per state N used in training (the runtime accepts any N ≤ capacity).
    pub particles: usize,
    pub encoder: EncoderConfig,
    pub dynamics: DynamicsConfig,
    pub renderer: RendererConfig,
}

/// Named starting points for a config.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// Paper scale: D 64, key 16, value 64, U-Net [32 … 32], N 131072.
    Paper,
    /// Small enough to train on 2 CPU cores: D 32, U-Net [8 … 8], N 4096.
    Small,
}

impl std::str::FromStr for Preset {
    type Err = ConfigError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "paper" => Ok(Preset::Paper),
            "small" => Ok(Preset::Small),
            other => Err(ConfigError::Invalid(format!(
                "unknown preset `{other}` (expected paper or small)"
            ))),
        }
    }
}

impl ModelConfig {
    pub fn preset(preset: Preset, variant: Variant) -> Self {
        let (width, value_dim, channels, particles, mlp_width, latent) = match preset {
            Preset::Paper => (
                64,
                64,
                [32, 64, 128, 256, 256, 128, 64, 32],
                131_072,
                64,
                128,
            ),
            Preset::Small => (32, 32, [8, 16, 32, 64, 64, 32, 16, 8], 4096, 32, 64),
        };
        ModelConfig {
            feature_dim: 16,
            particles,
            encoder: EncoderConfig {
                channels,
                max_depth: 2.0,
                workspace_min: [-0.1, -0.1, -0.05],
                workspace_max: [1.1, 1.1, 0.6],
            },
            dynamics: DynamicsConfig {
                variant,
                width,
                key_dim: 16,
                value_dim,
                ffn_dim: 2 * width,
                trunk_blocks: 3,
                anchor_divisor: 4,
                neighbors: 16,
                max_displacement: 0.15,
                gnn: GnnConfig {
                    latent,
                    abstract_divisor: 16,
                    abstract_neighbors: 8,
                    message_steps: 3,
                },
            },
            renderer: RendererConfig {
                near: 0.1,
                far: 2.0,
                step: 0.005,
                max_samples: 64,
                cell: 0.02,
                neighbors: 16,
                kernels: vec![[0.0, 0.01], [0.01, 0.01], [0.02, 0.01], [0.05, 0.05]],
                mlp_width,
                sigma_scale: 100.0,
            },
        }
    }

    /// Width of the tokens the dynamics head reads (D, or L for `gnn`).
    pub fn head_width(&self) -> usize {
        match self.dynamics.variant {
            Variant::Gnn => self.dynamics.gnn.latent,
            _ => self.dynamics.width,
        }
    }

    /// Scene token input width F + 3.
    pub fn scene_token_dim(&self) -> usize {
        self.feature_dim + 3
    }

    /// Rejects configs the runtime cannot run, with the reason.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let d = &self.dynamics;
        let bad = |msg: String| Err(ConfigError::Invalid(msg));
        if self.feature_dim == 0 || self.feature_dim > 256 {
            return bad(format!("feature_dim {} not in 1..=256", self.feature_dim));
        }
        for (name, v) in [
            ("width", d.width),
            ("key_dim", d.key_dim),
            ("value_dim", d.value_dim),
            ("ffn_dim", d.ffn_dim),
        ] {
            if v == 0 || v > 1024 {
                return bad(format!("dynamics.{name} {v} not in 1..=1024"));
            }
        }
        if d.anchor_divisor == 0 {
            return bad("dynamics.anchor_divisor must be ≥ 1".into());
        }
        if d.neighbors == 0 || d.neighbors > 64 {
            return bad(format!("dynamics.neighbors {} not in 1..=64", d.neighbors));
        }
        if !(d.max_displacement.is_finite() && d.max_displacement > 0.0) {
            return bad(format!(
                "dynamics.max_displacement {} must be finite and > 0",
                d.max_displacement
            ));
        }
        let g = &d.gnn;
        if g.latent == 0 || g.latent > 1024 || g.abstract_divisor == 0 {
            return bad("dynamics.gnn: latent in 1..=1024 and abstract_divisor ≥ 1".into());
        }
        if g.abstract_neighbors == 0 || g.abstract_neighbors > 64 {
            return bad(format!(
                "dynamics.gnn.abstract_neighbors {} not in 1..=64",
                g.abstract_neighbors
            ));
        }
        if self.encoder.channels.contains(&0) {
            return bad("encoder.channels must all be > 0".into());
        }
        let r = &self.renderer;
        if !(r.near > 0.0 && r.far > r.near && r.step > 0.0 && r.cell > 0.0) {
            return bad("renderer: need 0 < near < far, step > 0, cell > 0".into());
        }
        if r.kernels.is_empty() || r.kernels.iter().any(|k| !(k[1] > 0.0 && k[0] >= 0.0)) {
            return bad("renderer.kernels: need ≥ 1 kernel with radius ≥ 0, bandwidth > 0".into());
        }
        if r.neighbors == 0 || r.neighbors > 64 || r.max_samples == 0 || r.mlp_width == 0 {
            return bad("renderer: neighbors in 1..=64, max_samples and mlp_width > 0".into());
        }
        Ok(())
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serializes")
    }

    pub fn from_json(s: &str) -> Result<Self, ConfigError> {
        let c: ModelConfig =
            serde_json::from_str(s).map_err(|e| ConfigError::Json(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip_through_json() {
        for p in [Preset::Paper, Preset::Small] {
            for v in [Variant::Interlacer, Variant::PerformerPct, Variant::Gnn] {
                let c = ModelConfig::preset(p, v);
                c.validate().unwrap();
                assert_eq!(ModelConfig::from_json(&c.to_json()).unwrap(), c);
            }
        }
    }

    #[test]
    fn invalid_configs_are_rejected_with_a_reason() {
        let mut c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
        c.dynamics.neighbors = 0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("neighbors"), "{e}");
        assert!(ModelConfig::from_json("{not json").is_err());
        assert!("transformer".parse::<Variant>().is_err());
    }
}
