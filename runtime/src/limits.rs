//! The documented maxima every input is checked against before anything is allocated
//! or computed (docs/model.md, "Limits").

/// The largest |coordinate| (metres) a particle, skeleton joint or renderer position
/// may have. The cell the runtime models is about a metre across; 10 km leaves room
/// for any robot frame while keeping every squared distance (≤ 1.2e9 m²), grid cell
/// index and LayerNorm moment far inside f32 range. Larger finite values used to
/// overflow squared distances to infinity and came back as NaN outputs.
pub const MAX_ABS_COORDINATE: f32 = 1.0e4;

/// Index of the first value that is NaN, infinite or larger than `bound` in magnitude.
/// Branch-free per chunk (as `first_non_finite` in the dynamics): the integer compare
/// of the magnitude bits orders NaN > inf > every finite value.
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
}
