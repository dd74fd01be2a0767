//! A Performer block (docs/model.md §4.6: pre-LN linear attention, φ(z) = ReLU(z) + 1e-3, then
//! a pre-LN GELU FFN, both residual) as one fused candle op with a hand-written
//! backward. The candle graph spelled the block as ~30 ops over `[M, ·]` tensors, each
//! allocated and kept for its backward; here the forward keeps only what the backward
//! reads, and the attention backward goes through the `K×V` sums without an `M×M`
//! matrix:
//!
//! ```text
//! u = LN₁(h); q, k, v = u·Wᵀ + b; φq, φk = ReLU(q, k) + 1e-3
//! S = φkᵀ v [K×V]; z = Σ_rows φk [K]; num = φq S; den = φq·z; a = num / den
//! h₁ = h + a·Woᵀ + bo; out = h₁ + FFN(LN₂(h₁))
//! backward, with dA the gradient of a:
//!   dnum = dA/den; dden = −Σ_v dA⊙a / den
//!   dφq = dnum·Sᵀ + dden zᵀ; dS = φqᵀ dnum; dz = φqᵀ dden
//!   dφk = v·dSᵀ + 1 dzᵀ; dv = φk·dS; dq, dk = dφq, dφk ⊙ [q, k > 0]
//! ```
//!
//! Inputs: tokens `h [M, D]` and the block's 16 tensors packed into one vector in
//! `hdvpd_runtime::schema::attention_block_tensors` order (their gradients flow back through candle's `cat`).
//! Arithmetic in the tensors' dtype (f32 to train, f64 for the checks); matmuls by faer
//! on the calling thread (a snippet's thread: snippets of a batch run in parallel).

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use super::dense::{
    column_sums, gelu, gelu_backward, layer_norm, layer_norm_backward, linear, linear_backward, mm,
    mm_nt, mm_tn, with_values, Float, Real, Tape,
};
use super::pool::{stale, zeroed, Buf};

const PHI_FLOOR: f64 = 1e-3;

/// The op for one block of width `d`, key width `k`, value width `v`, FFN width `f`.
pub struct PerformerBlock {
    pub d: usize,
    pub k: usize,
    pub v: usize,
    pub f: usize,
    /// The forward's activations, taken by the backward (recomputed if absent).
    tape: Tape,
}

/// Offsets of the packed tensors.
struct Packed {
    at: [usize; 17],
}

impl Packed {
    fn new(b: &PerformerBlock) -> Self {
        let (d, k, v, f) = (b.d, b.k, b.v, b.f);
        let sizes = [
            d,
            d,
            k * d,
            k,
            k * d,
            k,
            v * d,
            v,
            d * v,
            d,
            d,
            d,
            f * d,
            f,
            d * f,
            d,
        ];
        let mut at = [0; 17];
        for (i, s) in sizes.iter().enumerate() {
            at[i + 1] = at[i] + s;
        }
        Packed { at }
    }

    fn len(&self) -> usize {
        self.at[16]
    }

    fn get<'a, T>(&self, p: &'a [T], i: usize) -> &'a [T] {
        &p[self.at[i]..self.at[i + 1]]
    }
}

// Tensor slots of the packed vector.
const LN1_W: usize = 0;
const LN1_B: usize = 1;
const Q_W: usize = 2;
const Q_B: usize = 3;
const K_W: usize = 4;
const K_B: usize = 5;
const V_W: usize = 6;
const V_B: usize = 7;
const O_W: usize = 8;
const O_B: usize = 9;
const LN2_W: usize = 10;
const LN2_B: usize = 11;
const F0_W: usize = 12;
const F0_B: usize = 13;
const F1_W: usize = 14;
const F1_B: usize = 15;

/// What the backward reads of one forward.
struct Saved<T: Float> {
    m: usize,
    xhat1: Buf<T>,
    inv1: Buf<T>,
    u1: Buf<T>,
    q: Buf<T>,
    k: Buf<T>,
    phq: Buf<T>,
    phk: Buf<T>,
    v: Buf<T>,
    s: Buf<T>,
    z: Buf<T>,
    den: Buf<T>,
    a: Buf<T>,
    xhat2: Buf<T>,
    inv2: Buf<T>,
    u2: Buf<T>,
    pre: Buf<T>,
    act: Buf<T>,
}

impl PerformerBlock {
    pub fn new(d: usize, k: usize, v: usize, f: usize) -> Self {
        PerformerBlock {
            d,
            k,
            v,
            f,
            tape: Tape::default(),
        }
    }

    fn check(&self, m: usize, d: usize, packed: usize) -> Result<()> {
        if d != self.d || packed != Packed::new(self).len() || m == 0 {
            candle_core::bail!(
                "performer block: tokens [{m}, {d}] or {packed} packed weights do not fit \
                 the block (D {}, K {}, V {}, F {})",
                self.d,
                self.k,
                self.v,
                self.f
            );
        }
        Ok(())
    }

