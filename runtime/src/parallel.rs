//! A fixed pool of worker threads that runs indexed tasks with zero heap allocations
//! per dispatch.
//!
//! Why not rayon: a `ThreadPool::install` from a thread outside the pool pushes a job
//! on crossbeam's injector, which allocates a new block every 63 pushes
//! (measured with rayon 1.12) — a robot's control thread is outside the pool, so
//! "zero allocations per step" would not hold. Here the caller publishes a borrowed
//! closure, every thread (the caller included) pulls task indices from an atomic
//! counter, and the caller waits until all workers have checked out.
//!
//! Determinism: callers make results depend on the task index only (each task writes
//! its own output slice; reductions store per-task partials and combine them in task
//! order), never on which thread ran a task.
//!
//! Panics: a panicking task never leaves the pool waiting or a worker inside a closure
//! that no longer exists. Every thread (caller included) runs its share of tasks under
//! `catch_unwind`; after a panic the remaining tasks are skipped, every worker still
//! checks out, and only then does `run` re-raise the first panic on the caller's thread.
//! The pool stays usable afterwards. Catching costs nothing on the non-panicking path
//! (no allocation: the payload box exists only once a panic has happened).
//!
//! Kernels: every job runs under the caller's active [`KernelChoice`] on every thread
//! (each worker makes it active for the job), so a stage's choice reaches the kernels
//! its tasks call whichever pool runs them.

use std::any::Any;
use std::cell::Cell;
use std::ops::Range;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use crate::kernels::KernelChoice;
use crate::scratch::PerThread;

type Task<'a> = dyn Fn(usize, usize) + Sync + 'a;
type PanicPayload = Box<dyn Any + Send + 'static>;

/// The most threads a pool may have (the caller's included): far above any core count
/// this runtime targets, low enough that a typo (`--threads 1000000`) is an error and
/// not an attempt to spawn a million threads.
pub const MAX_THREADS: usize = 1024;

