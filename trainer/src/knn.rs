//! Neighbour search for graph building: the runtime's exact `KnnGrid` (sorted by
//! (distance², index)), so trainer and runtime pick the same neighbours.

pub use hdvpd_runtime::neighbors::KnnGrid;
use hdvpd_runtime::InputError;

/// A grid indexing exactly `points`.
pub fn grid(points: &[[f32; 3]]) -> Result<KnnGrid, InputError> {
    let mut g = KnnGrid::with_capacity(points.len());
    g.build(points)?;
    Ok(g)
}
