//! hdvpd-capi: the HD-VPD runtime (encoder, dynamics, renderer) behind a C ABI.
//!
//! The header `include/hdvpd.h` is generated from this crate by cbindgen (config in
//! `capi/cbindgen.toml`); `capi/tests/header.rs` fails when the checked-in header
//! differs from what cbindgen makes of the current source. The doc comments below are
//! the header's comments. The contract common to all calls (ownership, allocation,
//! threads, errors) is stated at the top of the header (`cbindgen.toml`, `header`).
//!
//! Every extern function runs under a panic guard (`ffi::guard`): no Rust panic
//! unwinds into C; it becomes `HDVPD_STATUS_PANIC` and poisons the handle involved.

use std::ffi::{c_char, CStr};
use std::path::Path;
use std::time::{Duration, Instant};

use hdvpd_runtime::config::{SKELETON_POINTS, SKELETON_STEPS};
use hdvpd_runtime::dynamics::{AnchorChoice, Skeleton, StepInput};
use hdvpd_runtime::encode::{
    render_view, rig_camera, Camera, Depth, Encoder, Intrinsics, Observation,
};
use hdvpd_runtime::error::InputError;
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::limits::{check_image_size, MAX_CAMERAS};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::plan::{centroid, Cost, GraspCost, Planner, Plans, PushCost, Region};
use hdvpd_runtime::render::{Renderer, DEFAULT_GRID_CELLS};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::{Dynamics, Weights};

#[cfg(feature = "count-allocations")]
mod alloc;
mod ffi;

use ffi::{
    check_disjoint, guard, guard_handle, guard_pair, input, output, points, points_mut, CapiError,
    CapiResult, Poisonable, Span,
};

/// Version of this ABI: bumped on every incompatible change of a signature, struct
/// layout or status code. Compare with `hdvpd_abi_version()` when loading the shared
/// library at run time.
pub const HDVPD_ABI_VERSION: u32 = 1;

/// Points of one robot skeleton (world frame, metres).
pub const HDVPD_SKELETON_POINTS: usize = 26;

/// Skeletons one dynamics step reads (T−2, T−1, T).
pub const HDVPD_SKELETON_STEPS: usize = 3;

// cbindgen writes the literals above; these tie them to the runtime's constants.
const _: () = assert!(HDVPD_SKELETON_POINTS == SKELETON_POINTS);
const _: () = assert!(HDVPD_SKELETON_STEPS == SKELETON_STEPS);

/// Floats of one skeleton (`HDVPD_SKELETON_POINTS` × xyz).
const SKELETON_FLOATS: usize = HDVPD_SKELETON_POINTS * 3;

/// Result of every fallible call. On anything but `HDVPD_STATUS_OK`,
/// `hdvpd_last_error()` describes the failure and no output was written except
/// where the call says otherwise.
#[repr(i32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HdvpdStatus {
    Ok = 0,
    /// A required pointer (handle, buffer with nonzero length, out-parameter) is NULL.
    NullPointer = 1,
    /// A buffer's length does not match the shape the call needs.
    Length = 2,
    /// An argument is out of its domain (unknown precision, misaligned or
    /// overlapping buffers, path not UTF-8, ...).
    InvalidArgument = 3,
    /// The weights file cannot be opened or is not valid hdvpd weights.
    Weights = 4,
    /// The inputs are invalid for the model (too few or too many particles,
    /// non-finite or out-of-range values, bad camera, no valid depth, ...).
    Input = 5,
    /// Not available on this machine or in this build (bf16 without AMX, the
    /// allocation counter without its feature).
    Unsupported = 6,
    /// Memory limit (HDVPD_MEMORY_LIMIT) exceeded or a thread could not be spawned.
    Resource = 7,
    /// Reading or writing a file failed.
    Io = 8,
    /// A panic inside the library was caught; the handle is now poisoned.
    Panic = 9,
    /// The handle was poisoned by an earlier panic; only its `_free` call works.
    Poisoned = 10,
}

/// Arithmetic of the weight matmuls (the `precision` argument of the create calls).
#[repr(i32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HdvpdPrecision {
    /// f32 operands and accumulation: the reference, on every CPU.
    F32 = 0,
    /// bf16 operands, f32 accumulation, on Intel AMX tiles (Sapphire Rapids or
    /// later, Linux); `HDVPD_STATUS_UNSUPPORTED` elsewhere. The process asks Linux
    /// for AMX permission once. A call's AMX matmuls on the calling thread (pool
    /// thread 0) load a tile configuration, which the call releases
    /// (`tilerelease`) before it returns: no AMX state stays on the caller's thread
    /// (the pool's workers keep theirs between calls). Not verifiable on CPUs
    /// without AMX, where this path never runs.
    Bf16 = 1,
}

fn precision(p: i32) -> CapiResult<MatmulPrecision> {
    match p {
        x if x == HdvpdPrecision::F32 as i32 => Ok(MatmulPrecision::F32),
        x if x == HdvpdPrecision::Bf16 as i32 => Ok(MatmulPrecision::Bf16),
        other => Err(CapiError::Invalid(format!(
            "precision {other}: expected HDVPD_PRECISION_F32 (0) or HDVPD_PRECISION_BF16 (1)"
        ))),
    }
}

/// Validated model weights (opaque). Loading memory-maps the safetensors file,
/// validates every tensor against the schema of the config in its metadata and
/// unpacks them to f32; the mapping is closed before the call returns. Runtimes,
/// encoders and renderers copy what they need at create: the weights may be freed
/// after the create calls.
pub struct HdvpdWeights {
    weights: Weights,
}

/// The dynamics runtime (opaque): buffers for a fixed particle capacity and a pool
/// of `threads` threads (the caller's included), all made at create.
pub struct HdvpdRuntime {
    runtime: Dynamics,
    poisoned: bool,
}

/// The encoder (opaque): observations → particles; buffers for fixed image, camera
/// and particle maxima and its own pool, all made at create.
pub struct HdvpdEncoder {
    encoder: Encoder,
    pool: ThreadPool,
    poisoned: bool,
}

/// The renderer (opaque): particles → RGB and depth images; buffers for a fixed
/// particle maximum and its own pool, all made at create.
pub struct HdvpdRenderer {
    renderer: Renderer,
    pool: ThreadPool,
    poisoned: bool,
}

impl Poisonable for HdvpdRuntime {
    const NAME: &'static str = "runtime";
    fn poisoned(&mut self) -> &mut bool {
        &mut self.poisoned
    }
}

impl Poisonable for HdvpdEncoder {
    const NAME: &'static str = "encoder";
    fn poisoned(&mut self) -> &mut bool {
        &mut self.poisoned
    }
}

impl Poisonable for HdvpdRenderer {
    const NAME: &'static str = "renderer";
    fn poisoned(&mut self) -> &mut bool {
        &mut self.poisoned
    }
}

/// What a weights file holds.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct HdvpdModelInfo {
    /// F: features per particle (`f` buffers hold N·F floats).
    pub feature_dim: usize,
    /// The particle count the model was trained with.
    pub particles: usize,
    /// The fewest particles a dynamics step accepts.
    pub min_particles: usize,
    /// Largest valid depth in metres; larger or 0 counts as no depth.
    pub max_depth: f32,
}

