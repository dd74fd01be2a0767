//! Times the renderer's per-sample 16-NN on the bench scene (131072 particles from
//! `render::bench::encoded_scene`, rig camera 0): `KnnGrid::knn` per sample vs
//! `RayKnn` along each ray, one thread (CPU time: the machine may be shared), same
//! samples, answers compared. `KSET=avx2|portable` caps the grid's kernel set.
//! `cargo run --release -p hdvpd-runtime --example ray_knn_timing -- WEIGHTS [H W]`

use hdvpd_runtime::encode::rig_camera;
use hdvpd_runtime::kernels::KernelSet;
use hdvpd_runtime::measure::process_cpu_seconds;
use hdvpd_runtime::neighbors::{KnnGrid, RayKnn};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::bench::encoded_scene;
use hdvpd_runtime::render::{SampleParams, SamplePlacement};
use hdvpd_runtime::Weights;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let w = Weights::load(std::path::Path::new(&args[1])).expect("weights");
    let h: usize = args.get(2).map_or(120, |v| v.parse().expect("H"));
    let wd: usize = args.get(3).map_or(160, |v| v.parse().expect("W"));
    let pool = ThreadPool::new(2);
    let (x, _f) = encoded_scene(&pool, &w, 131072).expect("scene");
    let r = &w.config().renderer;
    let params = SampleParams {
        near: r.near,
        far: r.far,
        step: r.step,
        offset: 0.5,
        max_samples: r.max_samples,
    };
    let mut placement = SamplePlacement::with_capacity(r.cell, 1 << 24);
    placement.build(&x).expect("placement");
    let occupancy: f32 = std::env::var("OCC")
        .map_or(hdvpd_runtime::neighbors::DEFAULT_OCCUPANCY, |v| {
            v.parse().expect("OCC")
        });
    let mut grid = KnnGrid::with_occupancy(x.len(), occupancy);
    // KSET=avx2|portable caps the kernel set (what a CPU without AVX-512 runs).
    match std::env::var("KSET").as_deref() {
        Ok("avx2") => grid.set_kernel_set(KernelSet::Avx2Fma),
        Ok("portable") => grid.set_kernel_set(KernelSet::Portable),
        Ok(other) => panic!("KSET={other}: expected avx2 or portable"),
        Err(_) => {}
    }
    grid.build(&x).expect("grid");
    let cam = rig_camera(0, h, wd);
    // Samples of every ray, with the ray's ahead offset.
    let mut rays: Vec<(Vec<[f32; 3]>, [f32; 3])> = Vec::new();
    let mut ks = vec![0u32; r.max_samples];
    for p in 0..h * wd {
        let (o, d) = cam.ray(p % wd, p / wd);
        let n = placement.place(o, d, &params, &mut ks);
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let ahead = d.map(|v| v / norm * 4.0 * r.step * norm);
        let qs = ks[..n]
            .iter()
            .map(|&k| {
                let t = params.t(k as usize);
                [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]
            })
            .collect();
        rays.push((qs, ahead));
    }
    let samples: usize = rays.iter().map(|r| r.0.len()).sum();
    let (mut i1, mut d1) = ([0u32; 16], [0f32; 16]);
    let (mut i2, mut d2) = ([0u32; 16], [0f32; 16]);
    let mut check = 0u64;
    for round in 0..3 {
        let t = process_cpu_seconds();
        for (qs, _) in &rays {
            for &q in qs {
                grid.knn(q, 16, &mut i1, &mut d1);
                check = check.wrapping_add(i1[15] as u64);
            }
        }
        let grid_s = process_cpu_seconds() - t;
        let mut ray = RayKnn::with_capacity(hdvpd_runtime::neighbors::DEFAULT_RAY_CANDIDATES);
        let t = process_cpu_seconds();
        for (qs, ahead) in &rays {
            for &q in qs {
                ray.knn(&grid, q, *ahead, 16, &mut i2, &mut d2);
                check = check.wrapping_add(i2[15] as u64);
            }
        }
        let ray_s = process_cpu_seconds() - t;
        println!(
            "round {round}: {samples} samples: KnnGrid::knn {:.3} µs/sample, RayKnn {:.3} µs/sample ({:.1}×); {:?}",
            grid_s * 1e6 / samples as f64,
            ray_s * 1e6 / samples as f64,
            grid_s / ray_s,
            ray.stats
        );
    }
    // Same answers.
    let mut ray = RayKnn::with_capacity(hdvpd_runtime::neighbors::DEFAULT_RAY_CANDIDATES);
    for (qs, ahead) in &rays {
        for &q in qs {
            grid.knn(q, 16, &mut i1, &mut d1);
            ray.knn(&grid, q, *ahead, 16, &mut i2, &mut d2);
            if (i1, d1) != (i2, d2) {
                let want = hdvpd_runtime::neighbors::brute_force_knn(&x, q, 16);
                panic!("different answers at {q:?}: grid {i1:?}, ray {i2:?}, brute force {want:?}");
            }
        }
    }
    println!("answers identical ({check})");
}
