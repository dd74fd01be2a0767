//! Costs of a rolled-out candidate: the [`Cost`] trait (any `FnMut(&Rolled) -> f32`
//! is one) and the paper's two task costs, [`PushCost`] and [`GraspCost`].
//!
//! A cost reads the last input state and the predicted final state; particle `i` of
//! the prediction is particle `i` of the input moved by the dynamics (the head
//! predicts a displacement per particle), so "the object's particles" selected at the
//! input step (see [`super::select`]) are the same indices in the final state.

use crate::error::InputError;

/// What a cost sees of one candidate.
pub struct Rolled<'a> {
    /// Candidate index in the plan list.
    pub candidate: usize,
    /// The last input state (positions), where selections were made.
    pub initial_x: &'a [[f32; 3]],
    /// The predicted state after the candidate's last step.
    pub final_x: &'a [[f32; 3]],
    /// Its features (`[N, F]`).
    pub final_f: &'a [f32],
}

/// A candidate's cost (lower is better). Called once per evaluated candidate, inside
/// the control loop: it must not allocate (keep scratch in `self`, sized up front).
pub trait Cost {
    /// The candidate's cost; lower is better. Must not allocate.
    fn cost(&mut self, rolled: &Rolled<'_>) -> f32;

    /// Checked once per evaluation before any rollout: can this cost read states of
    /// `particles` particles (e.g. are its selected indices in range)?
    fn check(&self, particles: usize) -> Result<(), InputError> {
        let _ = particles;
        Ok(())
    }
}

impl<F: FnMut(&Rolled<'_>) -> f32> Cost for F {
    fn cost(&mut self, rolled: &Rolled<'_>) -> f32 {
        self(rolled)
    }
}

fn check_selection(what: &str, selection: &[u32], particles: usize) -> Result<(), InputError> {
    if let Some(&i) = selection.iter().find(|&&i| i as usize >= particles) {
        return Err(InputError::Other(format!(
            "{what}: selected particle {i} is out of range for {particles} particles"
        )));
    }
    Ok(())
}

fn nonempty(what: &str, selection: &[u32]) -> Result<(), InputError> {
    if selection.is_empty() {
        return Err(InputError::Other(format!(
            "{what}: the selection holds no particle"
        )));
    }
    Ok(())
}

/// A cost's selection replaced by `selection` and its per-particle scratch sized to
/// it, in the buffers it has (no allocation within their capacity).
fn retarget(own: &mut Vec<u32>, scratch: &mut Vec<f32>, selection: &[u32]) {
    own.clear();
    own.extend_from_slice(selection);
    scratch.clear();
    scratch.resize(selection.len(), 0.0);
}

/// Median of `v` (mean of the two middle values for an even count), reordering `v`;
/// NaN for an empty slice. No allocation (`select_nth_unstable`).
pub fn median_in_place(v: &mut [f32]) -> f32 {
    let n = v.len();
    if n == 0 {
        return f32::NAN;
    }
    let k = n / 2;
    let (lower, mid, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    let mid = *mid;
    if n % 2 == 1 {
        return mid;
    }
    let below = lower.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    0.5 * (below + mid)
}

/// The paper's push cost: `|median displacement of the box particles along the push
/// axis − goal distance|` (metres). The median, not the mean, so that a few particles
/// the model smears (edges, the pusher's fingertips selected by mistake) do not move
/// the estimate.
pub struct PushCost {
    selection: Vec<u32>,
    axis: [f32; 3],
    goal: f32,
    scratch: Vec<f32>,
}

impl PushCost {
    /// `axis` is normalised here (it must be finite and non-zero); `goal` is the signed
    /// distance along it (m).
    pub fn new(selection: Vec<u32>, axis: [f32; 3], goal: f32) -> Result<Self, InputError> {
        nonempty("push cost", &selection)?;
        let axis = Self::unit_axis(axis, goal)?;
        let scratch = vec![0.0; selection.len()];
        Ok(PushCost {
            selection,
            axis,
            goal,
            scratch,
        })
    }

    /// The normalised axis, or an error for a bad axis or goal.
    fn unit_axis(axis: [f32; 3], goal: f32) -> Result<[f32; 3], InputError> {
        let len = axis.iter().map(|a| a * a).sum::<f32>().sqrt();
        if !(len.is_finite() && len > 0.0) || axis.iter().any(|a| !a.is_finite()) {
            return Err(InputError::Other(format!(
                "push cost: axis {axis:?} must be finite and non-zero"
            )));
        }
        if !goal.is_finite() {
            return Err(InputError::Other(format!(
                "push cost: goal distance {goal} must be finite"
            )));
        }
        Ok(axis.map(|a| a / len))
    }

    /// Re-targets this cost as `new(selection.to_vec(), axis, goal)` would make it,
    /// reusing its buffers: no allocation where the cost was made with at least
    /// `selection.len()` particles (the C ABI's planner makes one with room for its
    /// capacity at create). On an error the cost is unchanged.
    pub fn reset(
        &mut self,
        selection: &[u32],
        axis: [f32; 3],
        goal: f32,
    ) -> Result<(), InputError> {
        nonempty("push cost", selection)?;
        self.axis = Self::unit_axis(axis, goal)?;
        self.goal = goal;
        retarget(&mut self.selection, &mut self.scratch, selection);
        Ok(())
    }

    /// Median displacement of the selected particles along the axis (m).
    pub fn displacement(&mut self, initial: &[[f32; 3]], final_x: &[[f32; 3]]) -> f32 {
        for (s, &i) in self.scratch.iter_mut().zip(&self.selection) {
            let (a, b) = (initial[i as usize], final_x[i as usize]);
            *s = (0..3).map(|k| (b[k] - a[k]) * self.axis[k]).sum();
        }
        median_in_place(&mut self.scratch)
    }

    /// The signed goal distance along the axis, in metres.
    pub fn goal(&self) -> f32 {
        self.goal
    }

    /// The selected particles' indices.
    pub fn selection(&self) -> &[u32] {
        &self.selection
    }
}

impl Cost for PushCost {
    fn cost(&mut self, r: &Rolled<'_>) -> f32 {
        (self.displacement(r.initial_x, r.final_x) - self.goal).abs()
    }

    fn check(&self, particles: usize) -> Result<(), InputError> {
        check_selection("push cost", &self.selection, particles)
    }
}

/// The paper's grasp cost: the mean distance (m) of the can's particles to a goal
/// point (the paper: 0.2 m above the table over the can). A lifted can ends near the
/// goal; a missed grasp leaves it on the table, 0.2 m away.
pub struct GraspCost {
    selection: Vec<u32>,
    goal: [f32; 3],
    scratch: Vec<f32>,
}

impl GraspCost {
    /// A cost for the particles `selection` (indices into the last input state) and a goal point
    /// (metres, the particles' frame); an error for an empty selection or a non-finite goal.
    /// Allocates its scratch here.
    pub fn new(selection: Vec<u32>, goal: [f32; 3]) -> Result<Self, InputError> {
        nonempty("grasp cost", &selection)?;
        Self::check_goal(goal)?;
        let scratch = vec![0.0; selection.len()];
        Ok(GraspCost {
            selection,
            goal,
            scratch,
        })
    }

    fn check_goal(goal: [f32; 3]) -> Result<(), InputError> {
        if goal.iter().any(|g| !g.is_finite()) {
            return Err(InputError::Other(format!(
                "grasp cost: goal {goal:?} must be finite"
            )));
        }
        Ok(())
    }

    /// Re-targets this cost as `new(selection.to_vec(), goal)` would make it, reusing
    /// its buffers (no allocation where it was made with at least `selection.len()`
    /// particles). On an error the cost is unchanged.
    pub fn reset(&mut self, selection: &[u32], goal: [f32; 3]) -> Result<(), InputError> {
        nonempty("grasp cost", selection)?;
        Self::check_goal(goal)?;
        self.goal = goal;
        retarget(&mut self.selection, &mut self.scratch, selection);
        Ok(())
    }

    /// Median vertical displacement of the selected particles (m): the predicted
    /// lift, for a success threshold.
    pub fn lift(&mut self, initial: &[[f32; 3]], final_x: &[[f32; 3]]) -> f32 {
        for (s, &i) in self.scratch.iter_mut().zip(&self.selection) {
            *s = final_x[i as usize][2] - initial[i as usize][2];
        }
        median_in_place(&mut self.scratch)
    }

    /// The goal point, in metres.
    pub fn goal(&self) -> [f32; 3] {
        self.goal
    }

    /// The selected particles' indices.
    pub fn selection(&self) -> &[u32] {
        &self.selection
    }
}

impl Cost for GraspCost {
    fn cost(&mut self, r: &Rolled<'_>) -> f32 {
        let mut sum = 0f64;
        for &i in &self.selection {
            let p = r.final_x[i as usize];
            let d2: f32 = (0..3).map(|k| (p[k] - self.goal[k]).powi(2)).sum();
            sum += d2.sqrt() as f64;
        }
        (sum / self.selection.len() as f64) as f32
    }

    fn check(&self, particles: usize) -> Result<(), InputError> {
        check_selection("grasp cost", &self.selection, particles)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_odd_even_and_empty() {
        assert_eq!(median_in_place(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median_in_place(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median_in_place(&mut []).is_nan());
    }

    #[test]
    fn push_cost_is_distance_of_median_displacement_to_goal() {
        let initial = [[0.0; 3], [0.0; 3], [0.0; 3], [1.0, 1.0, 1.0]];
        // Three selected particles moved 0.10, 0.12, 0.50 m along y; the outlier does
        // not move the median. Particle 3 is not selected.
        let final_x = [
            [0.0, 0.10, 0.0],
            [0.0, 0.12, 0.0],
            [0.0, 0.50, 0.0],
            [1.0, -5.0, 1.0],
        ];
        let mut c = PushCost::new(vec![0, 1, 2], [0.0, 2.0, 0.0], 0.1).unwrap();
        let r = Rolled {
            candidate: 0,
            initial_x: &initial,
            final_x: &final_x,
            final_f: &[],
        };
        assert!((c.cost(&r) - 0.02).abs() < 1e-6);
        assert!(c.check(4).is_ok());
        assert!(c.check(2).is_err());
        assert!(PushCost::new(vec![], [0.0, 1.0, 0.0], 0.1).is_err());
        assert!(PushCost::new(vec![0], [0.0; 3], 0.1).is_err());
        assert!(PushCost::new(vec![0], [0.0, 1.0, 0.0], f32::INFINITY).is_err());

        // `reset` makes what `new` makes, and leaves the cost alone on an error.
        let mut other = PushCost::new(vec![3; 4], [1.0, 0.0, 0.0], 0.7).unwrap();
        other.reset(&[0, 1, 2], [0.0, 2.0, 0.0], 0.1).unwrap();
        assert_eq!(other.selection(), c.selection());
        assert_eq!((other.axis, other.goal), (c.axis, c.goal));
        assert_eq!(other.cost(&r), c.cost(&r));
        assert!(other.reset(&[0], [0.0; 3], 0.2).is_err());
        assert!(other.reset(&[], [0.0, 1.0, 0.0], 0.2).is_err());
        assert_eq!((other.selection(), other.goal()), (c.selection(), c.goal()));
    }

    #[test]
    fn grasp_cost_is_mean_distance_to_goal() {
        let initial = [[0.0; 3], [0.0; 3]];
        let lifted = [[0.0, 0.0, 0.2], [0.0, 0.0, 0.2]];
        let missed = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]];
        let mut c = GraspCost::new(vec![0, 1], [0.0, 0.0, 0.2]).unwrap();
        fn c_cost(c: &mut GraspCost, i: &[[f32; 3]], f: &[[f32; 3]]) -> f32 {
            c.cost(&Rolled {
                candidate: 0,
                initial_x: i,
                final_x: f,
                final_f: &[],
            })
        }
        let (a, b) = (
            c_cost(&mut c, &initial, &lifted),
            c_cost(&mut c, &initial, &missed),
        );
        assert!(a.abs() < 1e-6 && (b - 0.2).abs() < 1e-6);
        assert!((c.lift(&initial, &lifted) - 0.2).abs() < 1e-6);

        let mut other = GraspCost::new(vec![0; 3], [1.0; 3]).unwrap();
        other.reset(&[0, 1], [0.0, 0.0, 0.2]).unwrap();
        assert_eq!(c_cost(&mut other, &initial, &missed), b);
        assert!(other.reset(&[0], [f32::NAN; 3]).is_err());
        assert_eq!(other.goal(), [0.0, 0.0, 0.2]);
    }
}
