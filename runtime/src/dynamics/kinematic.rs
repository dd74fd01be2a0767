//! Kinematic particles from robot skeletons (docs/model.md §3): the skeletons at T−2, T−1
//! and T give 78 particles, ordered step-major (index = step·26 + joint), each with
//! feature `onehot(joint, 26) ⊕ onehot(step, 3) ⊕ x`.

use crate::config::{KINEMATIC_INPUT, KINEMATIC_PARTICLES, SKELETON_POINTS, SKELETON_STEPS};

/// Skeleton points of one timestep, world frame, metres.
pub type Skeleton = [[f32; 3]; SKELETON_POINTS];

/// Writes the 78 positions and the `[78, 32]` embedding inputs.
pub fn kinematic_particles(
    skeletons: &[Skeleton; SKELETON_STEPS],
    positions: &mut [[f32; 3]],
    features: &mut [f32],
) {
    assert!(positions.len() >= KINEMATIC_PARTICLES);
    assert!(features.len() >= KINEMATIC_PARTICLES * KINEMATIC_INPUT);
    features[..KINEMATIC_PARTICLES * KINEMATIC_INPUT].fill(0.0);
    for (s, skel) in skeletons.iter().enumerate() {
        for (j, p) in skel.iter().enumerate() {
            let i = s * SKELETON_POINTS + j;
            positions[i] = *p;
            let row = &mut features[i * KINEMATIC_INPUT..(i + 1) * KINEMATIC_INPUT];
            row[j] = 1.0;
            row[SKELETON_POINTS + s] = 1.0;
            row[SKELETON_POINTS + SKELETON_STEPS..].copy_from_slice(p);
        }
    }
}
