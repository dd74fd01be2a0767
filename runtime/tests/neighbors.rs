//! The grid kNN against brute force on random, clustered and degenerate clouds.

use hdvpd_runtime::kernels::KernelSet;
use hdvpd_runtime::neighbors::{brute_force_knn, KnnGrid};
use hdvpd_runtime::rng::SplitMix64;

fn dist2_f64(a: [f32; 3], b: [f32; 3]) -> f64 {
    (0..3).map(|i| (a[i] as f64 - b[i] as f64).powi(2)).sum()
}

/// Checks the grid's answer against brute force. Exact ties are broken by index in
/// both; near-ties may order differently by f32 rounding, so the test compares the
/// distance sequence (relative 1e-5) and requires identical indices where distances
/// are separated.
fn check(points: &[[f32; 3]], queries: &[[f32; 3]], k: usize) {
    let mut grid = KnnGrid::with_capacity(points.len() + 10);
    grid.build(points).unwrap();
    let mut idx = vec![0u32; k];
    let mut d2 = vec![0f32; k];
    // The CPU's SIMD set (AVX-512 or AVX2 where present) and the portable code.
    for (q, portable) in queries.iter().flat_map(|q| [(q, false), (q, true)]) {
        grid.set_portable(portable);
        let m = grid.knn(*q, k, &mut idx, &mut d2);
        let want = brute_force_knn(points, *q, k);
        assert_eq!(m, want.len());
        for j in 0..m {
            let got = dist2_f64(points[idx[j] as usize], *q);
            let exp = dist2_f64(points[want[j] as usize], *q);
            assert!(
                (got - exp).abs() <= 1e-5 * exp.max(1e-12) + 1e-12,
                "query {q:?} rank {j}: grid {} (d²={got}) vs brute {} (d²={exp})",
                idx[j],
                want[j]
            );
        }
        let mut a: Vec<u32> = idx[..m].to_vec();
        let mut b = want.clone();
        a.sort();
        b.sort();
        if a != b {
            // Allowed only when the k-th distances tie.
            let kth = dist2_f64(points[want[m - 1] as usize], *q);
            for i in a.iter().filter(|i| !b.contains(i)) {
                let d = dist2_f64(points[*i as usize], *q);
                assert!((d - kth).abs() <= 1e-5 * kth.max(1e-12) + 1e-12);
            }
        }
    }
}

fn uniform(rng: &mut SplitMix64, n: usize, lo: f32, hi: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| [0; 3].map(|_: i32| lo + (hi - lo) * rng.next_f64() as f32))
        .collect()
}

#[test]
fn random_cloud_matches_brute_force() {
    let mut rng = SplitMix64::new(1);
    let pts = uniform(&mut rng, 5000, -1.0, 1.0);
    let queries: Vec<_> = pts.iter().step_by(7).copied().collect();
    check(&pts, &queries, 16);
    // Queries not in the set, some far outside the cloud.
    let outside = uniform(&mut rng, 200, -3.0, 3.0);
    check(&pts, &outside, 16);
    check(&pts, &outside, 1);
}

#[test]
fn clustered_surface_cloud_matches_brute_force() {
    // A table-like sheet plus dense blobs, as depth cameras produce.
    let mut rng = SplitMix64::new(2);
    let mut pts: Vec<[f32; 3]> = (0..6000)
        .map(|_| [rng.next_f64() as f32, rng.next_f64() as f32, 0.0])
        .collect();
    for c in 0..5 {
        let centre = [0.2 * c as f32, 0.5, 0.1];
        for _ in 0..500 {
            pts.push([0, 1, 2].map(|a| centre[a] + 0.01 * (rng.next_f64() as f32 - 0.5)));
        }
    }
    let queries: Vec<_> = pts.iter().step_by(13).copied().collect();
    check(&pts, &queries, 16);
}