/// Why a pool could not be built.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PoolError {
    /// The thread count exceeds [`MAX_THREADS`].
    #[error("thread count {threads} is out of range 1..={MAX_THREADS}")]
    ThreadCount {
        /// The thread count asked for.
        threads: usize,
    },
    /// The OS refused to spawn a worker thread.
    #[error("spawning worker thread {id}: {source}")]
    Spawn {
        /// The worker's index (1 ≤ id < threads).
        id: usize,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Pinning a worker to a CPU failed (CPU out of range or refused by the OS).
    #[error("pinning worker thread {id} to CPU {cpu}: {source}")]
    Pin {
        /// The worker's index (1 ≤ id < threads).
        id: usize,
        /// The CPU it was to be pinned to.
        cpu: usize,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Pinning was asked for on a platform other than Linux.
    #[error("pinning threads to CPUs is supported on Linux only")]
    PinUnsupported,
}

/// Erased pointer to the current job; valid only between publish and completion.
#[derive(Clone, Copy)]
struct JobPtr(*const Task<'static>);
// SAFETY: the pointee is `Sync`, and `run` keeps it alive until every worker is done.
unsafe impl Send for JobPtr {}

struct State {
    /// Incremented for each job; workers run a job once per epoch.
    epoch: u64,
    job: Option<JobPtr>,
    tasks: usize,
    /// Workers still busy with the current epoch.
    active: usize,
    /// The first panic a worker caught in the current job.
    panic: Option<PanicPayload>,
    /// The caller's kernel choice, active on every worker for the current job.
    kernels: KernelChoice,
    shutdown: bool,
}

struct Shared {
    state: Mutex<State>,
    wake: Condvar,
    done: Condvar,
    next: AtomicUsize,
    /// Held for the whole of a `run`: one job at a time, whichever thread calls.
    running: Mutex<()>,
}

impl Shared {
    /// The state lock. No user code runs while it is held, so a poisoned lock only
    /// means a panic elsewhere in this module's own bookkeeping; the state is still
    /// consistent, so go on with it.
    fn state(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

thread_local! {
    /// The pool whose task this thread is running (its `Shared` address), or 0.
    static IN_TASK_OF: Cell<usize> = const { Cell::new(0) };
}

/// A fixed-size pool; `threads` counts the calling thread, so `new(2)` spawns one
/// worker and the caller is the second.
pub struct ThreadPool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    threads: usize,
}

impl ThreadPool {
    /// A pool of `threads` threads (0 is taken as 1).
    ///
    /// # Panics
    /// If `threads` exceeds [`MAX_THREADS`] or the OS refuses a thread; use
    /// [`ThreadPool::try_new`] where the count comes from a user.
    pub fn new(threads: usize) -> Self {
        match Self::try_new(threads) {
            Ok(pool) => pool,
            Err(e) => panic!("{e}"),
        }
    }

    /// A pool of `threads` threads (0 is taken as 1), or why it cannot be built.
    pub fn try_new(threads: usize) -> Result<Self, PoolError> {
        if threads > MAX_THREADS {
            return Err(PoolError::ThreadCount { threads });
        }
        let threads = threads.max(1);
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                epoch: 0,
                job: None,
                tasks: 0,
                active: 0,
                panic: None,
                kernels: KernelChoice::DEFAULT,
                shutdown: false,
            }),
            wake: Condvar::new(),
            done: Condvar::new(),
            next: AtomicUsize::new(0),
            running: Mutex::new(()),
        });
        let mut pool = ThreadPool {
            shared,
            workers: Vec::with_capacity(threads - 1),
            threads,
        };
        // The caller runs tasks too: its stack is prefaulted like the workers' (so the
        // thread that creates a pool needs ≥ 256 KiB of free stack; Rust and pthread
        // defaults are 2–8 MiB).
        prefault_stack();
        for id in 1..threads {
            let s = Arc::clone(&pool.shared);
            let handle = std::thread::Builder::new()
                .name(format!("hdvpd-worker-{id}"))
                .stack_size(WORKER_STACK)
                .spawn(move || worker(&s, id))
                .map_err(|source| PoolError::Spawn { id, source })?;
            // On an early return, Drop shuts down and joins the workers spawned so far.
            pool.workers.push(handle);
        }
        Ok(pool)
    }

    /// Number of threads that execute tasks (caller included).
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Pins the pool's workers (threads 1..threads; the calling thread, thread 0 of
    /// every `run`, is the caller's to pin) to CPUs: worker k to `cpus[(k − 1) %
    /// cpus.len()]`, or with `cpus` empty to CPU k (mod the CPUs online), leaving
    /// CPU 0 to the caller. Linux (`pthread_setaffinity_np`); elsewhere
    /// [`PoolError::PinUnsupported`]. No allocation. On an error the workers pinned
    /// before it stay pinned. A pool of one thread has nothing to pin.
    pub fn pin_workers(&self, cpus: &[usize]) -> Result<(), PoolError> {
        #[cfg(target_os = "linux")]
        {
            use std::os::unix::thread::JoinHandleExt;
            // SAFETY: sysconf has no preconditions.
            let online = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1) as usize;
            for (i, w) in self.workers.iter().enumerate() {
                let id = i + 1;
                let cpu = if cpus.is_empty() {
                    id % online
                } else {
                    cpus[i % cpus.len()]
                };
                let err = |source| PoolError::Pin { id, cpu, source };
                if cpu >= libc::CPU_SETSIZE as usize {
                    return Err(err(std::io::Error::from_raw_os_error(libc::EINVAL)));
                }
                // SAFETY: a zeroed cpu_set_t is the empty set; `cpu` < CPU_SETSIZE
                // (checked); the pthread is alive (joined only by Drop).
                let rc = unsafe {
                    let mut set: libc::cpu_set_t = std::mem::zeroed();
                    libc::CPU_SET(cpu, &mut set);
                    libc::pthread_setaffinity_np(
                        w.as_pthread_t(),
                        std::mem::size_of::<libc::cpu_set_t>(),
                        &set,
                    )
                };
                if rc != 0 {
                    return Err(err(std::io::Error::from_raw_os_error(rc)));
                }
            }
            Ok(())
        }
        #[cfg(not(target_os = "linux"))]
        {
            let _ = cpus;
            if self.workers.is_empty() {
                return Ok(());
            }
            Err(PoolError::PinUnsupported)
        }
    }

    /// The CPUs worker `k` (1 ≤ k < threads) may run on (Linux; None elsewhere or
    /// for an index without a worker). Allocates the returned list: for tests and
    /// diagnostics, not for a control loop.
    pub fn worker_cpus(&self, k: usize) -> Option<Vec<usize>> {
        #[cfg(target_os = "linux")]
        {
            use std::os::unix::thread::JoinHandleExt;
            let w = self.workers.get(k.checked_sub(1)?)?;
            // SAFETY: a zeroed cpu_set_t is valid to write into; the pthread is alive.
            let set = unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                let rc = libc::pthread_getaffinity_np(
                    w.as_pthread_t(),
                    std::mem::size_of::<libc::cpu_set_t>(),
                    &mut set,
                );
                if rc != 0 {
                    return None;
                }
                set
            };
            // SAFETY: CPU_ISSET reads the set in bounds.
            Some(
                (0..libc::CPU_SETSIZE as usize)
                    .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
                    .collect(),
            )
        }
        #[cfg(not(target_os = "linux"))]
        {
            let _ = k;
            None
        }
    }

    /// Runs `f(task, thread)` for every task in `0..tasks`, in parallel, and returns
    /// when all are done. `thread` is in `0..threads()` and is unique among the tasks
    /// running at one time, so it can index per-thread scratch.
    ///
    /// Calls from several threads at once run one after the other. If a task panics,
    /// tasks not yet started are skipped and the first panic is re-raised here once
    /// every thread has left `f`.
    ///
    /// # Panics
    /// Re-raises a task's panic; panics if called from inside one of this pool's own
    /// tasks (that would wait for itself).
    pub fn run(&self, tasks: usize, f: &(dyn Fn(usize, usize) + Sync)) {
        if tasks == 0 {
            return;
        }
        let me = Arc::as_ptr(&self.shared) as usize;
        if IN_TASK_OF.with(Cell::get) == me {
            panic!("ThreadPool::run called from inside one of the same pool's tasks");
        }
        if self.threads == 1 || tasks == 1 {
            // Inline: a panic unwinds straight through, no other thread is involved.
            // Thread index 0 is the caller's; hold `running` so that a concurrent
            // `run` from another thread cannot hand index 0 out at the same time.
            let _one = self
                .shared
                .running
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            let _mark = TaskMark::enter(me);
            (0..tasks).for_each(|t| f(t, 0));
            return;
        }
        let _one = self
            .shared
            .running
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        // SAFETY: lifetime erasure; we do not return (or unwind) before every worker
        // has finished with this job (active == 0), so the borrow outlives all uses:
        // the caller's own share runs under catch_unwind, and the wait below has no
        // other way out.
        let ptr = JobPtr(unsafe { std::mem::transmute::<&Task<'_>, *const Task<'static>>(f) });
        self.shared.next.store(0, Ordering::Relaxed);
        {
            let mut st = self.shared.state();
            st.epoch += 1;
            st.job = Some(ptr);
            st.tasks = tasks;
            st.active = self.threads - 1;
            st.panic = None;
            st.kernels = KernelChoice::active();
        }
        self.shared.wake.notify_all();
        let mine = {
            let _mark = TaskMark::enter(me);
            catch_unwind(AssertUnwindSafe(|| drain(&self.shared.next, tasks, f, 0)))
        };
        if mine.is_err() {
            cancel(&self.shared.next, tasks);
        }
        let worker_panic = {
            let mut st = self.shared.state();
            while st.active > 0 {
                st = self.shared.done.wait(st).unwrap_or_else(|e| e.into_inner());
            }
            st.job = None;
            st.panic.take()
        };
        // Every worker has left `f`: unwinding past this frame is now safe.
        if let Err(payload) = mine {
            resume_unwind(payload);
        }
        if let Some(payload) = worker_panic {
            resume_unwind(payload);
        }
    }
}

/// Marks the current thread as running one of a pool's tasks, until dropped (also
/// when a task unwinds).
struct TaskMark(usize);

impl TaskMark {
    fn enter(pool: usize) -> Self {
        TaskMark(IN_TASK_OF.with(|c| c.replace(pool)))
    }
}

impl Drop for TaskMark {
    fn drop(&mut self) {
        IN_TASK_OF.with(|c| c.set(self.0));
    }
}

fn drain(next: &AtomicUsize, tasks: usize, f: &Task<'_>, thread: usize) {
    loop {
        let t = next.fetch_add(1, Ordering::Relaxed);
        if t >= tasks {
            break;
        }
        f(t, thread);
    }
}

/// Makes every thread's next fetch see the job as exhausted (tasks not yet started
/// are skipped). `tasks` plus one increment per thread and task cannot overflow.
fn cancel(next: &AtomicUsize, tasks: usize) {
    next.fetch_max(tasks, Ordering::Relaxed);
}

