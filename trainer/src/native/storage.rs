//! Tensor data in and out of the fused candle ops, which compute in f64 whatever the
//! tensors' dtype (f32 to train, f64 for the gradient checks).

use candle_core::{CpuStorage, DType, Layout, Result, Tensor};

/// The values of a contiguous f32 or f64 storage as f64, and its dtype.
pub(crate) fn values(s: &CpuStorage, l: &Layout) -> Result<(Vec<f64>, DType)> {
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("fused op: contiguous tensors only")
    };
    Ok(match s {
        CpuStorage::F32(v) => (v[a..b].iter().map(|&x| x as f64).collect(), DType::F32),
        CpuStorage::F64(v) => (v[a..b].to_vec(), DType::F64),
        _ => candle_core::bail!("fused op: f32 or f64 tensors only"),
    })
}

/// f64 results as a storage of `dtype`.
pub(crate) fn storage(v: Vec<f64>, dtype: DType) -> CpuStorage {
    match dtype {
        DType::F64 => CpuStorage::F64(v),
        _ => CpuStorage::F32(v.into_iter().map(|x| x as f32).collect()),
    }
}

/// A tensor's values as f64 (backward passes).
pub(crate) fn f64s(t: &Tensor) -> Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1()
}

/// f64 values as a tensor of `t`'s shape, dtype and device (a gradient of `t`).
pub(crate) fn like(v: Vec<f64>, t: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, t.shape(), t.device())?.to_dtype(t.dtype())
}
