//! Neighbour search for graph building: the runtime's exact `KnnGrid` (sorted by
//! (distance², index)), so trainer and runtime pick the same neighbours.

pub use hdvpd_runtime::neighbors::KnnGrid;
use hdvpd_runtime::neighbors::NearestCache;
use hdvpd_runtime::InputError;

/// A grid indexing exactly `points`.
pub fn grid(points: &[[f32; 3]]) -> Result<KnnGrid, InputError> {
    let mut g = KnnGrid::with_capacity(points.len());
    g.build(points)?;
    Ok(g)
}

/// For every point of `points_grid` (a grid over exactly `points`), the position in
/// `members` (ascending point indices, non-empty) of its nearest member, ties by
/// position: what a grid over the members' positions answers per point
/// ([`KnnGrid::nearest`]), computed as the runtime's Neighbor-Attender does it (points
/// in cell order share one gathered 3×3×3 block of members; a coarse member grid
/// answers what a block cannot prove), ~10× fewer distance evaluations.
pub fn nearest_members(
    points_grid: &KnnGrid,
    points: &[[f32; 3]],
    members: &[u32],
) -> Result<Vec<u32>, InputError> {
    let p = points.len();
    let member_pts: Vec<[f32; 3]> = members.iter().map(|&m| points[m as usize]).collect();
    // Coarse, as the runtime's anchor grid: it answers only sparse regions.
    let mut member_grid = KnnGrid::with_occupancy(member_pts.len(), 24.0);
    member_grid.build(&member_pts)?;
    let mut position = vec![u32::MAX; p];
    for (i, &m) in members.iter().enumerate() {
        position[m as usize] = i as u32;
    }
    let order = points_grid.cell_order();
    let by_slot: Vec<u32> = order.iter().map(|&pt| position[pt as usize]).collect();
    let mut cache = NearestCache::new(1024);
    let mut nearest = vec![0u32; p];
    for &pt in order {
        let q = points[pt as usize];
        nearest[pt as usize] = points_grid
            .nearest_member_cached(q, &by_slot, &mut cache)
            .or_else(|| member_grid.nearest(q))
            .map_or(0, |(i, _)| i);
    }
    Ok(nearest)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdvpd_runtime::rng::sample_without_replacement;

    /// Brute force: nearest member by (distance², position), f32 as the grid.
    fn naive(points: &[[f32; 3]], members: &[u32]) -> Vec<u32> {
        points
            .iter()
            .map(|q| {
                let d2 = |m: u32| {
                    let p = points[m as usize];
                    let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
                    dx * dx + dy * dy + dz * dz
                };
                (0..members.len() as u32)
                    .min_by(|&a, &b| d2(members[a as usize]).total_cmp(&d2(members[b as usize])))
                    .expect("members")
            })
            .collect()
    }

    #[test]
    fn nearest_members_equals_brute_force() {
        let mut rng = hdvpd_runtime::rng::SplitMix64::new(7);
        for (n, divisor) in [(1usize, 1usize), (50, 3), (3000, 8), (5000, 64)] {
            // A dense blob, a sparse shell and exact duplicates (ties by position).
            let mut points: Vec<[f32; 3]> = (0..n)
                .map(|i| {
                    let s = if i % 5 == 0 { 1.0 } else { 0.05 };
                    [0, 1, 2].map(|_| s * (rng.next_f64() as f32 - 0.5))
                })
                .collect();
            for i in (0..n).step_by(17).skip(1) {
                points[i] = points[i - 1];
            }
            let r = n.div_ceil(divisor);
            let (mut scratch, mut members) = (vec![0u32; n], vec![0u32; r]);
            sample_without_replacement(n as u64, n, &mut scratch, &mut members);
            members.sort_unstable();
            let g = grid(&points).unwrap();
            assert_eq!(
                nearest_members(&g, &points, &members).unwrap(),
                naive(&points, &members),
                "n {n}"
            );
        }
    }
}