/// A particle state read by a call: `x` holds N positions (3·N floats, xyz in
/// metres, world frame), `f` N·F features. N is `x_len / 3`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct HdvpdStateIn {
    pub x: *const f32,
    pub x_len: usize,
    pub f: *const f32,
    pub f_len: usize,
}

/// A particle state written by a call, laid out as `HdvpdStateIn`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct HdvpdStateOut {
    pub x: *mut f32,
    pub x_len: usize,
    pub f: *mut f32,
    pub f_len: usize,
}

/// A pinhole camera (OpenCV convention: x right, y down, z forward).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct HdvpdCamera {
    pub width: usize,
    pub height: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Camera-to-world rigid transform, row-major 4×4 `[R t; 0 0 0 1]`.
    pub camera_to_world: [f32; 16],
}

impl HdvpdCamera {
    fn camera(&self) -> Camera {
        let m = &self.camera_to_world;
        Camera {
            width: self.width,
            height: self.height,
            intrinsics: Intrinsics {
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            },
            camera_to_world: [0, 1, 2, 3]
                .map(|r| [m[4 * r], m[4 * r + 1], m[4 * r + 2], m[4 * r + 3]]),
        }
    }

    fn from_camera(c: &Camera) -> Self {
        let mut m = [0f32; 16];
        for (r, row) in c.camera_to_world.iter().enumerate() {
            m[4 * r..4 * r + 4].copy_from_slice(row);
        }
        HdvpdCamera {
            width: c.width,
            height: c.height,
            fx: c.intrinsics.fx,
            fy: c.intrinsics.fy,
            cx: c.intrinsics.cx,
            cy: c.intrinsics.cy,
            camera_to_world: m,
        }
    }

    /// width·height, or an error where it overflows.
    fn pixels(&self) -> CapiResult<usize> {
        self.width
            .checked_mul(self.height)
            .filter(|p| p.checked_mul(3).is_some())
            .ok_or_else(|| {
                CapiError::Invalid(format!("camera {}×{} overflows", self.height, self.width))
            })
    }
}

/// One camera's images at one timestep. Depth is either metres (`depth_m`, 0 or
/// non-finite = invalid) or millimetres (`depth_mm`, 0 = invalid): set exactly one of
/// the two pointers, the other NULL.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct HdvpdObservation {
    pub camera: HdvpdCamera,
    /// Row-major H×W×3 RGB bytes.
    pub rgb: *const u8,
    pub rgb_len: usize,
    pub depth_m: *const f32,
    pub depth_mm: *const u16,
    /// Elements of the depth image (H·W).
    pub depth_len: usize,
}

/// The handle `make` builds into `*out`, or an error (then `*out` is left alone).
/// `out` is checked first, so nothing is built for a NULL one.
///
/// # Safety
/// `out` is NULL or writable.
unsafe fn put<T>(out: *mut *mut T, make: impl FnOnce() -> CapiResult<T>) -> CapiResult {
    if out.is_null() {
        return Err(CapiError::Null("out"));
    }
    let boxed = Box::into_raw(Box::new(make()?));
    // SAFETY: non-NULL and writable (the caller's contract).
    unsafe { *out = boxed };
    Ok(())
}

/// # Safety
/// `w` is NULL or a live weights handle.
unsafe fn weights_ref<'a>(w: *const HdvpdWeights) -> CapiResult<&'a Weights> {
    // SAFETY: NULL or live (the caller's contract); only read.
    unsafe { w.as_ref() }
        .map(|w| &w.weights)
        .ok_or(CapiError::Null("weights"))
}

/// Frees a handle made by `Box::into_raw`; NULL is a no-op.
///
/// # Safety
/// `h` is NULL or a live handle of this type that no one uses afterwards.
unsafe fn free<T>(h: *mut T) {
    if !h.is_null() {
        // Dropping joins a pool's workers; a panic there must not reach C either.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            // SAFETY: made by `Box::into_raw` in `put`, not freed before (contract).
            drop(unsafe { Box::from_raw(h) })
        }));
    }
}

/// The library's version, e.g. "0.1.0" (static, NUL-terminated).
#[no_mangle]
pub extern "C" fn hdvpd_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// `HDVPD_ABI_VERSION` of the library actually linked or loaded.
#[no_mangle]
pub extern "C" fn hdvpd_abi_version() -> u32 {
    HDVPD_ABI_VERSION
}

/// The message of the calling thread's most recent failed call ("" if none), as
/// UTF-8, NUL-terminated. Owned by the library; valid until the thread's next failed
/// call. Successful calls leave it alone.
#[no_mangle]
pub extern "C" fn hdvpd_last_error() -> *const c_char {
    ffi::last_error_ptr()
}

/// Heap allocations made by the library's Rust code (all threads, since the process
/// started) into `*out`. `HDVPD_STATUS_UNSUPPORTED` in builds without the
/// `count-allocations` feature (on by default). A control loop reads it before and
/// after its steady-state iterations: the difference is 0.
///
/// # Safety
/// `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_allocation_count(out: *mut u64) -> HdvpdStatus {
    guard(|| {
        if out.is_null() {
            return Err(CapiError::Null("out"));
        }
        #[cfg(feature = "count-allocations")]
        {
            // SAFETY: non-NULL and writable (the caller's contract).
            unsafe { *out = alloc::allocations() };
            Ok(())
        }
        #[cfg(not(feature = "count-allocations"))]
        Err(CapiError::Unsupported(
            "allocation counting: the library was built without the `count-allocations` feature",
        ))
    })
}

/// Loads and validates a weights file (`path`: NUL-terminated UTF-8). Allocates the
/// handle and the f32 tensors; runs on the calling thread.
///
/// # Safety
/// `path` is NULL or NUL-terminated; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_weights_load(
    path: *const c_char,
    out: *mut *mut HdvpdWeights,
) -> HdvpdStatus {
    guard(|| {
        if path.is_null() {
            return Err(CapiError::Null("path"));
        }
        // SAFETY: non-NULL and NUL-terminated (the caller's contract).
        let path = unsafe { CStr::from_ptr(path) }
            .to_str()
            .map_err(|_| CapiError::Invalid("path is not UTF-8".into()))?;
        let load = || {
            let weights = Weights::load(Path::new(path)).map_err(hdvpd_runtime::Error::from)?;
            Ok(HdvpdWeights { weights })
        };
        // SAFETY: `out` is NULL or writable (the caller's contract).
        unsafe { put(out, load) }
    })
}

/// The model's sizes into `*out`. No allocation.
///
/// # Safety
/// `weights` is NULL or live; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_weights_info(
    weights: *const HdvpdWeights,
    out: *mut HdvpdModelInfo,
) -> HdvpdStatus {
    guard(|| {
        // SAFETY: NULL or live (the caller's contract).
        let w = unsafe { weights_ref(weights) }?;
        if out.is_null() {
            return Err(CapiError::Null("out"));
        }
        let c = w.config();
        // SAFETY: non-NULL and writable (the caller's contract).
        unsafe {
            *out = HdvpdModelInfo {
                feature_dim: c.feature_dim,
                particles: c.particles,
                min_particles: c.min_particles(),
                max_depth: c.encoder.max_depth,
            }
        };
        Ok(())
    })
}

