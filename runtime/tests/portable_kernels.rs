//! The portable kernels — what CPUs without AVX-512 run (ARM robot computers, older
//! x86) — against the naive f64 reference, on this machine too: each test makes the
//! portable [`KernelChoice`] active on its thread, so the runtime it builds runs
//! those kernels (and the tests beside it keep theirs). Same bound as
//! `dynamics_step.rs` (normalized error ≤ 1e-5).

mod common;

use common::check_against_reference;
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::kernels::{avx2_fma_available, avx512_available, KernelChoice, KernelScope};

fn portable() -> KernelScope {
    let scope = KernelChoice::PORTABLE.enter();
    assert!(!avx512_available() && !avx2_fma_available());
    scope
}

#[test]
fn portable_interlacer_matches_reference() {
    let _portable = portable();
    check_against_reference(
        ModelConfig::preset(Preset::Paper, Variant::Interlacer),
        700,
        12,
    );
}

#[test]
fn portable_performer_pct_matches_reference() {
    let _portable = portable();
    check_against_reference(
        ModelConfig::preset(Preset::Small, Variant::PerformerPct),
        500,
        13,
    );
}

#[test]
fn portable_gnn_matches_reference() {
    let _portable = portable();
    check_against_reference(ModelConfig::preset(Preset::Small, Variant::Gnn), 500, 14);
}
