//! Fixed workload for profiles and instruction-count comparisons of the dynamics
//! step (`perf record`, `valgrind --tool=callgrind`): paper-preset Interlacer steps
//! and nothing else (no matmul-peak measurement as in `hdvpd bench`).
//! Args: `[N=16384] [threads=1] [steps=1] [f32|bf16] [ab:half|ab:portable|ab:stream|ab:ahead]`.
//! With `ab:SWITCH` steps alternate between two runtimes in one process, A with the
//! switch off and B with it on (half: fp16 kernels; portable: the portable kernels;
//! stream: streaming stores *off*; ahead: trunk stage 1 ahead), so a busy host's slow
//! phases hit both arms alike; the summary gives each arm's median and the median of
//! the paired differences B − A.
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::kernels::{KernelChoice, MatmulPrecision};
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
    let input = s.step_input();
    let (mut x, mut f) = (vec![[0f32; 3]; n], vec![0f32; n * c.feature_dim]);
    let switch = args
        .get(4)
        .and_then(|s| s.strip_prefix("ab:"))
        .map(str::to_owned);
    let d = KernelChoice::DEFAULT;
    let (choice_a, choice_b) = match switch.as_deref() {
        Some("half") => (KernelChoice { fp16: false, ..d }, d),
        Some("portable") => (d, KernelChoice::PORTABLE),
        Some("stream") => (
            d,
            KernelChoice {
                streaming_stores: false,
                ..d
            },
        ),
        Some("ahead") | None => (d, d),
        Some(other) => panic!("unknown switch {other}"),
    };
    let build = |choice: KernelChoice, ahead: bool| {
        let _choice = choice.enter();
        let mut rt = Dynamics::new(&w, n, threads).unwrap();
        rt.set_matmul_precision(precision).unwrap();
        rt.set_trunk_stage1_ahead(ahead);
        rt
    };
    let ahead_ab = switch.as_deref() == Some("ahead");
    let mut arms = [build(choice_a, !ahead_ab), build(choice_b, true)];
    let mut times = [Vec::new(), Vec::new()];
    for i in 0..steps {
        let arm = i % 2;
        let rt = &mut arms[if switch.is_some() { arm } else { 0 }];
        let t = std::time::Instant::now();
        rt.step(&input, AnchorChoice::Seeded(1), &mut x, &mut f)
            .unwrap();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let tag = if switch.is_some() && arm == 1 {
            " (B)"
        } else {
            ""
        };
        eprintln!("step {ms:.1} ms{tag}");
        if i >= 2 {
            times[arm].push(ms);
        }
    }
    if switch.is_some() {
        let diffs: Vec<f64> = times[1].iter().zip(&times[0]).map(|(b, a)| b - a).collect();
        let med = |v: &[f64]| {
            let mut v = v.to_vec();
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
        };
        eprintln!(
            "A median {:.1} ms, B median {:.1} ms, paired B − A median {:+.1} ms ({} pairs)",
            med(&times[0]),
            med(&times[1]),
            med(&diffs),
            diffs.len()
        );
    }
    println!("{}", x[0][0]);
}
