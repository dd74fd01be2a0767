//! Row-major dense-layer maths for the native ops, generic over f32 (training) and f64
//! (the gradient checks): linear layers and their backward as faer matmuls, LayerNorm
//! and GELU over rows. Every function takes its outputs as slices, so an op plans its
//! buffers once.

use std::any::Any;
use std::ops::{Add, AddAssign, Div, DivAssign, Mul, MulAssign, Neg, Sub};
use std::sync::Mutex;

use candle_core::{CpuStorage, Layout, Result, Tensor, WithDType};
use faer::linalg::matmul::matmul;
use faer::traits::ComplexField;
use faer::{Accum, MatMut, MatRef, Par};
use hdvpd_runtime::kernels::fast_exp;

use super::pool::{Pool, Pooled};

/// f32 or f64.
pub trait Real:
    ComplexField
    + Copy
    + Default
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + MulAssign
    + DivAssign
    + Send
    + Sync
    + 'static
{
    fn of(x: f64) -> Self;
    fn get(self) -> f64;
    fn sqrt(self) -> Self;
    fn exp(self) -> Self;
    /// GELU (tanh form) and its derivative: in f32 the runtime's `kernels::gelu`
    /// formula (`x·σ(2y)` with its `fast_exp`, so the trainer's forward is the
    /// runtime's), in f64 the exact function.
    fn gelu(self) -> (Self, Self);
    /// [`Real::gelu`]'s value over a slice (vectorized for the CPU in f32).
    fn gelu_slice(z: &[Self], out: &mut [Self]) {
        for (o, &x) in out.iter_mut().zip(z) {
            *o = x.gelu().0;
        }
    }
    /// `dg ⊙ GELU'(z)` in place of `dg` (vectorized for the CPU in f32).
    fn gelu_backward_slice(z: &[Self], dg: &mut [Self]) {
        for (d, &x) in dg.iter_mut().zip(z) {
            *d *= x.gelu().1;
        }
    }
}

// The f32 GELU loops, compiled for the CPU's vector width (they are elementwise, so
// every target gives the same bits).
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn gelu_f32(z: &[f32], out: &mut [f32]) {
    for (o, &x) in out.iter_mut().zip(z) {
        *o = x.gelu().0;
    }
}

#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn gelu_backward_f32(z: &[f32], dg: &mut [f32]) {
    for (d, &x) in dg.iter_mut().zip(z) {
        *d *= x.gelu().1;
    }
}

impl Real for f32 {
    fn of(x: f64) -> Self {
        x as f32
    }
    fn get(self) -> f64 {
        self as f64
    }
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn exp(self) -> Self {
        fast_exp(self)
    }
    #[inline(always)]
    fn gelu(self) -> (Self, Self) {
        const C: f32 = 0.797_884_6; // √(2/π)
        let x = self;
        // g = x·σ(2y), y = c(x + 0.044715x³): g' = σ + 2xσ(1 − σ)·y'.
        let s = 1.0 / (1.0 + fast_exp(-2.0 * C * (x + 0.044_715 * x * x * x)));
        let dy = C * (1.0 + 3.0 * 0.044_715 * x * x);
        (x * s, s + 2.0 * x * s * (1.0 - s) * dy)
    }
    fn gelu_slice(z: &[Self], out: &mut [Self]) {
        gelu_f32(z, out)
    }
    fn gelu_backward_slice(z: &[Self], dg: &mut [Self]) {
        gelu_backward_f32(z, dg)
    }
}

impl Real for f64 {
    fn of(x: f64) -> Self {
        x
    }
    fn get(self) -> f64 {
        self
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn gelu(self) -> (Self, Self) {
        super::elementwise::gelu(self)
    }
}

/// The dtypes the fused ops compute in, with typed access to candle's storage.
pub trait Float: Real + WithDType + Pooled {
    fn storage(v: Vec<Self>) -> CpuStorage;
    fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [Self]>;
}

/// Runs `f` on a tensor's values in place, as `T` (no copy when the tensor is
/// contiguous: the backward passes read their inputs this way instead of `to_vec1`).
pub fn with_values<T: Float, R>(t: &Tensor, f: impl FnOnce(&[T]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    match &*s {
        candle_core::Storage::Cpu(cs) => f(T::slice(cs, l)?),
        _ => candle_core::bail!("fused op: CPU tensors only"),
    }
}

macro_rules! float {
    ($t:ty, $v:ident) => {
        impl Pooled for $t {
            fn pool() -> &'static Pool<Self> {
                static POOL: Pool<$t> = Pool::new();
                &POOL
            }
            const POISON: Self = <$t>::NAN;
        }
        impl Float for $t {
            fn storage(v: Vec<Self>) -> CpuStorage {
                CpuStorage::$v(v)
            }
            fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [Self]> {
                let Some((a, b)) = l.contiguous_offsets() else {
                    candle_core::bail!("fused op: contiguous tensors only")
                };
                match s {
                    CpuStorage::$v(v) => Ok(&v[a..b]),
                    _ => candle_core::bail!("fused op: inputs of different dtypes"),
                }
            }
        }
    };
}
float!(f32, F32);
float!(f64, F64);

/// The activations one forward of a fused op keeps for its backward (candle calls the
/// op's backward once per graph, with the op itself; an absent or mismatched tape
/// means "recompute").
#[derive(Default)]
pub struct Tape(Mutex<Option<Box<dyn Any + Send>>>);

impl Tape {
    pub fn put<S: Any + Send>(&self, s: S) {
        if let Ok(mut t) = self.0.lock() {
            *t = Some(Box::new(s));
        }
    }

