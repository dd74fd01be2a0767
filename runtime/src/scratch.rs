//! Per-thread scratch, sized once, on cache lines (tile rows; see `crate::aligned`). A pool task gets its thread index, unique among
//! concurrently running tasks, and uses that slot.

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::aligned::AlignedVec;
use crate::neighbors::NearestCache;

/// Points a nearest-anchor block may scan (27 cells of ~8 points, with room for
/// dense regions; larger blocks take the plain query).
const NEAREST_BLOCK: usize = 1024;

/// `n` default values whose pages are all resident: `vec![0; n]` comes from calloc, whose
/// zero pages are mapped on first touch, so a buffer sized for the worst case faults
/// the first time a call reaches further into it (a page fault in a control loop's
/// steady state). One volatile write per 4 KiB page makes it resident at construction.
pub fn resident_vec<T: Copy + Default>(n: usize) -> Vec<T> {
    let mut v = vec![T::default(); n];
    let per_page = (4096 / std::mem::size_of::<T>().max(1)).max(1);
    for i in (0..n).step_by(per_page) {
        // SAFETY: `i < n`, so the pointer is in bounds, aligned and writable; volatile
        // so that the store of the value already there is not elided.
        unsafe { std::ptr::write_volatile(v.as_mut_ptr().add(i), T::default()) };
    }
    v
}

/// One value of `T` per pool thread, indexed by the thread index a [`crate::parallel::ThreadPool`]
/// task receives; slots are made once at construction.
pub struct PerThread<T> {
    slots: Vec<UnsafeCell<T>>,
    /// Set while [`crate::parallel::run_with_scratch`] hands the slots out, so that a
    /// second such call on the same scratch (nested in a task, or on another thread's
    /// pool) panics instead of handing a slot out twice.
    lent: AtomicBool,
}

// SAFETY: a slot is only accessed by the one task that runs on that thread index at a
// time (the `ThreadPool::run` contract), and `T: Send` lets that task's thread use it.
unsafe impl<T: Send> Sync for PerThread<T> {}

impl<T> PerThread<T> {
    /// `threads` slots, each made by `make` (called once per slot, in order).
    pub fn new(threads: usize, mut make: impl FnMut() -> T) -> Self {
        PerThread {
            slots: (0..threads).map(|_| UnsafeCell::new(make())).collect(),
            lent: AtomicBool::new(false),
        }
    }

    /// # Safety
    /// No other reference to slot `thread` may be live while the returned one is:
    /// `thread` is the index a pool passed to the running task, every concurrent user
    /// of this scratch runs on that same pool, and the reference does not outlive the
    /// task. (The safe way: [`crate::parallel::run_with_scratch`].)
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn get(&self, thread: usize) -> &mut T {
        &mut *self.slots[thread].get()
    }

    /// Slot `thread`, through the unique borrow of the whole set: for sequential work
    /// outside any pool task.
    pub fn get_mut(&mut self, thread: usize) -> &mut T {
        self.slots[thread].get_mut()
    }

    /// Marks the slots as handed out until the guard drops.
    ///
    /// # Panics
    /// If they are handed out already.
    pub(crate) fn lend(&self) -> Lent<'_> {
        let was = self.lent.swap(true, Ordering::Acquire);
        assert!(!was, "per-thread scratch handed out twice at once");
        Lent(&self.lent)
    }
}

/// While alive, the slots of one [`PerThread`] are handed out (see [`PerThread::lend`]).
pub(crate) struct Lent<'a>(&'a AtomicBool);

impl Drop for Lent<'_> {
    fn drop(&mut self) {
        self.0.store(false, Ordering::Release);
    }
}

/// Float scratch vectors of one thread.
pub struct Scratch {
    /// Float scratch, `floats` values long (see [`Scratch::new`]).
    pub a: AlignedVec<f32>,
    /// Float scratch, `floats` values long (see [`Scratch::new`]).
    pub b: AlignedVec<f32>,
    /// Float scratch, `floats` values long (see [`Scratch::new`]).
    pub c: AlignedVec<f32>,
    /// bf16 activations between bf16 matmuls (twice as many values as `a`: an
    /// MLP's input and hidden rows).
    pub h16: AlignedVec<u16>,
    /// Neighbour indices, `neighbors` long.
    pub idx: Vec<u32>,
    /// Neighbour squared distances, `neighbors` long.
    pub d2: Vec<f32>,
    /// The last nearest-anchor block (reset per task).
    pub nearest: NearestCache,
}

impl Scratch {
    /// `neighbors`: room for that many (index, distance²) pairs.
    pub fn new(floats: usize, neighbors: usize) -> Self {
        Scratch {
            a: AlignedVec::zeroed(floats),
            b: AlignedVec::zeroed(floats),
            c: AlignedVec::zeroed(floats),
            h16: AlignedVec::zeroed(2 * floats),
            idx: vec![0; neighbors],
            d2: vec![0.0; neighbors],
            nearest: NearestCache::new(NEAREST_BLOCK),
        }
    }
}
