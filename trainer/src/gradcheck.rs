//! Finite-difference gradient checks (central differences, f64): the guard against
//! candle ops whose backward is missing or wrong, which would otherwise fail silently.

use candle_core::{DType, Result, Tensor, Var};
use hdvpd_runtime::rng::SplitMix64;

/// Result for one checked variable.
#[derive(Debug, Clone)]
pub struct GradCheck {
    pub name: String,
    /// max |fd − autodiff| over probes / max(max |gradient| over this var's probes,
    /// 1e-3 × the largest gradient of all checked vars): errors are relative to the
    /// gradient scale of the function, so a var with a near-zero gradient is not
    /// judged by finite-difference rounding noise alone.
    pub normalized_error: f64,
    pub max_abs_grad: f64,
    /// max |autodiff gradient| over the whole tensor (0 = graph cut).
    pub tensor_max_grad: f64,
    pub probes: usize,
}

/// A fixed random projection of `y` to a scalar, so that every output element counts
/// with a distinct weight: Σ y ⊙ R, R ~ U(−1, 1) from `seed`.
pub fn project(y: &Tensor, seed: u64) -> Result<Tensor> {
    let mut rng = SplitMix64::new(seed);
    let r: Vec<f64> = (0..y.elem_count())
        .map(|_| rng.next_f64() * 2.0 - 1.0)
        .collect();
    let r = Tensor::from_vec(r, y.dims(), y.device())?.to_dtype(y.dtype())?;
    (y * r)?.sum_all()
}

fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()
        .map(|v| v[0])
}

/// Checks d f / d var at `probes` random coordinates of each var (all coordinates if
/// fewer), with step `h`. `f` must recompute the scalar from the vars' current values.
pub fn check<F: Fn() -> Result<Tensor>>(
    vars: &[(String, Var)],
    f: F,
    probes: usize,
    h: f64,
    seed: u64,
) -> Result<Vec<GradCheck>> {
    let grads = f()?.backward()?;
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::new();
    for (name, var) in vars {
        let base = var
            .as_tensor()
            .flatten_all()?
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?;
        let an = match grads.get(var.as_tensor()) {
            Some(g) => g.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?,
            None => vec![0.0; base.len()],
        };
        let coords: Vec<usize> = if base.len() <= probes {
            (0..base.len()).collect()
        } else {
            (0..probes).map(|_| rng.below(base.len())).collect()
        };
        let (mut max_err, mut max_g) = (0f64, 0f64);
        for &i in &coords {
            let eval = |delta: f64| -> Result<f64> {
                let mut v = base.clone();
                v[i] += delta;
                var.set(&Tensor::from_vec(v, var.dims(), var.device())?.to_dtype(var.dtype())?)?;
                scalar(&f()?)
            };
            let fd = (eval(h)? - eval(-h)?) / (2.0 * h);
            if std::env::var("HDVPD_GRADCHECK_VERBOSE").is_ok() {
                eprintln!("  {name}[{i}]: fd {fd:.6e} autodiff {:.6e}", an[i]);
            }
            max_err = max_err.max((fd - an[i]).abs());
            max_g = max_g.max(an[i].abs()).max(fd.abs());
        }
        var.set(&Tensor::from_vec(base, var.dims(), var.device())?.to_dtype(var.dtype())?)?;
        out.push(GradCheck {
            name: name.clone(),
            normalized_error: max_err,
            max_abs_grad: max_g,
            tensor_max_grad: an.iter().fold(0f64, |m, g| m.max(g.abs())),
            probes: coords.len(),
        });
    }
    let scale = out.iter().map(|c| c.max_abs_grad).fold(0.0, f64::max);
    for c in &mut out {
        let denom = c.max_abs_grad.max(1e-3 * scale);
        c.normalized_error = if denom > 0.0 {
            c.normalized_error / denom
        } else {
            0.0
        };
    }
    Ok(out)
}

/// Asserts every check is within `tol` and that gradients are not all zero (a cut
/// graph would pass a pure error test with zero gradients on both sides).
pub fn assert_ok(checks: &[GradCheck], tol: f64) {
    for c in checks {
        assert!(
            c.normalized_error <= tol,
            "{}: normalized FD error {:.3e} > {tol:e} (max |grad| {:.3e}, {} probes)",
            c.name,
            c.normalized_error,
            c.max_abs_grad,
            c.probes
        );
        assert!(
            c.tensor_max_grad > 0.0,
            "{}: gradient is identically zero",
            c.name
        );
    }
}
