//! The binary's allocation counter: the runtime's counting allocator, so `bench` can
//! report allocations per step (expected: 0 after warm-up).

pub use hdvpd_runtime::measure::{allocations, CountingAllocator};
