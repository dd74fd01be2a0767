//! The one way every output of this project is written (weights, checkpoints, state
//! files, PNG, PLY, JSON, JSONL): all or nothing.
//!
//! Contract (docs/model.md, "Limits and outputs"):
//! - The bytes go to a new temp file in the output's own directory, named
//!   `.NAME.PID.COUNTER.RANDOM.tmp` and created with `create_new` (never an existing
//!   file: a user's `NAME.tmp` or a second writer's temp is never touched); then
//!   `fsync`, `rename` over the output, `fsync` of the directory.
//! - On any error (including one returned by the caller's writer) the temp file is
//!   removed and the old output is untouched.
//! - An output path that exists and is not a regular file — a symlink, a device node
//!   such as `/dev/null`, a FIFO, a directory — is refused with an error before
//!   anything is written: renaming over it would silently replace the link or node
//!   with a regular file. (Resolve a symlink yourself to write to its target.)
//! - A replaced file keeps its permission bits.
//!
//! Several outputs that belong together (a state file and its PLY) are prepared
//! first and committed together: [`AtomicFile::finish`] writes and syncs the temp
//! file, [`Prepared::commit`] renames it; a [`Prepared`] dropped uncommitted removes
//! its temp file.

use std::fs::{File, OpenOptions};
use std::hash::{BuildHasher, Hasher};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// Fails unless `path` is absent or a regular file (symlinks are not followed).
pub fn check_target(path: &Path) -> io::Result<()> {
    if path.file_name().is_none() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "the output path names no file",
        ));
    }
    match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e),
        Ok(m) if m.file_type().is_file() => Ok(()),
        Ok(m) => {
            let kind = if m.file_type().is_symlink() {
                "a symbolic link"
            } else if m.is_dir() {
                "a directory"
            } else {
                "not a regular file (device, FIFO or socket)"
            };
            Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("the output exists and is {kind}; refusing to replace it"),
            ))
        }
    }
}

fn temp_name(target: &Path) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let count = COUNTER.fetch_add(1, Ordering::Relaxed);
    // RandomState is seeded from the OS per process; mix in time and the counter.
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(count);
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    let tmp = format!(
        ".{name}.{}.{count}.{:016x}.tmp",
        std::process::id(),
        h.finish()
    );
    target.with_file_name(tmp)
}

/// A temp file being written for `target`; implements [`Write`].
pub struct AtomicFile {
    target: PathBuf,
    tmp: PathBuf,
    file: Option<BufWriter<File>>,
}

impl AtomicFile {
    /// Checks the target and creates a fresh temp file beside it.
    pub fn create(target: &Path) -> io::Result<Self> {
        check_target(target)?;
        let mut last = None;
        for _ in 0..16 {
            let tmp = temp_name(target);
            match OpenOptions::new().write(true).create_new(true).open(&tmp) {
                Ok(f) => {
                    return Ok(AtomicFile {
                        target: target.to_path_buf(),
                        tmp,
                        file: Some(BufWriter::new(f)),
                    })
                }
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => last = Some(e),
                Err(e) => return Err(e),
            }
        }
        Err(last.unwrap_or_else(|| io::Error::other("no free temp file name")))
    }

    /// The temp file's path (for tests).
    pub fn temp_path(&self) -> &Path {
        &self.tmp
    }

