//! `Linear → GELU → Linear` (`nn::mlp_gelu`) as one fused candle op with a hand-written
//! backward: the `gnn` variant's MLPs, the kinematic block's encoders and every MLP
//! outside the fused Neighbor-Attender and Performer ops. candle spelled it as two
//! matmuls, two broadcast adds and the GELU, five tensors kept for the backward; here
//! the forward keeps the pre-activations and activations.
//!
//! Inputs: rows `x [R, In]` and the four tensors packed `W0 [H, In] | b0 | W1 [Out, H] |
//! b1`. Arithmetic in the tensors' dtype.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use super::dense::{
    gelu, gelu_backward, linear, linear_backward, packed_rows_bwd, packed_rows_fwd, Float,
    PackedRowsOp, Tape,
};
use super::pool::{stale, Buf};

/// The op for an MLP of input width `inp`, hidden width `hidden`, output width `out`.
pub struct GeluMlp {
    pub inp: usize,
    pub hidden: usize,
    pub out: usize,
    tape: Tape,
}

pub struct Saved<T: Float> {
    rows: usize,
    pre: Buf<T>,
    act: Buf<T>,
}

impl GeluMlp {
    pub fn new(inp: usize, hidden: usize, out: usize) -> Self {
        GeluMlp {
            inp,
            hidden,
            out,
            tape: Tape::default(),
        }
    }

    /// Offsets of `b0, W1, b1` and the packed length.
    fn layout(&self) -> [usize; 4] {
        let a = self.hidden * self.inp;
        let b = a + self.hidden;
        let c = b + self.out * self.hidden;
        [a, b, c, c + self.out]
    }
}

impl PackedRowsOp for GeluMlp {
    type Saved<T: Float> = Saved<T>;
    const WHAT: &'static str = "GELU MLP";

    fn in_width(&self) -> usize {
        self.inp
    }

    fn out_width(&self) -> usize {
        self.out
    }

    fn packed_len(&self) -> usize {
        self.layout()[3]
    }

    fn tape(&self) -> &Tape {
        &self.tape
    }

    fn saved_rows<T: Float>(saved: &Saved<T>) -> usize {
        saved.rows
    }

    fn forward<T: Float>(&self, x: &[T], wp: &[T]) -> (Vec<T>, Saved<T>) {
        let [a, b, c, end] = self.layout();
        let rows = x.len() / self.inp;
        let z = T::default();
        let mut pre = stale::<T>(rows * self.hidden);
        linear(&mut pre, x, &wp[..a], &wp[a..b], rows, self.inp);
        let mut act = stale::<T>(rows * self.hidden);
        gelu(&pre, &mut act);
        let mut y = vec![z; rows * self.out];
        linear(&mut y, &act, &wp[b..c], &wp[c..end], rows, self.hidden);
        (y, Saved { rows, pre, act })
    }

    fn backward<T: Float>(&self, x: &[T], wp: &[T], g: &[T], sv: &Saved<T>) -> (Vec<T>, Vec<T>) {
        let [a, b, c, end] = self.layout();
        let rows = sv.rows;
        let z = T::default();
        let mut gw = vec![z; end];
        let mut dact = stale::<T>(rows * self.hidden);
        {
            let (gw1, gb1) = gw[b..].split_at_mut(c - b);
            linear_backward(
                g,
                &sv.act,
                &wp[b..c],
                rows,
                self.hidden,
                gw1,
                gb1,
                Some((&mut dact, false)),
            );
        }
        gelu_backward(&sv.pre, &mut dact);
        let mut dx = vec![z; rows * self.inp];
        {
            let (gw0, gb0) = gw[..b].split_at_mut(a);
            linear_backward(
                &dact,
                x,
                &wp[..a],
                rows,
                self.inp,
                gw0,
                gb0,
                Some((&mut dx, false)),
            );
        }
        (dx, gw)
    }
}

impl CustomOp2 for GeluMlp {
    fn name(&self) -> &'static str {
        "gelu-mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        packed_rows_fwd(self, s1, l1, s2, l2)
    }

    fn bwd(
        &self,
        x: &Tensor,
        wp: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        packed_rows_bwd(self, x, wp, grad)
    }
}
