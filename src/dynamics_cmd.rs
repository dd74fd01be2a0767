//! `hdvpd dynamics`: one step from a state file, for checking the runtime against any
//! other implementation. Input tensors (f32): `x_prev [N,3]`, `f_prev [N,F]`,
//! `x_last [N,3]`, `f_last [N,F]`, `skeleton [3,26,3]`; optional anchors
//! `anchors_prev`, `anchors_last`, `anchors_trunk` (U32/I32/I64). Output: `x_next`,
//! `f_next` and the sorted anchors used.

use std::collections::HashMap;
use std::path::Path;

use hdvpd_runtime::dynamics::{AnchorChoice, Runtime, Skeleton, StepInput};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::tensor_file::{self, read_f32, read_indices, MappedFile, TensorData, TensorOut};
use hdvpd_runtime::Weights;

type CliResult = Result<(), Box<dyn std::error::Error>>;

fn points(name: &str, shape: &[usize], v: Vec<f32>) -> Result<Vec<[f32; 3]>, String> {
    if shape.len() != 2 || shape[1] != 3 {
        return Err(format!("`{name}` has shape {shape:?}, expected [N, 3]"));
    }
    Ok(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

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
    let (st, _) = file.parse()?;
    let get = |name: &str| read_f32(&st, name);
    let (sx, x_prev) = get("x_prev")?;
    let x_prev = points("x_prev", &sx, x_prev)?;
    let (sx, x_last) = get("x_last")?;
    let x_last = points("x_last", &sx, x_last)?;
    let n = x_last.len();
    let (sf, f_prev) = get("f_prev")?;
    let (sl, f_last) = get("f_last")?;
    for (name, s) in [("f_prev", &sf), ("f_last", &sl)] {
        if s != &[x_prev.len(), f] && s != &[n, f] {
            return Err(format!("`{name}` has shape {s:?}, expected [{n}, {f}]").into());
        }
    }
    let (ss, skel) = get("skeleton")?;
    if ss != [3, 26, 3] {
        return Err(format!("`skeleton` has shape {ss:?}, expected [3, 26, 3]").into());
    }
    let mut skeletons: [Skeleton; 3] = [[[0.0; 3]; 26]; 3];
    for (i, c) in skel.chunks_exact(3).enumerate() {
        skeletons[i / 26][i % 26] = [c[0], c[1], c[2]];
    }
    let anchors: Vec<Option<Vec<u32>>> = ["anchors_prev", "anchors_last", "anchors_trunk"]
        .iter()
        .map(|name| read_indices(&st, name).map(|o| o.map(|(_, v)| v)))
        .collect::<Result<_, _>>()?;
    let choice = match (&anchors[0], &anchors[1], &anchors[2]) {
        (Some(prev), Some(last), Some(trunk)) => AnchorChoice::Given { prev, last, trunk },
        (None, None, None) => AnchorChoice::Seeded(seed),
        _ => {
            return Err(
                "give all three of anchors_prev, anchors_last, anchors_trunk, or none".into(),
            )
        }
    };
    let mut rt = Runtime::new(&w, n, threads)?;
    rt.set_matmul_precision(precision)?;
    let mut x_next = vec![[0f32; 3]; n];
    let mut f_next = vec![0f32; n * f];
    let input = StepInput {
        x_prev: &x_prev,
        f_prev: &f_prev,
        x_last: &x_last,
        f_last: &f_last,
        skeletons: &skeletons,
    };
    let t = std::time::Instant::now();
    rt.step(&input, choice, &mut x_next, &mut f_next)?;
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
            name: "anchors_prev".into(),
            shape: vec![used.prev.len()],
            data: TensorData::U32(used.prev),
        },
        TensorOut {
            name: "anchors_last".into(),
            shape: vec![used.last.len()],
            data: TensorData::U32(used.last),
        },
        TensorOut {
            name: "anchors_trunk".into(),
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
