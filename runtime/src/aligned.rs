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

#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([u8; 64]);

/// A fixed-length, zero-initialized, 64-byte aligned slice of `T`.
pub struct AlignedVec<T: Zeroable> {
    lines: Vec<Line>,
    len: usize,
    _t: std::marker::PhantomData<T>,
}

impl<T: Zeroable> AlignedVec<T> {
    pub fn zeroed(len: usize) -> Self {
        const { assert!(64 % std::mem::align_of::<T>() == 0) };
        let bytes = len * std::mem::size_of::<T>();
        AlignedVec {
            lines: vec![Line([0; 64]); bytes.div_ceil(64)],
            len,
            _t: std::marker::PhantomData,
        }
    }

    /// From a slice (copied).
    pub fn from_slice(v: &[T]) -> Self {
        let mut a = Self::zeroed(v.len());
        a.copy_from_slice(v);
        a
    }
}

impl<T: Zeroable> Deref for AlignedVec<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        // SAFETY: `lines` holds at least len·size_of::<T>() bytes, aligned for T
        // (64 is a multiple of T's alignment), initialized (zero is a valid T).
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast(), self.len) }
    }
}

impl<T: Zeroable> DerefMut for AlignedVec<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        // SAFETY: as in `deref`; `&mut self` gives exclusive access.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast(), self.len) }
    }
}

impl<T: Zeroable> Clone for AlignedVec<T> {
    fn clone(&self) -> Self {
        AlignedVec {
            lines: self.lines.clone(),
            len: self.len,
            _t: std::marker::PhantomData,
        }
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
}
