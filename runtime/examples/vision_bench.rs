//! Quick vision timings with an allocation counter:
//! `cargo run --release -p hdvpd-runtime --example vision_bench -- encode|render H W N ITERS THREADS`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::bench::bench_encode;
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::bench::{bench_render, encoded_scene};
use hdvpd_runtime::Weights;

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
}
#[global_allocator]
static A: Counting = Counting;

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
    let count = || ALLOCS.load(Ordering::Relaxed);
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