    fn forward<T: Float>(&self, h: &[T], p: &[T]) -> (Vec<T>, Saved<T>) {
        let (d, kd, vd, fd) = (self.d, self.k, self.v, self.f);
        let m = h.len() / d;
        let pk = Packed::new(self);
        let w = |i| pk.get(p, i);
        let mut sv = Saved {
            m,
            xhat1: stale(m * d),
            inv1: stale(m),
            u1: stale(m * d),
            q: stale(m * kd),
            k: stale(m * kd),
            phq: stale(m * kd),
            phk: stale(m * kd),
            v: stale(m * vd),
            s: stale(kd * vd),
            z: zeroed(kd),
            den: stale(m),
            a: stale(m * vd),
            xhat2: stale(m * d),
            inv2: stale(m),
            u2: stale(m * d),
            pre: stale(m * fd),
            act: stale(m * fd),
        };
        layer_norm(
            h,
            w(LN1_W),
            w(LN1_B),
            &mut sv.xhat1,
            &mut sv.inv1,
            &mut sv.u1,
        );
        linear(&mut sv.q, &sv.u1, w(Q_W), w(Q_B), m, d);
        linear(&mut sv.k, &sv.u1, w(K_W), w(K_B), m, d);
        linear(&mut sv.v, &sv.u1, w(V_W), w(V_B), m, d);
        let (floor, zero) = (T::of(PHI_FLOOR), T::default());
        let phi = |x: T| if x > zero { x + floor } else { floor };
        for (o, &x) in sv.phq.iter_mut().zip(&sv.q) {
            *o = phi(x);
        }
        for (o, &x) in sv.phk.iter_mut().zip(&sv.k) {
            *o = phi(x);
        }
        mm_tn(&mut sv.s, &sv.phk, &sv.v, m, kd, vd, false);
        column_sums(&mut sv.z, &sv.phk, m);
        mm(&mut sv.a, &sv.phq, &sv.s, m, kd, vd, false);
        for ((row, den), pq) in
            sv.a.chunks_exact_mut(vd)
                .zip(sv.den.iter_mut())
                .zip(sv.phq.chunks_exact(kd))
        {
            let mut dn = zero;
            for (&x, &zk) in pq.iter().zip(&sv.z) {
                dn += x * zk;
            }
            *den = dn;
            for x in row.iter_mut() {
                *x /= dn;
            }
        }
        // h1 = h + a·Woᵀ + bo, kept in `out`, which then takes the FFN's residual.
        let mut out = h.to_vec();
        mm_nt(&mut out, &sv.a, w(O_W), m, vd, d, true);
        add_bias(&mut out, w(O_B));
        layer_norm(
            &out,
            w(LN2_W),
            w(LN2_B),
            &mut sv.xhat2,
            &mut sv.inv2,
            &mut sv.u2,
        );
        linear(&mut sv.pre, &sv.u2, w(F0_W), w(F0_B), m, d);
        gelu(&sv.pre, &mut sv.act);
        mm_nt(&mut out, &sv.act, w(F1_W), m, fd, d, true);
        add_bias(&mut out, w(F1_B));
        (out, sv)
    }

