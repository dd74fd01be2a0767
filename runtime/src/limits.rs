//! The documented maxima every input is checked against before anything is allocated
//! or computed (docs/model.md, "Limits").

/// The largest |coordinate| (metres) a particle, skeleton joint or renderer position
/// may have. The cell the runtime models is about a metre across; 10 km leaves room
/// for any robot frame while keeping every squared distance (≤ 1.2e9 m²), grid cell
/// index and LayerNorm moment far inside f32 range. Larger finite values used to
/// overflow squared distances to infinity and came back as NaN outputs.
pub const MAX_ABS_COORDINATE: f32 = 1.0e4;

/// Largest feature magnitude accepted by `Dynamics::step` and `Renderer::prepare`:
/// beyond it the networks' activations can overflow f32 (found by the fuzz harness,
/// docs/fuzzing.md: features of 1e38 rendered NaN pixels).
pub const MAX_ABS_FEATURE: f32 = 1.0e4;

/// Most particles per state (encoder output, dynamics capacity, renderer input):
/// 128 × the paper's 131072. A larger count is refused before anything is allocated.
pub const MAX_PARTICLES: usize = 1 << 24;

/// Longest image side (pixels) read, synthesized, encoded or rendered.
pub const MAX_IMAGE_SIDE: usize = 16_384;

/// Most pixels of one image (64 Mpx; 8K UHD is 33 Mpx).
pub const MAX_IMAGE_PIXELS: usize = 1 << 26;

/// Most cameras of one observation.
pub const MAX_CAMERAS: usize = 64;

/// Images are processed by a U-Net that pools three times: sides are multiples of 8.
pub const IMAGE_MULTIPLE: usize = 8;

/// Most Performer blocks of the dynamics trunk (paper: 3).
pub const MAX_TRUNK_BLOCKS: usize = 64;

/// Most message-passing steps of the `gnn` baseline (GNS: 10).
pub const MAX_MESSAGE_STEPS: usize = 64;

/// Most channels of one U-Net layer.
pub const MAX_CHANNELS: usize = 4096;

/// Most kept samples per ray, S_max (paper: 64).
pub const MAX_RENDER_SAMPLES: usize = 4096;

/// Most candidate samples per ray, (far − near) / step (preset: 380).
pub const MAX_RENDER_CANDIDATES: usize = 1 << 20;

/// Most annular kernels of the renderer (paper: 4).
pub const MAX_RENDER_KERNELS: usize = 64;

/// Renderer and workspace distances (near, far, kernel radii, max depth) are at most
/// this many metres; the cell the model sees is about a metre across.
pub const MAX_DISTANCE_M: f32 = 1000.0;

/// Smallest renderer sample spacing δ and occupancy cell (metres): 0.1 mm.
pub const MIN_RENDER_STEP_M: f32 = 1e-4;

/// Largest occupancy-grid cell (metres).
pub const MAX_RENDER_CELL_M: f32 = 10.0;

/// Largest σ scale (1/m) of the renderer (preset: 100).
pub const MAX_SIGMA_SCALE: f32 = 1e6;

/// Most rays per timestep of a training snippet (paper: 128).
pub const MAX_RAYS: usize = 1 << 16;

/// Most snippets per training batch.
pub const MAX_BATCH: usize = 4096;

/// Most predicted steps per snippet, K (paper: 6).
pub const MAX_PREDICTED: usize = 256;

pub use hdvpd_format::MAX_TEXT_FILE_BYTES;

/// Most bytes read from a training log (JSONL) by `hdvpd-train plot`.
pub const MAX_LOG_FILE_BYTES: u64 = 1 << 30;

/// Environment variable overriding the memory limit (bytes; suffixes k, M, G, T of
/// 1024; `0` or `none` disables the check).
pub const MEMORY_LIMIT_ENV: &str = "HDVPD_MEMORY_LIMIT";

static MEMORY_LIMIT_OVERRIDE: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Sets the memory limit of this process (bytes; `None` = back to the default).
/// Takes precedence over [`MEMORY_LIMIT_ENV`].
pub fn set_memory_limit(bytes: Option<u64>) {
    MEMORY_LIMIT_OVERRIDE.store(
        bytes.map_or(0, |b| b.max(1)),
        std::sync::atomic::Ordering::Relaxed,
    );
}

