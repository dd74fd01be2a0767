//! The renderer's per-sample kernel features as one fused candle op with a
//! hand-written backward (the candle graph materialized `[Q, k, F]` tensors per kernel
//! and op: ~67 MB each at 32768 samples × 16 neighbours × F 32).
//!
//! For sample q with position p_q and neighbours j (k of them), and kernels
//! m = (r_m, b_m):
//!   d_j = √(‖p_q − x_j‖² + ε²) − ε (ε = 1e-6, the trainer's safe norm),
//!   w_jm = exp(−((d_j − r_m)/b_m)²),  s_m = Σ_j w_jm,  A_m = Σ_j w_jm f_j,
//!   g_m = A_m / (s_m + 1e-6);
//! output row `⊕_m (g_m ⊕ log(1 + s_m)) ⊕ Σ_m s_m` (the direction is appended by the
//! caller). Backward, with upstream G_g, G_l, G_t:
//!   ∂L/∂s_m = −(G_g·g_m)/(s_m + 1e-6) + G_l/(1 + s_m) + G_t,
//!   ∂L/∂w_jm = (G_g·f_j)/(s_m + 1e-6) + ∂L/∂s_m,
//!   ∂L/∂f_j += Σ_m w_jm G_g/(s_m + 1e-6),
//!   ∂L/∂x_j −= Σ_m ∂L/∂w_jm · w_jm · (−2(d_j − r_m)/b_m²) · (p_q − x_j)/√(‖·‖² + ε²).
//! The scatter to x and f runs in sample order on one thread (deterministic bits).
//!
//! The norm is the trainer's safe form, not the runtime's exact norm (its derivative
//! at a coincident particle needs it); the exponentials are the runtime's
//! `kernels::fast_exp` (|rel err| < 5e-7), vectorized over a sample's k·M weights. The
//! two renderers agree to ~1e-6 (render parity test).

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use hdvpd_runtime::kernels::fast_exp;

use super::dense::with_values;

const EPS: f32 = 1e-6;

/// The op over one render plan: `(x [N,3], f [N,F]) → [Q, M·(F+1) + 1]`.
pub struct KernelFeatures {
    pub kernels: Vec<[f32; 2]>,
    /// `Q·k` particle indices, sample after sample.
    pub neighbors: Vec<u32>,
    /// `Q` sample positions.
    pub positions: Vec<[f32; 3]>,
    pub k: usize,
}

impl KernelFeatures {
    fn width(&self, f: usize) -> usize {
        self.kernels.len() * (f + 1) + 1
    }

    /// Kernel weights of sample q into `w` (`k·M`) and its k distances into `d`;
    /// returns s_m. The arithmetic of [`Self::sample`], so the backward, which reads
    /// the forward's output instead of recomputing it, sees the same values.
    #[inline(always)]
    fn weights(&self, q: usize, x: &[f32], w: &mut [f32], d: &mut [f32]) -> [f32; 8] {
        let m_count = self.kernels.len();
        let p = self.positions[q];
        let nb = &self.neighbors[q * self.k..(q + 1) * self.k];
        for (j, &i) in nb.iter().enumerate() {
            let i = i as usize;
            let v = [p[0] - x[3 * i], p[1] - x[3 * i + 1], p[2] - x[3 * i + 2]];
            d[j] = v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + EPS * EPS;
        }
        for dj in d[..nb.len()].iter_mut() {
            *dj = dj.sqrt() - EPS;
        }
        // The exponents first, then all k·M exponentials in one loop (it vectorizes;
        // the runtime's `fast_exp`, as its renderer uses).
        let w = &mut w[..nb.len() * m_count];
        for (wj, &dj) in w.chunks_exact_mut(m_count).zip(d.iter()) {
            for (wt, kr) in wj.iter_mut().zip(&self.kernels) {
                let z = (dj - kr[0]) / kr[1];
                *wt = -(z * z);
            }
        }
        for wt in w.iter_mut() {
            *wt = fast_exp(*wt);
        }
        let mut s = [0.0f32; 8];
        for wj in w.chunks_exact(m_count) {
            for (s, &wt) in s.iter_mut().zip(wj) {
                *s += wt;
            }
        }
        s
    }

