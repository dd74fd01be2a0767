//! The model's seeding rules (docs/model.md §4.5), in one place for the runtime, the
//! trainer, the planner and the CLI: a step's three anchor sets draw from labelled
//! streams of the step seed, and rollout (and plan) step h from the sequence seed.

use crate::rng::SplitMix64;

/// The three anchor sets of an Interlacer step (the `gnn`'s abstract nodes use the
/// trunk stream).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AnchorSet {
    /// The T−2 particles' Neighbor-Attender.
    Prev,
    /// The T−1 particles' Neighbor-Attender.
    Last,
    /// The merged trunk set `[T−2 | T−1 | kinematic]`.
    Trunk,
}

impl AnchorSet {
    /// The three sets, in the order Prev, Last, Trunk.
    pub const ALL: [AnchorSet; 3] = [AnchorSet::Prev, AnchorSet::Last, AnchorSet::Trunk];

    /// The stream label, also the tensor name of given anchors in a dynamics input file.
    pub const fn label(self) -> &'static str {
        match self {
            AnchorSet::Prev => "anchors_prev",
            AnchorSet::Last => "anchors_last",
            AnchorSet::Trunk => "anchors_trunk",
        }
    }
}

/// Seed of one anchor set's draw in a step seeded `step_seed`.
pub fn anchor_seed(step_seed: u64, set: AnchorSet) -> u64 {
    SplitMix64::derived(step_seed, set.label()).next_u64()
}

/// Step seed of rollout step `h` of a rollout seeded `seed`.
pub fn rollout_step_seed(seed: u64, h: usize) -> u64 {
    SplitMix64::derived(seed, "rollout").next_u64() ^ (h as u64)
}

/// Step seed of step `h` of every candidate of a plan evaluation seeded `seed` (common
/// random numbers: the same for every candidate).
pub fn plan_step_seed(seed: u64, h: usize) -> u64 {
    SplitMix64::derived(seed, "plan").next_u64() ^ (h as u64)
}
