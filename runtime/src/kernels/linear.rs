//! A linear layer on row tiles: `out = act(x·W + b)` or `out += x·W + b`, with the
//! matmul done by faer in f32 or, where chosen and available, by AMX tiles in bf16
//! (sequential; the caller parallelizes over tiles), and the bias and activation
//! fused into one pass over the tile while it is in cache.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use super::activation::{bias_activation, Activation};
use super::amx::{self, PackedBf16};
use crate::error::Error;

/// Arithmetic of the weight matmuls.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MatmulPrecision {
    /// f32 operands and accumulation (faer): the reference path, on every CPU.
    #[default]
    F32,
    /// bf16 operands (rounded to nearest even), f32 accumulation, on AMX tiles
    /// (x86 Sapphire Rapids and later); [`MatmulPrecision::available`] tells.
    Bf16,
}

impl MatmulPrecision {
    /// Whether this precision runs on this machine (`Bf16`: AMX detected).
    pub fn available(self) -> bool {
        match self {
            MatmulPrecision::F32 => true,
            MatmulPrecision::Bf16 => amx::available(),
        }
    }

    /// `Ok` where this precision runs here, else the error to show the user.
    pub fn require(self) -> Result<(), Error> {
        if self.available() {
            return Ok(());
        }
        Err(Error::Unsupported(format!(
            "{} matmuls need Intel AMX-BF16 (Sapphire Rapids or later, Linux), which \
             this machine does not offer; use f32",
            self.name()
        )))
    }

    /// The precision's name: `f32` or `bf16`.
    pub fn name(self) -> &'static str {
        match self {
            MatmulPrecision::F32 => "f32",
            MatmulPrecision::Bf16 => "bf16",
        }
    }
}

/// The error for a model with a layer wider than the AMX kernel takes.
pub(crate) fn too_wide() -> Error {
    Error::Unsupported(format!(
        "a layer of this model has more than {} inputs, above the AMX kernel's limit; \
         use f32 matmuls",
        amx::MAX_K
    ))
}

impl std::str::FromStr for MatmulPrecision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(MatmulPrecision::F32),
            "bf16" => Ok(MatmulPrecision::Bf16),
            _ => Err(format!("unknown matmul precision `{s}` (f32 or bf16)")),
        }
    }
}

/// Weights prepacked at load: `w` is `[input, output]` row-major (the file stores
/// PyTorch's `[output, input]`).
#[derive(Clone, Debug)]
pub struct Linear {
    /// Input width (rows of `w`).
    pub input: usize,
    /// Output width (columns of `w`).
    pub output: usize,
    /// The weight, `[input, output]` row-major, f32.
    pub w: Vec<f32>,
    /// The bias, `[output]`.
    pub b: Vec<f32>,
    /// The bf16 AMX copy of `w`, present while the layer runs in bf16.
    packed: Option<PackedBf16>,
}

impl Linear {
    /// From file layout `weight [output, input]`, `bias [output]`.
    pub fn from_weights(weight: &[f32], bias: &[f32], output: usize, input: usize) -> Self {
        assert_eq!(weight.len(), output * input);
        assert_eq!(bias.len(), output);
        let mut w = vec![0f32; input * output];
        for o in 0..output {
            for i in 0..input {
                w[i * output + o] = weight[o * input + i];
            }
        }
        Linear::new(input, output, w, bias.to_vec())
    }

    /// From `w` `[input, output]` row-major and `b` `[output]`.
    pub fn new(input: usize, output: usize, w: Vec<f32>, b: Vec<f32>) -> Self {
        assert_eq!(w.len(), input * output);
        assert_eq!(b.len(), output);
        Linear {
            input,
            output,
            w,
            b,
            packed: None,
        }
    }

    /// Chooses the matmul arithmetic (packs the bf16 copy once; set-up time only).
    /// `Bf16` on a CPU without AMX, or with K above the AMX kernel's limit, is
    /// refused: `false`, and the layer stays f32.
    pub fn set_precision(&mut self, precision: MatmulPrecision) -> bool {
        match precision {
            MatmulPrecision::F32 => self.packed = None,
            MatmulPrecision::Bf16 => {
                if !amx::available() || !amx::fits(self.input) {
                    return false;
                }
                if self.packed.is_none() {
                    self.packed = Some(PackedBf16::pack(&self.w, self.input, self.output));
                }
            }
        }
        true
    }

    /// The matmul arithmetic this layer runs (`Bf16` once [`Linear::set_precision`] accepted it).
    pub fn precision(&self) -> MatmulPrecision {
        if self.packed.is_some() {
            MatmulPrecision::Bf16
        } else {
            MatmulPrecision::F32
        }
    }

    /// `out {=, +=} x·W` (no bias) in the layer's precision.
    pub fn matmul(&self, x: &[f32], out: &mut [f32], accum: Accum) {
        match &self.packed {
            Some(p) => {
                let rows = x.len() / self.input;
                amx::matmul(x, p, &mut out[..rows * self.output], accum == Accum::Add)
            }
            None => gemm(x, self.input, self.weight(), out, accum),
        }
    }