/// Frees weights (NULL: no-op). Handles created from them stay valid.
///
/// # Safety
/// `weights` is NULL or a live handle, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_weights_free(weights: *mut HdvpdWeights) {
    // SAFETY: the caller's contract.
    unsafe { free(weights) }
}

/// Creates a dynamics runtime for states of up to `capacity` particles, with a pool
/// of `threads` threads (0 counts as 1): `threads − 1` workers are spawned here and
/// park on a condition variable between calls; each step runs on the calling thread
/// (pool thread 0) and the workers. Allocates every buffer a step needs; `precision`
/// is an `HdvpdPrecision`.
///
/// # Safety
/// `weights` is NULL or live; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_runtime_create(
    weights: *const HdvpdWeights,
    capacity: usize,
    threads: usize,
    precision: i32,
    out: *mut *mut HdvpdRuntime,
) -> HdvpdStatus {
    guard(|| {
        // SAFETY: NULL or live (the caller's contract).
        let w = unsafe { weights_ref(weights) }?;
        let p = self::precision(precision)?;
        let rt = || {
            let mut runtime = Dynamics::new(w, capacity, threads)?;
            runtime.set_matmul_precision(p)?;
            Ok(HdvpdRuntime {
                runtime,
                poisoned: false,
            })
        };
        // SAFETY: `out` is NULL or writable (the caller's contract).
        unsafe { put(out, rt) }
    })
}

/// Frees a runtime and joins its workers (NULL: no-op).
///
/// # Safety
/// `runtime` is NULL or a live handle, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_runtime_free(runtime: *mut HdvpdRuntime) {
    // SAFETY: the caller's contract.
    unsafe { free(runtime) }
}

/// `len` floats as skeletons (26 points × xyz each).
///
/// # Safety
/// As `ffi::input` for `len` floats.
unsafe fn skeletons<'a>(ptr: *const f32, len: usize) -> CapiResult<&'a [Skeleton]> {
    // SAFETY: the caller's contract.
    unsafe { skeletons_named(ptr, len, "skeletons") }
}

/// As [`skeletons`], named `what` in errors.
///
/// # Safety
/// As `ffi::input` for `len` floats.
unsafe fn skeletons_named<'a>(
    ptr: *const f32,
    len: usize,
    what: &'static str,
) -> CapiResult<&'a [Skeleton]> {
    if !len.is_multiple_of(SKELETON_FLOATS) {
        return Err(CapiError::NotMultiple {
            what,
            multiple: SKELETON_FLOATS,
            found: len,
        });
    }
    // SAFETY: `Skeleton` is `[[f32; 3]; 26]`: f32's alignment, no padding, so `len`
    // floats are `len / 78` skeletons (the caller's contract covers the floats).
    unsafe { input(ptr.cast::<Skeleton>(), len / SKELETON_FLOATS, what) }
}

/// The read-only spans of two states and the skeletons, for overlap checks.
fn in_spans(
    prev: &HdvpdStateIn,
    last: &HdvpdStateIn,
    skel: *const f32,
    skel_len: usize,
) -> [Span; 5] {
    [
        Span::of("prev.x", prev.x, prev.x_len),
        Span::of("prev.f", prev.f, prev.f_len),
        Span::of("last.x", last.x, last.x_len),
        Span::of("last.f", last.f, last.f_len),
        Span::of("skeletons", skel, skel_len),
    ]
}

/// One dynamics step: from the states at T−2 (`prev`) and T−1 (`last`, N particles)
/// and the skeletons at T−2, T−1, T (`skeletons`: 3 × 26 × xyz = 234 floats,
/// step-major) predicts the state at T into `next` (N particles). Anchors are
/// sampled from `seed`; the same inputs and seed give the same bits for any thread
/// count (and the same bits as `Dynamics::step` with `AnchorChoice::Seeded(seed)`).
/// No allocation; runs on the calling thread and the runtime's workers; the caller
/// waits. Outputs must not overlap inputs. On an error `next` may be partly written.
///
/// # Safety
/// `runtime` is NULL or live and not used by another thread during the call; every
/// non-NULL buffer pointer is valid for its length.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_runtime_step(
    runtime: *mut HdvpdRuntime,
    prev: HdvpdStateIn,
    last: HdvpdStateIn,
    skeletons: *const f32,
    skeletons_len: usize,
    seed: u64,
    next: HdvpdStateOut,
) -> HdvpdStatus {
    let body = |h: &mut HdvpdRuntime| -> CapiResult {
        check_disjoint(
            &[
                Span::of("next.x", next.x, next.x_len),
                Span::of("next.f", next.f, next.f_len),
            ],
            &in_spans(&prev, &last, skeletons, skeletons_len),
        )?;
        // SAFETY: each pointer is valid for its length (the caller's contract); the
        // outputs overlap nothing (checked above).
        let (skel, x_prev, f_prev, x_last, f_last, x_next, f_next) = unsafe {
            (
                self::skeletons(skeletons, skeletons_len)?,
                points(prev.x, prev.x_len, "prev.x")?,
                input(prev.f, prev.f_len, "prev.f")?,
                points(last.x, last.x_len, "last.x")?,
                input(last.f, last.f_len, "last.f")?,
                points_mut(next.x, next.x_len, "next.x")?,
                output(next.f, next.f_len, "next.f")?,
            )
        };
        let skel: &[Skeleton; SKELETON_STEPS] = skel.try_into().map_err(|_| CapiError::Length {
            what: "skeletons",
            expected: SKELETON_STEPS * SKELETON_FLOATS,
            found: skeletons_len,
        })?;
        let input = StepInput {
            x_prev,
            f_prev,
            x_last,
            f_last,
            skeletons: skel,
        };
        h.runtime
            .step(&input, AnchorChoice::Seeded(seed), x_next, f_next)
            .map_err(CapiError::from)
    };
    // SAFETY: `runtime` is NULL or live and unshared (the caller's contract).
    unsafe { guard_handle(runtime, body) }
}

/// Rolls out H steps from `prev` and `last` (N particles each) along `skeletons`
/// (H + 2 skeletons, (H + 2) × 78 floats, H ≥ 1): step h predicts state h into
/// `out.x[h·3N ..]` and `out.f[h·N·F ..]` (`out` holds H·N particles), reading
/// skeletons h, h+1, h+2; anchors seeded from `(seed, h)` as `Dynamics::rollout`.
/// No allocation; threads as `hdvpd_runtime_step`.
///
/// # Safety
/// As `hdvpd_runtime_step`.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_runtime_rollout(
    runtime: *mut HdvpdRuntime,
    prev: HdvpdStateIn,
    last: HdvpdStateIn,
    skeletons: *const f32,
    skeletons_len: usize,
    seed: u64,
    out: HdvpdStateOut,
) -> HdvpdStatus {
    let body = |h: &mut HdvpdRuntime| -> CapiResult {
        check_disjoint(
            &[
                Span::of("out.x", out.x, out.x_len),
                Span::of("out.f", out.f, out.f_len),
            ],
            &in_spans(&prev, &last, skeletons, skeletons_len),
        )?;
        // SAFETY: as in `hdvpd_runtime_step`.
        let (skel, x_prev, f_prev, x_last, f_last, x_out, f_out) = unsafe {
            (
                self::skeletons(skeletons, skeletons_len)?,
                points(prev.x, prev.x_len, "prev.x")?,
                input(prev.f, prev.f_len, "prev.f")?,
                points(last.x, last.x_len, "last.x")?,
                input(last.f, last.f_len, "last.f")?,
                points_mut(out.x, out.x_len, "out.x")?,
                output(out.f, out.f_len, "out.f")?,
            )
        };
        h.runtime
            .rollout(x_prev, f_prev, x_last, f_last, skel, seed, x_out, f_out)
            .map_err(CapiError::from)
    };
    // SAFETY: `runtime` is NULL or live and unshared (the caller's contract).
    unsafe { guard_handle(runtime, body) }
}

