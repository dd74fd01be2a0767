//! hdvpd-format: the file formats every hdvpd crate shares, without the runtime's
//! kernels — safetensors I/O with 64-byte aligned tensors and memory-mapped reading
//! (`tensor_file`), atomic file replacement (`atomic_file`), bounded text reads, and
//! the typed errors of weights and config files. The runtime re-exports all of it;
//! the episode reader (`hdvpd-data`) needs only this crate.

#![deny(missing_docs)]

pub mod atomic_file;
pub mod error;
pub mod tensor_file;

pub use error::{ConfigError, WeightsError};

/// Most bytes read from a JSON or TOML file (configs, run files, manifests,
/// cameras.json, plans); larger files — or `/dev/zero` — are refused while reading.
pub const MAX_TEXT_FILE_BYTES: u64 = 64 << 20;

/// Reads a text file of at most `max` bytes; a longer file (or an endless one such
/// as `/dev/zero`) is an error after reading `max + 1` bytes, never an unbounded
/// allocation.
pub fn read_text(path: &std::path::Path, max: u64) -> std::io::Result<String> {
    use std::io::Read;
    let f = std::fs::File::open(path)?;
    let mut buf = Vec::new();
    f.take(max + 1).read_to_end(&mut buf)?;
    if buf.len() as u64 > max {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("larger than the limit of {max} bytes for this kind of file"),
        ));
    }
    String::from_utf8(buf)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()))
}
