//! The dynamics state file (`hdvpd dynamics --input`): one step's inputs as f32
//! safetensors tensors `x_prev [N,3]`, `f_prev [N,F]`, `x_last [N,3]`, `f_last [N,F]`,
//! `skeleton [3,26,3]`, and optionally the anchors `anchors_prev`, `anchors_last`,
//! `anchors_trunk` (U32 / I32 / I64; all three or none). One reader for the CLI and the
//! fuzz harness (`tests/fuzz_readers.rs`), so what is fuzzed is what users run.

use super::kinematic::Skeleton;
use super::step::{AnchorChoice, StepInput};
use crate::tensor_file::{parse_bytes, read_f32, read_indices};

/// A parsed state file.
#[derive(Clone, Debug)]
pub struct StateFile {
    /// `x_prev`: positions of state T−2 (metres), one per particle.
    pub x_prev: Vec<[f32; 3]>,
    /// `f_prev`: features of state T−2, row-major `[N, F]`.
    pub f_prev: Vec<f32>,
    /// `x_last`: positions of state T−1 (metres), one per particle.
    pub x_last: Vec<[f32; 3]>,
    /// `f_last`: features of state T−1, row-major `[N, F]`.
    pub f_last: Vec<f32>,
    /// `skeleton`: the robot's skeletons at T−2, T−1 and T.
    pub skeletons: [Skeleton; 3],
    /// `anchors_prev`, `anchors_last`, `anchors_trunk` where the file gives them.
    pub anchors: Option<[Vec<u32>; 3]>,
}

fn points(name: &str, shape: &[usize], v: Vec<f32>) -> Result<Vec<[f32; 3]>, String> {
    if shape.len() != 2 || shape[1] != 3 {
        return Err(format!("`{name}` has shape {shape:?}, expected [N, 3]"));
    }
    Ok(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

impl StateFile {
    /// Parses the bytes of a state file for a model with `feature_dim` features;
    /// `origin` names the file in errors. Shapes are checked here; values (finite,
    /// in range) and anchors (count, bounds) by the runtime's step.
    pub fn parse(origin: &str, bytes: &[u8], feature_dim: usize) -> Result<Self, String> {
        let (st, _) = parse_bytes(origin, bytes).map_err(|e| e.to_string())?;
        let get = |name: &str| read_f32(&st, name).map_err(|e| e.to_string());
        let (sx, x_prev) = get("x_prev")?;
        let x_prev = points("x_prev", &sx, x_prev)?;
        let (sx, x_last) = get("x_last")?;
        let x_last = points("x_last", &sx, x_last)?;
        let (sf, f_prev) = get("f_prev")?;
        let (sl, f_last) = get("f_last")?;
        let f = feature_dim;
        for (name, s, n) in [("f_prev", &sf, x_prev.len()), ("f_last", &sl, x_last.len())] {
            if s != &[n, f] {
                return Err(format!("`{name}` has shape {s:?}, expected [{n}, {f}]"));
            }
        }
        let (ss, skel) = get("skeleton")?;
        if ss != [3, 26, 3] {
            return Err(format!("`skeleton` has shape {ss:?}, expected [3, 26, 3]"));
        }
        let mut skeletons: [Skeleton; 3] = [[[0.0; 3]; 26]; 3];
        for (i, c) in skel.chunks_exact(3).enumerate() {
            skeletons[i / 26][i % 26] = [c[0], c[1], c[2]];
        }
        let given: Vec<Option<Vec<u32>>> = super::seeds::AnchorSet::ALL
            .iter()
            .map(|set| read_indices(&st, set.label()).map(|o| o.map(|(_, v)| v)))
            .collect::<Result<_, _>>()?;
        let anchors = match <[Option<Vec<u32>>; 3]>::try_from(given).expect("three names") {
            [Some(p), Some(l), Some(t)] => Some([p, l, t]),
            [None, None, None] => None,
            _ => {
                return Err(
                    "give all three of anchors_prev, anchors_last, anchors_trunk, or none".into(),
                )
            }
        };
        Ok(StateFile {
            x_prev,
            f_prev,
            x_last,
            f_last,
            skeletons,
            anchors,
        })
    }

    /// The step's inputs.
    pub fn input(&self) -> StepInput<'_> {
        StepInput {
            x_prev: &self.x_prev,
            f_prev: &self.f_prev,
            x_last: &self.x_last,
            f_last: &self.f_last,
            skeletons: &self.skeletons,
        }
    }

    /// The file's anchors, or anchors drawn with `seed` where it gives none.
    pub fn anchor_choice(&self, seed: u64) -> AnchorChoice<'_> {
        match &self.anchors {
            Some([prev, last, trunk]) => AnchorChoice::Given { prev, last, trunk },
            None => AnchorChoice::Seeded(seed),
        }
    }
}
