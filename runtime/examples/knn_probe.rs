//! Fixed workload for instruction-count comparisons of the neighbour search
//! (`valgrind --tool=callgrind`): 4096 16-NN and 16384 1-NN queries on a 65536-point
//! table-top cloud.
use hdvpd_runtime::neighbors::KnnGrid;
use hdvpd_runtime::synthetic::table_scene;

fn main() {
    let s = table_scene(65536, 1, 2);
    let mut grid = KnnGrid::with_capacity(65536);
    grid.build(&s.x_last).unwrap();
    let (mut idx, mut d2) = ([0u32; 16], [0f32; 16]);
    let mut acc = 0u64;
    for q in s.x_last.iter().step_by(16) {
        acc += grid.knn(*q, 16, &mut idx, &mut d2) as u64 + idx[15] as u64;
    }
    for q in s.x_prev.iter().step_by(4) {
        acc += grid.nearest(*q).unwrap().0 as u64;
    }
    println!("{acc}");
}
