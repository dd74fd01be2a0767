//! The ray-coherent kNN (`RayKnn`) gives exactly `KnnGrid::knn`'s answer (same
//! indices, same f32 distances², same order) and the f32 brute-force top-k (ties by
//! index), on randomized clouds and rays: surfaces, blobs, exact ties (duplicated and
//! lattice points), empty cells, rays that start outside and leave the grid, long
//! jumps between queries, and k from 1 to 16 (and above, which falls through).

use hdvpd_runtime::neighbors::{KnnGrid, RayKnn};
use hdvpd_runtime::rng::SplitMix64;

/// Top k by (f32 distance² as the grid computes it, index): the exact oracle.
fn brute_force_f32(points: &[[f32; 3]], q: [f32; 3], k: usize) -> Vec<(f32, u32)> {
    let mut all: Vec<(f32, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
            (dx * dx + dy * dy + dz * dz, i as u32)
        })
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    all.truncate(k);
    all
}

fn u(rng: &mut SplitMix64) -> f32 {
    rng.next_f64() as f32
}

/// One of several cloud shapes, chosen by `kind`.
fn cloud(rng: &mut SplitMix64, kind: u64, n: usize) -> Vec<[f32; 3]> {
    match kind {
        // Table-top sheet plus a box: surface-like, the renderer's case.
        0 => (0..n)
            .map(|i| {
                if i % 4 == 0 {
                    [0.3 + 0.1 * u(rng), 0.3 + 0.1 * u(rng), 0.1 * u(rng).powi(3)]
                } else {
                    [u(rng), u(rng), 0.002 * u(rng)]
                }
            })
            .collect(),
        // Integer lattice (spacing 1 cm): very many exact distance ties.
        1 => (0..n)
            .map(|_| {
                let c = |r: &mut SplitMix64| (r.next_u64() % 12) as f32 * 0.01;
                [c(rng), c(rng), c(rng)]
            })
            .collect(),
        // Two far clusters: the grid has many empty cells between them.
        2 => (0..n)
            .map(|i| {
                let off = if i % 2 == 0 { 0.0 } else { 0.8 };
                [off + 0.05 * u(rng), 0.05 * u(rng), off + 0.05 * u(rng)]
            })
            .collect(),
        // Duplicates: each point four times (ties by index among equal points).
        _ => {
            let base: Vec<[f32; 3]> = (0..n.div_ceil(4))
                .map(|_| [0.2 * u(rng), 0.2 * u(rng), 0.05 * u(rng)])
                .collect();
            (0..n).map(|i| base[i % base.len()]).collect()
        }
    }
}

/// Samples of a random ray through (around) the cloud's box, spaced `step`, some
/// starting outside the grid and running out of it.
fn ray_queries(rng: &mut SplitMix64, lo: [f32; 3], hi: [f32; 3], step: f32) -> Vec<[f32; 3]> {
    let pad = 0.1;
    let start: [f32; 3] =
        std::array::from_fn(|a| lo[a] - pad + (hi[a] - lo[a] + 2.0 * pad) * u(rng));
    let mut d: [f32; 3] = std::array::from_fn(|_| u(rng) * 2.0 - 1.0);
    let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-6);
    d = d.map(|v| v / norm);
    let count = 5 + (rng.next_u64() % 60) as usize;
    let mut out = Vec::with_capacity(count);
    let mut t = 0.0f32;
    for _ in 0..count {
        // Mostly consecutive samples; sometimes a gap (skipped empty cells).
        t += if rng.next_u64().is_multiple_of(8) {
            step * 10.0
        } else {
            step
        };
        out.push(std::array::from_fn(|a| start[a] + t * d[a]));
    }
    out
}

fn bounds(points: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

fn check_case(seed: u64, capacity: usize) -> hdvpd_runtime::neighbors::RayKnnStats {
    let mut rng = SplitMix64::new(seed);
    let kind = seed % 4;
    let n = 1 + (rng.next_u64() % 3000) as usize;
    let points = cloud(&mut rng, kind, n);
    let mut grid = KnnGrid::with_capacity(n);
    grid.build(&points).unwrap();
    let mut ray = RayKnn::with_capacity(capacity);
    let (lo, hi) = bounds(&points);
    let (mut i1, mut d1) = ([0u32; 20], [0f32; 20]);
    let (mut i2, mut d2) = ([0u32; 20], [0f32; 20]);
    for _ in 0..6 {
        let k = 1 + (rng.next_u64() % 17) as usize;
        let step = [0.002, 0.005, 0.02][(rng.next_u64() % 3) as usize];
        let ahead_len = [0.0, 0.01, 0.03][(rng.next_u64() % 3) as usize];
        let qs = ray_queries(&mut rng, lo, hi, step);
        for (s, &q) in qs.iter().enumerate() {
            let next = qs.get(s + 1).copied().unwrap_or(q);
            let dir: [f32; 3] = std::array::from_fn(|a| next[a] - q[a]);
            let len = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2])
                .sqrt()
                .max(1e-9);
            let ahead = dir.map(|v| v / len * ahead_len);
            let m1 = ray.knn(&grid, q, ahead, k, &mut i1, &mut d1);
            let m2 = grid.knn(q, k, &mut i2, &mut d2);
            assert_eq!(m1, m2, "seed {seed} query {q:?} k {k}");
            assert_eq!(i1[..m1], i2[..m2], "seed {seed} query {q:?} k {k}");
            assert_eq!(d1[..m1], d2[..m2], "seed {seed} query {q:?} k {k}");
            let want = brute_force_f32(&points, q, k);
            let got: Vec<(f32, u32)> = d1[..m1]
                .iter()
                .copied()
                .zip(i1[..m1].iter().copied())
                .collect();
            assert_eq!(got, want, "seed {seed} query {q:?} k {k}: vs brute force");
        }
    }
    ray.stats
}