/// Stack a worker touches at start: the deepest task (kNN fallbacks, kernels with
/// stack tiles) stays far below it, so no task faults in a fresh stack page later
/// (a page fault in a control loop's steady state).
/// The creating thread (which also runs tasks) needs at least this much stack free.
const PREFAULT_STACK: usize = 256 * 1024;

/// Workers' stack size (Rust's default, stated: the prefault must fit in it).
const WORKER_STACK: usize = 2 * 1024 * 1024;

/// Writes `PREFAULT_STACK` bytes of this thread's stack, making those pages resident.
#[inline(never)]
fn prefault_stack() {
    let mut probe = [0u8; PREFAULT_STACK];
    for i in (0..PREFAULT_STACK).step_by(4096) {
        // SAFETY: `i` is in bounds of the local array; volatile so the writes stay.
        unsafe { std::ptr::write_volatile(probe.as_mut_ptr().add(i), 1) };
    }
    std::hint::black_box(&probe);
}

fn worker(shared: &Shared, id: usize) {
    prefault_stack();
    let mut seen = 0u64;
    let me = shared as *const Shared as usize;
    loop {
        let (job, tasks, kernels) = {
            let mut st = shared.state();
            while st.epoch == seen && !st.shutdown {
                st = shared.wake.wait(st).unwrap_or_else(|e| e.into_inner());
            }
            if st.shutdown {
                return;
            }
            seen = st.epoch;
            match st.job {
                Some(job) => (job, st.tasks, st.kernels),
                // Unreachable: `run` publishes the job with the epoch. Check out anyway.
                None => {
                    st.active -= 1;
                    if st.active == 0 {
                        shared.done.notify_one();
                    }
                    continue;
                }
            }
        };
        // SAFETY: see `run`; the job stays alive until we decrement `active`, which
        // happens below whether or not the task panics.
        let f: &Task<'_> = unsafe { &*job.0 };
        let outcome = {
            let _mark = TaskMark::enter(me);
            let _kernels = kernels.enter();
            catch_unwind(AssertUnwindSafe(|| drain(&shared.next, tasks, f, id)))
        };
        if outcome.is_err() {
            cancel(&shared.next, tasks);
        }
        let mut st = shared.state();
        if let Err(payload) = outcome {
            if st.panic.is_none() {
                st.panic = Some(payload);
            }
        }
        st.active -= 1;
        if st.active == 0 {
            shared.done.notify_one();
        }
    }
}