    /// Forward of sample q into `out` (width floats); `w` gets `k·M` kernel weights,
    /// `d` the k distances; returns s_m.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn sample(
        &self,
        q: usize,
        x: &[f32],
        feats: &[f32],
        f: usize,
        out: &mut [f32],
        w: &mut [f32],
        d: &mut [f32],
    ) -> [f32; 8] {
        let m_count = self.kernels.len();
        let s = self.weights(q, x, w, d);
        out.fill(0.0);
        let nb = &self.neighbors[q * self.k..(q + 1) * self.k];
        for (j, &i) in nb.iter().enumerate() {
            let i = i as usize;
            let fj = &feats[i * f..(i + 1) * f];
            for m in 0..m_count {
                let wt = w[j * m_count + m];
                for (a, &fv) in out[m * (f + 1)..m * (f + 1) + f].iter_mut().zip(fj) {
                    *a += wt * fv;
                }
            }
        }
        let mut total = 0.0;
        for m in 0..m_count {
            let inv = 1.0 / (s[m] + 1e-6);
            let row = &mut out[m * (f + 1)..(m + 1) * (f + 1)];
            for g in row[..f].iter_mut() {
                *g *= inv;
            }
            row[f] = s[m].ln_1p();
            total += s[m];
        }
        out[m_count * (f + 1)] = total;
        s
    }
}

fn f32_data<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("kernel features: f32 tensors only")
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("kernel features: contiguous tensors only"),
    }
}

impl CustomOp2 for KernelFeatures {
    fn name(&self) -> &'static str {
        "kernel-features"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, feats) = (f32_data(s1, l1)?, f32_data(s2, l2)?);
        let (n, f) = l2.shape().dims2()?;
        if l1.shape().dims2()? != (n, 3) || self.kernels.len() > 8 || self.k > 16 {
            candle_core::bail!(
                "kernel features: x must be [N,3] beside f [N,F], ≤ 8 kernels, ≤ 16 neighbours"
            );
        }
        if self.neighbors.iter().any(|&i| i as usize >= n)
            || self.neighbors.len() != self.positions.len() * self.k
        {
            candle_core::bail!("kernel features: neighbour index out of range");
        }
        let q = self.positions.len();
        let width = self.width(f);
        let mut out = vec![0.0f32; q * width];
        let mut w = vec![0.0f32; self.k * self.kernels.len()];
        let mut d = vec![0.0f32; self.k];
        forward_dispatch(self, x, feats, f, &mut out, &mut w, &mut d);
        Ok((CpuStorage::F32(out), Shape::from((q, width))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        feats: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, f) = feats.dims2()?;
        if self.kernels.len() > 8 || self.k > 16 {
            candle_core::bail!("kernel features: ≤ 8 kernels, ≤ 16 neighbours");
        }
        let (gx, gf) = with_values::<f32, _>(x, |xv| {
            with_values::<f32, _>(feats, |fv| {
                with_values::<f32, _>(res, |out| {
                    with_values::<f32, _>(grad, |gv| Ok(self.backward(n, f, xv, fv, out, gv)))
                })
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(gx, (n, 3), dev)?),
            Some(Tensor::from_vec(gf, (n, f), dev)?),
        ))
    }
}

impl KernelFeatures {
    /// Gradients of the positions and features for upstream `gv [Q, width]`, given
    /// the forward's output `res [Q, width]`.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        n: usize,
        f: usize,
        xv: &[f32],
        fv: &[f32],
        res: &[f32],
        gv: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        backward_dispatch(self, n, f, xv, fv, res, gv)
    }
}

/// The forward of every sample, compiled for the CPU's vector width (no fused
/// multiply-adds are written, so every target gives the same bits).
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn forward_dispatch(
    this: &KernelFeatures,
    x: &[f32],
    feats: &[f32],
    f: usize,
    out: &mut [f32],
    w: &mut [f32],
    d: &mut [f32],
) {
    let width = this.width(f);
    for (qi, row) in out.chunks_mut(width).enumerate() {
        this.sample(qi, x, feats, f, row, w, d);
    }
}

