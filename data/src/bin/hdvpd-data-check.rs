//! `hdvpd-data-check DATASET_DIR`: opens and validates every episode and planning
//! candidate of a dataset folder; prints a summary, or one line naming the problem.

use std::path::Path;
use std::process::ExitCode;

use hdvpd_data::{DataError, Dataset, SnippetSpec};

fn run(dir: &Path) -> Result<String, DataError> {
    let ds = Dataset::open(dir)?;
    let m = ds.manifest();
    let mut frames = 0usize;
    let mut dims = None;
    for i in 0..m.episodes.len() {
        let ep = ds.episode(i)?;
        frames += ep.steps() * ep.cameras();
        dims.get_or_insert((ep.cameras(), ep.height(), ep.width()));
    }
    let mut candidates = 0usize;
    for ps in &m.planning_sets {
        for f in &ps.candidates {
            ds.open_file(f)?;
            candidates += 1;
        }
    }
    let mut splits: Vec<String> = Vec::new();
    let mut names: Vec<&String> = m.splits.keys().collect();
    names.sort();
    for name in names {
        let n = ds.snippets(name, SnippetSpec::default())?.len();
        splits.push(format!(
            "{name}: {} episodes, {n} 8-step snippets",
            m.splits[name].len()
        ));
    }
    let (c, h, w) = dims.unwrap_or((0, 0, 0));
    Ok(format!(
        "{}: {} episodes ({frames} camera frames, {c} cameras, {h}x{w}), {} planning sets ({candidates} candidates); {}",
        dir.display(),
        m.episodes.len(),
        m.planning_sets.len(),
        splits.join("; ")
    ))
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() != 1 || args[0].starts_with('-') {
        eprintln!("usage: hdvpd-data-check DATASET_DIR");
        return ExitCode::from(2);
    }
    match run(Path::new(&args[0])) {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("hdvpd-data-check: {e}");
            ExitCode::FAILURE
        }
    }
}