#[test]
fn degenerate_clouds_are_exact() {
    // All points equal: ties broken by index → 0..k.
    let pts = vec![[0.3f32, -0.2, 1.0]; 300];
    let mut g = KnnGrid::with_capacity(300);
    g.build(&pts).unwrap();
    let (mut idx, mut d2) = (vec![0u32; 16], vec![0f32; 16]);
    assert_eq!(g.knn(pts[5], 16, &mut idx, &mut d2), 16);
    assert_eq!(idx, (0..16).collect::<Vec<u32>>());
    assert_eq!(g.nearest([5.0, 5.0, 5.0]).unwrap().0, 0);

    // Huge count in one cell: a dense cluster next to far outliers.
    let mut rng = SplitMix64::new(3);
    let mut pts = uniform(&mut rng, 3000, 0.0, 1e-3);
    pts.push([1000.0, 1000.0, 1000.0]);
    pts.push([-500.0, 0.0, 20.0]);
    let queries: Vec<_> = pts
        .iter()
        .step_by(37)
        .copied()
        .chain([[999.0, 999.0, 999.0]])
        .collect();
    check(&pts, &queries, 16);

    // Collinear points (zero extent in two axes), fewer points than k.
    let line: Vec<[f32; 3]> = (0..10).map(|i| [i as f32 * 0.1, 2.0, 2.0]).collect();
    check(&line, &[[0.55, 2.0, 2.0], [-1.0, 0.0, 0.0]], 16);
}

#[test]
fn bad_input_is_an_error() {
    let mut g = KnnGrid::with_capacity(4);
    assert!(g.build(&[[0.0, f32::NAN, 0.0]]).is_err());
    assert!(g.build(&[[f32::INFINITY, 0.0, 0.0]]).is_err());
    assert!(g.build(&[[0.0; 3]; 5]).is_err());
    g.build(&[]).unwrap();
    assert!(g.nearest([0.0; 3]).is_none());
}

#[test]
fn random_shapes_and_sizes_build_and_match() {
    // Anisotropic boxes of random extent and count, including thin slabs whose cell
    // counts sit at rounding boundaries.
    let mut rng = SplitMix64::new(99);
    for case in 0..60 {
        let n = 1 + rng.below(700);
        let ext = [0; 3].map(|_: i32| 10f32.powf(rng.next_f64() as f32 * 6.0 - 4.0));
        let pts: Vec<[f32; 3]> = (0..n)
            .map(|_| [0, 1, 2].map(|a| ext[a] * rng.next_f64() as f32 + case as f32))
            .collect();
        let queries: Vec<_> = pts.iter().step_by(17).copied().collect();
        check(&pts, &queries, 1 + case % 20);
    }
}

#[test]
fn block_cached_nearest_member_is_exact() {
    use hdvpd_runtime::neighbors::NearestCache;
    let mut rng = SplitMix64::new(17);
    // Random volume, a thin surface with a dense cluster (blocks overflowing the
    // cache), all-equal points, and a cluster with far outliers.
    let mut clouds = vec![uniform(&mut rng, 4000, -1.0, 1.0)];
    let mut surface: Vec<[f32; 3]> = (0..6000)
        .map(|_| {
            [
                rng.next_f64() as f32,
                rng.next_f64() as f32,
                0.01 * rng.next_f64() as f32,
            ]
        })
        .collect();
    surface.extend(uniform(&mut rng, 3000, 0.4, 0.41));
    clouds.push(surface);
    clouds.push(vec![[0.3, -0.2, 1.0]; 500]);
    let mut outliers = uniform(&mut rng, 3000, 0.0, 1e-3);
    outliers.extend([[1000.0, 1000.0, 1000.0], [-500.0, 0.0, 20.0]]);
    clouds.push(outliers);
    for (c, pts) in clouds.iter().enumerate() {
        let mut grid = KnnGrid::with_capacity(pts.len());
        grid.build(pts).unwrap();
        // Every 4th point is a member, ids in point order (like anchor slots), then
        // looked up per slot of the cell order.
        let mut member = vec![u32::MAX; pts.len()];
        let mut subset = Vec::new();
        for i in (0..pts.len()).step_by(4) {
            member[i] = subset.len() as u32;
            subset.push(pts[i]);
        }
        let member: Vec<u32> = grid
            .cell_order()
            .iter()
            .map(|&i| member[i as usize])
            .collect();
        let mut plain = KnnGrid::with_occupancy(subset.len(), 2.0);
        plain.build(&subset).unwrap();
        // The runtime's capacity (scratch.rs NEAREST_BLOCK): 3×3×3 cells of ~8 points.
        let mut cache = NearestCache::new(1024);
        // Queries in the point grid's order (the runtime's case), then random ones,
        // far outside ones and exact duplicates of points.
        let mut queries: Vec<[f32; 3]> =
            grid.cell_order().iter().map(|&i| pts[i as usize]).collect();
        queries.extend(uniform(&mut rng, 500, -1.5, 1.5));
        queries.extend([[5000.0, 0.0, 0.0], [0.3, -0.2, 1.0]]);
        // The CPU's SIMD set (AVX-512 or AVX2 where present) and the portable code.
        for portable in [false, true] {
            grid.set_portable(portable);
            plain.set_portable(portable);
            cache.reset();
            let mut answered = 0;
            for q in &queries {
                if let Some(got) = grid.nearest_member_cached(*q, &member, &mut cache) {
                    let want = plain.nearest(*q);
                    assert_eq!(Some(got), want, "cloud {c} query {q:?} portable {portable}");
                    answered += 1;
                }
            }
            if c < 2 {
                assert!(
                    answered * 2 > queries.len(),
                    "cloud {c}: blocks answered {answered}"
                );
            }
        }
    }
}