impl Drop for ThreadPool {
    fn drop(&mut self) {
        self.shared.state().shutdown = true;
        self.shared.wake.notify_all();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// A slice that tasks write disjoint parts of. The pool's tasks each own a range
/// (by task index), which the borrow checker cannot see through a shared closure.
pub struct SharedMut<'a, T> {
    ptr: *mut T,
    len: usize,
    _life: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: access is to disjoint ranges only (caller contract of `range`).
unsafe impl<T: Send> Sync for SharedMut<'_, T> {}
unsafe impl<T: Send> Send for SharedMut<'_, T> {}

impl<'a, T> SharedMut<'a, T> {
    /// Borrows `slice` mutably for as long as this value lives; no allocation.
    pub fn new(slice: &'a mut [T]) -> Self {
        SharedMut {
            ptr: slice.as_mut_ptr(),
            len: slice.len(),
            _life: std::marker::PhantomData,
        }
    }

    /// # Safety
    /// No two live borrows obtained from this value may overlap.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn range(&self, start: usize, end: usize) -> &'a mut [T] {
        assert!(
            start <= end && end <= self.len,
            "range {start}..{end} of {}",
            self.len
        );
        std::slice::from_raw_parts_mut(self.ptr.add(start), end - start)
    }

    /// The slice's length, in elements.
    pub fn len(&self) -> usize {
        self.len
    }

    /// The start of the slice, for prefetch hints (which read nothing).
    pub fn as_ptr(&self) -> *const T {
        self.ptr
    }

    /// Whether the slice has no element.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// `pool.run(tasks, ..)` with each task handed its thread's slot of `scratch`:
/// `f(task, scratch)`. The safe form of a per-thread scratch lookup.
///
/// # Panics
/// If `scratch` is handed out already (a nested call on the same scratch), or where
/// `f` panics.
pub fn run_with_scratch<S: Send>(
    pool: &ThreadPool,
    tasks: usize,
    scratch: &PerThread<S>,
    f: &(dyn Fn(usize, &mut S) + Sync),
) {
    let _lent = scratch.lend();
    pool.run(tasks, &|task, thread| {
        // SAFETY: `thread` is unique among this pool's running tasks (`run`), and
        // `_lent` keeps any other safe user of `scratch` out until `run` returns, so
        // slot `thread` has no other live reference; the borrow ends with the task.
        f(task, unsafe { scratch.get(thread) });
    });
}

/// Claim bits for [`DisjointChunks`]: one bit per chunk, allocated once at
/// construction (a buffer set sized for its largest use), reset by every
/// [`DisjointChunks::new`].
#[derive(Debug, Default)]
pub struct ClaimSet {
    bits: Vec<AtomicU64>,
}

impl ClaimSet {
    /// Room for `chunks` chunks.
    pub fn new(chunks: usize) -> Self {
        ClaimSet {
            bits: (0..chunks.div_ceil(64)).map(|_| AtomicU64::new(0)).collect(),
        }
    }

    /// How many chunks it can track.
    pub fn capacity(&self) -> usize {
        self.bits.len() * 64
    }
}

/// A slice cut into chunks of `chunk` elements (the last may be shorter) that
/// concurrent tasks each claim by index, at most once: the safe form of "task t
/// writes tile t of a shared output" where the claim happens deep inside a callback
/// (a fused pass) rather than at the fan-out, so that the output cannot be split up
/// front. A second claim of one chunk panics instead of aliasing; a claim costs one
/// atomic `fetch_or`. No allocation.
pub struct DisjointChunks<'a, T> {
    ptr: *mut T,
    len: usize,
    chunk: usize,
    claims: &'a ClaimSet,
    _life: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: every chunk is handed out at most once (the claim bits), so no two threads
// ever hold overlapping borrows; `T: Send` because chunks move to other threads.
unsafe impl<T: Send> Sync for DisjointChunks<'_, T> {}
// SAFETY: as above; the value owns only the unique borrow of the slice.
unsafe impl<T: Send> Send for DisjointChunks<'_, T> {}

impl<'a, T> DisjointChunks<'a, T> {
    /// Borrows `data` for as long as this value lives, in chunks of `chunk` (≥ 1)
    /// elements, every chunk unclaimed.
    ///
    /// # Panics
    /// If `claims` has room for fewer chunks than `data` has.
    pub fn new(data: &'a mut [T], chunk: usize, claims: &'a mut ClaimSet) -> Self {
        let chunk = chunk.max(1);
        assert!(
            data.len().div_ceil(chunk) <= claims.capacity(),
            "{} chunks of {chunk} for {} claim bits",
            data.len().div_ceil(chunk),
            claims.capacity()
        );
        for b in &mut claims.bits {
            *b.get_mut() = 0;
        }
        DisjointChunks {
            ptr: data.as_mut_ptr(),
            len: data.len(),
            chunk,
            claims,
            _life: std::marker::PhantomData,
        }
    }

    /// Chunk `i`: elements `i·chunk .. min((i+1)·chunk, len)`.
    ///
    /// # Panics
    /// If chunk `i` does not exist or was claimed before.
    #[allow(clippy::mut_from_ref)]
    pub fn claim(&self, i: usize) -> &'a mut [T] {
        let start = i * self.chunk;
        assert!(start < self.len, "chunk {i} of a {}-element slice", self.len);
        let bit = 1u64 << (i % 64);
        let before = self.claims.bits[i / 64].fetch_or(bit, Ordering::Relaxed);
        assert!(before & bit == 0, "chunk {i} claimed twice");
        let end = (start + self.chunk).min(self.len);
        // SAFETY: `start..end` lies inside the borrowed slice (checked above), and
        // the claim bit (set just now, never cleared while `self` lives: `new` takes
        // the claim set by `&mut` for 'a) makes this the only borrow of those elements.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(start), end - start) }
    }

    /// The number of chunks.
    pub fn chunks(&self) -> usize {
        self.len.div_ceil(self.chunk)
    }
}

/// Runs `f(i, items[i])` for every item in parallel (one task each) and returns the
/// results in item order: the safe form of "task i owns slot i of several buffers"
/// (build the items from disjoint borrows — `split_at_mut`, array patterns — and hand
/// each task its own). No allocation: the items and results live in arrays on the
/// caller's stack, each behind an uncontended lock taken once.
///
/// # Panics
/// Where `f` panics (re-raised on the caller's thread, as [`ThreadPool::run`]).
pub fn run_each<T: Send, R: Send, const N: usize>(
    pool: &ThreadPool,
    items: [T; N],
    f: &(dyn Fn(usize, T) -> R + Sync),
) -> [R; N] {
    let items = items.map(|t| Mutex::new(Some(t)));
    let results: [Mutex<Option<R>>; N] = std::array::from_fn(|_| Mutex::new(None));
    let take = |m: &Mutex<Option<T>>| m.lock().unwrap_or_else(|e| e.into_inner()).take();
    pool.run(N, &|i, _| {
        if let Some(item) = take(&items[i]) {
            let r = f(i, item);
            *results[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
        }
    });
    results.map(|m| {
        m.into_inner()
            .unwrap_or_else(|e| e.into_inner())
            .expect("every task ran (a panic would have been re-raised)")
    })
}

/// Runs `f(chunk_index, chunk)` over `data` split into `chunk`-sized pieces.
pub fn for_each_chunk<T: Send>(
    pool: &ThreadPool,
    data: &mut [T],
    chunk: usize,
    f: &(dyn Fn(usize, &mut [T], usize) + Sync),
) {
    let n = data.len();
    let tasks = n.div_ceil(chunk.max(1));
    let shared = SharedMut::new(data);
    pool.run(tasks, &|t, thread| {
        let start = t * chunk;
        let end = (start + chunk).min(n);
        // SAFETY: task t owns [t·chunk, (t+1)·chunk), disjoint across tasks.
        let part = unsafe { shared.range(start, end) };
        f(t, part, thread);
    });
}

/// What [`for_each_row_tile`] runs per tile: `f(rows, out_rows, scratch)`.
pub type RowTileTask<'a, T, S> = dyn Fn(Range<usize>, &mut [T], &mut S) + Sync + 'a;
/// What [`for_each_row_tile2`] runs per tile: `f(rows, a_rows, b_rows)`.
pub type RowTileTask2<'a, T, U> = dyn Fn(Range<usize>, &mut [T], &mut [U]) + Sync + 'a;

/// Runs `f(rows, out_rows, scratch)` for each tile of `tile` rows of `out`, in
/// parallel: `out` is `rows` rows of `width` values; the task for tile t gets the row
/// range `t·tile .. min((t+1)·tile, rows)`, those rows of `out` and the scratch slot of
/// the thread that runs it. The tiles (and so the results) depend on `tile` only, not
/// on the thread count.
///
/// The safe form of a `SharedMut` output plus a `PerThread::get` lookup: the output
/// views are disjoint by construction and the scratch is handed out for this call only.
///
/// # Panics
/// If `out.len() != rows · width`, if `scratch` has fewer slots than the pool has
/// threads, if `scratch` is already handed out by another such call (nested in `f`,
/// or on another pool at the same time), or where `f` panics.
pub fn for_each_row_tile<T: Send, S: Send>(
    pool: &ThreadPool,
    rows: usize,
    tile: usize,
    (out, width): (&mut [T], usize),
    scratch: &PerThread<S>,
    f: &RowTileTask<'_, T, S>,
) {
    assert_eq!(out.len(), rows * width, "output of {rows} rows × {width}");
    let tile = tile.max(1);
    let out = SharedMut::new(out);
    run_with_scratch(pool, rows.div_ceil(tile), scratch, &|t, s| {
        let r = t * tile..((t + 1) * tile).min(rows);
        // SAFETY: task t's rows are its own (tiles are disjoint) and lie inside `out`
        // (`range` checks the bounds too).
        let o = unsafe { out.range(r.start * width, r.end * width) };
        f(r, o, s);
    });
}

/// [`for_each_row_tile`] over two outputs of `rows` rows each (of `width_a` and
/// `width_b` values), without scratch: `f(rows, a_rows, b_rows)`.
///
/// # Panics
/// If an output's length is not `rows` times its width, or where `f` panics.
pub fn for_each_row_tile2<T: Send, U: Send>(
    pool: &ThreadPool,
    rows: usize,
    tile: usize,
    a: (&mut [T], usize),
    b: (&mut [U], usize),
    f: &RowTileTask2<'_, T, U>,
) {
    // Zero-sized slots: no allocation.
    let none = PerThread::new(pool.threads(), || ());
    for_each_row_tile2_with_scratch(pool, rows, tile, a, b, &none, &|r, oa, ob, _| f(r, oa, ob));
}

/// What [`for_each_row_tile2_with_scratch`] runs per tile: `f(rows, a_rows, b_rows, scratch)`.
pub type RowTileScratchTask2<'a, T, U, S> =
    dyn Fn(Range<usize>, &mut [T], &mut [U], &mut S) + Sync + 'a;

/// [`for_each_row_tile2`] with the scratch slot of the thread that runs each tile, as
/// [`for_each_row_tile`] hands it out: `f(rows, a_rows, b_rows, scratch)`.
///
/// # Panics
/// If an output's length is not `rows` times its width, if `scratch` has fewer slots
/// than the pool has threads or is already handed out, or where `f` panics.
pub fn for_each_row_tile2_with_scratch<T: Send, U: Send, S: Send>(
    pool: &ThreadPool,
    rows: usize,
    tile: usize,
    a: (&mut [T], usize),
    b: (&mut [U], usize),
    scratch: &PerThread<S>,
    f: &RowTileScratchTask2<'_, T, U, S>,
) {
    row_tiles2(pool, rows, tile, a, b, scratch, None, f);
}

/// [`for_each_row_tile2_with_scratch`] with `side()` run as one more task of the same
/// job, beside the tiles (first, so that a long serial task does not finish last): work
/// that needs neither output, e.g. building an index the next stage reads.
///
/// # Panics
/// As [`for_each_row_tile2_with_scratch`], or where `side` panics.
#[allow(clippy::too_many_arguments)]
pub fn for_each_row_tile2_beside<T: Send, U: Send, S: Send>(
    pool: &ThreadPool,
    rows: usize,
    tile: usize,
    a: (&mut [T], usize),
    b: (&mut [U], usize),
    scratch: &PerThread<S>,
    side: &(dyn Fn() + Sync),
    f: &RowTileScratchTask2<'_, T, U, S>,
) {
    row_tiles2(pool, rows, tile, a, b, scratch, Some(side), f);
}

/// Two outputs of `rows` rows each (of `width_a` and `width_b` values) as shared
/// slices for disjoint per-task writes.
///
/// # Panics
/// If an output's length is not `rows` times its width.
fn shared_outputs2<'a, T, U>(
    rows: usize,
    (a, width_a): (&'a mut [T], usize),
    (b, width_b): (&'a mut [U], usize),
) -> (SharedMut<'a, T>, SharedMut<'a, U>) {
    assert_eq!(
        a.len(),
        rows * width_a,
        "first output of {rows} rows × {width_a}"
    );
    assert_eq!(
        b.len(),
        rows * width_b,
        "second output of {rows} rows × {width_b}"
    );
    (SharedMut::new(a), SharedMut::new(b))
}

#[allow(clippy::too_many_arguments)]
fn row_tiles2<T: Send, U: Send, S: Send>(
    pool: &ThreadPool,
    rows: usize,
    tile: usize,
    (a, width_a): (&mut [T], usize),
    (b, width_b): (&mut [U], usize),
    scratch: &PerThread<S>,
    side: Option<&(dyn Fn() + Sync)>,
    f: &RowTileScratchTask2<'_, T, U, S>,
) {
    let (a, b) = shared_outputs2(rows, (a, width_a), (b, width_b));
    let tile = tile.max(1);
    let extra = side.is_some() as usize;
    run_with_scratch(pool, rows.div_ceil(tile) + extra, scratch, &|task, s| {
        let t = match (side, task) {
            (Some(side), 0) => return side(),
            _ => task - extra,
        };
        let r = t * tile..((t + 1) * tile).min(rows);
        // SAFETY: task t's rows are its own in both outputs (tiles are disjoint) and
        // lie inside them (`range` checks the bounds too).
        let (oa, ob) = unsafe {
            (
                a.range(r.start * width_a, r.end * width_a),
                b.range(r.start * width_b, r.end * width_b),
            )
        };
        f(r, oa, ob, s);
    });
}

/// An order of `0..len` that holds every index exactly once: the proof that a scatter
/// through it writes each output row once. Built by [`Permutation::check`].
#[derive(Clone, Copy, Debug)]
pub struct Permutation<'a> {
    order: &'a [u32],
}

impl<'a> Permutation<'a> {
    /// `order` as a permutation, or `None` if an index is out of `0..order.len()` or
    /// repeated. `seen` is the caller's scratch of at least `order.len().div_ceil(64)`
    /// words (cleared here; no allocation).
    ///
    /// # Panics
    /// If `seen` is too short.
    pub fn check(order: &'a [u32], seen: &mut [u64]) -> Option<Self> {
        let n = order.len();
        let seen = &mut seen[..n.div_ceil(64)];
        seen.fill(0);
        for &i in order {
            let i = i as usize;
            if i >= n {
                return None;
            }
            let (w, b) = (i / 64, 1u64 << (i % 64));
            if seen[w] & b != 0 {
                return None;
            }
            seen[w] |= b;
        }
        Some(Permutation { order })
    }

    /// The number of indices.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// Whether it orders nothing.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    /// The indices, in order.
    pub fn as_slice(&self) -> &'a [u32] {
        self.order
    }
}

/// A task's view of a scatter ([`for_each_scatter_tile2`]): the output rows of the
/// source rows of its tile, one at a time.
pub struct ScatterRows<'s, T, U> {
    rows: Range<usize>,
    order: &'s [u32],
    a: &'s SharedMut<'s, T>,
    width_a: usize,
    b: &'s SharedMut<'s, U>,
    width_b: usize,
}

