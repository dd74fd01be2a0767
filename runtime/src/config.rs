//! The model description: one source of truth for trainer, exporter and runtime.
//!
//! A [`ModelConfig`] is serialized as JSON under the key `hdvpd_config` in a
//! safetensors file's `__metadata__`; the tensor schema (names, shapes, initialization) is derived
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
/// The most neighbours of one NA anchor's row, kinematic ones included: the edge
/// stage keeps a row's logits on the stack.
pub const MAX_NA_ROW: usize = 64;

/// Which dynamics network a weights file holds (docs/model.md §4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Neighbor-Attender + Performer interlaced (the paper's model).
    Interlacer,
    /// Performer-PCT only: NA layers replaced by per-timestep linear embeddings.
    PerformerPct,
    /// VPD-style hierarchical GNN baseline (docs/model.md §4.8).
    Gnn,
}

impl Variant {
    /// The variant's name in configs and on the command line: `interlacer`, `performer-pct` or
    /// `gnn`.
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

/// Dynamics network hyper-parameters (docs/model.md §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicsConfig {
    /// Which dynamics network.
    pub variant: Variant,
    /// Token width D.
    pub width: usize,
    /// Performer key dimension (paper: 16).
    pub key_dim: usize,
    /// Performer value dimension (paper: 64).
    pub value_dim: usize,
    /// Hidden width of the Performer feed-forward network (default 2·D; docs/model.md §4.6).
    pub ffn_dim: usize,
    /// Performer blocks after the trunk NA (paper: 3).
    pub trunk_blocks: usize,
    /// Anchors are ⌈P / anchor_divisor⌉ of P points (paper: 4).
    pub anchor_divisor: usize,
    /// Neighbours per anchor, s (paper: 16).
    pub neighbors: usize,
    /// Bound on |Δx| per axis and step, metres (paper: 0.15).
    pub max_displacement: f32,
    /// Kinematic neighbours of the trunk NA (docs/model.md §4.3 step 2, "kinematic
    /// neighbours"): each trunk anchor's s nearest points are followed by its this
    /// many nearest kinematic points not among them, so that every particle's anchor
    /// sees the robot wherever it is (0 = the paper's graph). Interlacer only; the
    /// trainer builds and trains this graph, the runtime refuses it until its kernels
    /// do too.
    #[serde(default)]
    pub kinematic_neighbors: usize,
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

/// U-Net encoder and unprojection (docs/model.md §2).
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

/// Point-NeRF renderer (docs/model.md §5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RendererConfig {
    /// Camera depth (metres) where candidate samples along a ray start.
    pub near: f32,
    /// Camera depth (metres) candidate samples do not go beyond (> `near`).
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
    /// The U-Net encoder and the unprojection.
    pub encoder: EncoderConfig,
    /// The dynamics network.
    pub dynamics: DynamicsConfig,
    /// The renderer.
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
    /// The config of `preset` with the dynamics network `variant` (not validated here; the presets
    /// pass [`ModelConfig::validate`]).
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
                kinematic_neighbors: 0,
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

    /// The fewest particles a state may have: the neighbour count s (a smaller
    /// state is an input error of the dynamics).
    pub fn min_particles(&self) -> usize {
        self.dynamics.neighbors.max(1)
    }

    /// Scene token input width F + 3.
    pub fn scene_token_dim(&self) -> usize {
        self.feature_dim + 3
    }

