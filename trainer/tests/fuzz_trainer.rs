//! Fuzz harness of the trainer's readers (docs/fuzzing.md): mutated run files and
//! mutated checkpoints must load, or give a typed error — never a panic, an abort, a
//! hang or a NaN that reaches the weights.
//!
//! `cargo test -p hdvpd-trainer --test fuzz_trainer` runs a few hundred cases per
//! target; `HDVPD_FUZZ_SECONDS=1800 cargo test --release -p hdvpd-trainer --test
//! fuzz_trainer -- --nocapture --test-threads 1` is a campaign (30 min per target).

mod common;
#[path = "../../runtime/tests/fuzz_common/mod.rs"]
mod fuzz_common;

use std::path::{Path, PathBuf};

use fuzz_common::{replay_corpus, run, scratch_dir, Mutator, Outcome};
use hdvpd_runtime::Variant;
use hdvpd_trainer::checkpoint::Checkpoint;
use hdvpd_trainer::train::{training_bytes, DataChoice, RunConfig, Trainer};

const CORPUS: &str = "tests/fuzz_corpus";

fn runs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("runs")
}

/// A small synthetic run writing into `out` (what the seeds of both targets start from).
fn seed_run(out: &Path) -> String {
    format!(
        r#"name = "fuzz"
out_dir = "{}"
seed = 3
steps = 1
batch = 1
predicted = 1
rays = 8
weight_decay = 1e-3
grad_clip = 0.01
checkpoint_every = 1
threads = 1

[schedule]
rates = [1e-3, 3e-4, 1e-4]
breakpoints = [10, 20]
reference_steps = 30

[model]
preset = "small"
variant = "interlacer"
particles = 64
max_samples = 8

[data]
kind = "synthetic"
count = 2
width = 16
height = 16
push = 0.01
"#,
        out.display()
    )
}

/// TOML mutated structurally (through its JSON image: numbers, arrays, keys, types)
/// or byte by byte.
fn mutate_toml(m: &mut Mutator, text: &str) -> Vec<u8> {
    if m.chance(3) {
        return m.bytes(text.as_bytes());
    }
    let Ok(value) = text.parse::<toml::Table>() else {
        return m.bytes(text.as_bytes());
    };
    let Ok(mut json) = serde_json::to_value(&value) else {
        return m.bytes(text.as_bytes());
    };
    for _ in 0..1 + m.below(3) {
        m.json_value(&mut json, 0);
    }
    match serde_json::from_value::<toml::Value>(json).map(|v| toml::to_string(&v)) {
        Ok(Ok(s)) => s.into_bytes(),
        // TOML has no null: values the mutation nulled go byte-level instead.
        _ => m.bytes(text.as_bytes()),
    }
}

/// Parses, validates and resolves a run file; for small synthetic runs that pass,
/// builds the trainer and (1 in 8) runs one optimizer step, whose loss must be finite
/// or an error. The out_dir is replaced by a scratch folder (a case never writes
/// elsewhere).
fn run_file_case(bytes: &[u8], scratch: &Path, step: bool) -> Result<(), String> {
    let text = std::str::from_utf8(bytes).map_err(|e| e.to_string())?;
    let mut run = RunConfig::from_toml(text).map_err(|e| e.to_string())?;
    run.out_dir = scratch.to_path_buf();
    run.validate().map_err(|e| e.to_string())?;
    let config = run.model.resolve().map_err(|e| e.to_string())?;
    let DataChoice::Synthetic { width, height, .. } = run.data else {
        // Episode sources need a dataset; opening a missing one is the error.
        return run.source().map(|_| ()).map_err(|e| e.to_string());
    };
    // Only cheap runs are built (the memory check itself is tested in robust.rs).
    if training_bytes(&config, &run, 2, height, width) > 64e6 || run.batch > 2 {
        return Ok(());
    }
    let mut trainer = Trainer::new(run).map_err(|e| e.to_string())?;
    if step {
        let log = trainer.train_step().map_err(|e| e.to_string())?;
        assert!(
            log.loss.is_finite(),
            "a step returned Ok with loss {}",
            log.loss
        );
        for (n, (_, v)) in trainer.params.to_named_f32().map_err(|e| e.to_string())? {
            assert!(v.iter().all(|x| x.is_finite()), "non-finite weight in {n}");
        }
    }
    Ok(())
}