    /// Flushes and syncs the temp file; the output is not replaced yet.
    pub fn finish(mut self) -> io::Result<Prepared> {
        let result = (|| {
            let mut w = self.file.take().expect("file present until finish");
            w.flush()?;
            let f = w.into_inner().map_err(|e| e.into_error())?;
            if let Ok(m) = std::fs::metadata(&self.target) {
                if m.is_file() {
                    f.set_permissions(m.permissions())?;
                }
            }
            f.sync_all()
        })();
        let tmp = std::mem::take(&mut self.tmp);
        let target = std::mem::take(&mut self.target);
        match result {
            Ok(()) => Ok(Prepared {
                target,
                tmp,
                done: false,
            }),
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                Err(e)
            }
        }
    }

    /// `finish` then `commit`.
    pub fn commit(self) -> io::Result<()> {
        self.finish()?.commit()
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.file.as_mut().expect("open").write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.file.as_mut().expect("open").flush()
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// A fully written, synced temp file waiting to replace its output.
pub struct Prepared {
    target: PathBuf,
    tmp: PathBuf,
    done: bool,
}

impl Prepared {
    /// Renames the temp file over the output and syncs the directory.
    pub fn commit(mut self) -> io::Result<()> {
        self.done = true;
        let result =
            check_target(&self.target).and_then(|()| std::fs::rename(&self.tmp, &self.target));
        if let Err(e) = result {
            let _ = std::fs::remove_file(&self.tmp);
            return Err(e);
        }
        sync_dir(&self.target);
        Ok(())
    }
}

impl Drop for Prepared {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Best effort: some filesystems refuse to fsync a directory; the rename is done.
fn sync_dir(target: &Path) {
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Writes `target` atomically with `write`; on any error the old file is untouched.
pub fn write_atomic(
    target: &Path,
    write: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    prepare(target, write)?.commit()
}

/// As [`write_atomic`], without the final rename: commit the result yourself.
pub fn prepare(
    target: &Path,
    write: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<Prepared> {
    let mut f = AtomicFile::create(target)?;
    write(&mut f)?;
    f.finish()
}

/// Writes `bytes` to `target` atomically.
pub fn write_bytes(target: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic(target, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("hdvpd-atomic-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn entries(d: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn replaces_the_output_and_leaves_nothing_else() {
        let d = dir("ok");
        let p = d.join("out.bin");
        write_bytes(&p, b"old").unwrap();
        write_bytes(&p, b"new contents").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new contents");
        assert_eq!(entries(&d), ["out.bin"]);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn a_failing_writer_keeps_the_old_file_and_removes_the_temp() {
        let d = dir("fail");
        let p = d.join("out.png");
        std::fs::write(&p, b"precious").unwrap();
        let e = write_atomic(&p, |w| {
            w.write_all(&[7u8; 100_000])?;
            Err(io::Error::other("injected failure"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("injected"), "{e}");
        assert_eq!(std::fs::read(&p).unwrap(), b"precious");
        assert_eq!(entries(&d), ["out.png"]);
        // A panic in the writer also removes the temp (Drop).
        let r = std::panic::catch_unwind(|| {
            let _ = write_atomic(&p, |w| {
                w.write_all(b"x")?;
                panic!("writer panicked")
            });
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"precious");
        assert_eq!(entries(&d), ["out.png"]);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn user_tmp_files_and_tmp_named_outputs_are_safe() {
        let d = dir("tmpnames");
        // The user's own NAME.tmp is never touched.
        std::fs::write(d.join("w.tmp"), b"mine").unwrap();
        write_bytes(&d.join("w.safetensors"), b"weights").unwrap();
        assert_eq!(std::fs::read(d.join("w.tmp")).unwrap(), b"mine");
        // An output named X.tmp is replaced, not truncated by its own temp; a failing
        // write leaves it as it was.
        let x = d.join("x.tmp");
        std::fs::write(&x, b"old x").unwrap();
        assert!(write_atomic(&x, |_| Err(io::Error::other("fail"))).is_err());
        assert_eq!(std::fs::read(&x).unwrap(), b"old x");
        write_bytes(&x, b"new x").unwrap();
        assert_eq!(std::fs::read(&x).unwrap(), b"new x");
        assert_eq!(entries(&d), ["w.safetensors", "w.tmp", "x.tmp"]);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn non_regular_targets_are_refused() {
        let d = dir("special");
        let e = write_bytes(Path::new("/dev/null"), b"x").unwrap_err();
        assert!(e.to_string().contains("not a regular file"), "{e}");
        let e = write_bytes(&d, b"x").unwrap_err();
        assert!(e.to_string().contains("directory"), "{e}");
        #[cfg(unix)]
        {
            let real = d.join("real");
            std::fs::write(&real, b"target").unwrap();
            let link = d.join("link");
            std::os::unix::fs::symlink(&real, &link).unwrap();
            let e = write_bytes(&link, b"x").unwrap_err();
            assert!(e.to_string().contains("symbolic link"), "{e}");
            assert!(std::fs::symlink_metadata(&link)
                .unwrap()
                .file_type()
                .is_symlink());
            assert_eq!(std::fs::read(&real).unwrap(), b"target");
        }
        // A missing directory is an error, nothing is created.
        assert!(write_bytes(&d.join("no/such/dir/f"), b"x").is_err());
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn prepared_outputs_commit_together_or_not_at_all() {
        let d = dir("pair");
        let (a, b) = (d.join("a"), d.join("b"));
        std::fs::write(&a, b"old a").unwrap();
        let pa = prepare(&a, |w| w.write_all(b"new a")).unwrap();
        let pb = prepare(&b, |_| Err(io::Error::other("second output failed")));
        assert!(pb.is_err());
        drop(pa);
        assert_eq!(std::fs::read(&a).unwrap(), b"old a");
        assert_eq!(entries(&d), ["a"]);
        let pa = prepare(&a, |w| w.write_all(b"new a")).unwrap();
        let pb = prepare(&b, |w| w.write_all(b"new b")).unwrap();
        pa.commit().unwrap();
        pb.commit().unwrap();
        assert_eq!(std::fs::read(&b).unwrap(), b"new b");
        assert_eq!(entries(&d), ["a", "b"]);
        std::fs::remove_dir_all(&d).ok();
    }

    #[cfg(unix)]
    #[test]
    fn permissions_of_a_replaced_file_are_kept() {
        use std::os::unix::fs::PermissionsExt;
        let d = dir("perm");
        let p = d.join("f");
        std::fs::write(&p, b"x").unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        write_bytes(&p, b"y").unwrap();
        let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        std::fs::remove_dir_all(&d).ok();
    }
}