    pub fn take<S: Any + Send>(&self) -> Option<S> {
        let b = self.0.lock().ok()?.take()?;
        b.downcast::<S>().ok().map(|b| *b)
    }
}

fn rows<T: Real>(v: &[T], r: usize, c: usize) -> MatRef<'_, T> {
    MatRef::from_row_major_slice(&v[..r * c], r, c)
}

fn rows_mut<T: Real>(v: &mut [T], r: usize, c: usize) -> MatMut<'_, T> {
    MatMut::from_row_major_slice_mut(&mut v[..r * c], r, c)
}

fn accum(add: bool) -> Accum {
    if add {
        Accum::Add
    } else {
        Accum::Replace
    }
}

/// `out[m×n] (+)= a[m×k] · b[k×n]`.
pub fn mm<T: Real>(out: &mut [T], a: &[T], b: &[T], m: usize, k: usize, n: usize, add: bool) {
    matmul(
        rows_mut(out, m, n),
        accum(add),
        rows(a, m, k),
        rows(b, k, n),
        T::of(1.0),
        Par::Seq,
    );
}

/// `out[m×n] (+)= a[m×k] · b[n×k]ᵀ` (a linear layer's forward with `W = b [out, in]`).
pub fn mm_nt<T: Real>(out: &mut [T], a: &[T], b: &[T], m: usize, k: usize, n: usize, add: bool) {
    matmul(
        rows_mut(out, m, n),
        accum(add),
        rows(a, m, k),
        rows(b, n, k).transpose(),
        T::of(1.0),
        Par::Seq,
    );
}

/// `out[k×n] (+)= a[m×k]ᵀ · b[m×n]` (a weight gradient: `dW = dYᵀ X`).
pub fn mm_tn<T: Real>(out: &mut [T], a: &[T], b: &[T], m: usize, k: usize, n: usize, add: bool) {
    matmul(
        rows_mut(out, k, n),
        accum(add),
        rows(a, m, k).transpose(),
        rows(b, m, n),
        T::of(1.0),
        Par::Seq,
    );
}

/// A linear layer `y = x·Wᵀ + b` over `m` rows; `w [out, inp]`.
pub fn linear<T: Real>(y: &mut [T], x: &[T], w: &[T], b: &[T], m: usize, inp: usize) {
    let out = b.len();
    mm_nt(y, x, w, m, inp, out, false);
    for row in y[..m * out].chunks_exact_mut(out) {
        for (v, &c) in row.iter_mut().zip(b) {
            *v += c;
        }
    }
}

/// The backward of [`linear`]: `dW += dyᵀ x`, `db += Σ dy`, and `dx (+)= dy·W` where
/// given.
#[allow(clippy::too_many_arguments)]
pub fn linear_backward<T: Real>(
    dy: &[T],
    x: &[T],
    w: &[T],
    m: usize,
    inp: usize,
    dw: &mut [T],
    db: &mut [T],
    dx: Option<(&mut [T], bool)>,
) {
    let out = db.len();
    mm_tn(dw, dy, x, m, out, inp, true);
    column_sums(db, dy, m);
    if let Some((dx, add)) = dx {
        mm(dx, dy, w, m, out, inp, add);
    }
}

/// `acc[c] += Σ_rows v[r][c]` over `m` rows of width `acc.len()`.
pub fn column_sums<T: Real>(acc: &mut [T], v: &[T], m: usize) {
    let n = acc.len();
    for row in v[..m * n].chunks_exact(n) {
        for (a, &x) in acc.iter_mut().zip(row) {
            *a += x;
        }
    }
}

pub const LN_EPS: f64 = 1e-5;

