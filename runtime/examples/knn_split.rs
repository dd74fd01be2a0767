//! Timing split of the NA's neighbour searches at the trunk size (temporary probe).
use hdvpd_runtime::neighbors::KnnGrid;
use hdvpd_runtime::synthetic::table_scene;
use std::time::Instant;

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .map_or(262144, |s| s.parse().unwrap());
    let s = table_scene(n, 1, 2);
    let pts = &s.x_last;
    let mut grid = KnnGrid::with_capacity(n);
    let anchors: Vec<[f32; 3]> = pts.iter().step_by(4).copied().collect();
    let mut agrid = KnnGrid::with_occupancy(anchors.len(), 2.0);
    let t = Instant::now();
    grid.build(pts).unwrap();
    agrid.build(&anchors).unwrap();
    println!("build {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    let (mut idx, mut d2) = ([0u32; 16], [0f32; 16]);
    let mut acc = 0u64;
    let t = Instant::now();
    for q in grid.cell_order().iter().step_by(4) {
        acc += grid.knn(pts[*q as usize], 16, &mut idx, &mut d2) as u64 + idx[15] as u64;
    }
    println!(
        "16-NN x{} {:.1} ms",
        anchors.len(),
        t.elapsed().as_secs_f64() * 1e3
    );
    let t = Instant::now();
    for q in grid.cell_order() {
        acc += agrid.nearest(pts[*q as usize]).unwrap().0 as u64;
    }
    println!("1-NN x{} {:.1} ms", n, t.elapsed().as_secs_f64() * 1e3);
    println!("{acc}");
}