/// Creates an encoder for up to `max_cameras` images of at most
/// `max_height × max_width` pixels (multiples of 8) and up to `max_particles`
/// particles per call, with its own pool of `threads` threads (spawned here, as for
/// the runtime). Allocates every buffer an encode needs.
///
/// # Safety
/// `weights` is NULL or live; `out` is NULL or writable.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn hdvpd_encoder_create(
    weights: *const HdvpdWeights,
    max_height: usize,
    max_width: usize,
    max_cameras: usize,
    max_particles: usize,
    threads: usize,
    precision: i32,
    out: *mut *mut HdvpdEncoder,
) -> HdvpdStatus {
    guard(|| {
        // SAFETY: NULL or live (the caller's contract).
        let w = unsafe { weights_ref(weights) }?;
        let p = self::precision(precision)?;
        let enc = || {
            let pool = ThreadPool::try_new(threads).map_err(hdvpd_runtime::Error::from)?;
            let mut encoder = Encoder::try_new(
                w,
                max_height,
                max_width,
                max_cameras,
                max_particles,
                pool.threads(),
            )?;
            encoder.set_matmul_precision(p)?;
            Ok(HdvpdEncoder {
                encoder,
                pool,
                poisoned: false,
            })
        };
        // SAFETY: `out` is NULL or writable (the caller's contract).
        unsafe { put(out, enc) }
    })
}

/// Frees an encoder and joins its workers (NULL: no-op).
///
/// # Safety
/// `encoder` is NULL or a live handle, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_encoder_free(encoder: *mut HdvpdEncoder) {
    // SAFETY: the caller's contract.
    unsafe { free(encoder) }
}

/// An observation as the runtime's view of it.
///
/// # Safety
/// `o`'s pointers are valid for their lengths.
unsafe fn observation<'a>(o: &HdvpdObservation) -> CapiResult<Observation<'a>> {
    // SAFETY (the unsafe blocks below): each pointer is valid for its length (the
    // caller's contract).
    let depth = match (o.depth_m.is_null(), o.depth_mm.is_null()) {
        (false, true) => {
            Depth::Meters(unsafe { input(o.depth_m, o.depth_len, "observation depth_m") }?)
        }
        (true, false) => {
            // SAFETY: `depth_mm` is valid for `depth_len` values (the caller's contract).
            Depth::Millimeters(unsafe { input(o.depth_mm, o.depth_len, "observation depth_mm") }?)
        }
        (true, true) if o.depth_len == 0 => Depth::Meters(&[]),
        (true, true) => return Err(CapiError::Null("observation depth_m and depth_mm")),
        (false, false) => {
            return Err(CapiError::Invalid(
                "observation: set one of depth_m and depth_mm, the other NULL".into(),
            ))
        }
    };
    Ok(Observation {
        camera: o.camera.camera(),
        // SAFETY: `rgb` is valid for `rgb_len` values (the caller's contract).
        rgb: unsafe { input(o.rgb, o.rgb_len, "observation rgb") }?,
        depth,
    })
}

/// The `cameras` observations at `observations` as the runtime's views, in a fixed
/// array (no allocation) with the count; each one's buffers checked against `outs`
/// for overlap.
///
/// # Safety
/// `observations` is NULL or points to `cameras` observations whose buffers are
/// valid for their lengths.
unsafe fn views<'a>(
    what: &'static str,
    observations: *const HdvpdObservation,
    cameras: usize,
    outs: &[Span],
) -> CapiResult<([Observation<'a>; MAX_CAMERAS], usize)> {
    // SAFETY: `observations` is valid for `cameras` elements (the caller's contract).
    let obs = unsafe { input(observations, cameras, "observations") }?;
    if obs.is_empty() || obs.len() > MAX_CAMERAS {
        return Err(InputError::CameraCount {
            what,
            found: obs.len(),
            max: MAX_CAMERAS,
        }
        .into());
    }
    for o in obs {
        let ins = [
            Span::of("observation rgb", o.rgb, o.rgb_len),
            Span::of("observation depth_m", o.depth_m, o.depth_len),
            Span::of("observation depth_mm", o.depth_mm, o.depth_len),
        ];
        check_disjoint(outs, &ins)?;
    }
    // SAFETY: every observation's buffers are valid for their lengths (contract).
    let first = unsafe { observation(&obs[0]) }?;
    let mut views = [first; MAX_CAMERAS];
    for (slot, o) in views.iter_mut().zip(obs).skip(1) {
        // SAFETY: as above.
        *slot = unsafe { observation(o) }?;
    }
    Ok((views, obs.len()))
}

/// Encodes one timestep's `cameras` observations into `out` (N = `out.x_len / 3`
/// particles, ≤ the encoder's `max_particles`), deterministically for a seed. No
/// allocation; runs on the calling thread and the encoder's workers. On an error
/// `out` may be partly written.
///
/// # Safety
/// `encoder` is NULL or live and not used by another thread during the call;
/// `observations` is NULL or points to `cameras` observations whose buffers are
/// valid for their lengths; `out`'s buffers are valid for their lengths.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_encode(
    encoder: *mut HdvpdEncoder,
    observations: *const HdvpdObservation,
    cameras: usize,
    seed: u64,
    out: HdvpdStateOut,
) -> HdvpdStatus {
    let body = |h: &mut HdvpdEncoder| -> CapiResult {
        let outs = [
            Span::of("out.x", out.x, out.x_len),
            Span::of("out.f", out.f, out.f_len),
        ];
        // SAFETY: `observations` is valid for `cameras` elements whose buffers are
        // valid for their lengths, and `out`'s buffers for theirs (the caller's
        // contract); the outputs overlap no input (checked by `views`).
        let ((views, count), x, f) = unsafe {
            (
                self::views("encode", observations, cameras, &outs)?,
                points_mut(out.x, out.x_len, "out.x")?,
                output(out.f, out.f_len, "out.f")?,
            )
        };
        h.encoder.encode(&h.pool, &views[..count], seed, x, f)?;
        Ok(())
    };
    // SAFETY: `encoder` is NULL or live and unshared (the caller's contract).
    unsafe { guard_handle(encoder, body) }
}

