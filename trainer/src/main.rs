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
use hdvpd_trainer::train::{Engine, RunConfig, Trainer};
use hdvpd_trainer::{Params, TrainError};

/// Counts allocations, so that `bench` reports allocations per step.
#[global_allocator]
static ALLOCATOR: hdvpd_runtime::measure::CountingAllocator =
    hdvpd_runtime::measure::CountingAllocator;

#[derive(Parser)]
#[command(
    name = "hdvpd-train",
    about = "Train the HD-VPD world model (docs/model.md §7)"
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
        /// Overrides the run file's engine.
        #[arg(long, value_enum)]
        engine: Option<Engine>,
        /// Stops after this step (writing its checkpoint) without changing the run's
        /// learning-rate schedule, which stays that of `steps`: for a branch that
        /// continues a run part of the way (an A/B arm, an anneal's starting point).
        #[arg(long)]
        until: Option<u64>,
    },
    /// PSNR/SSIM per timestep vs the static baseline on snippets of the run's data
    /// source (indices from --first), on workspace, moving-object and full-frame pixels
    /// (docs/model.md "Metrics"), written as JSONL to stdout; means on stderr.
    Eval {
        #[arg(long)]
        config: PathBuf,
        /// A trainer checkpoint …
        #[arg(long, required_unless_present = "weights", conflicts_with = "weights")]
        checkpoint: Option<PathBuf>,
        /// … or runtime weights (e.g. the shipped weights/mujoco-small-interlacer.safetensors).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// First snippet index (use indices not seen in training for held-out scores).
        #[arg(long, default_value_t = 0)]
        first: usize,
        #[arg(long, default_value_t = 4)]
        count: usize,
        /// Index step between evaluated snippets (windows are listed episode by
        /// episode, so a step coprime with the windows per episode spreads them).
        #[arg(long, default_value_t = 1)]
        every: usize,
        /// Only snippets in which an object moves between the last input and the last
        /// predicted step (needs the episodes' object poses); others are skipped and
        /// do not count towards --count.
        #[arg(long)]
        moving_only: bool,
        /// Also write one PNG per snippet here: per camera, rows ground truth / model /
        /// static baseline, one column per timestep.
        #[arg(long)]
        png: Option<PathBuf>,
    },
    /// The run's training loss (forward only) of each checkpoint on the same snippets
    /// of a split (default the generator's `val` episodes, never trained on): for
    /// choosing a run's checkpoint by a held-out curve. One JSON line per checkpoint.
    Validate {
        #[arg(long)]
        config: PathBuf,
        /// Checkpoints to score (repeat, or pass a shell glob).
        #[arg(long, required = true, num_args = 1..)]
        checkpoint: Vec<PathBuf>,
        /// Snippets, spread evenly over the split.
        #[arg(long, default_value_t = 32)]
        count: usize,
        /// The episodes' split to read (episode sources only).
        #[arg(long, default_value = "val")]
        split: String,
        /// Also write every snippet's own scores here (JSONL: one line per checkpoint
        /// and snippet, with the snippet's source index, loss, per-step MSE and object
        /// motion), written once all checkpoints are scored.
        #[arg(long)]
        windows: Option<PathBuf>,
    },
    /// The mean of several checkpoints' parameters (one run's late checkpoints: a
    /// stochastic-weight average, steadier than any one of them), written as a
    /// checkpoint with the last one's optimizer state, step and run config (so it
    /// validates, exports and resumes like the last). An existing output is replaced
    /// only once the new file is complete.
    Average {
        #[arg(long, required = true, num_args = 2..)]
        checkpoint: Vec<PathBuf>,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Training curve of a run's JSONL log as a PNG (MSE per step, log scale):
    /// reconstructions blue, predicted steps red, 20-step moving averages.
    Plot {
        /// One or more logs (repeat `--log`): the first in blue / red, the second in
        /// green / orange, further ones in greys.
        #[arg(long, required = true)]
        log: Vec<PathBuf>,
        #[arg(short, long)]
        output: PathBuf,
        /// Plot the object particles' error over their true displacement per step
        /// (`object_motion`, logged on labelled episodes; 1 = left in place) instead.
        #[arg(long)]
        object_motion: bool,
    },
    /// Times optimizer steps with the run's settings (batch, K, rays, particles) and
    /// prints one JSON line: engine, sizes, step time (median and min over the steps
    /// after a warm-up step), snippets/s, forward / backward time and the phases of a
    /// snippet, CPU time and allocations per step, peak RSS. `--stages` instead prints
    /// the candle forward's stage split of one snippet.
    Bench {
        #[arg(long)]
        config: PathBuf,
        /// Timed optimizer steps (after one warm-up step).
        #[arg(long, default_value_t = 3)]
        reps: usize,
        /// Overrides the run file's engine.
        #[arg(long, value_enum)]
        engine: Option<Engine>,
        #[arg(long)]
        stages: bool,
    },
}

