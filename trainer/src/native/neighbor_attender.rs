//! A whole Neighbor-Attender layer (docs/model.md §4.3 NA steps 3–6 over a fixed plan) as one
//! fused candle op with a hand-written backward: the edge stage of [`NaEdges`], the
//! gather of every point's nearest anchor, the update MLP on
//! `u_p = h_p ⊕ a_{n(p)} ⊕ (x_p − x_{n(p)})` and the residual where `Dout = Din`.
//! The candle graph spelled the part after the edge stage as index-selects, a concat of
//! `[P, 2Din + 13]`, two linear layers and a GELU, each a tensor kept for its backward.
//!
//! Inputs: positions `x [P,3]`, features `h [P,Din]`, and the layer's eight tensors
//! packed into one vector: the edge MLP as [`NaEdges`] packs it, then
//! `U0 [width, 2Din+13] | u0 | U1 [Dout, width] | u1`. Backward of the gather:
//! `∂L/∂a_i = Σ_{p: n(p)=i} ∂L/∂u_p[a]`, `∂L/∂x_p += ∂L/∂u_p[Δx]`,
//! `∂L/∂x_{anchor i} −= Σ_{p: n(p)=i} ∂L/∂u_p[Δx]`, then the edge stage's backward.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::dense::{gelu, gelu_backward, linear, linear_backward, with_values, Float, Tape};
use super::na_edges::{self, NaEdges};
use super::pool::{stale, zeroed, Buf};

const GEOMETRY: usize = 10;

/// The op over one NA plan: `(x, h, packed layer) → [P, Dout]`.
pub struct NeighborAttender {
    edges: NaEdges,
    /// For every point, the slot (0..r) of its nearest anchor.
    nearest: Vec<u32>,
    /// Hidden width of the update MLP.
    width: usize,
    dout: usize,
    tape: Tape,
}

struct Saved<T: Float> {
    din: usize,
    edges: na_edges::Saved<T>,
    u: Buf<T>,
    pre: Buf<T>,
    act: Buf<T>,
}

impl NeighborAttender {
    /// `edge_width` and `width` are the hidden widths of the edge and update MLPs.
    pub fn new(
        anchors: Vec<u32>,
        neighbors: Vec<u32>,
        s: usize,
        nearest: Vec<u32>,
        edge_width: usize,
        width: usize,
        dout: usize,
    ) -> Self {
        NeighborAttender {
            edges: NaEdges::new(anchors, neighbors, s, edge_width),
            nearest,
            width,
            dout,
            tape: Tape::default(),
        }
    }

    fn update_in(din: usize) -> usize {
        2 * din + GEOMETRY + 3
    }

    /// Offsets of `U0, u0, U1, u1` after the edge MLP, and the total length.
    fn layout(&self, din: usize) -> [usize; 5] {
        let e = self.edges.packed_len(din);
        let (w, ui) = (self.width, Self::update_in(din));
        let a = e + w * ui;
        let b = a + w;
        let c = b + self.dout * w;
        [e, a, b, c, c + self.dout]
    }

    fn check(&self, p: usize, din: usize, packed: usize) -> Result<()> {
        let r = self.edges.anchors.len();
        if self.nearest.len() != p
            || self.nearest.iter().any(|&i| i as usize >= r)
            || packed != self.layout(din)[4]
        {
            candle_core::bail!("neighbor attender: plan or packed weights do not fit the tensors");
        }
        self.edges.check(p, din, self.edges.packed_len(din))
    }

    fn forward<T: Float>(&self, x: &[T], h: &[T], wp: &[T], din: usize) -> (Vec<T>, Saved<T>) {
        let [e, a, b, c, end] = self.layout(din);
        let p = h.len() / din;
        let (ui, w, dout) = (Self::update_in(din), self.width, self.dout);
        let (agg, edges) = self.edges.forward(x, h, &wp[..e], din);
        let ew = GEOMETRY + din;
        let z = T::default();
        let mut u = stale::<T>(p * ui);
        for (q, (row, &n)) in u.chunks_exact_mut(ui).zip(&self.nearest).enumerate() {
            let n = n as usize;
            let anchor = self.edges.anchors[n] as usize;
            row[..din].copy_from_slice(&h[q * din..(q + 1) * din]);
            row[din..din + ew].copy_from_slice(&agg[n * ew..(n + 1) * ew]);
            for k in 0..3 {
                row[din + ew + k] = x[3 * q + k] - x[3 * anchor + k];
            }
        }
        let mut pre = stale::<T>(p * w);
        linear(&mut pre, &u, &wp[e..a], &wp[a..b], p, ui);
        let mut act = stale::<T>(p * w);
        gelu(&pre, &mut act);
        let mut out = vec![z; p * dout];
        linear(&mut out, &act, &wp[b..c], &wp[c..end], p, w);
        if dout == din {
            for (o, &v) in out.iter_mut().zip(h) {
                *o += v;
            }
        }
        (
            out,
            Saved {
                din,
                edges,
                u,
                pre,
                act,
            },
        )
    }