/// Creates a renderer for states of up to `max_particles` particles with its own
/// pool of `threads` threads (spawned here). Allocates every buffer a render needs
/// (including a 2²⁴-cell occupancy grid, 32 MiB).
///
/// # Safety
/// `weights` is NULL or live; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_renderer_create(
    weights: *const HdvpdWeights,
    max_particles: usize,
    threads: usize,
    out: *mut *mut HdvpdRenderer,
) -> HdvpdStatus {
    guard(|| {
        // SAFETY: NULL or live (the caller's contract).
        let w = unsafe { weights_ref(weights) }?;
        let r = || {
            let pool = ThreadPool::try_new(threads).map_err(hdvpd_runtime::Error::from)?;
            let renderer = Renderer::try_new(w, max_particles, pool.threads(), DEFAULT_GRID_CELLS)?;
            Ok(HdvpdRenderer {
                renderer,
                pool,
                poisoned: false,
            })
        };
        // SAFETY: `out` is NULL or writable (the caller's contract).
        unsafe { put(out, r) }
    })
}

/// Frees a renderer and joins its workers (NULL: no-op).
///
/// # Safety
/// `renderer` is NULL or a live handle, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_renderer_free(renderer: *mut HdvpdRenderer) {
    // SAFETY: the caller's contract.
    unsafe { free(renderer) }
}

/// Renders `state` from `camera` into `rgb` (H·W·3 floats in [0, 1], row-major) and
/// `depth` (H·W floats, camera depth in metres, 0 = nothing hit). No allocation;
/// runs on the calling thread and the renderer's workers.
///
/// # Safety
/// `renderer` is NULL or live and not used by another thread during the call;
/// `camera` is NULL or readable; every buffer is valid for its length.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_render(
    renderer: *mut HdvpdRenderer,
    camera: *const HdvpdCamera,
    state: HdvpdStateIn,
    rgb: *mut f32,
    rgb_len: usize,
    depth: *mut f32,
    depth_len: usize,
) -> HdvpdStatus {
    let body = |h: &mut HdvpdRenderer| -> CapiResult {
        // SAFETY: NULL or readable (the caller's contract).
        let cam = unsafe { camera.as_ref() }.ok_or(CapiError::Null("camera"))?;
        cam.pixels()?;
        check_disjoint(
            &[
                Span::of("rgb", rgb, rgb_len),
                Span::of("depth", depth, depth_len),
            ],
            &[
                Span::of("state.x", state.x, state.x_len),
                Span::of("state.f", state.f, state.f_len),
            ],
        )?;
        // SAFETY: every buffer is valid for its length (the caller's contract); the
        // outputs overlap nothing (checked above).
        let (x, f, rgb, depth) = unsafe {
            (
                points(state.x, state.x_len, "state.x")?,
                input(state.f, state.f_len, "state.f")?,
                output(rgb, rgb_len, "rgb")?,
                output(depth, depth_len, "depth")?,
            )
        };
        h.renderer
            .render(&h.pool, &cam.camera(), x, f, rgb, depth)?;
        Ok(())
    };
    // SAFETY: `renderer` is NULL or live and unshared (the caller's contract).
    unsafe { guard_handle(renderer, body) }
}

/// What a plan cost scores (`HdvpdPlanCost::kind`).
#[repr(i32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HdvpdCostKind {
    /// The paper's push cost: |median displacement of the selected particles along
    /// `axis` − `goal`| (metres), as `PushCost`.
    Push = 0,
    /// The paper's grasp cost: mean distance (m) of the selected particles to the
    /// point `goal` metres above their centroid in the last input state, as
    /// `GraspCost` with that goal point.
    Lift = 1,
}

/// Shape of an object selection (`HdvpdRegion::kind`).
#[repr(i32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HdvpdRegionKind {
    /// Axis-aligned box `min ≤ p ≤ max` per axis (inclusive).
    Box = 0,
    /// Ball `|p − center| ≤ radius`.
    Sphere = 1,
}

/// A region of the world frame (metres) that selects "the object": the particles of
/// the last input state inside it. A box reads `min` and `max`, a sphere `center`
/// and `radius`; the other fields are ignored.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct HdvpdRegion {
    /// An `HdvpdRegionKind`.
    pub kind: i32,
    pub min: [f32; 3],
    pub max: [f32; 3],
    pub center: [f32; 3],
    pub radius: f32,
}

impl HdvpdRegion {
    fn region(&self) -> CapiResult<Region> {
        match self.kind {
            k if k == HdvpdRegionKind::Box as i32 => Ok(Region::Box {
                min: self.min,
                max: self.max,
            }),
            k if k == HdvpdRegionKind::Sphere as i32 => Ok(Region::Sphere {
                center: self.center,
                radius: self.radius,
            }),
            other => Err(CapiError::Invalid(format!(
                "region kind {other}: expected HDVPD_REGION_KIND_BOX (0) or \
                 HDVPD_REGION_KIND_SPHERE (1)"
            ))),
        }
    }
}

/// The cost of a plan evaluation: which particles are the object (`region`, selected
/// in the last input state) and what should happen to them.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct HdvpdPlanCost {
    /// An `HdvpdCostKind`.
    pub kind: i32,
    pub region: HdvpdRegion,
    /// Push: the push direction (world frame, finite, non-zero; normalised by the
    /// library). Ignored by lift.
    pub axis: [f32; 3],
    /// Push: the signed goal distance along `axis` (m). Lift: the goal height above
    /// the selection's centroid (m).
    pub goal: f32,
}

/// What `hdvpd_planner_evaluate` did besides the costs and the ranking.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct HdvpdPlanSummary {
    /// Candidates evaluated: `costs[k]` and `ranking[r]` are valid for
    /// `k, r < evaluated` (all M unless the deadline stopped the loop).
    pub evaluated: usize,
    /// M, the candidates given.
    pub candidates: usize,
    /// 1 when the deadline stopped the loop before every candidate was evaluated.
    pub deadline_hit: u32,
    /// Particles the cost's region selected.
    pub selected: usize,
    /// Wall milliseconds of the call (selection, rollouts, costs, ranking).
    pub elapsed_ms: f64,
}

/// Plan evaluation (opaque): rolls M candidate plans of H steps out from one shared
/// input pair and scores each with a cost, as the Rust `Planner` does (the same
/// anchor seeds for every candidate). Holds a dynamics runtime with its pool,
/// three working states, the input pair and the cost's buffers, all made at create.
pub struct HdvpdPlanner {
    planner: Planner,
    max_horizon: usize,
    /// Room for `capacity` indices: the cost's selection, made per evaluation.
    selection: Vec<u32>,
    push: PushCost,
    lift: GraspCost,
    poisoned: bool,
}

impl Poisonable for HdvpdPlanner {
    const NAME: &'static str = "planner";
    fn poisoned(&mut self) -> &mut bool {
        &mut self.poisoned
    }
}

