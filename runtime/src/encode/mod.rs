//! Observations → particles (docs/model.md §2). Kinematic particles (§2) live in
//! `crate::dynamics::kinematic`.

#[cfg(any(test, feature = "dev-tools"))]
pub mod bench;
internal_mod!(camera);
internal_mod!(conv);
internal_mod!(encoder);
internal_mod!(files);
#[cfg(target_arch = "x86_64")]
mod fma_avx2;
internal_mod!(observation);
#[cfg(any(test, feature = "dev-tools"))]
pub mod synthetic;
internal_mod!(unet);
internal_mod!(winograd);

pub use camera::{validate_pose, Camera, Intrinsics, Pose};
pub use encoder::{in_box, workspace_mask, EncodeStats, Encoder};
pub use observation::{depth_is_valid, target_color, Depth, Observation, SIDE_MULTIPLE};
#[cfg(any(test, feature = "dev-tools"))]
pub use synthetic::{look_at, render_view, rig_camera, SyntheticView};
