//! The boundary machinery: typed errors and their status codes, the thread-local last
//! error, the panic guard, and checked views of caller-owned buffers.

use std::any::Any;
use std::cell::RefCell;
use std::ffi::{c_char, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};

use hdvpd_runtime::error::InputError;
use hdvpd_runtime::parallel::PoolError;
use hdvpd_runtime::Error;

use crate::HdvpdStatus;

/// Why a call failed, before it becomes a status code and a message.
#[derive(Debug, thiserror::Error)]
pub(crate) enum CapiError {
    #[error("{0} is NULL")]
    Null(&'static str),
    #[error("{what}: length {found} is not a multiple of {multiple}")]
    NotMultiple {
        what: &'static str,
        multiple: usize,
        found: usize,
    },
    #[error("{what}: length {found}, expected {expected}")]
    Length {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("{what}: {len} elements exceed the address space")]
    TooLong { what: &'static str, len: usize },
    #[error("{0} is not aligned for its element type")]
    Misaligned(&'static str),
    #[error("{out} overlaps {other}: outputs must not share memory with other buffers")]
    Overlap {
        out: &'static str,
        other: &'static str,
    },
    #[error("{0}")]
    Invalid(String),
    // Only the build without the allocation counter reports this one.
    #[cfg_attr(feature = "count-allocations", allow(dead_code))]
    #[error("{0}")]
    Unsupported(&'static str),
    #[error("{0} was left in an unknown state by an earlier panic; free it and create a new one")]
    Poisoned(&'static str),
    #[error("panic inside hdvpd: {0}")]
    Panic(String),
    #[error(transparent)]
    Runtime(#[from] Error),
}

impl From<InputError> for CapiError {
    fn from(e: InputError) -> Self {
        CapiError::Runtime(e.into())
    }
}

impl CapiError {
    pub(crate) fn status(&self) -> HdvpdStatus {
        use HdvpdStatus as S;
        match self {
            CapiError::Null(_) => S::NullPointer,
            CapiError::NotMultiple { .. }
            | CapiError::Length { .. }
            | CapiError::TooLong { .. } => S::Length,
            CapiError::Misaligned(_) | CapiError::Overlap { .. } | CapiError::Invalid(_) => {
                S::InvalidArgument
            }
            CapiError::Unsupported(_) => S::Unsupported,
            CapiError::Poisoned(_) => S::Poisoned,
            CapiError::Panic(_) => S::Panic,
            CapiError::Runtime(e) => match e {
                Error::Config(_) | Error::Weights(_) => S::Weights,
                Error::Input(InputError::Length { .. } | InputError::ImageSize { .. }) => S::Length,
                Error::Pool(PoolError::Pin { .. }) => S::InvalidArgument,
                Error::Pool(PoolError::PinUnsupported) => S::Unsupported,
                Error::Input(InputError::Memory { .. }) | Error::Pool(_) => S::Resource,
                Error::Input(_) => S::Input,
                Error::Unsupported(_) => S::Unsupported,
                Error::Output { .. } | Error::Read { .. } => S::Io,
                // A kind added to the runtime later: an input the model cannot take.
                _ => S::Input,
            },
        }
    }
}

pub(crate) type CapiResult<T = ()> = Result<T, CapiError>;

thread_local! {
    /// The message of this thread's most recent failed call (NUL-terminated).
    static LAST_ERROR: RefCell<Option<CString>> = const { RefCell::new(None) };
}

fn set_last_error(message: String) {
    // An interior NUL would cut the C string short; no message of ours has one, but
    // a file name might.
    let bytes: Vec<u8> = message
        .into_bytes()
        .into_iter()
        .filter(|&b| b != 0)
        .collect();
    let c = CString::new(bytes).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = Some(c));
}

/// The pointer `hdvpd_last_error` hands out: valid until this thread's next failed call.
pub(crate) fn last_error_ptr() -> *const c_char {
    LAST_ERROR.with(|e| match &*e.borrow() {
        Some(c) => c.as_ptr(),
        None => c"".as_ptr(),
    })
}

fn panic_message(payload: &(dyn Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "non-string panic payload".to_string()
    }
}

fn finish(result: Result<CapiResult, Box<dyn Any + Send>>) -> HdvpdStatus {
    // Every call ends here, on the caller's thread (pool thread 0 of the call): an
    // AMX tile configuration a bf16 matmul loaded on it is released (a thread-local
    // read where none was loaded).
    hdvpd_runtime::kernels::amx::release_tiles();
    let err = match result {
        Ok(Ok(())) => return HdvpdStatus::Ok,
        Ok(Err(e)) => e,
        Err(payload) => CapiError::Panic(panic_message(payload.as_ref())),
    };
    let status = err.status();
    set_last_error(err.to_string());
    status
}

/// Runs `f` with every panic caught: the status of its result, or `Panic`. The
/// success path allocates nothing (catching costs no allocation until a panic).
pub(crate) fn guard(f: impl FnOnce() -> CapiResult) -> HdvpdStatus {
    finish(catch_unwind(AssertUnwindSafe(f)))
}

/// A handle whose state a panic may have left half-updated.
pub(crate) trait Poisonable {
    const NAME: &'static str;
    fn poisoned(&mut self) -> &mut bool;
}

/// As [`guard`], on the handle behind `handle`: NULL and poisoned handles are errors,
/// and a panic poisons the handle (its buffers are then in an unknown state).
///
/// # Safety
/// `handle` is NULL or a live handle of type `H` that no other thread uses during
/// the call.
pub(crate) unsafe fn guard_handle<H: Poisonable>(
    handle: *mut H,
    f: impl FnOnce(&mut H) -> CapiResult,
) -> HdvpdStatus {
    if handle.is_null() {
        return finish(Ok(Err(CapiError::Null(H::NAME))));
    }
    let result = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: non-NULL, live and unshared for the call (the caller's contract).
        let h = unsafe { &mut *handle };
        if *h.poisoned() {
            return Err(CapiError::Poisoned(H::NAME));
        }
        f(h)
    }));
    if result.is_err() {
        // SAFETY: as above; the `&mut` inside the closure ended with the unwind.
        unsafe { *(*handle).poisoned() = true };
    }
    finish(result)
}

/// As [`guard_handle`], on two handles of distinct types (a call that uses both):
/// either NULL or poisoned is an error, and a panic poisons both.
///
/// # Safety
/// Each pointer is NULL or a live handle of its type that no other thread uses
/// during the call.
pub(crate) unsafe fn guard_pair<A: Poisonable, B: Poisonable>(
    a: *mut A,
    b: *mut B,
    f: impl FnOnce(&mut A, &mut B) -> CapiResult,
) -> HdvpdStatus {
    if a.is_null() {
        return finish(Ok(Err(CapiError::Null(A::NAME))));
    }
    if b.is_null() {
        return finish(Ok(Err(CapiError::Null(B::NAME))));
    }
    let result = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: non-NULL, live and unshared for the call (the caller's contract);
        // of distinct types, so distinct objects.
        let (a, b) = unsafe { (&mut *a, &mut *b) };
        if *a.poisoned() {
            return Err(CapiError::Poisoned(A::NAME));
        }
        if *b.poisoned() {
            return Err(CapiError::Poisoned(B::NAME));
        }
        f(a, b)
    }));
    if result.is_err() {
        // SAFETY: as above; the `&mut`s inside the closure ended with the unwind.
        unsafe {
            *(*a).poisoned() = true;
            *(*b).poisoned() = true;
        }
    }
    finish(result)
}

fn check_pointer<T>(ptr: *const T, len: usize, what: &'static str) -> CapiResult<bool> {
    if len == 0 {
        return Ok(false);
    }
    if ptr.is_null() {
        return Err(CapiError::Null(what));
    }
    if !ptr.is_aligned() {
        return Err(CapiError::Misaligned(what));
    }
    if len
        .checked_mul(size_of::<T>())
        .is_none_or(|b| b > isize::MAX as usize)
    {
        return Err(CapiError::TooLong { what, len });
    }
    Ok(true)
}

/// `len` elements at `ptr` as a slice; NULL is accepted only for `len == 0`.
///
/// # Safety
/// Where `len > 0`: `ptr` points to `len` initialized `T`s that nothing writes while
/// the returned slice lives.
pub(crate) unsafe fn input<'a, T>(
    ptr: *const T,
    len: usize,
    what: &'static str,
) -> CapiResult<&'a [T]> {
    if !check_pointer(ptr, len, what)? {
        return Ok(&[]);
    }
    // SAFETY: non-NULL, aligned, at most isize::MAX bytes (checked), readable for
    // `len` elements (the caller's contract).
    Ok(unsafe { std::slice::from_raw_parts(ptr, len) })
}