/// Parses a byte count with an optional k/M/G/T suffix (powers of 1024).
pub fn parse_bytes(s: &str) -> Option<u64> {
    let s = s.trim();
    let (num, mult) = match s.char_indices().last()? {
        (i, 'k' | 'K') => (&s[..i], 1u64 << 10),
        (i, 'm' | 'M') => (&s[..i], 1 << 20),
        (i, 'g' | 'G') => (&s[..i], 1 << 30),
        (i, 't' | 'T') => (&s[..i], 1 << 40),
        _ => (s, 1),
    };
    num.trim().parse::<u64>().ok()?.checked_mul(mult)
}

/// The machine's memory: MemTotal of /proc/meminfo (None where unknown).
pub fn machine_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kb.checked_mul(1024)
}

/// The memory a runtime, encoder, renderer or training run may plan to allocate:
/// [`set_memory_limit`], else [`MEMORY_LIMIT_ENV`], else the machine's memory;
/// `None` = unchecked.
pub fn memory_limit() -> Result<Option<u64>, crate::error::InputError> {
    let o = MEMORY_LIMIT_OVERRIDE.load(std::sync::atomic::Ordering::Relaxed);
    if o != 0 {
        return Ok(Some(o));
    }
    if let Ok(v) = std::env::var(MEMORY_LIMIT_ENV) {
        if matches!(v.trim(), "0" | "none") {
            return Ok(None);
        }
        return parse_bytes(&v).map(Some).ok_or_else(|| {
            crate::error::InputError::Other(format!(
                "{MEMORY_LIMIT_ENV}={v:?} is not a byte count (e.g. 8G)"
            ))
        });
    }
    Ok(machine_memory())
}

/// Refuses a plan to allocate `bytes` (an estimate in f64: no overflow) beyond the
/// memory limit.
pub fn check_memory(what: &'static str, bytes: f64) -> Result<(), crate::error::InputError> {
    match memory_limit()? {
        Some(limit) if bytes.is_nan() || bytes > limit as f64 => {
            Err(crate::error::InputError::Memory {
                what,
                needed: bytes,
                limit,
            })
        }
        _ => Ok(()),
    }
}

/// Refuses `value > max` with the name and the documented maximum.
pub fn check_max(
    what: &'static str,
    value: usize,
    max: usize,
) -> Result<(), crate::error::InputError> {
    if value > max {
        return Err(crate::error::InputError::TooLarge { what, value, max });
    }
    Ok(())
}

/// Checks an image size: both sides in 1..=MAX_IMAGE_SIDE, multiples of 8, at most
/// MAX_IMAGE_PIXELS pixels.
pub fn check_image_size(
    what: &str,
    height: usize,
    width: usize,
) -> Result<(), crate::error::InputError> {
    let bad = |why: String| {
        Err(crate::error::InputError::Other(format!(
            "{what}: image {height}×{width} {why}"
        )))
    };
    if height == 0 || width == 0 {
        return bad("is empty".into());
    }
    if height > MAX_IMAGE_SIDE || width > MAX_IMAGE_SIDE || height * width > MAX_IMAGE_PIXELS {
        return bad(format!(
            "exceeds the limit of {MAX_IMAGE_SIDE} pixels per side and {MAX_IMAGE_PIXELS} pixels"
        ));
    }
    if !height.is_multiple_of(IMAGE_MULTIPLE) || !width.is_multiple_of(IMAGE_MULTIPLE) {
        return bad(format!(
            "is not a multiple of {IMAGE_MULTIPLE} on both sides (the U-Net pools three times)"
        ));
    }
    Ok(())
}

pub use hdvpd_format::read_text;

/// Index of the first value that is NaN, infinite or larger than `bound` in magnitude.
/// Branch-free per chunk (a `position` search is a scalar loop with a branch per
/// value: ~2 ms per step at 131072 particles); the integer compare of the magnitude
/// bits orders NaN > inf > every finite value. Every feature of every particle goes
/// through it each step: compiled for AVX2 / AVX-512 / NEON too.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(crate) fn first_beyond(v: &[f32], bound: f32) -> Option<usize> {
    const CHUNK: usize = 256;
    let limit = bound.abs().to_bits();
    for (c, chunk) in v.chunks(CHUNK).enumerate() {
        let bad = chunk
            .iter()
            .fold(false, |bad, x| bad | (x.to_bits() & 0x7FFF_FFFF > limit));
        if bad {
            return chunk
                .iter()
                .position(|x| x.to_bits() & 0x7FFF_FFFF > limit)
                .map(|i| c * CHUNK + i);
        }
    }
    None
}