#[test]
fn ray_knn_is_the_grid_answer_and_brute_force() {
    let mut total = hdvpd_runtime::neighbors::RayKnnStats::default();
    for seed in 0..160 {
        let s = check_case(seed, 8192);
        total.queries += s.queries;
        total.cached += s.cached;
        total.fallbacks += s.fallbacks;
    }
    // The cache must actually answer most queries (else the test proves little
    // about its proof of exactness).
    assert!(total.queries > 5000, "{total:?}");
    assert!(total.cached * 2 > total.queries, "{total:?}");
}

#[test]
fn tiny_cache_capacity_falls_back_exactly() {
    // Capacities (non-empty cells) too small for most boxes: gather fails, answers
    // come from the grid.
    for seed in 200..240 {
        let s = check_case(seed, 1 + (seed as usize % 40));
        assert!(s.fallbacks > 0 || s.queries == 0);
    }
}

#[test]
fn rebuilt_grid_invalidates_the_cache() {
    let mut rng = SplitMix64::new(7);
    let a = cloud(&mut rng, 0, 2000);
    // The same cloud shifted by 3 cm: a stale cache would answer with old points.
    let b: Vec<[f32; 3]> = a.iter().map(|p| [p[0] + 0.03, p[1], p[2]]).collect();
    let mut grid = KnnGrid::with_capacity(2000);
    let mut ray = RayKnn::with_capacity(8192);
    let (mut i1, mut d1) = ([0u32; 16], [0f32; 16]);
    let (mut i2, mut d2) = ([0u32; 16], [0f32; 16]);
    let q = [0.35, 0.35, 0.01];
    for pts in [&a, &b, &a] {
        grid.build(pts).unwrap();
        for s in 0..10 {
            let qs = [q[0], q[1], q[2] + s as f32 * 0.005];
            ray.knn(&grid, qs, [0.0, 0.0, 0.02], 16, &mut i1, &mut d1);
            grid.knn(qs, 16, &mut i2, &mut d2);
            assert_eq!((i1, d1), (i2, d2));
        }
    }
}

#[test]
fn degenerate_queries_and_grids() {
    let mut grid = KnnGrid::with_capacity(64);
    let mut ray = RayKnn::with_capacity(256);
    let (mut i1, mut d1) = ([0u32; 16], [0f32; 16]);
    // Empty grid: nothing found.
    grid.build(&[]).unwrap();
    assert_eq!(ray.knn(&grid, [0.0; 3], [0.0; 3], 16, &mut i1, &mut d1), 0);
    // Fewer points than k; all points equal; a non-finite query.
    let same = vec![[0.1f32, 0.2, 0.3]; 5];
    grid.build(&same).unwrap();
    assert_eq!(ray.knn(&grid, [0.0; 3], [0.0; 3], 16, &mut i1, &mut d1), 5);
    assert_eq!(i1[..5], [0, 1, 2, 3, 4]);
    let m = ray.knn(&grid, [f32::NAN, 0.0, 0.0], [0.0; 3], 16, &mut i1, &mut d1);
    let (mut i2, mut d2) = ([0u32; 16], [0f32; 16]);
    assert_eq!(m, grid.knn([f32::NAN, 0.0, 0.0], 16, &mut i2, &mut d2));
    // Far-away query and huge `ahead`: still exact.
    let m = ray.knn(
        &grid,
        [1e6, -1e6, 0.0],
        [1e30, 0.0, 0.0],
        3,
        &mut i1,
        &mut d1,
    );
    let m2 = grid.knn([1e6, -1e6, 0.0], 3, &mut i2, &mut d2);
    assert_eq!((m, &i1[..m], &d1[..m]), (m2, &i2[..m2], &d2[..m2]));
}
