//! Dynamics: two particle states + robot skeletons → the next particle state
//! (docs/model.md §3–4). `network` packs the layers, `runtime` owns the buffers and runs
//! steps and rollouts.

mod anchor_index;
pub(crate) mod attention;
internal_mod!(flops);
pub(crate) mod gnn;
internal_mod!(kinematic);
pub(crate) mod neighbor_attender;
pub(crate) mod network;
internal_mod!(seeds);
internal_mod!(stages);
internal_mod!(state_file);
internal_mod!(step);

pub use kinematic::Skeleton;
pub use state_file::StateFile;
pub use step::{anchor_count, AnchorChoice, Dynamics, StepInput, UsedAnchors, STAGES};
