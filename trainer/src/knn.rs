//! Neighbour search for graph building: the runtime's exact `KnnGrid` (sorted by
//! (distance², index)), so trainer and runtime pick the same neighbours.

pub use hdvpd_runtime::neighbors::KnnGrid;
use hdvpd_runtime::InputError;

/// A grid indexing exactly `points`.
pub fn grid(points: &[[f32; 3]]) -> Result<KnnGrid, InputError> {
    // Capacity slack: KnnGrid::build at exactly full capacity can index past its cell
    // table (reported to the runtime owner); results do not depend on capacity.
    let mut g = KnnGrid::with_capacity(2 * points.len() + 16);
    g.build(points)?;
    Ok(g)
}
