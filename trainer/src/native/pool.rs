//! Recycled buffers for the fused ops' saved activations and backward temporaries.
//!
//! Every training step asks for the same buffers again (the same shapes, step after
//! step). Fresh `vec![0; n]` costs a `malloc` and a full `memset` each time (the
//! allocator keeps freed memory, so the zeroing is pure bandwidth: ~9 % of a step at
//! N 16384 by `perf`). A [`Buf`] goes back to its dtype's pool when dropped, and
//! [`stale`] hands one out without clearing it, for outputs the op overwrites
//! completely (matmuls with `Accum::Replace`, elementwise maps, row-wise writes).
//! Accumulators take [`zeroed`].
//!
//! In debug builds (the test suite) a stale buffer is filled with NaN, so an op that
//! reads an element before writing it poisons its result and the gradient tests fail.

use std::collections::BTreeMap;
use std::ops::{Deref, DerefMut};
use std::sync::Mutex;

/// Buffers a pool keeps at most; more are freed. A step holds every fused op's saved
/// activations until its backward: at N 16384, K 4 with two snippets at once that is
/// more than 256 buffers, and a cap of 256 freed the rest at every step (each then
/// came back as a fresh `malloc` + `memset`: ~2.6 % of a step by `perf`).
const MAX_POOLED: usize = 8192;

/// Free buffers by capacity (smallest fit in O(log n)), and how many there are.
type Free<T> = (BTreeMap<usize, Vec<Vec<T>>>, usize);

/// Free buffers of one dtype.
pub struct Pool<T>(Mutex<Free<T>>);

impl<T> Pool<T> {
    pub const fn new() -> Self {
        Pool(Mutex::new((BTreeMap::new(), 0)))
    }
}

impl<T> Default for Pool<T> {
    fn default() -> Self {
        Self::new()
    }
}

/// A dtype with a process-wide pool.
pub trait Pooled: Copy + Default + Send + 'static {
    fn pool() -> &'static Pool<Self>;
    /// What a stale buffer holds in debug builds.
    const POISON: Self;
}

/// A buffer of `len` values that returns to its pool when dropped.
pub struct Buf<T: Pooled> {
    v: Vec<T>,
}

impl<T: Pooled> Deref for Buf<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.v
    }
}

impl<T: Pooled> DerefMut for Buf<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.v
    }
}

impl<'a, T: Pooled> IntoIterator for &'a Buf<T> {
    type Item = &'a T;
    type IntoIter = std::slice::Iter<'a, T>;
    fn into_iter(self) -> Self::IntoIter {
        self.v.iter()
    }
}

impl<'a, T: Pooled> IntoIterator for &'a mut Buf<T> {
    type Item = &'a mut T;
    type IntoIter = std::slice::IterMut<'a, T>;
    fn into_iter(self) -> Self::IntoIter {
        self.v.iter_mut()
    }
}

impl<T: Pooled> Drop for Buf<T> {
    fn drop(&mut self) {
        if self.v.capacity() == 0 {
            return;
        }
        if let Ok(mut guard) = T::pool().0.lock() {
            let (free, count) = &mut *guard;
            if *count < MAX_POOLED {
                let v = std::mem::take(&mut self.v);
                free.entry(v.capacity()).or_default().push(v);
                *count += 1;
            }
        }
    }
}

/// The smallest pooled buffer that holds `len` values, resized to `len`, or a new one.
fn take<T: Pooled>(len: usize) -> Vec<T> {
    let found = T::pool().0.lock().ok().and_then(|mut guard| {
        let (free, count) = &mut *guard;
        let entry = free.range_mut(len..).next()?;
        let v = entry.1.pop().expect("no empty capacity lists");
        if entry.1.is_empty() {
            let cap = *entry.0;
            free.remove(&cap);
        }
        *count -= 1;
        Some(v)
    });
    match found {
        Some(mut v) => {
            // Within capacity: no allocation; only a grown tail is written.
            v.resize(len, T::default());
            v
        }
        None => vec![T::default(); len],
    }
}

/// A buffer of `len` values with unspecified contents (NaN in debug builds): for
/// outputs that are written in full before they are read.
pub fn stale<T: Pooled>(len: usize) -> Buf<T> {
    let mut v = take(len);
    if cfg!(debug_assertions) {
        v.fill(T::POISON);
    }
    Buf { v }
}

/// A buffer of `len` zeros.
pub fn zeroed<T: Pooled>(len: usize) -> Buf<T> {
    let mut v = take(len);
    v.fill(T::default());
    Buf { v }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_are_reused_and_sized() {
        let a = zeroed::<f64>(1000);
        let ptr = a.as_ptr();
        assert!(a.iter().all(|&x| x == 0.0));
        drop(a);
        // Another test may take the buffer in between; only sizes are guaranteed.
        let b = stale::<f64>(500);
        assert_eq!(b.len(), 500);
        if b.as_ptr() == ptr && cfg!(debug_assertions) {
            assert!(b.iter().all(|x| x.is_nan()));
        }
        let c = zeroed::<f64>(2000);
        assert_eq!(c.len(), 2000);
        assert!(c.iter().all(|&x| x == 0.0));
    }
}
