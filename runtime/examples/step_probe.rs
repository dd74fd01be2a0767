//! Fixed workload for profiles and instruction-count comparisons of the dynamics
//! step (`perf record`, `valgrind --tool=callgrind`): paper-preset Interlacer steps
//! and nothing else (no matmul-peak measurement as in `hdvpd bench`).
//! Args: `[N=16384] [threads=1] [steps=1] [f32|bf16]`.
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Runtime};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize, d: usize| args.get(i).map_or(d, |s| s.parse().unwrap());
    let (n, threads, steps) = (arg(0, 16384), arg(1, 1), arg(2, 1));
    let precision: MatmulPrecision = args.get(3).map_or("f32", |s| s).parse().unwrap();
    let c = ModelConfig::preset(Preset::Paper, Variant::Interlacer);
    let w = Weights::init(&c, 0, false);
    let s = table_scene(n, c.feature_dim, 1);
    let mut rt = Runtime::new(&w, n, threads).unwrap();
    rt.set_matmul_precision(precision).unwrap();
    let input = s.step_input();
    let (mut x, mut f) = (vec![[0f32; 3]; n], vec![0f32; n * c.feature_dim]);
    for _ in 0..steps {
        let t = std::time::Instant::now();
        rt.step(&input, AnchorChoice::Seeded(1), &mut x, &mut f)
            .unwrap();
        eprintln!("step {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    }
    println!("{}", x[0][0]);
}
