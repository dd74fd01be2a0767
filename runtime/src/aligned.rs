//! Buffers whose start is 64-byte aligned (a cache line and an AMX tile row).
//!
//! Why: a tile load or store whose rows straddle cache lines runs ~5× slower on
//! Sapphire Rapids (measured by `examples/amx_sched`: `tileloadd` 8.6 → 49.6 and
//! `tilestored` 17 → 40 cycles for a 1 KiB tile 16 bytes off a line), and the heap
//! gives `Vec<f32>` only 16-byte alignment. Rows of a multiple of 16 floats (32
//! bf16) inside such a buffer then start on a line too.

use std::ops::{Deref, DerefMut};

/// Plain values for which all-zero bytes are a valid value.
pub trait Zeroable: Copy {}
impl Zeroable for f32 {}
impl Zeroable for u16 {}
impl Zeroable for u32 {}

/// Alignment of every [`AlignedVec`].
const ALIGN: usize = 64;

/// A fixed-length, zero-initialized, 64-byte aligned slice of `T`. Allocated
/// zeroed (pages the program never touches cost no memory, as with `vec![0; n]`).
pub struct AlignedVec<T: Zeroable> {
    /// The allocation (16-byte aligned, `ALIGN` bytes longer than the data).
    raw: std::ptr::NonNull<u8>,
    /// The first line-aligned address in it.
    ptr: std::ptr::NonNull<T>,
    len: usize,
}

// SAFETY: an owned buffer of plain values, like `Vec<T>`.
unsafe impl<T: Zeroable + Send> Send for AlignedVec<T> {}
unsafe impl<T: Zeroable + Sync> Sync for AlignedVec<T> {}

impl<T: Zeroable> AlignedVec<T> {
    /// The allocation's layout: 16-byte alignment, so that `alloc_zeroed` is a
    /// `calloc` (fresh zero pages, untouched until used); a 64-byte alignment would
    /// make the system allocator write every byte. The data start is rounded up.
    fn layout(len: usize) -> std::alloc::Layout {
        const { assert!(ALIGN.is_multiple_of(std::mem::align_of::<T>())) };
        let bytes = len * std::mem::size_of::<T>() + ALIGN;
        std::alloc::Layout::from_size_align(bytes, 16).expect("buffer size overflow")
    }

    /// `len` zeros, allocated here (zeroed pages, untouched until used); aborts via
    /// `handle_alloc_error` if the allocation fails.
    pub fn zeroed(len: usize) -> Self {
        let layout = Self::layout(len);
        // SAFETY: the layout has a non-zero size.
        let Some(raw) = std::ptr::NonNull::new(unsafe { std::alloc::alloc_zeroed(layout) }) else {
            std::alloc::handle_alloc_error(layout)
        };
        let skip = raw.as_ptr().align_offset(ALIGN);
        // SAFETY: skip < ALIGN, inside the allocation (ALIGN bytes of slack).
        let ptr = unsafe { raw.add(skip) }.cast::<T>();
        AlignedVec { raw, ptr, len }
    }

    /// From a slice (copied).
    pub fn from_slice(v: &[T]) -> Self {
        let mut a = Self::zeroed(v.len());
        a.copy_from_slice(v);
        a
    }
}

/// The empty buffer, without an allocation (for `std::mem::take`).
impl<T: Zeroable> Default for AlignedVec<T> {
    fn default() -> Self {
        AlignedVec {
            raw: std::ptr::NonNull::dangling(),
            ptr: std::ptr::NonNull::dangling(),
            len: 0,
        }
    }
}

impl<T: Zeroable> Drop for AlignedVec<T> {
    fn drop(&mut self) {
        if self.raw == std::ptr::NonNull::dangling() {
            return; // `default()`: nothing allocated
        }
        // SAFETY: allocated in `zeroed` with this layout.
        unsafe { std::alloc::dealloc(self.raw.as_ptr(), Self::layout(self.len)) };
    }
}

impl<T: Zeroable> Deref for AlignedVec<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        // SAFETY: `ptr` holds `len` initialized values (zero is a valid T).
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }
}

impl<T: Zeroable> DerefMut for AlignedVec<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        // SAFETY: as in `deref`; `&mut self` gives exclusive access.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.len) }
    }
}

impl<T: Zeroable> Clone for AlignedVec<T> {
    fn clone(&self) -> Self {
        Self::from_slice(self)
    }
}

impl<T: Zeroable + std::fmt::Debug> std::fmt::Debug for AlignedVec<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.iter()).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_on_a_line_and_holds_zeros() {
        for len in [0, 1, 15, 16, 17, 1000] {
            let mut a = AlignedVec::<f32>::zeroed(len);
            assert_eq!(a.as_ptr() as usize % 64, 0);
            assert_eq!(a.len(), len);
            assert!(a.iter().all(|&v| v == 0.0));
            a.iter_mut().enumerate().for_each(|(i, v)| *v = i as f32);
            let b = a.clone();
            assert_eq!(&b[..], &a[..]);
            assert_eq!(b.as_ptr() as usize % 64, 0);
        }
        let h = AlignedVec::<u16>::from_slice(&[1, 2, 3]);
        assert_eq!(&h[..], &[1, 2, 3]);
    }

    /// `take` leaves an empty buffer behind and gives the original back intact.
    #[test]
    fn take_and_put_back() {
        let mut slot = AlignedVec::<f32>::from_slice(&[1.0, 2.0]);
        let taken = std::mem::take(&mut slot);
        assert!(slot.is_empty());
        assert_eq!(&taken[..], &[1.0, 2.0]);
        slot = taken;
        assert_eq!(slot.len(), 2);
        drop(AlignedVec::<u16>::default());
    }
}