/// [`KernelFeatures::backward`] compiled for the CPU's vector width (no fused
/// multiply-adds are written, so every target gives the same bits).
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
#[allow(clippy::too_many_arguments)]
fn backward_dispatch(
    this: &KernelFeatures,
    n: usize,
    f: usize,
    xv: &[f32],
    fv: &[f32],
    res: &[f32],
    gv: &[f32],
) -> (Vec<f32>, Vec<f32>) {
    {
        let (m_count, k, width) = (this.kernels.len(), this.k, this.width(f));
        let mut gx = vec![0.0f32; n * 3];
        let mut gf = vec![0.0f32; n * f];
        let mut w = vec![0.0f32; k * m_count];
        let mut d = vec![0.0f32; k];
        // The k neighbours' features transposed, `[F][16]` (k ≤ 16): the M·k dot
        // products G_g,m · f_j then run over whole 16-lane neighbour vectors instead
        // of one short reduction each.
        let mut ft = vec![0.0f32; f * 16];
        let mut row = vec![0.0f32; f];
        // −2/b_m², the derivative of −((d − r_m)/b_m)² per unit of (d − r_m).
        let mut slopes = [0.0f32; 8];
        for (s, kr) in slopes.iter_mut().zip(&this.kernels) {
            *s = -2.0 / (kr[1] * kr[1]);
        }
        for q in 0..this.positions.len() {
            // Recompute the weights (cheaper than storing Q·k·M of them); the
            // normalized features g_m are the forward's output.
            let sums = this.weights(q, xv, &mut w, &mut d);
            let out = &res[q * width..(q + 1) * width];
            let g = &gv[q * width..(q + 1) * width];
            let g_total = g[m_count * (f + 1)];
            let mut inv = [0.0f32; 8];
            let mut ds = [0.0f32; 8];
            for m in 0..m_count {
                let s = sums[m];
                inv[m] = 1.0 / (s + 1e-6);
                let gg = &g[m * (f + 1)..m * (f + 1) + f];
                let gm = &out[m * (f + 1)..m * (f + 1) + f];
                ds[m] = -dot(gg, gm) * inv[m] + g[m * (f + 1) + f] / (1.0 + s) + g_total;
            }
            let nb = &this.neighbors[q * k..(q + 1) * k];
            for (j, &i) in nb.iter().enumerate() {
                let fj = &fv[i as usize * f..(i as usize + 1) * f];
                for (c, &v) in fj.iter().enumerate() {
                    ft[c * 16 + j] = v;
                }
            }
            // ∂L/∂d_j = Σ_m ∂L/∂w_jm · w_jm · (−2(d_j − r_m)/b_m²), m in order.
            let mut dd = [0.0f32; 16];
            for (m, (kr, &slope)) in this.kernels.iter().zip(&slopes).enumerate() {
                let gg = &g[m * (f + 1)..m * (f + 1) + f];
                let mut dots = [0.0f32; 16];
                for (c, &gc) in gg.iter().enumerate() {
                    let col: &[f32; 16] = ft[c * 16..c * 16 + 16].try_into().expect("16");
                    for l in 0..16 {
                        dots[l] += gc * col[l];
                    }
                }
                for j in 0..k {
                    let dw = dots[j] * inv[m] + ds[m];
                    let wt = w[j * m_count + m];
                    dd[j] += dw * wt * ((d[j] - kr[0]) * slope);
                }
            }
            // ∂d_j/∂x_j = −(p_q − x_j)/(d_j + ε): the factor per neighbour, at once.
            let mut along = [0.0f32; 16];
            for j in 0..k {
                along[j] = dd[j] / (d[j] + EPS);
            }
            let p = this.positions[q];
            for (j, &i) in nb.iter().enumerate() {
                let i = i as usize;
                // ∂L/∂f_j += Σ_m (w_jm / (s_m + 1e-6)) G_g,m.
                row.fill(0.0);
                for m in 0..m_count {
                    let scale = w[j * m_count + m] * inv[m];
                    let gg = &g[m * (f + 1)..m * (f + 1) + f];
                    for (r, &v) in row.iter_mut().zip(gg) {
                        *r += scale * v;
                    }
                }
                for (o, &r) in gf[i * f..(i + 1) * f].iter_mut().zip(&row) {
                    *o += r;
                }
                for a in 0..3 {
                    gx[3 * i + a] -= along[j] * (p[a] - xv[3 * i + a]);
                }
            }
        }
        (gx, gf)
    }
}

/// `a · b` with 8 partial sums (the loop vectorizes; a single running sum cannot be
/// reordered by the compiler).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a[..n].chunks_exact(8), b[..n].chunks_exact(8));
    let (ta, tb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0f32;
    for (x, y) in ta.iter().zip(tb) {
        tail += x * y;
    }
    let pairs = [
        acc[0] + acc[4],
        acc[1] + acc[5],
        acc[2] + acc[6],
        acc[3] + acc[7],
    ];
    (pairs[0] + pairs[2]) + (pairs[1] + pairs[3]) + tail
}