/// Checks that every coordinate of `points` is finite and within
/// [`MAX_ABS_COORDINATE`]; the error names the point.
pub(crate) fn check_positions(
    what: &'static str,
    points: &[[f32; 3]],
) -> Result<(), crate::error::InputError> {
    match first_beyond(points.as_flattened(), MAX_ABS_COORDINATE) {
        None => Ok(()),
        Some(i) => {
            let value = points.as_flattened()[i];
            Err(if value.is_finite() {
                crate::error::InputError::OutOfRange {
                    what,
                    index: i / 3,
                    value,
                    bound: MAX_ABS_COORDINATE,
                }
            } else {
                crate::error::InputError::NonFinite { what, index: i / 3 }
            })
        }
    }
}

/// Checks that every feature is finite and within [`MAX_ABS_FEATURE`]; the error
/// names the particle (`width` features each).
pub(crate) fn check_features(
    what: &'static str,
    features: &[f32],
    width: usize,
) -> Result<(), crate::error::InputError> {
    match first_beyond(features, MAX_ABS_FEATURE) {
        None => Ok(()),
        Some(i) => {
            let value = features[i];
            let index = i / width.max(1);
            Err(if value.is_finite() {
                crate::error::InputError::FeatureOutOfRange {
                    what,
                    index,
                    value,
                    bound: MAX_ABS_FEATURE,
                }
            } else {
                crate::error::InputError::NonFinite { what, index }
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_beyond_finds_nan_inf_and_large_values() {
        let mut v = vec![0.5f32; 1000];
        assert_eq!(first_beyond(&v, 1e4), None);
        v[700] = -1e4;
        assert_eq!(first_beyond(&v, 1e4), None);
        v[600] = 1.0001e4;
        assert_eq!(first_beyond(&v, 1e4), Some(600));
        v[300] = f32::NEG_INFINITY;
        assert_eq!(first_beyond(&v, 1e4), Some(300));
        v[3] = f32::NAN;
        assert_eq!(first_beyond(&v, 1e4), Some(3));
        assert_eq!(first_beyond(&[-f32::NAN], 1e4), Some(0));
    }

    #[test]
    fn positions_report_the_point() {
        let p = vec![[0.0, 0.0, 0.0], [0.0, 2e4, 0.0], [f32::NAN, 0.0, 0.0]];
        let e = check_positions("x", &p).unwrap_err();
        assert!(
            matches!(e, crate::error::InputError::OutOfRange { index: 1, .. }),
            "{e}"
        );
        let e = check_positions("x", &p[2..]).unwrap_err();
        assert!(
            matches!(e, crate::error::InputError::NonFinite { index: 0, .. }),
            "{e}"
        );
    }

    #[test]
    fn byte_counts_and_bounded_reads() {
        assert_eq!(parse_bytes("8G"), Some(8 << 30));
        assert_eq!(parse_bytes("512 k"), Some(512 << 10));
        assert_eq!(parse_bytes("123"), Some(123));
        assert_eq!(parse_bytes("99999999999T"), None);
        assert_eq!(parse_bytes("x"), None);
        let e = read_text(std::path::Path::new("/dev/zero"), 1000).unwrap_err();
        assert!(e.to_string().contains("limit of 1000 bytes"), "{e}");
        assert!(machine_memory().is_some_and(|m| m > 1 << 20));
    }

    #[test]
    fn memory_plans_beyond_the_limit_are_refused() {
        check_memory("test", 1e6).unwrap();
        let e = check_memory("test", 1e30).unwrap_err();
        assert!(e.to_string().contains("test"), "{e}");
        assert!(check_memory("test", f64::INFINITY).is_err());
        assert!(check_memory("test", f64::NAN).is_err());
    }

    #[test]
    fn image_sizes() {
        check_image_size("x", 240, 320).unwrap();
        for (h, w) in [(0, 8), (8, 7), (60_000, 60_000), (100_000, 8)] {
            assert!(check_image_size("x", h, w).is_err(), "{h}x{w}");
        }
    }
}
