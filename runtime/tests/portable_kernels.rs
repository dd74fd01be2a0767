//! The portable kernels — what CPUs without AVX-512 run (ARM robot computers, older
//! x86) — against the naive f64 reference, on this machine too: the AVX-512 kernels
//! are switched off for the whole process (its own test binary, so no other test
//! sees the switch). Same bound as `dynamics_step.rs` (normalized error ≤ 1e-5).

mod common;

use common::check_against_reference;
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::kernels::{avx512_available, set_portable_kernels};

fn portable() {
    set_portable_kernels(true);
    assert!(!avx512_available());
}

#[test]
fn portable_interlacer_matches_reference() {
    portable();
    check_against_reference(
        ModelConfig::preset(Preset::Paper, Variant::Interlacer),
        700,
        12,
    );
}

#[test]
fn portable_performer_pct_matches_reference() {
    portable();
    check_against_reference(
        ModelConfig::preset(Preset::Small, Variant::PerformerPct),
        500,
        13,
    );
}

#[test]
fn portable_gnn_matches_reference() {
    portable();
    check_against_reference(ModelConfig::preset(Preset::Small, Variant::Gnn), 500, 14);
}
