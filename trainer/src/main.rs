//! `hdvpd-train`: train the HD-VPD model from a run config; errors print as one line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use hdvpd_trainer::train::{RunConfig, Trainer};

#[derive(Parser)]
#[command(
    name = "hdvpd-train",
    about = "Train the HD-VPD world model (SPEC.md §5)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train from a TOML run config, optionally resuming from a checkpoint.
    Train {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        resume: Option<PathBuf>,
        /// No progress bar (the JSONL log is still written).
        #[arg(long)]
        quiet: bool,
    },
}

fn run(cli: Cli) -> hdvpd_trainer::Result<()> {
    match cli.cmd {
        Cmd::Train {
            config,
            resume,
            quiet,
        } => {
            let run = RunConfig::load(&config)?;
            let mut t = match resume {
                Some(ck) => Trainer::resume(run, &ck)?,
                None => Trainer::new(run)?,
            };
            t.run(quiet)
        }
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("hdvpd-train: {e}");
            ExitCode::FAILURE
        }
    }
}
