//! Constructors refuse absurd sizes with typed errors before allocating anything
//! (these used to abort with "capacity overflow" or "memory allocation failed").

use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::encode::Encoder;
use hdvpd_runtime::error::{Error, InputError};
use hdvpd_runtime::limits::set_memory_limit;
use hdvpd_runtime::render::{Renderer, DEFAULT_GRID_CELLS};
use hdvpd_runtime::{Dynamics, Weights};

fn too_large(r: Result<impl Sized, Error>) -> String {
    match r {
        Err(Error::Input(e @ InputError::TooLarge { .. })) => e.to_string(),
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("accepted"),
    }
}

#[test]
fn sizes_and_memory_are_checked_before_allocation() {
    // One test: the memory limit is process-wide.
    let w = Weights::init(
        &ModelConfig::preset(Preset::Small, Variant::Interlacer),
        0,
        true,
    );
    let e = too_large(Dynamics::new(&w, 1 << 62, 2));
    assert!(e.contains("capacity"), "{e}");
    let e = too_large(Dynamics::new(&w, 1_000_000_000_000, 2));
    assert!(e.contains("16777216"), "{e}");
    let e = too_large(Dynamics::new(&w, 1024, 1_000_000_000_000));
    assert!(e.contains("threads"), "{e}");
    let e = too_large(Renderer::try_new(&w, 1 << 62, 2, DEFAULT_GRID_CELLS));
    assert!(e.contains("renderer particles"), "{e}");
    let e = too_large(Encoder::try_new(&w, 48, 64, 2, 1 << 62, 2));
    assert!(e.contains("encoder particles"), "{e}");
    assert!(Encoder::try_new(&w, 60_000, 60_000, 2, 100, 2).is_err());
    assert!(
        Encoder::try_new(&w, 48, 60, 2, 100, 2).is_err(),
        "not a multiple of 8"
    );

    set_memory_limit(Some(64 << 20));
    let e = Dynamics::new(&w, 1 << 20, 2).err().expect("over the limit");
    assert!(
        matches!(e, Error::Input(InputError::Memory { limit, .. }) if limit == 64 << 20),
        "{e}"
    );
    assert!(e.to_string().contains("HDVPD_MEMORY_LIMIT"), "{e}");
    assert!(Encoder::try_new(&w, 8192, 8192, 4, 1000, 2).is_err());
    // Normal sizes fit.
    Dynamics::new(&w, 4096, 2).unwrap();
    Encoder::try_new(&w, 240, 320, 2, 4096, 2).unwrap();
    Renderer::try_new(&w, 4096, 2, 1 << 20).unwrap();
    set_memory_limit(None);
}

/// An anchor's row holds at most 64 neighbours, kinematic ones included (the edge
/// stage's logits live on the stack): a config asking more is refused by name.
#[test]
fn rows_longer_than_64_neighbours_are_refused() {
    let mut c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    c.dynamics.neighbors = 60;
    c.dynamics.kinematic_neighbors = 5;
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("kinematic_neighbors") && e.contains("64"), "{e}");
    c.dynamics.kinematic_neighbors = 4;
    c.validate().unwrap();
    let w = Weights::init(&c, 0, true);
    Dynamics::new(&w, 1024, 1).unwrap();
}