impl<T, U> ScatterRows<'_, T, U> {
    /// The rows of both outputs that source row `i` (in this task's tile) goes to:
    /// row `order[i]`. One pair at a time (the borrow of `self`).
    ///
    /// # Panics
    /// If `i` is not in this task's tile.
    pub fn rows(&mut self, i: usize) -> (&mut [T], &mut [U]) {
        assert!(self.rows.contains(&i), "row {i} outside {:?}", self.rows);
        let o = self.order[i] as usize;
        // SAFETY: `order` is a permutation (`Permutation::check`) and the tiles'
        // source ranges are disjoint, so output row `o` belongs to this task alone;
        // the returned borrows end before the next call (`&mut self`).
        unsafe {
            (
                self.a.range(o * self.width_a, (o + 1) * self.width_a),
                self.b.range(o * self.width_b, (o + 1) * self.width_b),
            )
        }
    }

    /// Start addresses of the output rows of source row `i` (for prefetch hints,
    /// which read nothing), or `None` past the permutation's end.
    pub fn row_addresses(&self, i: usize) -> Option<(*const T, *const U)> {
        let o = *self.order.get(i)? as usize;
        Some((
            self.a.as_ptr().wrapping_add(o * self.width_a),
            self.b.as_ptr().wrapping_add(o * self.width_b),
        ))
    }
}

