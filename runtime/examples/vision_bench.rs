//! Quick vision timings with an allocation counter:
//! `cargo run --release -p hdvpd-runtime --example vision_bench -- encode|render H W N ITERS THREADS`.

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::bench::bench_encode;
use hdvpd_runtime::measure::{allocations, CountingAllocator};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::bench::{bench_render, encoded_scene};
use hdvpd_runtime::Weights;

#[global_allocator]
static A: CountingAllocator = CountingAllocator;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let num = |i: usize, d: usize| a.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (h, w, n, iters, threads) = (
        num(2, 240),
        num(3, 320),
        num(4, 65536),
        num(5, 5),
        num(6, 2),
    );
    let cfg = ModelConfig::preset(Preset::Paper, Variant::Interlacer);
    let weights = Weights::init(&cfg, 1, true);
    let pool = ThreadPool::new(threads);
    let count = allocations;
    let row = match a.get(1).map(String::as_str) {
        Some("render") => {
            let (x, f) = encoded_scene(&pool, &weights, n).unwrap();
            bench_render(&pool, &weights, &x, &f, h, w, iters, 0.0, &count).map_err(Into::into)
        }
        _ => bench_encode(
            &pool,
            &weights,
            2,
            h,
            w,
            n,
            iters,
            Default::default(),
            &count,
        ),
    };
    match row {
        Ok(r) => println!("{}", r.to_json()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1)
        }
    }
}