    fn backward<T: Float>(&self, wp: &[T], g: &[T], sv: &Saved<T>) -> (Vec<T>, Vec<T>, Vec<T>) {
        let din = sv.din;
        let [e, a, b, c, end] = self.layout(din);
        let (ui, w, dout) = (Self::update_in(din), self.width, self.dout);
        let p = self.nearest.len();
        let r = self.edges.anchors.len();
        let ew = GEOMETRY + din;
        let z = T::default();
        let mut gw = vec![z; end];
        let mut dact = stale::<T>(p * w);
        {
            let (gu1, gb1) = gw[b..end].split_at_mut(c - b);
            linear_backward(
                g,
                &sv.act,
                &wp[b..c],
                p,
                w,
                gu1,
                gb1,
                Some((&mut dact, false)),
            );
        }
        gelu_backward(&sv.pre, &mut dact);
        let mut du = stale::<T>(p * ui);
        {
            let (gu0, gb0) = gw[e..b].split_at_mut(a - e);
            linear_backward(
                &dact,
                &sv.u,
                &wp[e..a],
                p,
                ui,
                gu0,
                gb0,
                Some((&mut du, false)),
            );
        }
        let mut gh = vec![z; p * din];
        let mut gx = vec![z; p * 3];
        let mut dagg = zeroed::<T>(r * ew);
        for (q, (row, &n)) in du.chunks_exact(ui).zip(&self.nearest).enumerate() {
            let n = n as usize;
            let anchor = self.edges.anchors[n] as usize;
            for (o, &v) in gh[q * din..(q + 1) * din].iter_mut().zip(&row[..din]) {
                *o += v;
            }
            for (o, &v) in dagg[n * ew..(n + 1) * ew]
                .iter_mut()
                .zip(&row[din..din + ew])
            {
                *o += v;
            }
            for k in 0..3 {
                let d = row[din + ew + k];
                gx[3 * q + k] += d;
                gx[3 * anchor + k] += -d;
            }
        }
        if dout == din {
            for (o, &v) in gh.iter_mut().zip(g) {
                *o += v;
            }
        }
        let (ex, eh, ew_grad) = self.edges.backward(&wp[..e], &dagg, p, &sv.edges);
        for (o, &v) in gx.iter_mut().zip(&ex) {
            *o += v;
        }
        for (o, &v) in gh.iter_mut().zip(&eh) {
            *o += v;
        }
        gw[..e].copy_from_slice(&ew_grad);
        (gx, gh, gw)
    }

    fn fwd_typed<T: Float>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, h, wp) = (T::slice(s1, l1)?, T::slice(s2, l2)?, T::slice(s3, l3)?);
        let (p, din) = l2.shape().dims2()?;
        if l1.shape().dims2()? != (p, 3) {
            candle_core::bail!("neighbor attender: x must be [P,3] beside h [P,Din]");
        }
        self.check(p, din, wp.len())?;
        let (out, saved) = self.forward(x, h, wp, din);
        self.tape.put(saved);
        Ok((T::storage(out), Shape::from((p, self.dout))))
    }

    fn bwd_typed<T: Float>(
        &self,
        x_t: &Tensor,
        h_t: &Tensor,
        wp_t: &Tensor,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let (p, din) = h_t.dims2()?;
        let (gx, gh, gw) = with_values::<T, _>(wp_t, |wp| {
            with_values::<T, _>(grad, |g| {
                self.check(p, din, wp.len())?;
                let saved = match self.tape.take::<Saved<T>>().filter(|s| s.din == din) {
                    Some(s) => s,
                    None => with_values::<T, _>(x_t, |x| {
                        with_values::<T, _>(h_t, |h| Ok(self.forward(x, h, wp, din).1))
                    })?,
                };
                Ok(self.backward(wp, g, &saved))
            })
        })?;
        let d = x_t.device();
        Ok((
            Tensor::from_vec(gx, x_t.shape(), d)?,
            Tensor::from_vec(gh, h_t.shape(), d)?,
            Tensor::from_vec(gw, wp_t.shape(), d)?,
        ))
    }
}

impl CustomOp3 for NeighborAttender {
    fn name(&self) -> &'static str {
        "neighbor-attender"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match s1 {
            CpuStorage::F32(_) => self.fwd_typed::<f32>(s1, l1, s2, l2, s3, l3),
            CpuStorage::F64(_) => self.fwd_typed::<f64>(s1, l1, s2, l2, s3, l3),
            _ => candle_core::bail!("neighbor attender: f32 or f64 tensors only"),
        }
    }

    fn bwd(
        &self,
        x_t: &Tensor,
        h_t: &Tensor,
        wp_t: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gx, gh, gw) = match x_t.dtype() {
            candle_core::DType::F32 => self.bwd_typed::<f32>(x_t, h_t, wp_t, grad)?,
            candle_core::DType::F64 => self.bwd_typed::<f64>(x_t, h_t, wp_t, grad)?,
            dt => candle_core::bail!("neighbor attender: {dt:?} tensors"),
        };
        Ok((Some(gx), Some(gh), Some(gw)))
    }
}