    /// Gradients of the tokens and of the packed weights for upstream `g [M, D]`.
    fn backward<T: Float>(&self, p: &[T], g: &[T], sv: &Saved<T>) -> (Vec<T>, Vec<T>) {
        let (d, kd, vd, fd, m) = (self.d, self.k, self.v, self.f, sv.m);
        let pk = Packed::new(self);
        let w = |i| pk.get(p, i);
        let z0 = T::default();
        let mut gp = vec![z0; pk.len()];
        // Split the packed gradient into the 16 tensors' slices.
        let mut slots: Vec<&mut [T]> = Vec::with_capacity(16);
        let mut rest = gp.as_mut_slice();
        for i in 0..16 {
            let (a, b) = rest.split_at_mut(pk.at[i + 1] - pk.at[i]);
            slots.push(a);
            rest = b;
        }
        let mut dh1 = g.to_vec();
        // FFN: out = h1 + act·W1ᵀ + b1, act = GELU(pre), pre = u2·W0ᵀ + b0.
        let mut dact = stale::<T>(m * fd);
        {
            let (a, b) = slots.split_at_mut(F1_B);
            linear_backward(
                g,
                &sv.act,
                w(F1_W),
                m,
                fd,
                a[F1_W],
                b[0],
                Some((&mut dact, false)),
            );
        }
        gelu_backward(&sv.pre, &mut dact);
        let mut du = stale::<T>(m * d);
        {
            let (a, b) = slots.split_at_mut(F0_B);
            linear_backward(
                &dact,
                &sv.u2,
                w(F0_W),
                m,
                d,
                a[F0_W],
                b[0],
                Some((&mut du, false)),
            );
        }
        {
            let (a, b) = slots.split_at_mut(LN2_B);
            layer_norm_backward(
                &du,
                &sv.xhat2,
                &sv.inv2,
                w(LN2_W),
                &mut dh1,
                true,
                a[LN2_W],
                b[0],
            );
        }
        // Attention output projection: h1 = h + a·Woᵀ + bo.
        let mut da = stale::<T>(m * vd);
        {
            let (a, b) = slots.split_at_mut(O_B);
            linear_backward(
                &dh1,
                &sv.a,
                w(O_W),
                m,
                vd,
                a[O_W],
                b[0],
                Some((&mut da, false)),
            );
        }
        // a = num / den.
        let mut dnum = da;
        let mut dden = stale::<T>(m);
        for (((dn, dd), ar), &den) in dnum
            .chunks_exact_mut(vd)
            .zip(dden.iter_mut())
            .zip(sv.a.chunks_exact(vd))
            .zip(&sv.den)
        {
            let mut s = z0;
            for (&x, &y) in dn.iter().zip(ar) {
                s += x * y;
            }
            *dd = -(s / den);
            for x in dn.iter_mut() {
                *x /= den;
            }
        }
        // num = φq·S, den = φq·z.
        let mut dq = stale::<T>(m * kd);
        mm_nt(&mut dq, &dnum, &sv.s, m, vd, kd, false);
        for (row, &dd) in dq.chunks_exact_mut(kd).zip(&dden) {
            for (x, &zk) in row.iter_mut().zip(&sv.z) {
                *x += dd * zk;
            }
        }
        let mut ds = stale::<T>(kd * vd);
        mm_tn(&mut ds, &sv.phq, &dnum, m, kd, vd, false);
        let mut dz = stale::<T>(kd);
        mm_tn(&mut dz, &sv.phq, &dden, m, kd, 1, false);
        // S = φkᵀ v, z = Σ φk.
        let mut dk = stale::<T>(m * kd);
        mm_nt(&mut dk, &sv.v, &ds, m, vd, kd, false);
        for row in dk.chunks_exact_mut(kd) {
            for (x, &g) in row.iter_mut().zip(&dz) {
                *x += g;
            }
        }
        let mut dv = stale::<T>(m * vd);
        mm(&mut dv, &sv.phk, &ds, m, kd, vd, false);
        for (x, &pre) in dq.iter_mut().zip(&sv.q).chain(dk.iter_mut().zip(&sv.k)) {
            if pre <= z0 {
                *x = z0;
            }
        }
        // q, k, v = u1·Wᵀ + b.
        let mut du1 = du;
        for (i, (dy, (wi, bi))) in [(&dq, (Q_W, Q_B)), (&dk, (K_W, K_B)), (&dv, (V_W, V_B))]
            .into_iter()
            .enumerate()
        {
            let (a, b) = slots.split_at_mut(bi);
            linear_backward(
                dy,
                &sv.u1,
                w(wi),
                m,
                d,
                a[wi],
                b[0],
                Some((&mut du1, i > 0)),
            );
        }
        let mut dh = dh1;
        {
            let (a, b) = slots.split_at_mut(LN1_B);
            layer_norm_backward(
                &du1,
                &sv.xhat1,
                &sv.inv1,
                w(LN1_W),
                &mut dh,
                true,
                a[LN1_W],
                b[0],
            );
        }
        (dh, gp)
    }

    fn bwd_typed<T: Float>(&self, h: &Tensor, p: &Tensor, g: &Tensor) -> Result<(Tensor, Tensor)> {
        let (dh, dp) = with_values::<T, _>(h, |hv| {
            with_values::<T, _>(p, |pv| {
                with_values::<T, _>(g, |gv| {
                    let saved = self
                        .tape
                        .take::<Saved<T>>()
                        .filter(|s| s.m * self.d == hv.len());
                    let saved = match saved {
                        Some(s) => s,
                        None => self.forward(hv, pv).1,
                    };
                    Ok(self.backward(pv, gv, &saved))
                })
            })
        })?;
        Ok((
            Tensor::from_vec(dh, h.shape(), h.device())?,
            Tensor::from_vec(dp, p.shape(), p.device())?,
        ))
    }

    fn fwd_typed<T: Float>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (h, p) = (T::slice(s1, l1)?, T::slice(s2, l2)?);
        let (m, d) = l1.shape().dims2()?;
        self.check(m, d, p.len())?;
        let (out, saved) = self.forward(h, p);
        self.tape.put(saved);
        Ok((T::storage(out), l1.shape().clone()))
    }
}

fn add_bias<T: Real>(y: &mut [T], b: &[T]) {
    for row in y.chunks_exact_mut(b.len()) {
        for (v, &c) in row.iter_mut().zip(b) {
            *v += c;
        }
    }
}

impl CustomOp2 for PerformerBlock {
    fn name(&self) -> &'static str {
        "performer-block"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match s1 {
            CpuStorage::F32(_) => self.fwd_typed::<f32>(s1, l1, s2, l2),
            CpuStorage::F64(_) => self.fwd_typed::<f64>(s1, l1, s2, l2),
            _ => candle_core::bail!("performer block: f32 or f64 tokens only"),
        }
    }

    fn bwd(
        &self,
        h: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dh, dp) = match h.dtype() {
            candle_core::DType::F32 => self.bwd_typed::<f32>(h, p, grad)?,
            candle_core::DType::F64 => self.bwd_typed::<f64>(h, p, grad)?,
            dt => candle_core::bail!("performer block: {dt:?} tokens"),
        };
        Ok((Some(dh), Some(dp)))
    }
}