/// Creates a planner for input states of up to `capacity` particles, up to
/// `max_candidates` candidate plans of up to `max_horizon` steps per evaluation,
/// with a pool of `threads` threads (0 counts as 1; spawned here, as for the
/// runtime) and matmul `precision` (an `HdvpdPrecision`). Allocates every buffer an
/// evaluation needs (three working states, the input pair, a selection and cost
/// scratch of `capacity` entries, costs and ranking of `max_candidates`), then rolls
/// one warm-up step of a synthetic scene of `capacity` particles (where that is at
/// least `min_particles`) on the calling thread and the workers, so that the matmul
/// library's lazily made per-thread buffers exist before the first evaluation: from
/// then on the planner's calls allocate nothing on this thread (a different calling
/// thread makes its own such buffers in its first call). The planner has no input
/// state afterwards.
///
/// # Safety
/// `weights` is NULL or live; `out` is NULL or writable.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn hdvpd_planner_create(
    weights: *const HdvpdWeights,
    capacity: usize,
    max_candidates: usize,
    max_horizon: usize,
    threads: usize,
    precision: i32,
    out: *mut *mut HdvpdPlanner,
) -> HdvpdStatus {
    guard(|| {
        // SAFETY: NULL or live (the caller's contract).
        let w = unsafe { weights_ref(weights) }?;
        let p = self::precision(precision)?;
        if max_horizon == 0 || max_horizon > MAX_PLAN_HORIZON {
            return Err(CapiError::Invalid(format!(
                "max_horizon {max_horizon}: expected 1 ..= {MAX_PLAN_HORIZON}"
            )));
        }
        let make = || {
            let mut planner = Planner::new(w, capacity, max_candidates, threads)?;
            planner.set_matmul_precision(p)?;
            planner.warm_up()?;
            // Costs made for `capacity` selected particles: `reset` then re-targets
            // them without allocating. Index 0 repeated is a valid placeholder.
            let room = capacity.max(1);
            let push = PushCost::new(vec![0; room], [1.0, 0.0, 0.0], 0.0)?;
            let lift = GraspCost::new(vec![0; room], [0.0; 3])?;
            let mut selection = Vec::new();
            selection
                .try_reserve_exact(room)
                .map_err(|_| CapiError::Invalid(format!("{room} selection indices")))?;
            Ok(HdvpdPlanner {
                planner,
                max_horizon,
                selection,
                push,
                lift,
                poisoned: false,
            })
        };
        // SAFETY: `out` is NULL or writable (the caller's contract).
        unsafe { put(out, make) }
    })
}

/// Most steps of one candidate plan (`max_horizon` of `hdvpd_planner_create`).
pub const MAX_PLAN_HORIZON: usize = 1024;

/// Frees a planner and joins its workers (NULL: no-op).
///
/// # Safety
/// `planner` is NULL or a live handle, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_planner_free(planner: *mut HdvpdPlanner) {
    // SAFETY: the caller's contract.
    unsafe { free(planner) }
}

/// Two skeletons (2 × 78 floats) as an array.
///
/// # Safety
/// As `ffi::input` for `len` floats.
unsafe fn skeleton_pair(ptr: *const f32, len: usize) -> CapiResult<[Skeleton; 2]> {
    // SAFETY: the caller's contract.
    let s = unsafe { skeletons(ptr, len) }?;
    s.try_into().map_err(|_| CapiError::Length {
        what: "skeletons",
        expected: 2 * SKELETON_FLOATS,
        found: len,
    })
}

/// Sets the planner's input pair: the encoded states at T−2 (`prev`) and T−1
/// (`last`, the same N ≤ capacity particles) and their two skeletons (`skeletons`:
/// 2 × 78 floats, T−2 first). Copies them (the buffers may be reused at once); the
/// values are checked by the first step. No allocation; calling thread only.
///
/// # Safety
/// `planner` is NULL or live and not used by another thread during the call; every
/// buffer is valid for its length.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_planner_set_state(
    planner: *mut HdvpdPlanner,
    prev: HdvpdStateIn,
    last: HdvpdStateIn,
    skeletons: *const f32,
    skeletons_len: usize,
) -> HdvpdStatus {
    let body = |h: &mut HdvpdPlanner| -> CapiResult {
        // SAFETY: each pointer is valid for its length (the caller's contract); all
        // are read only.
        let (skel, x_prev, f_prev, x_last, f_last) = unsafe {
            (
                skeleton_pair(skeletons, skeletons_len)?,
                points(prev.x, prev.x_len, "prev.x")?,
                input(prev.f, prev.f_len, "prev.f")?,
                points(last.x, last.x_len, "last.x")?,
                input(last.f, last.f_len, "last.f")?,
            )
        };
        h.planner
            .set_state(x_prev, f_prev, x_last, f_last, skel)
            .map_err(CapiError::from)
    };
    // SAFETY: `planner` is NULL or live and unshared (the caller's contract).
    unsafe { guard_handle(planner, body) }
}

/// Encodes the planner's input pair straight from observations: `prev` (the
/// `prev_cameras` views at T−2, seed `seed`) and `last` (T−1, seed `seed + 1`),
/// each into `capacity` particles (the encoder's `max_particles` must be at least
/// the planner's capacity), with their two skeletons as in
/// `hdvpd_planner_set_state`. The same bits as `hdvpd_encode` of each into N =
/// capacity particles. No allocation; runs on the calling thread and the
/// encoder's workers. On an error the planner has no input state.
///
/// # Safety
/// `planner` and `encoder` are NULL or live and not used by another thread during
/// the call; the observations and skeletons are valid as in `hdvpd_encode`.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn hdvpd_planner_encode(
    planner: *mut HdvpdPlanner,
    encoder: *mut HdvpdEncoder,
    prev: *const HdvpdObservation,
    prev_cameras: usize,
    last: *const HdvpdObservation,
    last_cameras: usize,
    seed: u64,
    skeletons: *const f32,
    skeletons_len: usize,
) -> HdvpdStatus {
    let body = |h: &mut HdvpdPlanner, e: &mut HdvpdEncoder| -> CapiResult {
        // SAFETY: the observations and skeletons are valid for their lengths (the
        // caller's contract); the planner's buffers are its own (no overlap).
        let (skel, (prev_views, np), (last_views, nl)) = unsafe {
            (
                skeleton_pair(skeletons, skeletons_len)?,
                views("planner prev", prev, prev_cameras, &[])?,
                views("planner last", last, last_cameras, &[])?,
            )
        };
        h.planner.encode_inputs(
            &mut e.encoder,
            &e.pool,
            &prev_views[..np],
            &last_views[..nl],
            seed,
            skel,
        )?;
        Ok(())
    };
    // SAFETY: NULL or live and unshared (the caller's contract).
    unsafe { guard_pair(planner, encoder, body) }
}

