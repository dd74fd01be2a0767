//! A fixed pool of worker threads that runs indexed tasks with zero heap allocations
//! per dispatch.
//!
//! Why not rayon: a `ThreadPool::install` from a thread outside the pool pushes a job
//! on crossbeam's injector, which allocates a new block every 63 pushes
//! (measured, rust-ml-findings.md) — a robot's control thread is outside the pool, so
//! "zero allocations per step" would not hold. Here the caller publishes a borrowed
//! closure, every thread (the caller included) pulls task indices from an atomic
//! counter, and the caller waits until all workers have checked out.
//!
//! Determinism: callers make results depend on the task index only (each task writes
//! its own output slice; reductions store per-task partials and combine them in task
//! order), never on which thread ran a task.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

type Task<'a> = dyn Fn(usize, usize) + Sync + 'a;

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
    shutdown: bool,
}

struct Shared {
    state: Mutex<State>,
    wake: Condvar,
    done: Condvar,
    next: AtomicUsize,
}

/// A fixed-size pool; `threads` counts the calling thread, so `new(2)` spawns one
/// worker and the caller is the second.
pub struct ThreadPool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    threads: usize,
}

impl ThreadPool {
    pub fn new(threads: usize) -> Self {
        let threads = threads.max(1);
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                epoch: 0,
                job: None,
                tasks: 0,
                active: 0,
                shutdown: false,
            }),
            wake: Condvar::new(),
            done: Condvar::new(),
            next: AtomicUsize::new(0),
        });
        let workers = (1..threads)
            .map(|id| {
                let s = Arc::clone(&shared);
                std::thread::Builder::new()
                    .name(format!("hdvpd-worker-{id}"))
                    .spawn(move || worker(&s, id))
                    .expect("spawn worker thread")
            })
            .collect();
        ThreadPool {
            shared,
            workers,
            threads,
        }
    }

    /// Number of threads that execute tasks (caller included).
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs `f(task, thread)` for every task in `0..tasks`, in parallel, and returns
    /// when all are done. `thread` is in `0..threads()` and is unique among the tasks
    /// running at one time, so it can index per-thread scratch.
    pub fn run(&self, tasks: usize, f: &(dyn Fn(usize, usize) + Sync)) {
        if tasks == 0 {
            return;
        }
        if self.threads == 1 || tasks == 1 {
            (0..tasks).for_each(|t| f(t, 0));
            return;
        }
        // SAFETY: lifetime erasure; we do not return before every worker has finished
        // with this job (active == 0), so the borrow outlives all uses.
        let ptr = JobPtr(unsafe { std::mem::transmute::<&Task<'_>, *const Task<'static>>(f) });
        self.shared.next.store(0, Ordering::Relaxed);
        {
            let mut st = self.shared.state.lock().unwrap();
            st.epoch += 1;
            st.job = Some(ptr);
            st.tasks = tasks;
            st.active = self.threads - 1;
        }
        self.shared.wake.notify_all();
        drain(&self.shared.next, tasks, f, 0);
        let mut st = self.shared.state.lock().unwrap();
        while st.active > 0 {
            st = self.shared.done.wait(st).unwrap();
        }
        st.job = None;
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

fn worker(shared: &Shared, id: usize) {
    let mut seen = 0u64;
    loop {
        let (job, tasks) = {
            let mut st = shared.state.lock().unwrap();
            while st.epoch == seen && !st.shutdown {
                st = shared.wake.wait(st).unwrap();
            }
            if st.shutdown {
                return;
            }
            seen = st.epoch;
            (st.job.expect("job published with epoch"), st.tasks)
        };
        // SAFETY: see `run`; the job stays alive until we decrement `active`.
        let f: &Task<'_> = unsafe { &*job.0 };
        drain(&shared.next, tasks, f, id);
        let mut st = shared.state.lock().unwrap();
        st.active -= 1;
        if st.active == 0 {
            shared.done.notify_one();
        }
    }
}

impl Drop for ThreadPool {
    fn drop(&mut self) {
        self.shared.state.lock().unwrap().shutdown = true;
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

    pub fn len(&self) -> usize {
        self.len
    }

    /// The start of the slice, for prefetch hints (which read nothing).
    pub fn as_ptr(&self) -> *const T {
        self.ptr
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
