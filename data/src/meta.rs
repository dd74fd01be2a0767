//! Episode metadata: JSON stored under the safetensors metadata key `hdvpd_episode`.

use serde::{Deserialize, Serialize};

/// Metadata key holding the episode JSON.
pub const METADATA_KEY: &str = "hdvpd_episode";
/// Value of the `format` field.
pub const FORMAT: &str = "hdvpd-episode";
/// The format version this reader understands.
pub const FORMAT_VERSION: u32 = 1;

/// What a reader needs from the metadata; unknown fields are kept in `extra`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub format: String,
    pub format_version: u32,
    /// Seconds between consecutive steps (0.5 in the paper).
    pub dt: f64,
    /// Camera names, one per camera index of the image tensors.
    pub cameras: Vec<String>,
    /// Object names, one per object index of `object_poses` / id `o + 1`.
    #[serde(default)]
    pub objects: Vec<String>,
    /// Task label ("push", "grasp", "free", or the user's own).
    #[serde(default)]
    pub task: String,
    /// Unit of an integer depth tensor: "mm" (the only one defined).
    #[serde(default)]
    pub depth_unit: Option<String>,
    /// Per-pixel id of robot pixels in `object_ids` (objects are 1..=O, other 0).
    #[serde(default)]
    pub robot_id: Option<u8>,
    #[serde(default)]
    pub seed: Option<u64>,
    #[serde(default)]
    pub generator: Option<String>,
    /// Plan parameters (task specific, e.g. push distance or grasp offset).
    #[serde(default)]
    pub plan: serde_json::Value,
    /// True outcome (e.g. box displacement, lift height, success).
    #[serde(default)]
    pub outcome: serde_json::Value,
    #[serde(default)]
    pub skeleton_names: Vec<String>,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

impl EpisodeMeta {
    /// Parses and checks the fields that do not depend on tensor shapes.
    pub fn parse(json: &str) -> Result<Self, String> {
        let m: EpisodeMeta =
            serde_json::from_str(json).map_err(|e| format!("invalid JSON: {e}"))?;
        if m.format != FORMAT {
            return Err(format!("format is `{}`, expected `{FORMAT}`", m.format));
        }
        if m.format_version != FORMAT_VERSION {
            return Err(format!(
                "format_version {} is not supported (this reader reads {FORMAT_VERSION})",
                m.format_version
            ));
        }
        if !(m.dt.is_finite() && m.dt > 0.0) {
            return Err(format!(
                "dt must be a positive number of seconds, got {}",
                m.dt
            ));
        }
        if let Some(u) = &m.depth_unit {
            if u != "mm" && u != "m" {
                return Err(format!("depth_unit `{u}` is not `mm` or `m`"));
            }
        }
        Ok(m)
    }

    /// A float field of `outcome` (e.g. "can_lift_height").
    pub fn outcome_f64(&self, key: &str) -> Option<f64> {
        self.outcome.get(key).and_then(|v| v.as_f64())
    }
}