/// The AVX-512 kernels (the ring search's vector selection, and for k ≥ 8 the batch
/// selection over blocks) give the portable kernels' answers bit for bit — indices
/// and distances — on random, clustered, duplicated, dense and degenerate clouds.
#[test]
#[cfg_attr(not(hdvpd_host_avx512), ignore = "needs AVX-512 (this CPU lacks it)")]
fn simd_selection_gives_the_portable_answers() {
    assert!(
        hdvpd_runtime::kernels::avx512_available(),
        "the CPU has AVX-512 but the runtime does not use it"
    );
    same_answers_as_portable(KernelSet::Avx512);
}

/// The AVX2 batch selection (k ≥ 8; forced on an AVX-512 CPU too) gives the portable
/// kernels' answers bit for bit on the same clouds.
#[test]
#[cfg_attr(
    not(hdvpd_host_avx2),
    ignore = "needs AVX2 + FMA + POPCNT (this CPU lacks them)"
)]
fn avx2_selection_gives_the_portable_answers() {
    same_answers_as_portable(KernelSet::Avx2Fma);
}

fn same_answers_as_portable(set: KernelSet) {
    let mut rng = SplitMix64::new(9);
    let mut clouds = vec![uniform(&mut rng, 3000, -1.0, 1.0)];
    // A thin surface with many exact duplicates (ties broken by index).
    let mut surface = uniform(&mut rng, 2000, 0.0, 0.5);
    surface
        .iter_mut()
        .for_each(|p| p[2] = (p[2] * 8.0).round() * 1e-3);
    surface.extend_from_within(..700);
    clouds.push(surface);
    clouds.push(vec![[0.25; 3]; 40]);
    clouds.push(uniform(&mut rng, 5, -1.0, 1.0));
    // A dense knot (more points in one block than the batch selection holds) in a
    // sparse cloud, and a grid of exactly equal distances (many ties at the k-th).
    let mut knot = uniform(&mut rng, 1500, -1.0, 1.0);
    knot.extend(uniform(&mut rng, 1500, 0.1, 0.1005));
    clouds.push(knot);
    let lattice: Vec<[f32; 3]> = (0..1000)
        .map(|i| {
            [
                (i % 10) as f32 * 0.125,
                (i / 10 % 10) as f32 * 0.125,
                (i / 100) as f32 * 0.125,
            ]
        })
        .collect();
    clouds.push(lattice);
    for pts in &clouds {
        let mut grid = KnnGrid::with_capacity(pts.len());
        grid.build(pts).unwrap();
        let mut queries: Vec<_> = pts.iter().step_by(5).copied().collect();
        queries.extend(uniform(&mut rng, 50, -3.0, 3.0));
        for k in [1, 2, 7, 8, 12, 15, 16] {
            let (mut ia, mut da) = ([0u32; 16], [0f32; 16]);
            let (mut ib, mut db) = ([0u32; 16], [0f32; 16]);
            for q in &queries {
                grid.set_kernel_set(set);
                let m = grid.knn(*q, k, &mut ia, &mut da);
                grid.set_portable(true);
                assert_eq!(m, grid.knn(*q, k, &mut ib, &mut db));
                assert_eq!(ia[..m], ib[..m], "k {k}, query {q:?}: indices");
                let bits = |d: &[f32]| d.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&da[..m]), bits(&db[..m]), "k {k}, query {q:?}");
            }
        }
    }
}
