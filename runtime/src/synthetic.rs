//! Synthetic particle states for tests and benchmarks: a table-top sheet of points
//! with a box-shaped cluster (what unprojected depth looks like), moving slightly
//! between the two states, and random skeletons above the table.

use crate::dynamics::{Skeleton, StepInput};
use crate::rng::SplitMix64;

/// A synthetic input pair and three skeletons, owned (see [`table_scene`]).
pub struct Scene {
    /// Positions of state T−2 (metres), `[N]`.
    pub x_prev: Vec<[f32; 3]>,
    /// Features of state T−2, row-major `[N, F]`.
    pub f_prev: Vec<f32>,
    /// Positions of state T−1 (metres), `[N]`.
    pub x_last: Vec<[f32; 3]>,
    /// Features of state T−1, row-major `[N, F]`.
    pub f_last: Vec<f32>,
    /// Skeletons at T−2, T−1 and T.
    pub skeletons: [Skeleton; 3],
}

impl Scene {
    /// The scene as the input of one dynamics step.
    pub fn step_input(&self) -> StepInput<'_> {
        StepInput {
            x_prev: &self.x_prev,
            f_prev: &self.f_prev,
            x_last: &self.x_last,
            f_last: &self.f_last,
            skeletons: &self.skeletons,
        }
    }
}

/// A scene of `n` particles with `f` features each, a function of `seed`: every third particle in a
/// 10 cm box at x 0.4–0.5, y 0.5–0.6, z 0.02–0.12 m, the rest on the unit table square (z ≤ 1 cm);
/// state T−1 moves each particle by < 1 cm in x and y; features uniform in [−1, 1]; skeleton joints
/// uniform over [0, 1]² × [0, 0.3] m.
pub fn table_scene(n: usize, f: usize, seed: u64) -> Scene {
    let mut rng = SplitMix64::new(seed);
    let mut u = || rng.next_f64() as f32;
    let x_prev: Vec<[f32; 3]> = (0..n)
        .map(|i| {
            if i % 3 == 0 {
                [0.4 + 0.1 * u(), 0.5 + 0.1 * u(), 0.02 + 0.1 * u()]
            } else {
                [u(), u(), 0.01 * u()]
            }
        })
        .collect();
    let x_last = x_prev
        .iter()
        .map(|p| [p[0] + 0.01 * u(), p[1] - 0.01 * u(), p[2]])
        .collect();
    let f_prev = (0..n * f).map(|_| u() * 2.0 - 1.0).collect();
    let f_last = (0..n * f).map(|_| u() * 2.0 - 1.0).collect();
    let skeletons = [0, 1, 2].map(|_| [[0f32; 3]; 26].map(|_| [u(), u(), 0.3 * u()]));
    Scene {
        x_prev,
        f_prev,
        x_last,
        f_last,
        skeletons,
    }
}