/// As [`input`], writable.
///
/// # Safety
/// Where `len > 0`: `ptr` points to `len` `T`s that nothing else reads or writes
/// while the returned slice lives ([`check_disjoint`] checks the other arguments).
pub(crate) unsafe fn output<'a, T>(
    ptr: *mut T,
    len: usize,
    what: &'static str,
) -> CapiResult<&'a mut [T]> {
    if !check_pointer(ptr, len, what)? {
        return Ok(&mut []);
    }
    // SAFETY: as in `input`, and exclusive (the caller's contract).
    Ok(unsafe { std::slice::from_raw_parts_mut(ptr, len) })
}

/// `len` floats as `len / 3` points.
///
/// # Safety
/// As [`input`] for `len` floats.
pub(crate) unsafe fn points<'a>(
    ptr: *const f32,
    len: usize,
    what: &'static str,
) -> CapiResult<&'a [[f32; 3]]> {
    if !len.is_multiple_of(3) {
        return Err(CapiError::NotMultiple {
            what,
            multiple: 3,
            found: len,
        });
    }
    // SAFETY: [f32; 3] has f32's alignment and no padding, so `len` floats are
    // `len / 3` points (the caller's contract covers the floats).
    unsafe { input(ptr.cast::<[f32; 3]>(), len / 3, what) }
}

