//! Wall time of the Neighbor-Attender's searches on a table-top cloud, one thread:
//! grid builds, 16-NN of every 4th point, and the nearest anchor of every point
//! in grid order as the runtime issues them.
//! `cargo run --release -p hdvpd-runtime --example knn_timing -- 262144 [occupancy] [trunk]`
use hdvpd_runtime::neighbors::{KnnGrid, NearestCache};
use hdvpd_runtime::synthetic::table_scene;
use std::time::Instant;

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .map_or(262144, |s| s.parse().unwrap());
    // `trunk` (third argument): both states of an n/2-particle scene, as the
    // trunk NA indexes them (every point has a near twin a step away).
    let trunk = std::env::args().nth(3).is_some_and(|m| m == "trunk");
    let pts = &if trunk {
        let s = table_scene(n / 2, 1, 1);
        [s.x_prev, s.x_last].concat()
    } else {
        table_scene(n, 1, 2).x_last
    };
    // Points per occupied cell of the point grid (default: the runtime's).
    let occupancy: f32 = std::env::args()
        .nth(2)
        .map_or(hdvpd_runtime::neighbors::DEFAULT_OCCUPANCY, |s| {
            s.parse().unwrap()
        });
    let mut grid = KnnGrid::with_occupancy(n, occupancy);
    let anchors: Vec<[f32; 3]> = pts.iter().step_by(4).copied().collect();
    let mut agrid = KnnGrid::with_occupancy(anchors.len(), 2.0);
    let t = Instant::now();
    grid.build(pts).unwrap();
    let build_points = ms(t);
    let t = Instant::now();
    agrid.build(&anchors).unwrap();
    let build_anchors = ms(t);
    // A rebuild of the same grid starts from the last cell edge (the runtime's case).
    let t = Instant::now();
    grid.build(pts).unwrap();
    let rebuild_points = ms(t);
    let (mut idx, mut d2) = ([0u32; 16], [0f32; 16]);
    let mut acc = 0u64;
    let t = Instant::now();
    for q in grid.cell_order().iter().step_by(4) {
        acc += grid.knn(pts[*q as usize], 16, &mut idx, &mut d2) as u64 + idx[15] as u64;
    }
    let knn16 = ms(t);
    grid.set_portable(true);
    let t = Instant::now();
    for q in grid.cell_order().iter().step_by(4) {
        acc += grid.knn(pts[*q as usize], 16, &mut idx, &mut d2) as u64 + idx[15] as u64;
    }
    let knn16_portable = ms(t);
    grid.set_portable(false);
    let t = Instant::now();
    for q in grid.cell_order().iter().step_by(4) {
        acc += grid.knn(pts[*q as usize], 1, &mut idx, &mut d2) as u64 + idx[0] as u64;
    }
    let knn1 = ms(t);
    let t = Instant::now();
    for q in grid.cell_order().iter().step_by(4) {
        acc += grid.knn(pts[*q as usize], 4, &mut idx, &mut d2) as u64 + idx[0] as u64;
    }
    let knn4 = ms(t);
    let t = Instant::now();
    for q in grid.cell_order() {
        acc += agrid.nearest(pts[*q as usize]).unwrap().0 as u64;
    }
    let plain = ms(t);
    // The runtime's way: anchors as members of the point grid, block-cached
    // queries in cell order, the anchor grid for what a block cannot prove.
    let mut member = vec![u32::MAX; n];
    for (slot, i) in (0..n).step_by(4).enumerate() {
        member[i] = slot as u32;
    }
    let member: Vec<u32> = grid
        .cell_order()
        .iter()
        .map(|&i| member[i as usize])
        .collect();
    let mut cache = NearestCache::new(1024);
    let t = Instant::now();
    for q in grid.cell_order() {
        let q = pts[*q as usize];
        let a = grid
            .nearest_member_cached(q, &member, &mut cache)
            .or_else(|| agrid.nearest(q));
        acc += a.unwrap().0 as u64;
    }
    let cached = ms(t);
    println!(
        "{n} points (occupancy {occupancy}): build {build_points:.1} (rebuild {rebuild_points:.1}) + {build_anchors:.1} ms, 16-NN ×{} {knn16:.1} ms (portable selection {knn16_portable:.1}; same queries 1-NN {knn1:.1}, 4-NN {knn4:.1}), \
         nearest ×{n} {plain:.1} ms, block-cached {cached:.1} ms ({acc})",
        anchors.len()
    );
}