/// What [`for_each_scatter_tile`] runs per tile: `f(rows, scatter, scratch)`.
pub type ScatterTask<'a, T, S> =
    dyn Fn(Range<usize>, &mut ScatterRows<'_, T, ()>, &mut S) + Sync + 'a;

/// [`for_each_scatter_tile2`] over one output (`scatter.rows(i).0`).
///
/// # Panics
/// As [`for_each_scatter_tile2`].
pub fn for_each_scatter_tile<T: Send, S: Send>(
    pool: &ThreadPool,
    order: Permutation<'_>,
    tile: usize,
    out: (&mut [T], usize),
    scratch: &PerThread<S>,
    f: &ScatterTask<'_, T, S>,
) {
    for_each_scatter_tile2(pool, order, tile, out, (&mut [], 0), scratch, f);
}

/// What [`for_each_scatter_tile2`] runs per tile: `f(rows, scatter, scratch)`.
pub type ScatterTask2<'a, T, U, S> =
    dyn Fn(Range<usize>, &mut ScatterRows<'_, T, U>, &mut S) + Sync + 'a;

/// A parallel scatter through a permutation: for each tile of `tile` source rows of
/// `0..order.len()`, `f(rows, scatter, scratch)` where `scatter.rows(i)` hands out
/// rows `order[i]` of `a` (`width_a` values each) and `b` (`width_b`), and `scratch`
/// is the running thread's slot (as [`for_each_row_tile`]). The safe form of
/// writing `out[order[i]]` from many tasks.
///
/// # Panics
/// If an output does not hold `order.len()` rows of its width, if `scratch` has fewer
/// slots than the pool has threads or is already handed out, or where `f` panics.
pub fn for_each_scatter_tile2<T: Send, U: Send, S: Send>(
    pool: &ThreadPool,
    order: Permutation<'_>,
    tile: usize,
    (a, width_a): (&mut [T], usize),
    (b, width_b): (&mut [U], usize),
    scratch: &PerThread<S>,
    f: &ScatterTask2<'_, T, U, S>,
) {
    let n = order.len();
    let (a, b) = shared_outputs2(n, (a, width_a), (b, width_b));
    let tile = tile.max(1);
    run_with_scratch(pool, n.div_ceil(tile), scratch, &|t, s| {
        let mut scatter = ScatterRows {
            rows: t * tile..((t + 1) * tile).min(n),
            order: order.order,
            a: &a,
            width_a,
            b: &b,
            width_b,
        };
        f(scatter.rows.clone(), &mut scatter, s);
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disjoint_chunks_hand_each_chunk_out_once() {
        let pool = ThreadPool::new(2);
        let mut data = vec![0u32; 103];
        let mut claims = ClaimSet::new(11);
        {
            let chunks = DisjointChunks::new(&mut data, 10, &mut claims);
            assert_eq!(chunks.chunks(), 11);
            pool.run(11, &|t, _| {
                let c = chunks.claim(t);
                assert_eq!(c.len(), if t == 10 { 3 } else { 10 });
                c.iter_mut().for_each(|v| *v = t as u32 + 1);
            });
        }
        assert!(data.iter().enumerate().all(|(i, &v)| v == i as u32 / 10 + 1));
        // A new borrow resets the claims; a second claim of one chunk panics.
        let chunks = DisjointChunks::new(&mut data, 10, &mut claims);
        chunks.claim(3)[0] = 7;
        let again = std::panic::catch_unwind(AssertUnwindSafe(|| chunks.claim(3).len()));
        assert!(again.is_err(), "second claim of chunk 3");
        let outside = std::panic::catch_unwind(AssertUnwindSafe(|| chunks.claim(11).len()));
        assert!(outside.is_err(), "chunk past the end");
    }

    #[test]
    #[should_panic(expected = "claim bits")]
    fn disjoint_chunks_need_room_for_every_chunk() {
        let mut data = [0u8; 65 * 2];
        let mut claims = ClaimSet::new(64);
        let _ = DisjointChunks::new(&mut data, 2, &mut claims);
    }

    #[test]
    fn permutations_are_checked_and_scatters_write_each_row_once() {
        let mut seen = [0u64; 2];
        assert!(Permutation::check(&[2, 0, 1], &mut seen).is_some());
        assert!(Permutation::check(&[], &mut seen).is_some());
        assert!(
            Permutation::check(&[0, 0, 1], &mut seen).is_none(),
            "repeat"
        );
        assert!(
            Permutation::check(&[0, 3, 1], &mut seen).is_none(),
            "out of range"
        );
        // 100 rows through a scrambled order, tiles of 7, on 3 threads: row order[i]
        // of `a` gets i, of `b` gets (i, −i).
        let n = 100;
        let order: Vec<u32> = (0..n as u32).map(|i| (i * 37) % n as u32).collect();
        let p = Permutation::check(&order, &mut seen).unwrap();
        let pool = ThreadPool::new(3);
        let scratch = PerThread::new(3, || 0usize);
        let (mut a, mut b) = (vec![usize::MAX; n], vec![0i64; 2 * n]);
        for_each_scatter_tile2(
            &pool,
            p,
            7,
            (&mut a, 1),
            (&mut b, 2),
            &scratch,
            &|rows, out, s| {
                for i in rows {
                    *s += 1;
                    assert!(out.row_addresses(i).is_some());
                    let (ra, rb) = out.rows(i);
                    ra[0] = i;
                    rb.copy_from_slice(&[i as i64, -(i as i64)]);
                }
            },
        );
        for (i, &o) in order.iter().enumerate() {
            assert_eq!(a[o as usize], i);
            assert_eq!(
                b[2 * o as usize..2 * o as usize + 2],
                [i as i64, -(i as i64)]
            );
        }
        let mut one = vec![0u32; n];
        for_each_scatter_tile(&pool, p, 16, (&mut one, 1), &scratch, &|rows, out, _| {
            for i in rows {
                out.rows(i).0[0] = i as u32 + 1;
            }
        });
        assert!(one.iter().all(|&v| v > 0));
    }

    #[test]
    #[should_panic(expected = "outside")]
    fn a_scatter_task_gets_only_its_own_rows() {
        let mut seen = [0u64; 1];
        let order = [1u32, 0, 3, 2];
        let p = Permutation::check(&order, &mut seen).unwrap();
        let pool = ThreadPool::new(1);
        let scratch = PerThread::new(1, || ());
        let mut a = vec![0u8; 4];
        for_each_scatter_tile(&pool, p, 2, (&mut a, 1), &scratch, &|rows, out, _| {
            let _ = out.rows(rows.end % 4);
        });
    }

    /// Every thread of a job runs under the caller's kernel choice, and a worker
    /// returns to the default between jobs (a later caller's choice, not the last one).
    #[test]
    fn jobs_run_under_the_callers_kernel_choice() {
        use crate::kernels::KernelSet;
        let pool = ThreadPool::new(3);
        let seen = || {
            let out: Vec<Mutex<Option<KernelChoice>>> = (0..32).map(|_| Mutex::new(None)).collect();
            pool.run(32, &|t, _| {
                std::thread::sleep(std::time::Duration::from_micros(200));
                *out[t].lock().unwrap() = Some(KernelChoice::active());
            });
            out.into_iter()
                .map(|m| m.into_inner().unwrap().unwrap())
                .collect::<Vec<_>>()
        };
        let portable = {
            let _choice = KernelChoice::DEFAULT
                .with_fastest(KernelSet::Portable)
                .enter();
            seen()
        };
        assert!(portable.iter().all(|c| c.fastest == KernelSet::Portable));
        assert!(seen().iter().all(|&c| c == KernelChoice::DEFAULT));
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn pinned_workers_run_where_they_were_pinned() {
        let pool = ThreadPool::new(3);
        let before = pool.worker_cpus(1).unwrap();
        assert!(!before.is_empty());
        let cpu = before[0];
        pool.pin_workers(&[cpu]).unwrap();
        assert_eq!(pool.worker_cpus(1).unwrap(), vec![cpu]);
        assert_eq!(pool.worker_cpus(2).unwrap(), vec![cpu]);
        assert!(pool.worker_cpus(0).is_none() && pool.worker_cpus(3).is_none());
        // The pool still runs every task.
        let hits = AtomicUsize::new(0);
        pool.run(50, &|_, _| {
            hits.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(hits.load(Ordering::Relaxed), 50);
        // A CPU out of the set's range is an error naming the worker.
        let e = pool.pin_workers(&[1 << 20]).unwrap_err();
        assert!(matches!(e, PoolError::Pin { id: 1, .. }), "{e}");
        // Default placement: worker k on CPU k mod the CPUs online.
        // SAFETY: sysconf has no preconditions.
        let online = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1) as usize;
        match pool.pin_workers(&[]) {
            Ok(()) => {
                assert_eq!(pool.worker_cpus(1).unwrap(), vec![1 % online]);
                assert_eq!(pool.worker_cpus(2).unwrap(), vec![2 % online]);
            }
            // A CPU outside this process's cpuset (containers) is refused.
            Err(e) => assert!(matches!(e, PoolError::Pin { .. }), "{e}"),
        }
        assert!(
            ThreadPool::new(1).pin_workers(&[0]).is_ok(),
            "no worker to pin"
        );
    }

    #[test]
    fn every_task_runs_once_with_valid_thread_ids() {
        for threads in [1, 2, 3] {
            let pool = ThreadPool::new(threads);
            for tasks in [0, 1, 5, 100] {
                let hits: Vec<AtomicUsize> = (0..tasks).map(|_| AtomicUsize::new(0)).collect();
                pool.run(tasks, &|t, th| {
                    assert!(th < threads);
                    hits[t].fetch_add(1, Ordering::Relaxed);
                });
                assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
            }
        }
    }

    /// Runs `body` on its own thread and fails (instead of hanging the test run) if it
    /// does not finish within a generous bound.
    fn within_seconds(secs: u64, body: impl FnOnce() + Send + 'static) {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            body();
            let _ = tx.send(());
        });
        rx.recv_timeout(std::time::Duration::from_secs(secs))
            .expect("the pool hung (or the test body panicked)");
    }

    /// Two tasks that each wait until both have started, so that task 0 runs on one
    /// thread and task 1 on the other; then the one on `panicking_thread` panics and
    /// the other sleeps before it records that it finished.
    fn panic_on(panicking_thread: usize) {
        let pool = ThreadPool::new(2);
        let started = AtomicUsize::new(0);
        let finished = AtomicUsize::new(0);
        let result = catch_unwind(AssertUnwindSafe(|| {
            pool.run(2, &|_, thread| {
                started.fetch_add(1, Ordering::SeqCst);
                let t0 = std::time::Instant::now();
                while started.load(Ordering::SeqCst) < 2 {
                    assert!(
                        t0.elapsed().as_secs() < 10,
                        "the other thread never started"
                    );
                    std::hint::spin_loop();
                }
                if thread == panicking_thread {
                    panic!("task on thread {thread} fails on purpose");
                }
                std::thread::sleep(std::time::Duration::from_millis(50));
                finished.fetch_add(1, Ordering::SeqCst);
            });
        }));
        let payload = result.expect_err("the task's panic reaches the caller");
        let msg = payload
            .downcast_ref::<String>()
            .cloned()
            .unwrap_or_default();
        assert!(msg.contains("fails on purpose"), "payload: {msg:?}");
        // `run` returned only after the other thread had left the closure.
        assert_eq!(finished.load(Ordering::SeqCst), 1);
        // The pool is still usable, on both threads.
        let hits: Vec<AtomicUsize> = (0..64).map(|_| AtomicUsize::new(0)).collect();
        pool.run(64, &|t, _| {
            hits[t].fetch_add(1, Ordering::Relaxed);
        });
        assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
    }

    #[test]
    fn a_panic_on_a_worker_reaches_the_caller_after_all_threads_leave() {
        within_seconds(60, || panic_on(1));
    }

    #[test]
    fn a_panic_on_the_caller_waits_for_the_workers() {
        within_seconds(60, || panic_on(0));
    }

    #[test]
    fn a_panic_skips_the_remaining_tasks() {
        within_seconds(60, || {
            let pool = ThreadPool::new(3);
            let ran = AtomicUsize::new(0);
            let r = catch_unwind(AssertUnwindSafe(|| {
                pool.run(100_000, &|t, _| {
                    ran.fetch_add(1, Ordering::Relaxed);
                    if t == 10 {
                        panic!("stop");
                    }
                    std::thread::sleep(std::time::Duration::from_micros(20));
                });
            }));
            assert!(r.is_err());
            assert!(ran.load(Ordering::Relaxed) < 100_000);
        });
    }

    #[test]
    fn a_single_thread_pool_propagates_panics() {
        let pool = ThreadPool::new(1);
        let r = catch_unwind(AssertUnwindSafe(|| pool.run(3, &|t, _| assert!(t < 2))));
        assert!(r.is_err());
        let n = AtomicUsize::new(0);
        pool.run(3, &|_, _| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 3);
    }

    #[test]
    fn a_nested_run_is_a_panic_not_a_deadlock() {
        within_seconds(60, || {
            for threads in [1, 2] {
                let pool = ThreadPool::new(threads);
                let r = catch_unwind(AssertUnwindSafe(|| {
                    pool.run(4, &|_, _| pool.run(2, &|_, _| {}));
                }));
                let payload = r.expect_err("nested run must panic");
                let msg = payload.downcast_ref::<&str>().copied().unwrap_or_default();
                assert!(
                    msg.contains("inside one of the same pool's tasks"),
                    "{msg:?}"
                );
                // Another pool inside a task is fine.
                let inner = ThreadPool::new(2);
                let n = AtomicUsize::new(0);
                pool.run(2, &|_, _| {
                    inner.run(3, &|_, _| {
                        n.fetch_add(1, Ordering::Relaxed);
                    })
                });
                assert_eq!(n.load(Ordering::Relaxed), 6);
            }
        });
    }

    #[test]
    fn concurrent_runs_from_two_threads_never_share_a_thread_index() {
        within_seconds(120, || {
            let pool = Arc::new(ThreadPool::new(2));
            let busy: Arc<[AtomicUsize; 2]> = Arc::new([AtomicUsize::new(0), AtomicUsize::new(0)]);
            let callers: Vec<_> = (0..2)
                .map(|_| {
                    let (pool, busy) = (Arc::clone(&pool), Arc::clone(&busy));
                    std::thread::spawn(move || {
                        let mut total = 0usize;
                        for _ in 0..200 {
                            let count = AtomicUsize::new(0);
                            pool.run(16, &|_, th| {
                                assert_eq!(busy[th].fetch_add(1, Ordering::SeqCst), 0);
                                count.fetch_add(1, Ordering::Relaxed);
                                busy[th].fetch_sub(1, Ordering::SeqCst);
                            });
                            total += count.load(Ordering::Relaxed);
                        }
                        total
                    })
                })
                .collect();
            for c in callers {
                assert_eq!(c.join().expect("caller thread"), 200 * 16);
            }
        });
    }

    #[test]
    fn thread_counts_are_bounded() {
        assert!(matches!(
            ThreadPool::try_new(MAX_THREADS + 1),
            Err(PoolError::ThreadCount { .. })
        ));
        assert!(ThreadPool::try_new(usize::MAX).is_err());
        assert_eq!(ThreadPool::try_new(0).unwrap().threads(), 1);
    }

    #[test]
    fn chunks_cover_the_slice() {
        let pool = ThreadPool::new(2);
        let mut v = vec![0usize; 1001];
        for_each_chunk(&pool, &mut v, 64, &|c, part, _| {
            for (i, x) in part.iter_mut().enumerate() {
                *x = c * 64 + i;
            }
        });
        assert!(v.iter().enumerate().all(|(i, &x)| i == x));
    }

    #[test]
    fn row_tiles_cover_the_rows_with_per_thread_scratch() {
        for threads in [1, 2, 3] {
            let pool = ThreadPool::new(threads);
            let scratch = PerThread::new(threads, || vec![0usize; 4]);
            let (rows, width) = (1001, 3);
            let mut v = vec![0usize; rows * width];
            for_each_row_tile(&pool, rows, 64, (&mut v, width), &scratch, &|r, out, s| {
                assert_eq!(out.len(), r.len() * width);
                s[0] += 1;
                for (i, x) in out.iter_mut().enumerate() {
                    *x = r.start * width + i;
                }
            });
            assert!(v.iter().enumerate().all(|(i, &x)| i == x));
            let mut a = vec![0usize; rows];
            let mut b = vec![0u8; rows * 2];
            for_each_row_tile2(&pool, rows, 100, (&mut a, 1), (&mut b, 2), &|r, oa, ob| {
                assert_eq!((oa.len(), ob.len()), (r.len(), 2 * r.len()));
                oa.iter_mut().zip(r).for_each(|(x, i)| *x = i);
                ob.fill(7);
            });
            assert!(a.iter().enumerate().all(|(i, &x)| i == x));
            assert!(b.iter().all(|&x| x == 7));
            let tiles = PerThread::new(threads, || 0usize);
            let (mut a, mut b) = (vec![0usize; rows * 3], vec![0u8; rows]);
            for_each_row_tile2_with_scratch(
                &pool,
                rows,
                50,
                (&mut a, 3),
                (&mut b, 1),
                &tiles,
                &|r, oa, ob, s| {
                    assert_eq!((oa.len(), ob.len()), (3 * r.len(), r.len()));
                    *s += r.len();
                    for (i, x) in oa.iter_mut().enumerate() {
                        *x = r.start * 3 + i;
                    }
                    ob.fill(9);
                },
            );
            assert!(a.iter().enumerate().all(|(i, &x)| i == x));
            assert!(b.iter().all(|&x| x == 9));
            // SAFETY: no task is running.
            let counted: usize = (0..threads).map(|t| unsafe { *tiles.get(t) }).sum();
            assert_eq!(
                counted, rows,
                "every row counted once, in some thread's slot"
            );
        }
    }

    /// Handing the same scratch out again from inside a task (here on another pool,
    /// which `run` alone would allow) is a panic, not two `&mut` to one slot; the
    /// scratch is usable again afterwards.
    #[test]
    fn nested_row_tiles_on_one_scratch_panic() {
        within_seconds(60, || {
            let (outer, inner) = (ThreadPool::new(2), ThreadPool::new(2));
            let scratch = PerThread::new(2, || 0u32);
            let mut v = vec![0u32; 8];
            let r = catch_unwind(AssertUnwindSafe(|| {
                for_each_row_tile(&outer, 8, 4, (&mut v, 1), &scratch, &|_, _, _| {
                    let mut w = vec![0u32; 2];
                    for_each_row_tile(&inner, 2, 1, (&mut w, 1), &scratch, &|_, _, _| {});
                });
            }));
            let payload = r.expect_err("the nested call must panic");
            let msg = payload.downcast_ref::<&str>().copied().unwrap_or_default();
            assert!(msg.contains("handed out twice"), "{msg:?}");
            for_each_row_tile(&outer, 8, 4, (&mut v, 1), &scratch, &|_, o, s| {
                *s += 1;
                o.fill(1);
            });
            assert!(v.iter().all(|&x| x == 1));
        });
    }
}
