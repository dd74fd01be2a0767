//! hdvpd-data: the episode format of HD-VPD (docs/data.md) and its reader.
//!
//! An episode is one safetensors file: multi-view RGB-D video with camera parameters
//! (OpenCV convention, camera-to-world), the robot's 26-point skeleton per step, joint
//! and gripper state, and optional evaluation-only object poses and per-pixel object
//! ids. A dataset is a folder with `manifest.json` (episodes, splits, planning sets).
//! Files are memory-mapped and validated once at open; accessors then only slice.

pub mod camera;
pub mod dataset;
pub mod episode;
pub mod error;
pub mod meta;
pub mod pose;
pub mod snippet;

pub use camera::Camera;
pub use dataset::{Dataset, Manifest, PlanningSet};
pub use episode::{DepthStorage, Episode, SKELETON_POINTS};
pub use error::{DataError, Result};
pub use meta::EpisodeMeta;
pub use snippet::{Snippet, SnippetSpec};
