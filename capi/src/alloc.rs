//! The library's allocation counter (feature `count-allocations`, on by default): the
//! runtime's counting allocator (`hdvpd_runtime::measure::CountingAllocator`)
//! installed as the global allocator, so that a C program can check that its control
//! loop makes none after warm-up.

use hdvpd_runtime::measure::CountingAllocator;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Heap allocations (alloc, alloc_zeroed, realloc) by Rust code in this process since
/// it started.
pub(crate) fn allocations() -> u64 {
    hdvpd_runtime::measure::allocations()
}
