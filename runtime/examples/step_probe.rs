//! Fixed workload for instruction-count comparisons of the dynamics step
//! (`valgrind --tool=callgrind`): one paper-preset Interlacer step on 16384 particles,
//! one thread.
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::dynamics::{AnchorChoice, Runtime};
use hdvpd_runtime::synthetic::table_scene;
use hdvpd_runtime::Weights;

fn main() {
    let n = 16384;
    let c = ModelConfig::preset(Preset::Paper, Variant::Interlacer);
    let w = Weights::init(&c, 0, false);
    let s = table_scene(n, c.feature_dim, 1);
    let mut rt = Runtime::new(&w, n, 1).unwrap();
    let input = s.step_input();
    let (mut x, mut f) = (vec![[0f32; 3]; n], vec![0f32; n * c.feature_dim]);
    rt.step(&input, AnchorChoice::Seeded(1), &mut x, &mut f)
        .unwrap();
    println!("{}", x[0][0]);
}
