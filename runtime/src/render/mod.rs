//! Particles → images (docs/model.md §5): rays, sample placement on the particles'
//! occupancy grid, 16-NN annular kernel features, the NeRF MLP, compositing against
//! white; PNG and PLY output.

#[cfg(any(test, feature = "dev-tools"))]
pub mod bench;
pub mod composite;
pub mod features;
pub mod image;
pub mod occupancy;
pub mod renderer;

pub use composite::{composite, Compositor, RayResult};
pub use features::sample_features;
pub use image::{write_ply, RgbImage};
pub use occupancy::{SampleParams, SamplePlacement};
pub use renderer::{
    RenderStats, Renderer, DEFAULT_GRID_CELLS, DEFAULT_TRANSMITTANCE_CUTOFF, RAYS_PER_TASK,
};
