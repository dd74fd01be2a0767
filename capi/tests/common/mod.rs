//! Shared by the C-ABI tests: status checks, the shipped weights, synthetic inputs.

#![allow(dead_code)]

use std::ffi::{CStr, CString};
use std::path::PathBuf;
use std::ptr;

use hdvpd_capi::*;

pub const SKELETON_FLOATS: usize = HDVPD_SKELETON_STEPS * HDVPD_SKELETON_POINTS * 3;

pub fn last_error() -> String {
    // SAFETY: the library returns a NUL-terminated string valid until this thread's
    // next failed call; it is copied at once.
    unsafe { CStr::from_ptr(hdvpd_last_error()) }
        .to_string_lossy()
        .into_owned()
}

#[track_caller]
pub fn ok(s: HdvpdStatus) {
    assert_eq!(s, HdvpdStatus::Ok, "{}", last_error());
}

/// `s` is `want`, and the last error mentions `needle`.
#[track_caller]
pub fn fails(s: HdvpdStatus, want: HdvpdStatus, needle: &str) {
    let msg = last_error();
    assert_eq!(s, want, "{msg}");
    assert!(msg.contains(needle), "`{msg}` does not mention `{needle}`");
}

pub fn weights_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../weights/mujoco-small-interlacer.safetensors")
}

pub fn load_weights() -> *mut HdvpdWeights {
    let path = CString::new(weights_path().to_str().expect("UTF-8 path")).expect("no NUL");
    let mut w = ptr::null_mut();
    // SAFETY: a NUL-terminated path and a writable out-parameter.
    ok(unsafe { hdvpd_weights_load(path.as_ptr(), &mut w) });
    w
}

pub fn info(w: *const HdvpdWeights) -> HdvpdModelInfo {
    let mut i = HdvpdModelInfo::default();
    // SAFETY: a live handle and a writable out-parameter.
    ok(unsafe { hdvpd_weights_info(w, &mut i) });
    i
}

/// A particle state owned by a test.
#[derive(Clone, PartialEq, Debug)]
pub struct State {
    pub x: Vec<f32>,
    pub f: Vec<f32>,
}

impl State {
    pub fn zeros(n: usize, f: usize) -> Self {
        State {
            x: vec![0.0; 3 * n],
            f: vec![0.0; n * f],
        }
    }

    pub fn input(&self) -> HdvpdStateIn {
        HdvpdStateIn {
            x: self.x.as_ptr(),
            x_len: self.x.len(),
            f: self.f.as_ptr(),
            f_len: self.f.len(),
        }
    }

    pub fn output(&mut self) -> HdvpdStateOut {
        HdvpdStateOut {
            x: self.x.as_mut_ptr(),
            x_len: self.x.len(),
            f: self.f.as_mut_ptr(),
            f_len: self.f.len(),
        }
    }

    pub fn points(&self) -> Vec<[f32; 3]> {
        self.x.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }
}

/// A synthetic camera view through the C helper.
pub struct View {
    pub camera: HdvpdCamera,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
}

impl View {
    pub fn new(index: usize, h: usize, w: usize) -> Self {
        let mut v = View {
            camera: HdvpdCamera::default(),
            rgb: vec![0; h * w * 3],
            depth: vec![0.0; h * w],
        };
        // SAFETY: buffers of the stated lengths, a writable camera.
        ok(unsafe {
            hdvpd_synthetic_view(
                index,
                h,
                w,
                &mut v.camera,
                v.rgb.as_mut_ptr(),
                v.rgb.len(),
                v.depth.as_mut_ptr(),
                v.depth.len(),
            )
        });
        v
    }

    pub fn observation(&self) -> HdvpdObservation {
        HdvpdObservation {
            camera: self.camera,
            rgb: self.rgb.as_ptr(),
            rgb_len: self.rgb.len(),
            depth_m: self.depth.as_ptr(),
            depth_mm: ptr::null(),
            depth_len: self.depth.len(),
        }
    }
}

pub fn skeletons(seed: u64, count: usize) -> Vec<f32> {
    let mut s = vec![0f32; count * HDVPD_SKELETON_POINTS * 3];
    // SAFETY: a buffer of the stated length.
    ok(unsafe { hdvpd_synthetic_skeletons(seed, s.as_mut_ptr(), s.len()) });
    s
}

/// Image size and threads of the ABI tests' encoders.
pub const TEST_H: usize = 48;
pub const TEST_W: usize = 64;
pub const TEST_THREADS: usize = 2;

/// A 2-camera encoder handle for `TEST_H × TEST_W` images.
pub fn encoder(w: *const HdvpdWeights, particles: usize) -> *mut HdvpdEncoder {
    let mut e = ptr::null_mut();
    // SAFETY: a live weights handle and a writable out-parameter.
    ok(unsafe {
        hdvpd_encoder_create(
            w,
            TEST_H,
            TEST_W,
            2,
            particles,
            TEST_THREADS,
            HdvpdPrecision::F32 as i32,
            &mut e,
        )
    });
    e
}

/// Flat skeleton floats (78 per step) as runtime skeletons.
pub fn skeleton_array(flat: &[f32]) -> Vec<hdvpd_runtime::dynamics::Skeleton> {
    flat.chunks_exact(78)
        .map(|c| std::array::from_fn(|j| [c[3 * j], c[3 * j + 1], c[3 * j + 2]]))
        .collect()
}
