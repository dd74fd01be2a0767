//! `hdvpd`: run the HD-VPD runtime from the command line.

mod alloc_counter;
mod bench;
mod cli_vision;
mod control_bench;
mod dynamics_cmd;
mod episode_rollout;

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use hdvpd_runtime::kernels::{KernelSet, MatmulPrecision};

#[global_allocator]
static ALLOCATOR: alloc_counter::CountingAllocator = alloc_counter::CountingAllocator;

#[derive(Parser)]
#[command(name = "hdvpd", version, about = "HD-VPD world model runtime")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// One dynamics step from a safetensors state file (see README "dynamics I/O").
    Dynamics {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
        /// Seed for anchor sampling when the input holds no anchors.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Weight matmul arithmetic: f32 (reference) or bf16 (AMX tiles; Sapphire
        /// Rapids or later).
        #[arg(long, default_value = "f32")]
        precision: MatmulPrecision,
    },
    /// Latency of a stage on synthetic scenes: the dynamics step (variant from the
    /// weights), the encoder (2 cameras, 240×320 and 480×640, 65536 particles), the
    /// renderer (131072 particles, 120×160 and 480×640), or the control step
    /// (`control`: encode 2 × 240×320 + one dynamics step at 65536, timed together).
    Bench {
        #[arg(long)]
        weights: PathBuf,
        /// dynamics, encode, render or control.
        #[arg(long, default_value = "dynamics")]
        stage: String,
        /// Particle counts, comma-separated.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "4096,16384,32768,65536,131072"
        )]
        particles: Vec<usize>,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Timed steps per particle count (after 2 warm-up steps).
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
        /// Weight matmul arithmetic: f32 (reference) or bf16 (AMX tiles; Sapphire
        /// Rapids or later).
        #[arg(long, default_value = "f32")]
        precision: MatmulPrecision,
        /// Fastest kernel set the encoder's convolutions may use: avx512, avx2 or
        /// portable (default: the fastest this CPU has). Lets an AVX-512 machine
        /// measure what an AVX2 + FMA CPU runs.
        #[arg(long)]
        kernel_set: Option<String>,
    },
    #[command(flatten)]
    Vision(cli_vision::VisionCommand),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Dynamics {
            weights,
            input,
            output,
            seed,
            threads,
            precision,
        } => dynamics_cmd::run(&weights, &input, &output, seed, threads, precision),
        Command::Bench { steps, .. } if !(1..=bench::MAX_STEPS).contains(&steps) => {
            Err(format!("--steps {steps}: need 1..={} timed steps", bench::MAX_STEPS).into())
        }
        Command::Bench {
            weights,
            stage,
            particles,
            threads,
            steps,
            json,
            precision,
            kernel_set,
        } => match kernel_set.as_deref().map(|n| (n, KernelSet::from_name(n))) {
            Some((n, None)) => {
                Err(format!("--kernel-set {n}: expected avx512, avx2 or portable").into())
            }
            Some((_, Some(set))) if !set.supported() => Err(format!(
                "--kernel-set {}: CPU lacks {}",
                set.name(),
                set.requirement()
            )
            .into()),
            limit => {
                if let Some((_, Some(set))) = limit {
                    hdvpd_runtime::kernels::limit_kernel_set(set);
                }
                match stage.as_str() {
                    "dynamics" => bench::run(&weights, &particles, threads, steps, json, precision),
                    "control" => control_bench::run(&weights, threads, steps, json, precision),
                    other => cli_vision::bench(other, &weights, threads, steps, json, precision),
                }
            }
        },
        Command::Vision(v) => cli_vision::run(v),
    };
    if let Err(e) = result {
        eprintln!("hdvpd: error: {e}");
        std::process::exit(1);
    }
}