/// LayerNorm over rows of width `n` (eps 1e-5, as `nn::layer_norm`): writes the
/// normalized rows `x̂`, `1/σ` per row and `y = γ x̂ + β`.
pub fn layer_norm<T: Real>(x: &[T], g: &[T], b: &[T], xhat: &mut [T], inv: &mut [T], y: &mut [T]) {
    let n = g.len();
    let scale = T::of(1.0 / n as f64);
    for (((row, xh), is), out) in x
        .chunks_exact(n)
        .zip(xhat.chunks_exact_mut(n))
        .zip(inv.iter_mut())
        .zip(y.chunks_exact_mut(n))
    {
        let mut mean = T::default();
        for &v in row {
            mean += v;
        }
        mean *= scale;
        let mut var = T::default();
        for &v in row {
            var += (v - mean) * (v - mean);
        }
        let s = T::of(1.0) / (var * scale + T::of(LN_EPS)).sqrt();
        *is = s;
        for ((o, h), (&v, (&gk, &bk))) in out
            .iter_mut()
            .zip(xh.iter_mut())
            .zip(row.iter().zip(g.iter().zip(b)))
        {
            *h = (v - mean) * s;
            *o = *h * gk + bk;
        }
    }
}

/// The backward of [`layer_norm`]: with `ĝ = γ ⊙ dy`,
/// `dx (+)= (ĝ − mean(ĝ) − x̂·mean(ĝ x̂))/σ`, `dγ += Σ dy ⊙ x̂`, `dβ += Σ dy`.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_backward<T: Real>(
    dy: &[T],
    xhat: &[T],
    inv: &[T],
    g: &[T],
    dx: &mut [T],
    add: bool,
    dg: &mut [T],
    db: &mut [T],
) {
    let n = g.len();
    let scale = T::of(1.0 / n as f64);
    for (((dyr, xr), &is), dxr) in dy
        .chunks_exact(n)
        .zip(xhat.chunks_exact(n))
        .zip(inv)
        .zip(dx.chunks_exact_mut(n))
    {
        let (mut mg, mut mgx) = (T::default(), T::default());
        for k in 0..n {
            let gh = dyr[k] * g[k];
            mg += gh;
            mgx += gh * xr[k];
            dg[k] += dyr[k] * xr[k];
            db[k] += dyr[k];
        }
        let (mg, mgx) = (mg * scale, mgx * scale);
        for k in 0..n {
            let v = (dyr[k] * g[k] - mg - xr[k] * mgx) * is;
            if add {
                dxr[k] += v;
            } else {
                dxr[k] = v;
            }
        }
    }
}

/// GELU (tanh form, [`Real::gelu`]) of `z` into `out`.
pub fn gelu<T: Real>(z: &[T], out: &mut [T]) {
    T::gelu_slice(z, out)
}

/// `dz = dg ⊙ GELU'(z)` in place of `dg`.
pub fn gelu_backward<T: Real>(z: &[T], dg: &mut [T]) {
    T::gelu_backward_slice(z, dg)
}

/// A fused op over rows `x [R, In]` and one packed weight vector (the MLP ops): what
/// the shared candle glue ([`packed_rows_fwd`], [`packed_rows_bwd`]) needs of it.
pub trait PackedRowsOp {
    /// What the forward keeps for the backward.
    type Saved<T: Float>: Any + Send;
    /// The op's name in error messages.
    const WHAT: &'static str;
    fn in_width(&self) -> usize;
    fn out_width(&self) -> usize;
    fn packed_len(&self) -> usize;
    fn tape(&self) -> &Tape;
    /// The rows the saved values are of.
    fn saved_rows<T: Float>(saved: &Self::Saved<T>) -> usize;
    fn forward<T: Float>(&self, x: &[T], wp: &[T]) -> (Vec<T>, Self::Saved<T>);
    /// `(∂x, ∂wp)` for upstream `g [R, Out]`.
    fn backward<T: Float>(
        &self,
        x: &[T],
        wp: &[T],
        g: &[T],
        saved: &Self::Saved<T>,
    ) -> (Vec<T>, Vec<T>);
}