    /// Rejects configs the runtime cannot run, with the reason: every field is
    /// checked against its documented range (docs/model.md "Limits";
    /// [`crate::limits`]), every float is finite.
    pub fn validate(&self) -> Result<(), ConfigError> {
        use crate::limits::*;
        let d = &self.dynamics;
        let bad = |msg: String| Err(ConfigError::Invalid(msg));
        let int = |name: &str, v: usize, lo: usize, hi: usize| -> Result<(), ConfigError> {
            if v < lo || v > hi {
                return bad(format!("{name} {v} not in {lo}..={hi}"));
            }
            Ok(())
        };
        // A float in [lo, hi] (`open_lo`: lo itself excluded); NaN and ±inf fail.
        let float =
            |name: &str, v: f32, lo: f32, open_lo: bool, hi: f32| -> Result<(), ConfigError> {
                let ok = v.is_finite() && v <= hi && if open_lo { v > lo } else { v >= lo };
                if !ok {
                    let l = if open_lo { "(" } else { "[" };
                    return bad(format!("{name} {v} not finite in {l}{lo}, {hi}]"));
                }
                Ok(())
            };
        int("feature_dim", self.feature_dim, 1, 256)?;
        int("particles", self.particles, 1, MAX_PARTICLES)?;
        for (name, v) in [
            ("dynamics.width", d.width),
            ("dynamics.key_dim", d.key_dim),
            ("dynamics.value_dim", d.value_dim),
            ("dynamics.ffn_dim", d.ffn_dim),
        ] {
            int(name, v, 1, 1024)?;
        }
        int("dynamics.trunk_blocks", d.trunk_blocks, 1, MAX_TRUNK_BLOCKS)?;
        int(
            "dynamics.anchor_divisor",
            d.anchor_divisor,
            1,
            MAX_PARTICLES,
        )?;
        int("dynamics.neighbors", d.neighbors, 1, MAX_NA_ROW)?;
        int(
            "dynamics.kinematic_neighbors",
            d.kinematic_neighbors,
            0,
            KINEMATIC_PARTICLES,
        )?;
        if d.neighbors + d.kinematic_neighbors > MAX_NA_ROW {
            return bad(format!(
                "dynamics.neighbors {} + dynamics.kinematic_neighbors {} = {}: an anchor's row \
                 holds at most {MAX_NA_ROW} neighbours",
                d.neighbors,
                d.kinematic_neighbors,
                d.neighbors + d.kinematic_neighbors
            ));
        }
        if d.kinematic_neighbors > 0 && d.variant != Variant::Interlacer {
            return bad(format!(
                "dynamics.kinematic_neighbors {} needs the interlacer (the {} has no trunk NA)",
                d.kinematic_neighbors,
                d.variant.name()
            ));
        }
        float(
            "dynamics.max_displacement",
            d.max_displacement,
            0.0,
            true,
            MAX_DISTANCE_M,
        )?;
        let g = &d.gnn;
        int("dynamics.gnn.latent", g.latent, 1, 1024)?;
        int(
            "dynamics.gnn.abstract_divisor",
            g.abstract_divisor,
            1,
            MAX_PARTICLES,
        )?;
        int(
            "dynamics.gnn.abstract_neighbors",
            g.abstract_neighbors,
            1,
            64,
        )?;
        int(
            "dynamics.gnn.message_steps",
            g.message_steps,
            0,
            MAX_MESSAGE_STEPS,
        )?;
        let e = &self.encoder;
        for (i, &c) in e.channels.iter().enumerate() {
            if c == 0 || c > MAX_CHANNELS {
                return bad(format!(
                    "encoder.channels[{i}] {c} not in 1..={MAX_CHANNELS}"
                ));
            }
        }
        float("encoder.max_depth", e.max_depth, 0.0, true, MAX_DISTANCE_M)?;
        for a in 0..3 {
            for (name, v) in [
                ("encoder.workspace_min", e.workspace_min[a]),
                ("encoder.workspace_max", e.workspace_max[a]),
            ] {
                float(name, v, -MAX_ABS_COORDINATE, false, MAX_ABS_COORDINATE)?;
            }
            if e.workspace_min[a] >= e.workspace_max[a] {
                return bad(format!(
                    "encoder.workspace_min {:?} must be below workspace_max {:?} on every axis",
                    e.workspace_min, e.workspace_max
                ));
            }
        }
        let r = &self.renderer;
        float("renderer.near", r.near, 0.0, true, MAX_DISTANCE_M)?;
        float("renderer.far", r.far, 0.0, true, MAX_DISTANCE_M)?;
        if r.far <= r.near {
            return bad(format!(
                "renderer.far {} must exceed renderer.near {}",
                r.far, r.near
            ));
        }
        float(
            "renderer.step",
            r.step,
            MIN_RENDER_STEP_M,
            false,
            MAX_DISTANCE_M,
        )?;
        let candidates = (r.far as f64 - r.near as f64) / r.step as f64;
        if !(1.0..=MAX_RENDER_CANDIDATES as f64).contains(&(candidates + 1e-6)) {
            return bad(format!(
                "renderer: (far − near) / step = {candidates:.0} candidate samples per ray, not in 1..={MAX_RENDER_CANDIDATES}"
            ));
        }
        int("renderer.max_samples", r.max_samples, 1, MAX_RENDER_SAMPLES)?;
        float(
            "renderer.cell",
            r.cell,
            MIN_RENDER_STEP_M,
            false,
            MAX_RENDER_CELL_M,
        )?;
        int("renderer.neighbors", r.neighbors, 1, 64)?;
        int("renderer.mlp_width", r.mlp_width, 1, 1024)?;
        float(
            "renderer.sigma_scale",
            r.sigma_scale,
            0.0,
            true,
            MAX_SIGMA_SCALE,
        )?;
        int(
            "renderer.kernels (count)",
            r.kernels.len(),
            1,
            MAX_RENDER_KERNELS,
        )?;
        for k in &r.kernels {
            float("renderer.kernels radius", k[0], 0.0, false, MAX_DISTANCE_M)?;
            float(
                "renderer.kernels bandwidth",
                k[1],
                0.0,
                true,
                MAX_DISTANCE_M,
            )?;
        }
        Ok(())
    }