/// As [`points`], writable.
///
/// # Safety
/// As [`output`] for `len` floats.
pub(crate) unsafe fn points_mut<'a>(
    ptr: *mut f32,
    len: usize,
    what: &'static str,
) -> CapiResult<&'a mut [[f32; 3]]> {
    if !len.is_multiple_of(3) {
        return Err(CapiError::NotMultiple {
            what,
            multiple: 3,
            found: len,
        });
    }
    // SAFETY: as in `points`.
    unsafe { output(ptr.cast::<[f32; 3]>(), len / 3, what) }
}

/// A named byte range of an argument buffer, for overlap checks.
#[derive(Clone, Copy)]
pub(crate) struct Span {
    pub name: &'static str,
    start: usize,
    end: usize,
}

impl Span {
    pub fn of<T>(name: &'static str, ptr: *const T, len: usize) -> Span {
        let start = ptr as usize;
        Span {
            name,
            start,
            end: start.saturating_add(len.saturating_mul(size_of::<T>())),
        }
    }
}

/// Outputs must overlap neither each other nor any input: Rust's `&mut` promises
/// exclusive access, and a step reading a buffer it writes would be undefined.
pub(crate) fn check_disjoint(outputs: &[Span], inputs: &[Span]) -> CapiResult {
    for (i, o) in outputs.iter().enumerate() {
        for other in outputs[i + 1..].iter().chain(inputs) {
            if o.start < o.end
                && other.start < other.end
                && o.start < other.end
                && other.start < o.end
            {
                return Err(CapiError::Overlap {
                    out: o.name,
                    other: other.name,
                });
            }
        }
    }
    Ok(())
}
