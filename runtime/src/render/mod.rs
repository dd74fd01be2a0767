//! Particles → images (docs/model.md §5): rays, sample placement on the particles'
//! occupancy grid, 16-NN annular kernel features, the NeRF MLP, compositing against
//! white; PNG and PLY output.

#[cfg(any(test, feature = "dev-tools"))]
pub mod bench;
internal_mod!(composite);
internal_mod!(features);
internal_mod!(image);
internal_mod!(occupancy);
internal_mod!(renderer);

internal_use!(composite::{composite, Compositor, RayResult});
internal_use!(features::sample_features);
pub use image::{write_ply, RgbImage};
internal_use!(occupancy::{SampleParams, SamplePlacement});
pub use renderer::{
    RenderStats, Renderer, DEFAULT_GRID_CELLS, DEFAULT_TRANSMITTANCE_CUTOFF, RAYS_PER_TASK,
};