/// Evaluates M = `candidates` plans of H = `horizon` steps (≤ the create call's
/// maxima) from the input pair (set by `hdvpd_planner_set_state` or
/// `hdvpd_planner_encode`). `plans` holds M·H skeletons, candidate-major
/// (`plans_len` = M·H·78 floats): candidate k's skeleton at future step h starts at
/// float (k·H + h)·78; step h of a candidate reads the skeletons h−2, h−1, h, with
/// −2 and −1 the input pair's. Every candidate runs with the same anchor seeds
/// (derived from `seed`), as the Rust `Planner` with `set_seed(seed)`: the same
/// costs, bit for bit.
///
/// `cost` selects the object's particles in the last input state (an empty
/// selection is an error) and says what to score. With `deadline_ms ≥ 0` the call
/// aims to return within that many milliseconds of its start: a candidate starts
/// only if the time left is at least the mean duration of those before it, and a
/// rollout in progress is abandoned at a step boundary past the deadline;
/// `deadline_ms < 0` (or +infinity) evaluates every candidate; NaN is an error.
///
/// Outputs (caller-owned, M entries each): `costs[k]` the cost of candidate k (NaN
/// where not evaluated), `ranking` the evaluated candidates from best (lowest cost)
/// to worst, ties by index, non-finite costs last (UINT32_MAX past the evaluated
/// ones), and `*summary`. No allocation; runs on the calling thread and the
/// planner's workers.
///
/// # Safety
/// `planner` is NULL or live and not used by another thread during the call; `cost`
/// and `summary` are NULL or valid; every buffer is valid for its length.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn hdvpd_planner_evaluate(
    planner: *mut HdvpdPlanner,
    plans: *const f32,
    plans_len: usize,
    candidates: usize,
    horizon: usize,
    cost: *const HdvpdPlanCost,
    seed: u64,
    deadline_ms: f64,
    costs: *mut f32,
    costs_len: usize,
    ranking: *mut u32,
    ranking_len: usize,
    summary: *mut HdvpdPlanSummary,
) -> HdvpdStatus {
    let body = |h: &mut HdvpdPlanner| -> CapiResult {
        let start = Instant::now();
        // SAFETY: NULL or readable (the caller's contract).
        let cost = *unsafe { cost.as_ref() }.ok_or(CapiError::Null("cost"))?;
        if summary.is_null() {
            return Err(CapiError::Null("summary"));
        }
        let deadline = if deadline_ms.is_nan() {
            return Err(CapiError::Invalid("deadline_ms is NaN".into()));
        } else if deadline_ms < 0.0 {
            None
        } else {
            Duration::try_from_secs_f64(deadline_ms / 1e3)
                .ok()
                .and_then(|d| start.checked_add(d))
        };
        if candidates == 0 || candidates > h.planner.max_candidates() {
            return Err(CapiError::Invalid(format!(
                "candidates {candidates}: expected 1 ..= {} (the create call's max_candidates)",
                h.planner.max_candidates()
            )));
        }
        if horizon == 0 || horizon > h.max_horizon {
            return Err(CapiError::Invalid(format!(
                "horizon {horizon}: expected 1 ..= {} (the create call's max_horizon)",
                h.max_horizon
            )));
        }
        for (what, expected, found) in [
            ("plans", candidates * horizon * SKELETON_FLOATS, plans_len),
            ("costs", candidates, costs_len),
            ("ranking", candidates, ranking_len),
        ] {
            if found != expected {
                return Err(CapiError::Length {
                    what,
                    expected,
                    found,
                });
            }
        }
        check_disjoint(
            &[
                Span::of("costs", costs, costs_len),
                Span::of("ranking", ranking, ranking_len),
                Span::of("summary", summary, 1),
            ],
            &[Span::of("plans", plans, plans_len)],
        )?;
        // SAFETY: valid for their lengths (the caller's contract), the outputs
        // disjoint from everything else (checked above).
        let (skel, costs_out, ranking_out) = unsafe {
            (
                skeletons_named(plans, plans_len, "plans")?,
                output(costs, costs_len, "costs")?,
                output(ranking, ranking_len, "ranking")?,
            )
        };
        if !summary.is_aligned() {
            return Err(CapiError::Misaligned("summary"));
        }
        let plans = Plans::new(skel, horizon)?;
        if h.planner.particles() == 0 {
            return Err(CapiError::Invalid(
                "planner: no input state (call hdvpd_planner_set_state or hdvpd_planner_encode first)"
                    .into(),
            ));
        }
        let region = cost.region.region()?;
        region.select_into(h.planner.initial_x(), &mut h.selection)?;
        let selected = h.selection.len();
        let c: &mut dyn Cost = match cost.kind {
            k if k == HdvpdCostKind::Push as i32 => {
                h.push.reset(&h.selection, cost.axis, cost.goal)?;
                &mut h.push
            }
            k if k == HdvpdCostKind::Lift as i32 => {
                let c0 = centroid(h.planner.initial_x(), &h.selection);
                h.lift
                    .reset(&h.selection, [c0[0], c0[1], c0[2] + cost.goal])?;
                &mut h.lift
            }
            other => {
                return Err(CapiError::Invalid(format!(
                "cost kind {other}: expected HDVPD_COST_KIND_PUSH (0) or HDVPD_COST_KIND_LIFT (1)"
            )))
            }
        };
        h.planner.set_seed(seed);
        let ev = h.planner.evaluate(&plans, c, deadline)?;
        let evaluated = ev.evaluated;
        costs_out[..evaluated].copy_from_slice(ev.costs);
        costs_out[evaluated..].fill(f32::NAN);
        ranking_out[..evaluated].copy_from_slice(ev.ranking);
        ranking_out[evaluated..].fill(u32::MAX);
        let s = HdvpdPlanSummary {
            evaluated,
            candidates: ev.candidates,
            deadline_hit: ev.deadline_hit as u32,
            selected,
            elapsed_ms: start.elapsed().as_secs_f64() * 1e3,
        };
        // SAFETY: non-NULL, aligned (checked) and writable (the caller's contract).
        unsafe { *summary = s };
        Ok(())
    };
    // SAFETY: `planner` is NULL or live and unshared (the caller's contract).
    unsafe { guard_handle(planner, body) }
}

/// Rolls one plan of H = `horizon` steps (`plan_len` = H·78 floats, H ≤ the
/// create call's `max_horizon`) from the input pair exactly as
/// `hdvpd_planner_evaluate` with `seed` rolls a candidate, and writes its final
/// state into `out` (N particles, the input pair's), e.g. to render the chosen
/// plan's outcome. No allocation; threads as `hdvpd_planner_evaluate`.
///
/// # Safety
/// As `hdvpd_planner_evaluate`; `out`'s buffers are valid for their lengths.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_planner_rollout(
    planner: *mut HdvpdPlanner,
    plan: *const f32,
    plan_len: usize,
    seed: u64,
    out: HdvpdStateOut,
) -> HdvpdStatus {
    let body = |h: &mut HdvpdPlanner| -> CapiResult {
        check_disjoint(
            &[
                Span::of("out.x", out.x, out.x_len),
                Span::of("out.f", out.f, out.f_len),
            ],
            &[Span::of("plan", plan, plan_len)],
        )?;
        // SAFETY: valid for their lengths (the caller's contract); disjoint (checked).
        let (skel, x, f) = unsafe {
            (
                skeletons_named(plan, plan_len, "plan")?,
                points_mut(out.x, out.x_len, "out.x")?,
                output(out.f, out.f_len, "out.f")?,
            )
        };
        if skel.is_empty() || skel.len() > h.max_horizon {
            return Err(CapiError::Invalid(format!(
                "plan of {} steps: expected 1 ..= {} (the create call's max_horizon)",
                skel.len(),
                h.max_horizon
            )));
        }
        let (n, fd) = (h.planner.particles(), h.planner.feature_dim());
        if h.planner.particles() == 0 {
            return Err(CapiError::Invalid(
                "planner: no input state (call hdvpd_planner_set_state or hdvpd_planner_encode first)"
                    .into(),
            ));
        }
        for (what, expected, found) in [("out.x", 3 * n, out.x_len), ("out.f", n * fd, out.f_len)] {
            if expected != found {
                return Err(CapiError::Length {
                    what,
                    expected,
                    found,
                });
            }
        }
        h.planner.set_seed(seed);
        let (fx, ff) = h.planner.rollout_candidate(skel)?;
        x.copy_from_slice(fx);
        f.copy_from_slice(ff);
        Ok(())
    };
    // SAFETY: `planner` is NULL or live and unshared (the caller's contract).
    unsafe { guard_handle(planner, body) }
}