fn packed_rows_fwd_typed<O: PackedRowsOp, T: Float>(
    op: &O,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> Result<(CpuStorage, candle_core::Shape)> {
    let (x, wp) = (T::slice(s1, l1)?, T::slice(s2, l2)?);
    let (rows, cols) = l1.shape().dims2()?;
    if cols != op.in_width() || wp.len() != op.packed_len() {
        candle_core::bail!(
            "{}: rows of width {cols} or {} packed weights do not fit (input width {}, {} weights)",
            O::WHAT,
            wp.len(),
            op.in_width(),
            op.packed_len()
        );
    }
    let (y, saved) = op.forward(x, wp);
    op.tape().put(saved);
    Ok((
        T::storage(y),
        candle_core::Shape::from((rows, op.out_width())),
    ))
}

/// `CustomOp2::cpu_fwd` of a [`PackedRowsOp`]: checks the shapes, runs the forward in
/// the tensors' dtype (f32 or f64) and keeps its saved values on the op's tape.
pub fn packed_rows_fwd<O: PackedRowsOp>(
    op: &O,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> Result<(CpuStorage, candle_core::Shape)> {
    match s1 {
        CpuStorage::F32(_) => packed_rows_fwd_typed::<O, f32>(op, s1, l1, s2, l2),
        CpuStorage::F64(_) => packed_rows_fwd_typed::<O, f64>(op, s1, l1, s2, l2),
        _ => candle_core::bail!("{}: f32 or f64 tensors only", O::WHAT),
    }
}

fn packed_rows_bwd_typed<O: PackedRowsOp, T: Float>(
    op: &O,
    x_t: &Tensor,
    wp_t: &Tensor,
    grad: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let (dx, gw) = with_values::<T, _>(x_t, |x| {
        with_values::<T, _>(wp_t, |wp| {
            with_values::<T, _>(grad, |g| {
                let rows = x.len() / op.in_width();
                // The tape holds the last forward's values; another call's are recomputed.
                let saved = match op.tape().take::<O::Saved<T>>() {
                    Some(s) if O::saved_rows(&s) == rows => s,
                    _ => op.forward(x, wp).1,
                };
                Ok(op.backward(x, wp, g, &saved))
            })
        })
    })?;
    Ok((
        Tensor::from_vec(dx, x_t.shape(), x_t.device())?,
        Tensor::from_vec(gw, wp_t.shape(), wp_t.device())?,
    ))
}

/// `CustomOp2::bwd` of a [`PackedRowsOp`]: the gradients of `x` and of the packed
/// weights, in the tensors' dtype.
pub fn packed_rows_bwd<O: PackedRowsOp>(
    op: &O,
    x: &Tensor,
    wp: &Tensor,
    grad: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>)> {
    let (dx, gw) = match x.dtype() {
        candle_core::DType::F32 => packed_rows_bwd_typed::<O, f32>(op, x, wp, grad)?,
        candle_core::DType::F64 => packed_rows_bwd_typed::<O, f64>(op, x, wp, grad)?,
        dt => candle_core::bail!("{}: {dt:?} tensors", O::WHAT),
    };
    Ok((Some(dx), Some(gw)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The f32 GELU and its slope against the f64 function (the runtime's bound for
    /// its `gelu`, 5e-7 relative to 1 + |g|; the slope by central differences of f64).
    #[test]
    fn f32_gelu_and_slope_match_f64() {
        let (mut wv, mut ws) = (0f64, 0f64);
        for i in -16000..16000 {
            let x = i as f32 * 5e-4;
            let (g, s) = x.gelu();
            let (g64, s64) = (x as f64).gelu();
            wv = wv.max((g as f64 - g64).abs() / (1.0 + g64.abs()));
            ws = ws.max((s as f64 - s64).abs());
            let h = 1e-6;
            let fd = ((x as f64 + h).gelu().0 - (x as f64 - h).gelu().0) / (2.0 * h);
            assert!((fd - s64).abs() < 1e-8, "f64 slope at {x}");
        }
        assert!(wv < 5e-7, "gelu {wv:.2e}");
        assert!(ws < 2e-6, "slope {ws:.2e}");
    }

    /// The three matmul layouts against a naive f64 triple loop.
    #[test]
    fn matmul_layouts_match_naive_loops() {
        let (m, k, n) = (7, 5, 3);
        let a: Vec<f64> = (0..m * k).map(|i| (i as f64 * 0.37).sin()).collect();
        let b: Vec<f64> = (0..k * n).map(|i| (i as f64 * 0.91).cos()).collect();
        let at = |i: usize, j: usize| a[i * k + j];
        let bt = |i: usize, j: usize| b[i * n + j];
        let mut out = vec![0.0; m * n];
        mm(&mut out, &a, &b, m, k, n, false);
        for i in 0..m {
            for j in 0..n {
                let want: f64 = (0..k).map(|l| at(i, l) * bt(l, j)).sum();
                assert!((out[i * n + j] - want).abs() < 1e-12);
            }
        }
        // b as [n, k] for mm_nt: bᵀ laid out row-major.
        let bnt: Vec<f64> = (0..n * k).map(|i| bt(i % k, i / k)).collect();
        let mut out2 = vec![1.0; m * n];
        mm_nt(&mut out2, &a, &bnt, m, k, n, true);
        for (x, y) in out2.iter().zip(&out) {
            assert!((x - 1.0 - y).abs() < 1e-12);
        }
        // aᵀ·c with c [m, n]
        let mut out3 = vec![0.0; k * n];
        mm_tn(&mut out3, &a, &out, m, k, n, false);
        for i in 0..k {
            for j in 0..n {
                let want: f64 = (0..m).map(|l| at(l, i) * out[l * n + j]).sum();
                assert!((out3[i * n + j] - want).abs() < 1e-12);
            }
        }
    }
}
