//! Which kernels an instance runs: a per-instance choice ([`KernelChoice`]), active on
//! a thread while that instance works on it.
//!
//! Why a thread-local and not an argument: the choice is read inside ~20 element-wise,
//! attention and neighbour kernels that every stage shares, deep below the stages'
//! signatures. Each stage ([`crate::Dynamics`], [`crate::encode::Encoder`],
//! [`crate::render::Renderer`], [`crate::plan::Planner`], [`crate::Pipeline`]) keeps the choice that
//! was active on the thread that created it and makes it active for the length of each
//! call ([`KernelChoice::enter`]); its pool hands the caller's choice to every worker
//! for the length of each job (`parallel::ThreadPool::run`). So two instances in one
//! process, on one thread or several, never change each other's arithmetic, and no
//! process-wide switch exists.

use std::cell::Cell;
use std::marker::PhantomData;

use super::KernelSet;

/// The kernels an instance may use. The default is the fastest this CPU runs, with
/// streaming stores and the fp16 kernels on: what every stage uses unless its creator
/// made another choice active ([`KernelChoice::enter`]) when creating it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelChoice {
    /// No instruction set faster than this (e.g. [`KernelSet::Avx2Fma`] on an
    /// AVX-512 machine, to run what an AVX2 robot computer runs;
    /// [`KernelSet::Portable`] for the plain-Rust reference kernels). The kernels use
    /// the fastest set at or below it that the CPU has.
    pub fastest: KernelSet,
    /// Non-temporal stores of write-once rows (AVX-512 only; the same bits either
    /// way, only the memory traffic differs).
    pub streaming_stores: bool,
    /// The fp16 element-wise kernels beside bf16 matmuls (AVX512-FP16 CPUs only;
    /// results within the bf16 bounds of docs/model.md either way).
    pub fp16: bool,
}

impl Default for KernelChoice {
    fn default() -> Self {
        KernelChoice::DEFAULT
    }
}

thread_local! {
    static ACTIVE: Cell<KernelChoice> = const { Cell::new(KernelChoice::DEFAULT) };
}

impl KernelChoice {
    /// The fastest kernels the CPU runs, streaming stores and fp16 on.
    pub const DEFAULT: KernelChoice = KernelChoice {
        fastest: KernelSet::Avx512,
        streaming_stores: true,
        fp16: true,
    };

    /// The portable kernels only (the reference other CPUs run).
    pub const PORTABLE: KernelChoice = KernelChoice {
        fastest: KernelSet::Portable,
        streaming_stores: false,
        fp16: false,
    };

    /// This choice with no set faster than `fastest`.
    pub const fn with_fastest(self, fastest: KernelSet) -> Self {
        KernelChoice { fastest, ..self }
    }

    /// The choice active on this thread (the default unless a scope is open).
    #[inline(always)]
    pub fn active() -> KernelChoice {
        ACTIVE.with(Cell::get)
    }

    /// Makes this choice active on the calling thread until the returned scope is
    /// dropped (scopes nest; dropping one restores the choice before it). No
    /// allocation.
    pub fn enter(self) -> KernelScope {
        KernelScope {
            previous: ACTIVE.with(|c| c.replace(self)),
            _not_send: PhantomData,
        }
    }

    /// Whether kernels of `set` may run under this choice (the CPU aside).
    pub fn allows(self, set: KernelSet) -> bool {
        set.rank() >= self.fastest.rank()
    }
}

/// An open [`KernelChoice::enter`]: restores the thread's previous choice when dropped.
/// Bound to its thread (not `Send`).
#[must_use = "the choice is active only while the scope lives"]
pub struct KernelScope {
    previous: KernelChoice,
    _not_send: PhantomData<*const ()>,
}

impl Drop for KernelScope {
    fn drop(&mut self) {
        ACTIVE.with(|c| c.set(self.previous));
    }
}