fn file_error(path: &std::path::Path, e: std::io::Error) -> TrainError {
    TrainError::File {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

fn run(cli: Cli) -> hdvpd_trainer::Result<()> {
    match cli.cmd {
        Cmd::Train {
            config,
            resume,
            quiet,
            engine,
            until,
        } => {
            let mut run = RunConfig::load(&config)?;
            if let Some(e) = engine {
                run.engine = e;
            }
            configure_candle_threads(&run);
            let mut t = match resume {
                Some(ck) => Trainer::resume(run, &ck)?,
                None => Trainer::new(run)?,
            };
            t.run_until(quiet, until.unwrap_or(u64::MAX))
        }
        Cmd::Average { checkpoint, output } => {
            let loaded = checkpoint
                .iter()
                .map(|p| Checkpoint::load(p))
                .collect::<hdvpd_trainer::Result<Vec<_>>>()?;
            let avg = Checkpoint::average(&loaded).map_err(TrainError::RunConfig)?;
            let run: RunConfig = serde_json::from_str(&avg.run_json).map_err(|e| {
                TrainError::RunConfig(format!("the last checkpoint's run config: {e}"))
            })?;
            let (p, opt) = avg.restore(run.weight_decay)?;
            hdvpd_trainer::checkpoint::save(&output, &p, &opt, avg.step, &avg.run_json)?;
            eprintln!(
                "wrote {}: the mean of {} checkpoints (steps {})",
                output.display(),
                loaded.len(),
                loaded
                    .iter()
                    .map(|c| c.step.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            Ok(())
        }
        Cmd::Validate {
            config,
            checkpoint,
            count,
            split,
            windows,
        } => {
            let run = RunConfig::load(&config)?;
            configure_candle_threads(&run);
            if let Some(w) = &windows {
                hdvpd_runtime::atomic_file::check_target(w).map_err(|e| file_error(w, e))?;
            }
            let source = run.split_source(&split)?;
            let mut window_lines = String::new();
            for ck in checkpoint {
                let t0 = std::time::Instant::now();
                let c = Checkpoint::load(&ck)?;
                if c.config != run.model.resolve()? {
                    return Err(TrainError::RunConfig(format!(
                        "{}: checkpoint model config differs from the run config's",
                        ck.display()
                    )));
                }
                let p = Params::from_weights(&c.weights()?, candle_core::DType::F32)?;
                let v = hdvpd_trainer::train::validation_loss(&p, &run, source.as_ref(), count)?;
                println!(
                    "{}",
                    serde_json::json!({
                        "checkpoint": ck.display().to_string(),
                        "step": c.step,
                        "loss": v.loss,
                        "per_step": v.per_step,
                        "snippets": v.snippets,
                        "object_motion": v.object_motion,
                        "seconds": t0.elapsed().as_secs_f64(),
                    })
                );
                for w in &v.windows {
                    let line = serde_json::json!({"checkpoint": ck.display().to_string(), "step": c.step, "window": w});
                    window_lines.push_str(&line.to_string());
                    window_lines.push('\n');
                }
            }
            if let Some(w) = &windows {
                hdvpd_runtime::atomic_file::write_bytes(w, window_lines.as_bytes())
                    .map_err(|e| file_error(w, e))?;
            }
            Ok(())
        }
        Cmd::Eval {
            config,
            checkpoint,
            weights,
            first,
            count,
            every,
            moving_only,
            png,
        } => {
            let run = RunConfig::load(&config)?;
            let w = match (checkpoint, weights) {
                (Some(ck), _) => Checkpoint::load(&ck)?.weights()?,
                (None, Some(w)) => hdvpd_runtime::Weights::load(&w)?,
                (None, None) => {
                    return Err(TrainError::RunConfig(
                        "eval needs --checkpoint or --weights".into(),
                    ))
                }
            };
            let p = Params::from_weights(&w, candle_core::DType::F32)?;
            let source = run.source()?;
            // Per timestep and metric: sum and count of the finite values (region
            // scores are NaN where a snippet has no such pixels).
            let mut sums: Vec<[(f64, usize); 16]> = vec![[(0.0, 0); 16]; 2 + run.predicted];
            let mut i = first;
            let mut done = 0;
            // Synthetic sources generate any index (those past `len` were never
            // trained on); episode sources report an index out of range as an error.
            // With --moving-only, running out of windows ends the evaluation.
            while done < count && !(moving_only && i >= source.len()) {
                let sn = source.get(i)?;
                sn.check(2 + run.predicted)?;
                if moving_only && !hdvpd_trainer::eval::objects_move(&sn, 1, 1 + run.predicted) {
                    i += every.max(1);
                    continue;
                }
                done += 1;
                let seed = SplitMix64::derived(run.seed, &format!("eval{i}")).next_u64();
                let ev = evaluate_snippet(&p, &sn, run.predicted, seed)?;
                if let Some(dir) = &png {
                    let path = dir.join(format!("snippet{i:05}.png"));
                    write_strip(&ev, &path)?;
                    eprintln!("wrote {}", path.display());
                }
                for s in ev.scores {
                    println!("{}", serde_json::json!({"snippet": i, "score": s}));
                    let parts = [
                        s.workspace_psnr,
                        s.workspace_ssim,
                        s.static_workspace_psnr,
                        s.static_workspace_ssim,
                        s.moving_psnr,
                        s.moving_ssim,
                        s.static_moving_psnr,
                        s.static_moving_ssim,
                        s.psnr,
                        s.ssim,
                        s.static_psnr,
                        s.static_ssim,
                        s.changed_psnr,
                        s.static_changed_psnr,
                        s.robot_psnr,
                        s.static_robot_psnr,
                    ];
                    for (a, v) in sums[s.timestep].iter_mut().zip(parts) {
                        if v.is_finite() {
                            *a = (a.0 + v, a.1 + 1);
                        }
                    }
                }
                i += every.max(1);
            }
            if done < count {
                eprintln!("eval: {done} of {count} snippets (the source ran out)");
            }
            let mean = |a: (f64, usize)| if a.1 == 0 { f64::NAN } else { a.0 / a.1 as f64 };
            for (t, a) in sums.iter().enumerate() {
                let m: Vec<f64> = a.iter().map(|&x| mean(x)).collect();
                eprintln!(
                    "t{t} ({}): PSNR / SSIM model vs static | workspace {:.2} / {:.4} vs {:.2} / {:.4} | moving objects {:.2} / {:.4} vs {:.2} / {:.4} ({} snippets) | full frame {:.2} / {:.4} vs {:.2} / {:.4} | changed pixels PSNR {:.2} vs {:.2} | robot PSNR {:.2} vs {:.2}",
                    if t < 2 { "input" } else { "predicted" },
                    m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], a[4].1, m[8], m[9], m[10], m[11], m[12], m[13], m[14], m[15]
                );
            }
            Ok(())
        }
        Cmd::Plot {
            log,
            output,
            object_motion,
        } => {
            let logs: Vec<&std::path::Path> = log.iter().map(|l| l.as_path()).collect();
            if object_motion {
                hdvpd_trainer::plot::object_motion_curves(&logs, &output)?;
            } else {
                hdvpd_trainer::plot::training_curves(&logs, &output)?;
            }
            eprintln!("wrote {}", output.display());
            Ok(())
        }
        Cmd::Bench {
            config,
            reps,
            engine,
            stages: false,
        } => {
            let mut run = RunConfig::load(&config)?;
            if let Some(e) = engine {
                run.engine = e;
            }
            configure_candle_threads(&run);
            let (h, w) = {
                let sn = run.source()?.get(0)?;
                (sn.frames[0][0].height, sn.frames[0][0].width)
            };
            let mut t = Trainer::new(run)?;
            t.train_step()?; // warm-up
            let mut allocs = Vec::new();
            let logs: Vec<_> = (0..reps.max(1))
                .map(|_| {
                    let a0 = hdvpd_runtime::measure::allocations();
                    let l = t.train_step();
                    allocs.push(hdvpd_runtime::measure::allocations() - a0);
                    l
                })
                .collect::<hdvpd_trainer::Result<_>>()?;
            allocs.sort_unstable();
            let mut ms: Vec<f64> = logs.iter().map(|l| l.seconds * 1e3).collect();
            ms.sort_by(f64::total_cmp);
            let r = &t.run;
            let p50 = ms[ms.len() / 2];
            // Medians of the per-step phase times and CPU time (ms).
            let median = |f: &dyn Fn(&hdvpd_trainer::train::StepLog) -> f64| {
                let mut v: Vec<f64> = logs.iter().map(|l| f(l) * 1e3).collect();
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            println!(
                "{}",
                serde_json::json!({
                    "engine": format!("{:?}", r.engine).to_lowercase(),
                    "particles": t.params.config().particles,
                    "batch": r.batch,
                    "predicted": r.predicted,
                    "rays": r.rays,
                    "height": h,
                    "width": w,
                    "steps_timed": ms.len(),
                    "step_ms": p50,
                    "step_ms_p50": p50,
                    "step_ms_min": ms[0],
                    "snippets_per_s": r.batch as f64 / (p50 / 1e3),
                    "forward_ms": median(&|l| l.phases.forward()),
                    "backward_ms": median(&|l| l.phases.backward()),
                    "update_ms": median(&|l| l.update_seconds),
                    "snippet_phases_ms": {
                        "encode": median(&|l| l.phases.encode),
                        "dynamics_render": median(&|l| l.phases.dynamics_render),
                        "graph_backward": median(&|l| l.phases.graph_backward),
                        "encoder_backward": median(&|l| l.phases.encoder_backward),
                    },
                    "cpu_ms_per_step": median(&|l| l.cpu_seconds),
                    "allocs_per_step": allocs[allocs.len() / 2],
                    "peak_rss_mb": peak_rss_mb(),
                })
            );
            Ok(())
        }
        Cmd::Bench {
            config,
            reps,
            engine: _,
            stages: true,
        } => {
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
                if kin.is_empty() {
                    eprintln!("K = 0: no dynamics step to time");
                } else {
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
                }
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

/// candle's CPU ops run on a pool whose idle workers spin; on 2 cores the spinning
/// costs more than the parallelism gains when snippets already run in parallel
/// (docs/perf.md, "Training"). So candle gets the cores left to each concurrent
/// snippet, unless CANDLE_NUM_THREADS says otherwise. Must run before the first candle
/// op, while the process has one thread.
fn configure_candle_threads(run: &RunConfig) {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", run.threads_per_snippet().to_string());
    }
}

/// The process's peak resident set (VmHWM), in MB; None where /proc is missing.
fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Per camera three rows (ground truth, model, static), one column per timestep.
fn write_strip(
    ev: &hdvpd_trainer::eval::SnippetEval,
    path: &std::path::Path,
) -> hdvpd_trainer::Result<()> {
    use hdvpd_runtime::render::RgbImage;
    let img_err = |e: hdvpd_runtime::InputError| TrainError::Data(e.to_string());
    let cameras = ev.frames.first().map_or(0, Vec::len);
    let mut rows: Vec<Vec<RgbImage>> = Vec::new();
    for c in 0..cameras {
        for pick in 0..3 {
            let mut row = Vec::new();
            for f in &ev.frames {
                let f = &f[c];
                let v = [&f.target, &f.model, &f.baseline][pick];
                row.push(RgbImage::from_f32(f.width, f.height, v).map_err(img_err)?);
            }
            rows.push(row);
        }
    }
    let refs: Vec<Vec<&RgbImage>> = rows.iter().map(|r| r.iter().collect()).collect();
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| TrainError::File {
            path: dir.display().to_string(),
            reason: e.to_string(),
        })?;
    }
    RgbImage::grid(&refs)
        .map_err(img_err)?
        .write_png(path)
        .map_err(|e| TrainError::Data(e.to_string()))
}

/// Keeps freed memory in the process: a training step allocates and frees the same
/// large buffers every step (candle's tensors, the native ops' tapes), and glibc's
/// defaults return blocks above 128 kB–32 MB to the kernel on free, so every step paid
/// for page faults and zeroing of fresh pages (measured on `bench-shipped.toml`:
/// ~14 500 minor faults per step with the defaults, ~1 000 with these settings; docs/perf.md).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

fn main() -> ExitCode {
    keep_freed_memory();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("hdvpd-train: {e}");
            ExitCode::FAILURE
        }
    }
}
