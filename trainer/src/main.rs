//! `hdvpd-train`: train the HD-VPD model from a run config; errors print as one line.

use std::path::PathBuf;
use std::process::ExitCode;

use std::time::Instant;

use clap::{Parser, Subcommand};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_trainer::checkpoint::Checkpoint;
use hdvpd_trainer::dynamics::{dynamics_step, points_of, StepPlan};
use hdvpd_trainer::eval::evaluate_snippet;
use hdvpd_trainer::model::{encode_step, render_loss, rollout, snippet_loss};
use hdvpd_trainer::train::{RunConfig, Trainer};
use hdvpd_trainer::{Params, TrainError};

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
    /// PSNR/SSIM per timestep vs the static baseline on snippets of the run's data
    /// source (indices from --first), written as JSONL to stdout.
    Eval {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        checkpoint: PathBuf,
        /// First snippet index (use indices not seen in training for held-out scores).
        #[arg(long, default_value_t = 0)]
        first: usize,
        #[arg(long, default_value_t = 4)]
        count: usize,
    },
    /// Times the forward and backward pass of one snippet with the run's settings.
    Bench {
        #[arg(long)]
        config: PathBuf,
        #[arg(long, default_value_t = 3)]
        reps: usize,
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
        Cmd::Eval {
            config,
            checkpoint,
            first,
            count,
        } => {
            let run = RunConfig::load(&config)?;
            let ck = Checkpoint::load(&checkpoint)?;
            let p = Params::from_weights(&ck.weights()?, candle_core::DType::F32)?;
            let source = run.source()?;
            let mut sums: Vec<[f64; 6]> = vec![[0.0; 6]; 2 + run.predicted];
            for i in first..first + count {
                let sn = source.get(i)?;
                sn.check(2 + run.predicted)?;
                let seed = SplitMix64::derived(run.seed, &format!("eval{i}")).next_u64();
                for s in evaluate_snippet(&p, &sn, run.predicted, seed)? {
                    println!("{}", serde_json::json!({"snippet": i, "score": s}));
                    let a = &mut sums[s.timestep];
                    let parts = [
                        s.psnr,
                        s.ssim,
                        s.static_psnr,
                        s.static_ssim,
                        s.changed_psnr,
                        s.static_changed_psnr,
                    ];
                    for (k, v) in parts.into_iter().enumerate() {
                        a[k] += v / count as f64;
                    }
                }
            }
            for (t, a) in sums.iter().enumerate() {
                eprintln!(
                    "t{t} ({}): PSNR {:.2} SSIM {:.4} | static PSNR {:.2} SSIM {:.4} | changed pixels: PSNR {:.2} vs static {:.2}",
                    if t < 2 { "input" } else { "predicted" },
                    a[0],
                    a[1],
                    a[2],
                    a[3],
                    a[4],
                    a[5]
                );
            }
            Ok(())
        }
        Cmd::Bench { config, reps } => {
            let run = RunConfig::load(&config)?;
            let c = run.model.resolve()?;
            let p = Params::init_for_training(&c, run.seed, candle_core::DType::F32)?;
            let sn = run.source()?.get(0)?;
            sn.check(2 + run.predicted)?;
            for r in 0..reps {
                // Stage split of the forward pass (same work as snippet_loss).
                let seed = r as u64;
                let t = Instant::now();
                let s0 = encode_step(&p, &sn, 0, seed)?;
                let s1 = encode_step(&p, &sn, 1, seed)?;
                let t_enc = t.elapsed().as_secs_f64();
                let t = Instant::now();
                let kin: Vec<Vec<[f32; 3]>> = (2..2 + run.predicted)
                    .map(|t| sn.kinematic_points(t))
                    .collect();
                let states = rollout(&p, s0, s1, &kin, seed)?;
                let t_dyn = t.elapsed().as_secs_f64();
                let t = Instant::now();
                let plan = StepPlan::build(
                    &p,
                    &points_of(&states[0].x)?,
                    &points_of(&states[1].x)?,
                    &kin[0],
                    seed,
                )?;
                let t_plan = t.elapsed().as_secs_f64();
                let t = Instant::now();
                dynamics_step(&p, &states[0], &states[1], &kin[0], &plan)?;
                let t_step = t.elapsed().as_secs_f64();
                eprintln!("one dynamics step: graph building {t_plan:.3} s, differentiable forward {t_step:.3} s");
                let t = Instant::now();
                render_loss(
                    &p,
                    &states,
                    &sn.frames[..2 + run.predicted],
                    run.rays,
                    seed,
                    true,
                )?;
                let t_ren = t.elapsed().as_secs_f64();
                eprintln!("forward stages: encode 2 steps {t_enc:.3} s, dynamics {} steps {t_dyn:.3} s, render {} steps {t_ren:.3} s", run.predicted, 2 + run.predicted);
                let t0 = Instant::now();
                let out = snippet_loss(&p, &sn, run.predicted, run.rays, r as u64, true)?;
                let fwd = t0.elapsed().as_secs_f64();
                let t1 = Instant::now();
                let g = out.loss.backward().map_err(TrainError::from)?;
                let bwd = t1.elapsed().as_secs_f64();
                eprintln!(
                    "snippet: N {} K {} rays {} — forward {:.3} s, backward {:.3} s ({} grads), loss {:.5}",
                    c.particles, run.predicted, run.rays, fwd, bwd,
                    p.names().iter().filter(|n| g.get(p.get(n).unwrap()).is_some()).count(),
                    out.loss.to_scalar::<f32>().map_err(TrainError::from)?
                );
            }
            Ok(())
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
