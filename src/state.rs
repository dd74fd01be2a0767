//! Particle states on the command line: the in-memory state, its safetensors file
//! (`x [N,3]`, `f [N,F]`; a dynamics output `x_next`/`f_next` or input
//! `x_last`/`f_last` reads as well), the particle-count check and the CLI's result
//! type. Shared by every command, so the command modules do not import each other.

use std::collections::HashMap;
use std::path::Path;

use hdvpd_runtime::atomic_file::Prepared;
use hdvpd_runtime::config::SKELETON_STEPS;
use hdvpd_runtime::dynamics::{Skeleton, StepInput};
use hdvpd_runtime::limits::MAX_PARTICLES;
use hdvpd_runtime::tensor_file::{self, read_f32, MappedFile, TensorData, TensorOut};

pub type CliResult<T = ()> = Result<T, Box<dyn std::error::Error>>;

/// A particle state in memory.
#[derive(Clone)]
pub struct State {
    pub x: Vec<[f32; 3]>,
    pub f: Vec<f32>,
}

impl State {
    /// `n` particles at the origin with zero features (an output buffer).
    pub fn zeros(n: usize, feature_dim: usize) -> Self {
        State {
            x: vec![[0f32; 3]; n],
            f: vec![0f32; n * feature_dim],
        }
    }

    /// The dynamics input predicting the state after `last` (`prev` one step earlier).
    pub fn step_input<'a>(
        prev: &'a State,
        last: &'a State,
        skeletons: &'a [Skeleton; SKELETON_STEPS],
    ) -> StepInput<'a> {
        StepInput {
            x_prev: &prev.x,
            f_prev: &prev.f,
            x_last: &last.x,
            f_last: &last.f,
            skeletons,
        }
    }
}

/// A state file written and synced beside `path`, not yet renamed over it.
pub fn prepare_state(path: &Path, s: &State, feature_dim: usize) -> CliResult<Prepared> {
    let flat: Vec<f32> = s.x.iter().flatten().copied().collect();
    let n = s.x.len();
    let tensors = vec![
        TensorOut {
            name: "x".into(),
            shape: vec![n, 3],
            data: TensorData::F32(&flat),
        },
        TensorOut {
            name: "f".into(),
            shape: vec![n, feature_dim],
            data: TensorData::F32(&s.f),
        },
    ];
    Ok(tensor_file::prepare_tensors(
        path,
        &tensors,
        &HashMap::new(),
    )?)
}

/// Refuses a particle count outside `min..=MAX_PARTICLES` before anything is
/// allocated or written.
pub fn check_particles(n: usize, min: usize) -> CliResult {
    if n < min || n > MAX_PARTICLES {
        return Err(format!("--particles {n}: need {min}..={MAX_PARTICLES} particles").into());
    }
    Ok(())
}

pub fn load_state(path: &Path, feature_dim: usize) -> CliResult<State> {
    let file = MappedFile::open(path)?;
    let (st, _) = file.parse()?;
    for (xn, fname) in [("x", "f"), ("x_next", "f_next"), ("x_last", "f_last")] {
        let Ok((sx, x)) = read_f32(&st, xn) else {
            continue;
        };
        let (sf, f) = read_f32(&st, fname)?;
        let n = x.len() / 3;
        if sx != [n, 3] || sf != [n, feature_dim] {
            return Err(format!(
                "{}: `{xn}` {sx:?} / `{fname}` {sf:?}, expected [N,3] / [N,{feature_dim}]",
                path.display()
            )
            .into());
        }
        let x = x.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        return Ok(State { x, f });
    }
    Err(format!(
        "{}: no x/f, x_next/f_next or x_last/f_last tensors",
        path.display()
    )
    .into())
}