    /// Sub-block of rows `rows` of the `[input, output]` matrix (for split inputs).
    pub fn rows(&self, rows: std::ops::Range<usize>) -> MatRef<'_, f32> {
        MatRef::from_row_major_slice(
            &self.w[rows.start * self.output..rows.end * self.output],
            rows.len(),
            self.output,
        )
    }

    /// The whole `[input, output]` weight as a matrix view (no copy).
    pub fn weight(&self) -> MatRef<'_, f32> {
        self.rows(0..self.input)
    }

    /// `out[r, :] = act(x[r, :]·W + b)`; `x` is `[rows, input]`, `out` `[rows, output]`.
    pub fn forward(&self, x: &[f32], out: &mut [f32], act: Activation) {
        let rows = x.len() / self.input;
        debug_assert_eq!(out.len(), rows * self.output);
        self.matmul(x, out, Accum::Replace);
        self.bias_activation(out, act);
    }

    /// `out[r, :] = act(out[r, :] + b)`. Beside bf16 matmuls the GELU runs in fp16
    /// where the CPU has AVX512-FP16 (its output feeds the next bf16 matmul; bound in
    /// docs/model.md); on the f32 path always in f32.
    pub fn bias_activation(&self, out: &mut [f32], act: Activation) {
        if act == Activation::Gelu && self.packed.is_some() && super::half::bias_gelu(out, &self.b)
        {
            return;
        }
        bias_activation(out, &self.b, act);
    }

    /// `hidden16 = bf16(GELU(hidden + b))` row by row, for a following layer that
    /// takes bf16 input ([`Linear::matmul_bf16_input`]): beside bf16 matmuls, with
    /// the GELU in fp16 where the CPU has AVX512-FP16 (the bits the f32 round trip
    /// would give). False (nothing done) where that path does not run here.
    pub fn bias_gelu_to_bf16(&self, hidden: &[f32], hidden16: &mut [u16]) -> bool {
        self.packed.is_some() && super::half::bias_gelu_to_bf16(hidden, &self.b, hidden16)
    }

    /// Whether this layer takes bf16 rows of exactly `input` values (its input width
    /// is a multiple of 32 and it runs in bf16).
    pub fn takes_bf16_rows(&self) -> bool {
        self.packed
            .as_ref()
            .is_some_and(|p| p.padded_k() == self.input)
    }

    /// `out = start + a·W + b` for bf16 rows `a` (see [`Linear::takes_bf16_rows`]).
    pub fn forward_bf16_input(&self, a: &[u16], start: amx::Start<'_>, out: &mut [f32]) {
        let rows = a.len() / self.input;
        self.matmul_bf16_input(a, start, out);
        bias_activation(&mut out[..rows * self.output], &self.b, Activation::None);
    }

    /// `out = start + a·W` (no bias) for bf16 rows `a`.
    pub fn matmul_bf16_input(&self, a: &[u16], start: amx::Start<'_>, out: &mut [f32]) {
        let p = self.packed.as_ref().expect("a bf16 layer");
        let rows = a.len() / self.input;
        amx::matmul_bf16_input(a, p, &mut out[..rows * self.output], start);
    }

    /// Residual form into a separate output: `out[r, :] = base[r, :] + x[r, :]·W + b`
    /// (on AMX the accumulators start from `base`: no copy first).
    pub fn forward_onto(&self, x: &[f32], base: &[f32], out: &mut [f32]) {
        let rows = x.len() / self.input;
        let out = &mut out[..rows * self.output];
        match &self.packed {
            Some(p) => amx::matmul_onto(x, p, &base[..rows * self.output], out),
            None => {
                out.copy_from_slice(&base[..rows * self.output]);
                gemm(x, self.input, self.weight(), out, Accum::Add);
            }
        }
        bias_activation(out, &self.b, Activation::None);
    }

    /// Residual form: `out[r, :] += x[r, :]·W + b`.
    pub fn forward_add(&self, x: &[f32], out: &mut [f32]) {
        self.matmul(x, out, Accum::Add);
        bias_activation(out, &self.b, Activation::None);
    }
}

/// `out (rows × n) {=, +=} x (rows × k, row-major) · w (k × n)`.
pub fn gemm(x: &[f32], k: usize, w: MatRef<'_, f32>, out: &mut [f32], accum: Accum) {
    let n = w.ncols();
    let rows = x.len() / k;
    if rows == 0 {
        return;
    }
    let lhs = MatRef::from_row_major_slice(&x[..rows * k], rows, k);
    let dst = MatMut::from_row_major_slice_mut(&mut out[..rows * n], rows, n);
    matmul(dst, accum, lhs, w, 1.0, Par::Seq);
}
