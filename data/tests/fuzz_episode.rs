//! Fuzz harness of the episode reader, the episode metadata and the dataset manifest
//! (docs/fuzzing.md): every mutated file must open, or give a typed error, and every
//! accessor of an episode that opened must answer `Ok` or a typed error — never a
//! panic, an abort or a hang.
//!
//! `cargo test --workspace --test fuzz_episode` runs a few hundred cases per target;
//! `HDVPD_FUZZ_SECONDS=300 cargo test --release --workspace --test fuzz_episode --
//! --nocapture --test-threads 1` runs each target for 5 minutes.

#[path = "../../runtime/tests/fuzz_common/mod.rs"]
mod fuzz_common;

use std::path::{Path, PathBuf};

use fuzz_common::{replay_corpus, run, scratch_dir, Outcome};
use hdvpd_data::{Dataset, Episode, EpisodeMeta, SnippetSpec};

const CORPUS: &str = "tests/fuzz_corpus";

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("sample")
}

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Opens an episode and calls every accessor on a few steps and cameras: in range
/// (their errors are the case's result) and out of range (must be errors).
fn exercise(path: &Path) -> Result<(), String> {
    let ep = Episode::open(path).map_err(err)?;
    let (steps, cams) = (ep.steps(), ep.cameras());
    let mut first_err = None;
    let mut note = |r: Result<(), String>, in_range: bool| match r {
        Err(e) if in_range => {
            first_err.get_or_insert(e);
        }
        Ok(()) if !in_range => panic!("an accessor answered Ok out of range"),
        _ => {}
    };
    let ts = [0, 1, steps.saturating_sub(1), steps, usize::MAX];
    let cs = [0, cams.saturating_sub(1), cams];
    for &t in &ts {
        let ok_t = t < steps;
        note(ep.skeleton(t).map(|_| ()).map_err(err), ok_t);
        let _ = ep.skeleton_target(t);
        let _ = ep.joint_positions(t);
        let _ = ep.gripper_opening(t);
        let _ = ep.object_poses(t);
        for &c in &cs {
            let ok = ok_t && c < cams;
            note(ep.rgb(t, c).map(|_| ()).map_err(err), ok);
            note(ep.depth_m(t, c).map(|_| ()).map_err(err), ok);
            note(ep.extrinsic(t, c).map(|_| ()).map_err(err), ok);
            note(ep.camera(t, c).map(|_| ()).map_err(err), ok);
            let _ = ep.object_ids(t, c);
        }
    }
    for &c in &cs {
        note(ep.intrinsics(c).map(|_| ()).map_err(err), c < cams);
    }
    if steps > 0 && cams > 0 {
        note(ep.unproject(0, 0, 2.0).map(|_| ()).map_err(err), true);
    }
    let _ = ep.meta();
    first_err.map_or(Ok(()), Err)
}

#[test]
fn fuzz_episode() {
    let make = || {
        let seed = std::fs::read(sample().join("episodes/push_00001.safetensors")).unwrap();
        (seed, scratch_dir("episode").join("e.safetensors"))
    };
    run("episode", 500, make, |(seed, path), m| {
        let bytes = m.safetensors(seed);
        std::fs::write(&*path, &bytes).unwrap();
        // The input saved is the header only: the data region is the shipped file's.
        let header_len = fuzz_common::split_safetensors(&bytes)
            .map_or(bytes.len().min(64 << 10), |(h, _)| 8 + h.len());
        Outcome {
            result: exercise(path),
            input: bytes[..header_len.min(bytes.len())].to_vec(),
        }
    });
}

/// The episode metadata JSON (`hdvpd.episode` in the safetensors metadata) alone.
#[test]
fn fuzz_episode_meta() {
    let make = || {
        let bytes = std::fs::read(sample().join("episodes/grasp_00000.safetensors")).unwrap();
        let (header, _) = fuzz_common::split_safetensors(&bytes).unwrap();
        let h: serde_json::Value = serde_json::from_slice(header).unwrap();
        let meta = h["__metadata__"]
            .as_object()
            .unwrap()
            .values()
            .find_map(|v| v.as_str().filter(|s| s.starts_with('{')).map(String::from))
            .unwrap();
        meta
    };
    run("episode_meta", 5000, make, |seed, m| {
        let bytes = m.json_text(seed);
        let text = String::from_utf8_lossy(&bytes).into_owned();
        Outcome {
            result: EpisodeMeta::parse(&text).map(|_| ()),
            input: bytes,
        }
    });
}

fn manifest_case(root: &Path, bytes: &[u8]) -> Result<(), String> {
    std::fs::write(root.join("manifest.json"), bytes).unwrap();
    let ds = Dataset::open(root).map_err(err)?;
    let splits: Vec<String> = ds.manifest().splits.keys().cloned().collect();
    let mut first = None;
    for s in &splits {
        if let Err(e) = ds.split(s) {
            first.get_or_insert(err(e));
        }
        if let Err(e) = ds.snippets(s, SnippetSpec::default()) {
            first.get_or_insert(err(e));
        }
    }
    assert!(ds.split("no such split").is_err());
    let n = ds.manifest().episodes.len();
    if n > 0 {
        if let Err(e) = ds.episode(0) {
            first.get_or_insert(err(e));
        }
    }
    assert!(ds.episode(n).is_err());
    first.map_or(Ok(()), Err)
}

fn manifest_root() -> PathBuf {
    let root = scratch_dir("manifest");
    for d in ["episodes", "planning", "preview"] {
        let _ = std::os::unix::fs::symlink(sample().join(d), root.join(d));
    }
    root
}

#[test]
fn fuzz_manifest() {
    let make = || {
        let seed = std::fs::read_to_string(sample().join("manifest.json")).unwrap();
        (seed, manifest_root())
    };
    run("manifest", 600, make, |(seed, root), m| {
        let bytes = m.json_text(seed);
        Outcome {
            result: manifest_case(root, &bytes),
            input: bytes,
        }
    });
}

/// Committed inputs (`tests/fuzz_corpus/`): episode headers (over the shipped file's
/// data), metadata and manifests.
#[test]
fn fuzz_corpus_replays() {
    let dir = Path::new(CORPUS);
    let seed = std::fs::read(sample().join("episodes/push_00001.safetensors")).unwrap();
    let (_, data) = fuzz_common::split_safetensors(&seed).unwrap();
    let path = scratch_dir("corpus").join("e.safetensors");
    let n1 = replay_corpus(dir, "episode-", |b| {
        let mut f = b.to_vec();
        f.extend_from_slice(data);
        std::fs::write(&path, &f).unwrap();
        let _ = exercise(&path);
    });
    let n2 = replay_corpus(dir, "episode_meta-", |b| {
        let _ = EpisodeMeta::parse(&String::from_utf8_lossy(b));
    });
    let root = manifest_root();
    let n3 = replay_corpus(dir, "manifest-", |b| {
        let _ = manifest_case(&root, b);
    });
    eprintln!("corpus: {n1} episode headers, {n2} metadata, {n3} manifests");
}