    /// The config as compact JSON (the form stored in a weights file's metadata).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serializes")
    }

    /// Parses and validates a JSON config: [`ConfigError::Json`] for malformed JSON or missing
    /// fields, [`ConfigError::Invalid`] for values [`ModelConfig::validate`] rejects.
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
        type Edit = fn(&mut ModelConfig);
        let cases: [(&str, Edit); 22] = [
            ("kinematic_neighbors", |c| {
                c.dynamics.kinematic_neighbors = 79
            }),
            ("kinematic_neighbors", |c| {
                c.dynamics.variant = Variant::Gnn;
                c.dynamics.kinematic_neighbors = 4;
            }),
            ("renderer.step", |c| c.renderer.step = 1e-30),
            ("renderer.step", |c| c.renderer.step = f32::NAN),
            ("renderer.far", |c| c.renderer.far = f32::INFINITY),
            ("renderer.cell", |c| c.renderer.cell = 1e-30),
            ("renderer.cell", |c| c.renderer.cell = f32::INFINITY),
            ("renderer.sigma_scale", |c| c.renderer.sigma_scale = -100.0),
            ("renderer.sigma_scale", |c| {
                c.renderer.sigma_scale = f32::INFINITY
            }),
            ("renderer.max_samples", |c| {
                c.renderer.max_samples = 1_000_000_000_000
            }),
            ("renderer.kernels", |c| c.renderer.kernels[1][1] = f32::NAN),
            ("renderer.near", |c| c.renderer.near = 0.0),
            ("renderer.far", |c| c.renderer.far = 0.05),
            ("trunk_blocks", |c| c.dynamics.trunk_blocks = 1_000_000_000),
            ("particles", |c| c.particles = 1_000_000_000_000_000),
            ("particles", |c| c.particles = 0),
            ("max_displacement", |c| {
                c.dynamics.max_displacement = f32::INFINITY
            }),
            ("max_depth", |c| c.encoder.max_depth = f32::NAN),
            ("workspace", |c| c.encoder.workspace_max[2] = -1.0),
            ("workspace_min", |c| {
                c.encoder.workspace_min[0] = f32::NEG_INFINITY
            }),
            ("message_steps", |c| c.dynamics.gnn.message_steps = 1 << 40),
            ("channels", |c| c.encoder.channels[3] = 1 << 40),
        ];
        for (field, edit) in cases {
            let mut c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
            edit(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }
}
