//! Safetensors I/O shared by weights, checkpoints and the CLI's state files.
//!
//! Writing is done here rather than by `safetensors::serialize` because the runtime
//! wants every tensor 64-byte aligned in the file (for in-place use of a mapping):
//! the format packs tensors back to back, so alignment gaps are filled by small `U8`
//! padding tensors named `__pad.N`, which readers skip.

use std::collections::HashMap;
use std::path::Path;

use half::f16;
use safetensors::tensor::{Dtype, SafeTensors};

use crate::WeightsError;

/// Alignment of tensor data within a file written by [`write_tensors`].
pub const FILE_ALIGNMENT: usize = 64;
/// Prefix of the padding tensors inserted for alignment.
pub const PAD_PREFIX: &str = "__pad.";

/// Element storage of a tensor to write.
pub enum TensorData<'a> {
    /// f32 values, written as F32.
    F32(&'a [f32]),
    /// f32 values written as f16 (round to nearest even).
    F16(&'a [f32]),
    /// Written as U32.
    U32(&'a [u32]),
    /// Written as I64.
    I64(&'a [i64]),
    /// Written as U8.
    U8(&'a [u8]),
}

/// One named tensor to write.
pub struct TensorOut<'a> {
    /// The tensor's name in the file.
    pub name: String,
    /// The tensor's shape, row-major; its product must be the data's length.
    pub shape: Vec<usize>,
    /// The values, row-major, and the dtype to store them in.
    pub data: TensorData<'a>,
}

impl TensorData<'_> {
    fn len(&self) -> usize {
        match self {
            TensorData::F32(d) | TensorData::F16(d) => d.len(),
            TensorData::U32(d) => d.len(),
            TensorData::I64(d) => d.len(),
            TensorData::U8(d) => d.len(),
        }
    }
    fn dtype(&self) -> &'static str {
        match self {
            TensorData::F32(_) => "F32",
            TensorData::F16(_) => "F16",
            TensorData::U32(_) => "U32",
            TensorData::I64(_) => "I64",
            TensorData::U8(_) => "U8",
        }
    }
    fn append_bytes(&self, out: &mut Vec<u8>) {
        match self {
            TensorData::F32(d) => d
                .iter()
                .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
            TensorData::F16(d) => d
                .iter()
                .for_each(|v| out.extend_from_slice(&f16::from_f32(*v).to_le_bytes())),
            TensorData::U32(d) => d
                .iter()
                .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
            TensorData::I64(d) => d
                .iter()
                .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
            TensorData::U8(d) => out.extend_from_slice(d),
        }
    }
}

/// Serializes tensors (in the given order, each 64-byte aligned) with metadata.
pub fn serialize_tensors(
    tensors: &[TensorOut<'_>],
    metadata: &HashMap<String, String>,
) -> Result<Vec<u8>, String> {
    let mut data = Vec::new();
    let mut header = serde_json::Map::new();
    let mut pads = 0usize;
    for t in tensors {
        if t.shape.iter().product::<usize>() != t.data.len() {
            return Err(format!(
                "tensor `{}`: shape {:?} does not match {} elements",
                t.name,
                t.shape,
                t.data.len()
            ));
        }
        let gap = (FILE_ALIGNMENT - data.len() % FILE_ALIGNMENT) % FILE_ALIGNMENT;
        if gap > 0 {
            let begin = data.len();
            data.resize(begin + gap, 0);
            header.insert(
                format!("{PAD_PREFIX}{pads}"),
                serde_json::json!({"dtype": "U8", "shape": [gap], "data_offsets": [begin, begin + gap]}),
            );
            pads += 1;
        }
        let begin = data.len();
        t.data.append_bytes(&mut data);
        header.insert(
            t.name.clone(),
            serde_json::json!({"dtype": t.data.dtype(), "shape": t.shape, "data_offsets": [begin, data.len()]}),
        );
    }
    header.insert(
        "__metadata__".into(),
        serde_json::to_value(metadata).unwrap(),
    );
    let mut json = serde_json::to_vec(&serde_json::Value::Object(header)).unwrap();
    // Data starts at 8 + header length: pad the header with spaces to alignment.
    while !(8 + json.len()).is_multiple_of(FILE_ALIGNMENT) {
        json.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + json.len() + data.len());
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&data);
    Ok(out)
}

/// Writes tensors to `path` atomically ([`crate::atomic_file`]: unique temp file,
/// fsync, rename; on failure the old file is untouched and no temp file is left).
pub fn write_tensors(
    path: &Path,
    tensors: &[TensorOut<'_>],
    metadata: &HashMap<String, String>,
) -> Result<(), WeightsError> {
    prepare_tensors(path, tensors, metadata)?
        .commit()
        .map_err(|e| write_err(path, e))
}

/// As [`write_tensors`] up to the final rename: the caller commits (to replace
/// several outputs only once all of them are written).
pub fn prepare_tensors(
    path: &Path,
    tensors: &[TensorOut<'_>],
    metadata: &HashMap<String, String>,
) -> Result<crate::atomic_file::Prepared, WeightsError> {
    let bytes = serialize_tensors(tensors, metadata).map_err(|e| write_err(path, e))?;
    crate::atomic_file::prepare(path, |w| w.write_all(&bytes)).map_err(|e| write_err(path, e))
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> WeightsError {
    WeightsError::Write {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// A memory-mapped safetensors file.
pub struct MappedFile {
    path: String,
    mmap: memmap2::Mmap,
}

impl MappedFile {
    /// Memory-maps the regular file at `path`, read-only; [`WeightsError::Corrupt`] for a
    /// non-regular file, [`WeightsError::Io`] where it cannot be opened or mapped. Nothing is
    /// parsed yet.
    pub fn open(path: &Path) -> Result<Self, WeightsError> {
        let p = path.display().to_string();
        // Only regular files are mapped: a device maps nothing useful and opening a
        // FIFO would block until a writer appears.
        match std::fs::metadata(path) {
            Ok(m) if !m.is_file() => {
                return Err(WeightsError::Corrupt {
                    path: p,
                    reason: "not a regular file".into(),
                })
            }
            _ => {}
        }
        let file = std::fs::File::open(path).map_err(|source| WeightsError::Io {
            path: p.clone(),
            source,
        })?;
        // SAFETY: the file is opened read-only; as with every mmap, a concurrent writer
        // truncating the file could fault. Weights files are written atomically.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|source| WeightsError::Io {
            path: p.clone(),
            source,
        })?;
        Ok(MappedFile { path: p, mmap })
    }

    /// The path, as given to [`MappedFile::open`] (for error messages).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// The file's bytes (the mapping).
    pub fn bytes(&self) -> &[u8] {
        &self.mmap
    }

    /// Parses the header (validates offsets and lengths) and returns the views and
    /// the metadata.
    pub fn parse(&self) -> Result<(SafeTensors<'_>, HashMap<String, String>), WeightsError> {
        parse_bytes(&self.path, &self.mmap)
    }
}

/// Parses safetensors `bytes` (header offsets and lengths validated) into the tensor views and the
/// `__metadata__` map (empty if absent); `path` names them in errors ([`WeightsError::Corrupt`]).
pub fn parse_bytes<'a>(
    path: &str,
    bytes: &'a [u8],
) -> Result<(SafeTensors<'a>, HashMap<String, String>), WeightsError> {
    let corrupt = |reason: String| WeightsError::Corrupt {
        path: path.to_string(),
        reason,
    };
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    Ok((st, metadata))
}

/// Reads a floating tensor (F16 or F32) as f32.
pub fn read_f32(st: &SafeTensors<'_>, name: &str) -> Result<(Vec<usize>, Vec<f32>), WeightsError> {
    let view = st.tensor(name).map_err(|_| WeightsError::MissingTensor {
        name: name.to_string(),
    })?;
    let shape = view.shape().to_vec();
    let bytes = view.data();
    let values: Vec<f32> = match view.dtype() {
        Dtype::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F16 => {
            let halves: Vec<f16> = bytes
                .chunks_exact(2)
                .map(|c| f16::from_le_bytes([c[0], c[1]]))
                .collect();
            let mut out = vec![0f32; halves.len()];
            half::slice::HalfFloatSliceExt::convert_to_f32_slice(&halves[..], &mut out);
            out
        }
        other => {
            return Err(WeightsError::Dtype {
                name: name.to_string(),
                found: format!("{other:?}"),
            })
        }
    };
    Ok((shape, values))
}

/// Shape and values of an index tensor.
pub type IndexTensor = (Vec<usize>, Vec<u32>);

/// Reads an index tensor (U32, I64 or I32) as u32, rejecting negative or huge values.
pub fn read_indices(st: &SafeTensors<'_>, name: &str) -> Result<Option<IndexTensor>, String> {
    let Ok(view) = st.tensor(name) else {
        return Ok(None);
    };
    let shape = view.shape().to_vec();
    let b = view.data();
    let vals: Vec<i64> = match view.dtype() {
        Dtype::U32 => b
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
            .collect(),
        Dtype::I32 => b
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
            .collect(),
        Dtype::I64 => b
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        other => {
            return Err(format!(
                "tensor `{name}` has dtype {other:?}, expected U32 or I64"
            ))
        }
    };
    let mut out = Vec::with_capacity(vals.len());
    for v in vals {
        if !(0..=u32::MAX as i64).contains(&v) {
            return Err(format!(
                "tensor `{name}` holds index {v}, not a valid point index"
            ));
        }
        out.push(v as u32);
    }
    Ok(Some((shape, out)))
}