/// Pins a pool's workers (see `hdvpd_runtime_pin_workers`).
///
/// # Safety
/// `cpus` is NULL or valid for `len` elements.
unsafe fn pin(pool: &ThreadPool, cpus: *const usize, len: usize) -> CapiResult {
    // SAFETY: the caller's contract.
    let cpus = unsafe { input(cpus, len, "cpus") }?;
    pool.pin_workers(cpus)
        .map_err(|e| CapiError::from(hdvpd_runtime::Error::from(e)))
}

/// Pins the runtime's workers to CPUs (Linux, `pthread_setaffinity_np`): worker k
/// (pool thread k, 1 ≤ k < threads) to `cpus[(k − 1) % len]`, or with `len` 0 (then
/// `cpus` may be NULL) to CPU k mod the CPUs online, leaving CPU 0 to the caller.
/// The calling thread (pool thread 0 of every call) is not pinned: that is the
/// caller's choice (`pthread_setaffinity_np(pthread_self(), ...)`). Optional; call
/// after create, before the loop. No allocation. `HDVPD_STATUS_INVALID_ARGUMENT`
/// for a CPU the process may not use (the workers before it stay pinned),
/// `HDVPD_STATUS_UNSUPPORTED` off Linux (for a pool with workers).
///
/// # Safety
/// `runtime` is NULL or live and not used by another thread during the call; `cpus`
/// is NULL or valid for `len` elements.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_runtime_pin_workers(
    runtime: *mut HdvpdRuntime,
    cpus: *const usize,
    len: usize,
) -> HdvpdStatus {
    // SAFETY: the caller's contract (both).
    unsafe { guard_handle(runtime, |h| pin(h.runtime.pool(), cpus, len)) }
}

/// As `hdvpd_runtime_pin_workers`, for the encoder's pool.
///
/// # Safety
/// As `hdvpd_runtime_pin_workers`.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_encoder_pin_workers(
    encoder: *mut HdvpdEncoder,
    cpus: *const usize,
    len: usize,
) -> HdvpdStatus {
    // SAFETY: the caller's contract (both).
    unsafe { guard_handle(encoder, |h| pin(&h.pool, cpus, len)) }
}

/// As `hdvpd_runtime_pin_workers`, for the renderer's pool.
///
/// # Safety
/// As `hdvpd_runtime_pin_workers`.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_renderer_pin_workers(
    renderer: *mut HdvpdRenderer,
    cpus: *const usize,
    len: usize,
) -> HdvpdStatus {
    // SAFETY: the caller's contract (both).
    unsafe { guard_handle(renderer, |h| pin(&h.pool, cpus, len)) }
}

/// As `hdvpd_runtime_pin_workers`, for the planner's pool.
///
/// # Safety
/// As `hdvpd_runtime_pin_workers`.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_planner_pin_workers(
    planner: *mut HdvpdPlanner,
    cpus: *const usize,
    len: usize,
) -> HdvpdStatus {
    // SAFETY: the caller's contract (both).
    unsafe { guard_handle(planner, |h| pin(h.planner.runtime().pool(), cpus, len)) }
}

/// A synthetic RGB-D view of a table-top scene (a checkered table and a box) from
/// camera `index` of a fixed rig (0 and 1 look from the front-left and front-right),
/// `height × width` pixels (multiples of 8): the camera into `*camera`, RGB into
/// `rgb` (H·W·3) and depth in metres into `depth_m` (H·W). For demos and tests
/// (`hdvpd synth-obs` draws the same views); allocates a temporary image.
///
/// # Safety
/// `camera` is NULL or writable; `rgb` and `depth_m` are valid for their lengths.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn hdvpd_synthetic_view(
    index: usize,
    height: usize,
    width: usize,
    camera: *mut HdvpdCamera,
    rgb: *mut u8,
    rgb_len: usize,
    depth_m: *mut f32,
    depth_len: usize,
) -> HdvpdStatus {
    guard(|| {
        check_image_size("synthetic view", height, width)?;
        if index >= MAX_CAMERAS {
            return Err(CapiError::Invalid(format!(
                "camera index {index}: the rig has {MAX_CAMERAS} cameras"
            )));
        }
        if camera.is_null() {
            return Err(CapiError::Null("camera"));
        }
        for (what, expected, found) in [
            ("rgb", height * width * 3, rgb_len),
            ("depth_m", height * width, depth_len),
        ] {
            if expected != found {
                return Err(CapiError::Length {
                    what,
                    expected,
                    found,
                });
            }
        }
        check_disjoint(
            &[
                Span::of("rgb", rgb, rgb_len),
                Span::of("depth_m", depth_m, depth_len),
            ],
            &[],
        )?;
        // SAFETY: valid for their lengths (the caller's contract), disjoint (checked).
        let (rgb, depth) = unsafe {
            (
                output(rgb, rgb_len, "rgb")?,
                output(depth_m, depth_len, "depth_m")?,
            )
        };
        let view = render_view(&rig_camera(index, height, width));
        rgb.copy_from_slice(&view.rgb);
        depth.copy_from_slice(&view.depth);
        // SAFETY: non-NULL and writable (the caller's contract).
        unsafe { *camera = HdvpdCamera::from_camera(&view.camera) };
        Ok(())
    })
}

/// Fills `out` (`len` floats, a multiple of 78) with skeletons of random points
/// above the synthetic table (x, y in [0, 1), z in [0, 0.3) m) from `seed`, as the
/// runtime's synthetic scenes draw them. No allocation.
///
/// # Safety
/// `out` is valid for `len` floats.
#[no_mangle]
pub unsafe extern "C" fn hdvpd_synthetic_skeletons(
    seed: u64,
    out: *mut f32,
    len: usize,
) -> HdvpdStatus {
    guard(|| {
        if !len.is_multiple_of(SKELETON_FLOATS) {
            return Err(CapiError::NotMultiple {
                what: "skeletons",
                multiple: SKELETON_FLOATS,
                found: len,
            });
        }
        // SAFETY: valid for `len` floats (the caller's contract).
        let pts = unsafe { points_mut(out, len, "skeletons") }?;
        let mut rng = SplitMix64::new(seed);
        for p in pts {
            *p = [
                rng.next_f64() as f32,
                rng.next_f64() as f32,
                0.3 * rng.next_f64() as f32,
            ];
        }
        Ok(())
    })
}

/// Test builds only (feature `panic-probe`): panics inside a runtime call, to show
/// that the panic becomes `HDVPD_STATUS_PANIC` and poisons the handle.
///
/// # Safety
/// As `hdvpd_runtime_step` for `runtime`.
#[cfg(feature = "panic-probe")]
#[no_mangle]
pub unsafe extern "C" fn hdvpd_debug_panic(runtime: *mut HdvpdRuntime) -> HdvpdStatus {
    let body = |h: &mut HdvpdRuntime| -> CapiResult {
        let capacity = h.runtime.capacity();
        panic!("hdvpd_debug_panic on a runtime of capacity {capacity}")
    };
    // SAFETY: `runtime` is NULL or live and unshared (the caller's contract).
    unsafe { guard_handle(runtime, body) }
}
