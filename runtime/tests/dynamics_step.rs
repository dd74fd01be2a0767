//! The optimized dynamics step against the naive f64 reference (docs/model.md §4), on fresh
//! random inputs, for both attention variants and two widths.
//!
//! Tolerance: normalized error ‖got − ref‖ / ‖ref‖ of the predicted deltas (Δx, Δf)
//! ≤ 1e-5 (observed ~3e-7). The weights are rounded to f16 first (what an f16 file holds), so the
//! only differences are f32 arithmetic and the fast exp/tanh (rel. err < 5e-7).

mod common;

use common::check_against_reference;
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};

#[test]
fn interlacer_small_matches_reference() {
    check_against_reference(
        ModelConfig::preset(Preset::Small, Variant::Interlacer),
        600,
        11,
    );
}

#[test]
fn interlacer_paper_width_matches_reference() {
    // Several Performer tiles (256 rows) and anchor tiles (64 anchors).
    check_against_reference(
        ModelConfig::preset(Preset::Paper, Variant::Interlacer),
        700,
        12,
    );
}

/// The trunk NA's kinematic neighbours (docs/model.md §4.3): rows of s + k, past the
/// fp16 edge kernels' 16 (k = 6), and a row that fits them (s 8 + k 4) at paper width.
#[test]
fn interlacer_with_kinematic_neighbours_matches_reference() {
    let mut c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    c.dynamics.kinematic_neighbors = 6;
    check_against_reference(c, 600, 15);
    let mut c = ModelConfig::preset(Preset::Paper, Variant::Interlacer);
    c.dynamics.neighbors = 8;
    c.dynamics.kinematic_neighbors = 4;
    check_against_reference(c, 700, 16);
}

#[test]
fn performer_pct_matches_reference() {
    check_against_reference(
        ModelConfig::preset(Preset::Paper, Variant::PerformerPct),
        500,
        13,
    );
}

#[test]
fn gnn_matches_reference() {
    check_against_reference(ModelConfig::preset(Preset::Small, Variant::Gnn), 700, 14);
}
