//! `hdvpd dynamics`: one step from a state file, for checking the runtime against any
//! other implementation. Input tensors (f32): `x_prev [N,3]`, `f_prev [N,F]`,
//! `x_last [N,3]`, `f_last [N,F]`, `skeleton [3,26,3]`; optional anchors
//! `anchors_prev`, `anchors_last`, `anchors_trunk` (U32/I32/I64). Output: `x_next`,
//! `f_next` and the sorted anchors used.

use std::collections::HashMap;
use std::path::Path;

use hdvpd_runtime::dynamics::seeds::AnchorSet;
use hdvpd_runtime::dynamics::{Dynamics, StateFile};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::tensor_file::{self, MappedFile, TensorData, TensorOut};
use hdvpd_runtime::Weights;

type CliResult = Result<(), Box<dyn std::error::Error>>;

pub fn run(
    weights: &Path,
    input: &Path,
    output: &Path,
    seed: u64,
    threads: usize,
    precision: MatmulPrecision,
) -> CliResult {
    hdvpd_runtime::atomic_file::check_target(output)
        .map_err(|e| format!("{}: {e}", output.display()))?;
    let w = Weights::load(weights)?;
    let f = w.config().feature_dim;
    let file = MappedFile::open(input)?;
    let state = StateFile::parse(&input.display().to_string(), file.bytes(), f)?;
    let n = state.x_last.len();
    let mut rt = Dynamics::new(&w, n, threads)?;
    rt.set_matmul_precision(precision)?;
    let mut x_next = vec![[0f32; 3]; n];
    let mut f_next = vec![0f32; n * f];
    let t = std::time::Instant::now();
    rt.step(
        &state.input(),
        state.anchor_choice(seed),
        &mut x_next,
        &mut f_next,
    )?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let used = rt.used_anchors();
    let flat: Vec<f32> = x_next.iter().flatten().copied().collect();
    let tensors = vec![
        TensorOut {
            name: "x_next".into(),
            shape: vec![n, 3],
            data: TensorData::F32(&flat),
        },
        TensorOut {
            name: "f_next".into(),
            shape: vec![n, f],
            data: TensorData::F32(&f_next),
        },
        TensorOut {
            name: AnchorSet::Prev.label().into(),
            shape: vec![used.prev.len()],
            data: TensorData::U32(used.prev),
        },
        TensorOut {
            name: AnchorSet::Last.label().into(),
            shape: vec![used.last.len()],
            data: TensorData::U32(used.last),
        },
        TensorOut {
            name: AnchorSet::Trunk.label().into(),
            shape: vec![used.trunk.len()],
            data: TensorData::U32(used.trunk),
        },
    ];
    let mut meta = HashMap::new();
    meta.insert(
        "variant".to_string(),
        w.config().dynamics.variant.name().to_string(),
    );
    tensor_file::write_tensors(output, &tensors, &meta)?;
    println!(
        "dynamics: {n} particles, variant {}, step {ms:.1} ms (cold: includes first touch of buffers) -> {}",
        w.config().dynamics.variant.name(),
        output.display()
    );
    Ok(())
}
