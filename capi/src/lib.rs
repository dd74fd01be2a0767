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

use hdvpd_runtime::config::{SKELETON_POINTS, SKELETON_STEPS};
use hdvpd_runtime::dynamics::{AnchorChoice, Skeleton, StepInput};
use hdvpd_runtime::encode::{
    render_view, rig_camera, Camera, Depth, Encoder, Intrinsics, Observation,
};
use hdvpd_runtime::error::InputError;
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::limits::{check_image_size, MAX_CAMERAS};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::{Renderer, DEFAULT_GRID_CELLS};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::{Runtime, Weights};

#[cfg(feature = "count-allocations")]
mod alloc;
mod ffi;

use ffi::{
    check_disjoint, guard, guard_handle, input, output, points, points_mut, CapiError, CapiResult,
    Poisonable, Span,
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
    /// later, Linux); `HDVPD_STATUS_UNSUPPORTED` elsewhere. The calling thread keeps
    /// an AMX tile configuration loaded after the first such call (the process asks
    /// Linux for AMX permission once); f32 leaves no such state.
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
    runtime: Runtime,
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
            let mut runtime = Runtime::new(w, capacity, threads)?;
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
    if !len.is_multiple_of(SKELETON_FLOATS) {
        return Err(CapiError::NotMultiple {
            what: "skeletons",
            multiple: SKELETON_FLOATS,
            found: len,
        });
    }
    // SAFETY: `Skeleton` is `[[f32; 3]; 26]`: f32's alignment, no padding, so `len`
    // floats are `len / 78` skeletons (the caller's contract covers the floats).
    unsafe { input(ptr.cast::<Skeleton>(), len / SKELETON_FLOATS, "skeletons") }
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
/// count (and the same bits as `Runtime::step` with `AnchorChoice::Seeded(seed)`).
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
/// skeletons h, h+1, h+2; anchors seeded from `(seed, h)` as `Runtime::rollout`.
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
        // SAFETY: `observations` is valid for `cameras` elements (the caller's contract).
        let obs = unsafe { input(observations, cameras, "observations") }?;
        if obs.is_empty() || obs.len() > MAX_CAMERAS {
            return Err(InputError::CameraCount {
                what: "encode",
                found: obs.len(),
                max: MAX_CAMERAS,
            }
            .into());
        }
        let outs = [
            Span::of("out.x", out.x, out.x_len),
            Span::of("out.f", out.f, out.f_len),
        ];
        for o in obs {
            let ins = [
                Span::of("observation rgb", o.rgb, o.rgb_len),
                Span::of("observation depth_m", o.depth_m, o.depth_len),
                Span::of("observation depth_mm", o.depth_mm, o.depth_len),
            ];
            check_disjoint(&outs, &ins)?;
        }
        // SAFETY: every observation's buffers and `out`'s are valid for their lengths
        // (the caller's contract); the outputs overlap no input (checked above).
        let (first, x, f) = unsafe {
            (
                observation(&obs[0])?,
                points_mut(out.x, out.x_len, "out.x")?,
                output(out.f, out.f_len, "out.f")?,
            )
        };
        // A fixed array instead of a Vec: encode allocates nothing.
        let mut views = [first; MAX_CAMERAS];
        for (slot, o) in views.iter_mut().zip(obs).skip(1) {
            // SAFETY: as above.
            *slot = unsafe { observation(o) }?;
        }
        h.encoder.encode(&h.pool, &views[..obs.len()], seed, x, f)?;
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