#[test]
fn fuzz_run_file() {
    let make = || {
        let scratch = scratch_dir("run_file");
        let mut seeds = vec![seed_run(&scratch)];
        // The shipped run files, reading the repo's sample dataset.
        let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/sample");
        for f in [
            "mujoco-small.toml",
            "mujoco-16k.toml",
            "synthetic-small.toml",
        ] {
            let text = std::fs::read_to_string(runs().join(f)).unwrap();
            let text: String = text
                .lines()
                .map(|l| match l.starts_with("dir = ") {
                    true => format!("dir = {:?}\n", sample.display().to_string()),
                    false => format!("{l}\n"),
                })
                .collect();
            seeds.push(text);
        }
        (seeds, scratch)
    };
    run("run_file", 300, make, |(seeds, scratch), m| {
        let seed = seeds[m.below(seeds.len())].clone();
        let bytes = mutate_toml(m, &seed);
        let step = m.chance(8);
        Outcome {
            result: run_file_case(&bytes, scratch, step),
            input: bytes,
        }
    });
}

/// Loads a checkpoint as `--resume` and the exporter do: metadata, tensors, the
/// finiteness check, the weights against the schema, parameters and moments.
fn checkpoint_case(path: &Path) -> Result<(), String> {
    let ck = Checkpoint::load(path).map_err(|e| e.to_string())?;
    ck.check_finite()?;
    ck.weights().map_err(|e| e.to_string())?;
    let (params, opt) = ck.restore(1e-3).map_err(|e| e.to_string())?;
    assert_eq!(params.names().len(), opt.m.len());
    Ok(())
}

/// A real checkpoint of a tiny model after one step (the seed of the target).
fn seed_checkpoint(dir: &Path) -> Vec<u8> {
    let text = seed_run(dir);
    let mut run = RunConfig::from_toml(&text).unwrap();
    let cfg = dir.join("model.json");
    std::fs::write(&cfg, common::tiny(Variant::Interlacer).to_json()).unwrap();
    run.model.config_json = Some(cfg);
    let mut t = Trainer::new(run).unwrap();
    t.train_step().unwrap();
    let path = dir.join("seed.safetensors");
    t.save(&path).unwrap();
    std::fs::read(path).unwrap()
}

#[test]
fn fuzz_checkpoint() {
    let make = || {
        let dir = scratch_dir("checkpoint");
        let seed = seed_checkpoint(&dir);
        (seed, dir.join("case.safetensors"))
    };
    run("checkpoint", 300, make, |(seed, path), m| {
        let bytes = m.safetensors(seed);
        std::fs::write(&*path, &bytes).unwrap();
        Outcome {
            result: checkpoint_case(path),
            input: bytes,
        }
    });
}

/// Committed inputs (`tests/fuzz_corpus/`): run files and checkpoint headers (over the
/// seed checkpoint's data).
#[test]
fn fuzz_corpus_replays() {
    let dir = Path::new(CORPUS);
    let scratch = scratch_dir("corpus");
    let n1 = replay_corpus(dir, "run_file-", |b| {
        let _ = run_file_case(b, &scratch, true);
    });
    let seed = seed_checkpoint(&scratch);
    let (_, data) = fuzz_common::split_safetensors(&seed).unwrap();
    let path = scratch.join("c.safetensors");
    let n2 = replay_corpus(dir, "checkpoint-", |b| {
        let mut f = b.to_vec();
        f.extend_from_slice(data);
        std::fs::write(&path, &f).unwrap();
        let _ = checkpoint_case(&path);
    });
    eprintln!("corpus: {n1} run files, {n2} checkpoint headers");
}
