//! Training-loop tests: a tiny model overfits one snippet; a resumed run continues
//! with exactly the loss an uninterrupted run has; checkpoints carry their metadata.

mod common;

use std::path::PathBuf;

use hdvpd_runtime::Variant;
use hdvpd_trainer::checkpoint::Checkpoint;
use hdvpd_trainer::optim::Schedule;
use hdvpd_trainer::train::{DataChoice, Engine, ModelChoice, Objective, RunConfig, Trainer};

fn run_config(tag: &str, steps: u64, every: u64, rate: f64) -> RunConfig {
    let dir = std::env::temp_dir().join(format!("hdvpd-trainer-test-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut c = common::tiny(Variant::Interlacer);
    c.feature_dim = 8;
    // ~2 cm particle spacing on the 1 m table (fewer particles cannot resolve its
    // 10 cm checker) and a U-Net and NeRF MLP wide enough to carry colour.
    c.particles = 1536;
    c.renderer.max_samples = 24;
    c.encoder.channels = [8, 16, 16, 16, 16, 16, 8, 8];
    c.renderer.mlp_width = 32;
    let cfg: PathBuf = dir.join("model.json");
    std::fs::write(&cfg, c.to_json()).unwrap();
    RunConfig {
        name: tag.into(),
        out_dir: dir,
        seed: 5,
        steps,
        batch: 1,
        predicted: 1,
        rays: 128,
        motion_rays: 0.0,
        workspace_rays: false,
        motion_clearance: 0.0,
        feature_change_penalty: 0.0,
        pose_supervision: 0.0,
        objective: Objective::default(),
        validate_every: None,
        validate_count: 32,
        step_weights: None,
        long_windows: None,
        schedule: Schedule {
            rates: [rate; 3],
            breakpoints: [0, 0],
            reference_steps: 1,
        },
        weight_decay: 1e-3,
        grad_clip: 1.0,
        checkpoint_every: every,
        threads: 1,
        engine: Engine::default(),
        budget_minutes: None,
        model: ModelChoice {
            preset: "small".into(),
            variant: "interlacer".into(),
            particles: None,
            feature_dim: None,
            max_samples: None,
            workspace_min: None,
            workspace_max: None,
            kinematic_neighbors: None,
            render_kernels: None,
            encoder_channels: None,
            mlp_width: None,
            config_json: Some(cfg),
        },
        data: DataChoice::Synthetic {
            count: 1,
            width: 32,
            height: 24,
            push: 0.01,
        },
    }
}

/// The shipped sample episodes (labelled, with a `val` split).
fn sample_episodes() -> DataChoice {
    DataChoice::Episodes {
        dir: std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/sample"),
        split: "train".into(),
        stride: 1,
    }
}

/// A trainer of `run` after 2 steps, and its checkpoint at step 2.
fn trained_two_steps(run: &RunConfig) -> (Trainer, PathBuf) {
    let mut t = Trainer::new(run.clone()).unwrap();
    t.train_step().unwrap();
    t.train_step().unwrap();
    let path = run.checkpoint_path(2);
    t.save(&path).unwrap();
    (t, path)
}

/// `run` with the model config `c`, written to `OUT/name.json`.
fn with_model(run: &RunConfig, c: &hdvpd_runtime::ModelConfig, name: &str) -> RunConfig {
    let cfg = run.out_dir.join(format!("{name}.json"));
    std::fs::write(&cfg, c.to_json()).unwrap();
    let mut r = run.clone();
    r.model.config_json = Some(cfg);
    r
}

#[test]
fn tiny_model_overfits_one_snippet() {
    let mut t = Trainer::new(run_config("overfit", 150, 1000, 3e-3)).unwrap();
    let mut losses = Vec::new();
    for _ in 0..150 {
        losses.push(t.train_step().unwrap().loss);
    }
    let head: f64 = losses[..10].iter().sum::<f64>() / 10.0;
    let tail: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    eprintln!(
        "overfit: first-10 mean {head:.5}, last-10 mean {tail:.5}; curve {:?}",
        losses
            .iter()
            .step_by(10)
            .map(|l| format!("{l:.4}"))
            .collect::<Vec<_>>()
    );
    assert!(tail < head / 4.0, "loss fell only from {head} to {tail}");
}

#[test]
fn resume_continues_with_the_same_next_step_loss() {
    let run = run_config("resume", 3, 2, 3e-3);
    let (mut a, path) = trained_two_steps(&run);
    let mut b = Trainer::resume(run.clone(), &path).unwrap();
    for n in a.params.names() {
        let va = a
            .params
            .get(n)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let vb = b
            .params
            .get(n)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(va == vb, "parameter {n} differs after restore");
        for (ma, mb) in [(&a.opt.m[n], &b.opt.m[n]), (&a.opt.v[n], &b.opt.v[n])] {
            assert!(
                ma.flatten_all().unwrap().to_vec1::<f32>().unwrap()
                    == mb.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                "moment of {n} differs"
            );
        }
    }
    let next_a = a.train_step().unwrap();
    // Nothing kept across steps may hold a computation graph (it would keep every
    // step's activations alive: a memory leak that grows per step).
    for n in a.params.names() {
        assert!(
            !a.opt.m[n].track_op() && !a.opt.v[n].track_op(),
            "AdamW state of {n} holds a graph"
        );
    }

    let ck = Checkpoint::load(&path).unwrap();
    assert_eq!(ck.step, 2);
    assert_eq!(ck.adam_t, 2);
    assert_eq!(ck.config, run.model.resolve().unwrap());
    let next_b = b.train_step().unwrap();
    assert_eq!(
        next_a.loss.to_bits(),
        next_b.loss.to_bits(),
        "{} vs {}",
        next_a.loss,
        next_b.loss
    );
    assert_eq!(next_a.grad_norm.to_bits(), next_b.grad_norm.to_bits());
    std::fs::remove_dir_all(&run.out_dir).ok();
}

/// A run with a time budget stops at the first step that spends it, checkpoints
/// there, and a resumed run counts the budget already spent from the log.
#[test]
fn time_budget_stops_the_run_with_a_checkpoint() {
    let mut run = run_config("budget", 1000, 1000, 1e-3);
    // Tiny: the first step's CPU time over the run's cores exceeds it.
    run.budget_minutes = Some(1e-6);
    let mut t = Trainer::new(run.clone()).unwrap();
    t.run(true).unwrap();
    assert_eq!(t.step, 1, "stopped after the step that spent the budget");
    assert!(run.checkpoint_path(1).exists(), "checkpoint at the stop");
    // Resumed, the log already holds the spent budget: no further step.
    let mut r = Trainer::resume(run.clone(), &run.checkpoint_path(1)).unwrap();
    r.run(true).unwrap();
    assert_eq!(r.step, 1);
    let log = std::fs::read_to_string(run.out_dir.join("budget.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 1);
    // A larger budget on resume trains on. (Generous: a step's CPU seconds are the
    // process's, which include the other tests' threads when they run beside it.)
    let mut more = run.clone();
    more.budget_minutes = Some(1e3);
    more.steps = 2;
    let mut m = Trainer::resume(more, &run.checkpoint_path(1)).unwrap();
    m.run(true).unwrap();
    assert_eq!(m.step, 2);
    std::fs::remove_dir_all(&run.out_dir).ok();
}

/// `run_until` stops at its step with a checkpoint there, on the schedule of the run's
/// full length (an A/B arm stopped part-way must train exactly like the run it
/// branches from), and a resumed `run` finishes the remaining steps.
#[test]
fn run_until_stops_early_on_the_full_runs_schedule() {
    let mut run = run_config("until", 4, 1000, 1e-3);
    run.schedule = Schedule {
        rates: [1e-3, 3e-4, 1e-4],
        breakpoints: [1, 3],
        reference_steps: 4,
    };
    let mut full = run.clone();
    full.name = "until-full".into();
    let mut f = Trainer::new(full).unwrap();
    let full_lr: Vec<f64> = (0..4).map(|_| f.train_step().unwrap().lr).collect();
    assert!(
        full_lr[0] > full_lr[1] && full_lr[2] > full_lr[3],
        "{full_lr:?}"
    );

    let mut t = Trainer::new(run.clone()).unwrap();
    t.run_until(true, 2).unwrap();
    assert_eq!(t.step, 2);
    assert!(run.checkpoint_path(2).exists(), "checkpoint at the stop");
    let mut r = Trainer::resume(run.clone(), &run.checkpoint_path(2)).unwrap();
    r.run_until(true, 99).unwrap();
    assert_eq!(r.step, 4, "an `until` past the run's end stops at its end");
    let log = std::fs::read_to_string(run.out_dir.join("until.jsonl")).unwrap();
    let lr: Vec<f64> = log
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["lr"]
                .as_f64()
                .unwrap()
        })
        .collect();
    assert_eq!(lr, full_lr, "learning rates of the stopped-and-resumed run");
    std::fs::remove_dir_all(&run.out_dir).ok();
}

/// `run` with batches of 2 snippets drawn from 4 synthetic ones.
fn batch_of_two(mut run: RunConfig) -> RunConfig {
    run.batch = 2;
    run.data = DataChoice::Synthetic {
        count: 4,
        width: 32,
        height: 24,
        push: 0.01,
    };
    run
}

#[test]
fn parallel_snippets_give_the_same_step_as_sequential() {
    let mut run = batch_of_two(run_config("threads", 2, 1000, 3e-3));
    let mut seq = Trainer::new(run.clone()).unwrap();
    run.threads = 2;
    let mut par = Trainer::new(run.clone()).unwrap();
    for _ in 0..2 {
        let (a, b) = (seq.train_step().unwrap(), par.train_step().unwrap());
        assert_eq!(
            a.loss.to_bits(),
            b.loss.to_bits(),
            "{} vs {}",
            a.loss,
            b.loss
        );
        assert_eq!(a.grad_norm.to_bits(), b.grad_norm.to_bits());
    }
    std::fs::remove_dir_all(&run.out_dir).ok();
}

/// The native engine (U-Net and renderer kernel features native, hand-written
/// backward) and the candle reference train the same model. At the first step they
/// compute the same loss and gradient (up to f32 rounding: Winograd vs candle's
/// convolutions, summation order); after that the runs drift apart as any two f32
/// runs do (AdamW turns rounding-level differences of near-zero gradient components
/// into ±lr steps), so later steps are held to a looser bound.
#[test]
fn native_and_candle_engines_follow_the_same_loss_curve() {
    let steps = 12;
    let mut run = batch_of_two(run_config("engines", steps, 1000, 1e-3));
    run.engine = Engine::Candle;
    let mut candle = Trainer::new(run.clone()).unwrap();
    run.engine = Engine::Native;
    let mut native = Trainer::new(run.clone()).unwrap();
    let mut worst: f64 = 0.0;
    for step in 0..steps {
        let (a, b) = (candle.train_step().unwrap(), native.train_step().unwrap());
        let rel = (a.loss - b.loss).abs() / a.loss;
        let rel_g = (a.grad_norm - b.grad_norm).abs() / a.grad_norm;
        eprintln!(
            "step {step}: loss {:.8} vs {:.8} ({rel:.1e}), grad norm {:.6e} vs {:.6e} ({rel_g:.1e})",
            a.loss, b.loss, a.grad_norm, b.grad_norm
        );
        worst = worst.max(rel);
        if step == 0 {
            assert!(
                rel < 1e-6 && rel_g < 1e-4,
                "step 0: loss {rel:e}, grad norm {rel_g:e}"
            );
        }
        assert!(
            rel < 1e-2,
            "step {step}: loss {} (candle) vs {} (native)",
            a.loss,
            b.loss
        );
    }
    eprintln!("engines: worst relative loss difference over {steps} steps {worst:.2e}");
    std::fs::remove_dir_all(&run.out_dir).ok();
}

/// The validation loss is a function of the parameters and the snippets only (same
/// bits on a second call, with two concurrent snippets, with another batch size), and
/// it measures what training lowers: after steps on its one snippet it falls.
#[test]
fn validation_loss_is_deterministic_and_tracks_training() {
    use hdvpd_trainer::train::validation_loss;
    let mut run = run_config("validate", 40, 1000, 3e-3);
    run.data = DataChoice::Synthetic {
        count: 3,
        width: 32,
        height: 24,
        push: 0.01,
    };
    let mut t = Trainer::new(run.clone()).unwrap();
    let source = run.source().unwrap();
    let before = validation_loss(&t.params, &run, source.as_ref(), 3).unwrap();
    assert_eq!(before.snippets, 3);
    assert_eq!(before.per_step.len(), 2 + run.predicted);
    assert!(before.loss.is_finite() && before.loss > 0.0);
    let again = validation_loss(&t.params, &run, source.as_ref(), 3).unwrap();
    assert_eq!(before.loss.to_bits(), again.loss.to_bits());
    let mut wide = run.clone();
    (wide.threads, wide.batch) = (2, 2);
    let paired = validation_loss(&t.params, &wide, source.as_ref(), 3).unwrap();
    assert_eq!(before.loss.to_bits(), paired.loss.to_bits());
    for (a, b) in before.per_step.iter().zip(&paired.per_step) {
        assert_eq!(a.to_bits(), b.to_bits());
    }
    // The per-window scores: one per snippet, in source order, whose mean is the mean
    // reported (and the same windows with two concurrent snippets).
    let index: Vec<usize> = before.windows.iter().map(|w| w.index).collect();
    assert_eq!(index, [0, 1, 2]);
    let mean = before.windows.iter().map(|w| w.loss).sum::<f64>() / 3.0;
    assert!(
        (mean - before.loss).abs() <= 1e-12 * before.loss,
        "{mean} vs {}",
        before.loss
    );
    for (w, p) in before.windows.iter().zip(&paired.windows) {
        assert_eq!((w.index, w.loss.to_bits()), (p.index, p.loss.to_bits()));
        assert_eq!(w.per_step.len(), 2 + run.predicted);
    }
    for _ in 0..40 {
        t.train_step().unwrap();
    }
    let after = validation_loss(&t.params, &run, source.as_ref(), 3).unwrap();
    eprintln!("validation loss {:.5} -> {:.5}", before.loss, after.loss);
    assert!(
        after.loss < 0.8 * before.loss,
        "40 steps on these snippets lower their validation loss ({} -> {})",
        before.loss,
        after.loss
    );
}

/// Workspace rays: the pixel list holds exactly the workspace pixels of every camera
/// (indices counted over the cameras in order), and a run that draws its rays there
/// trains (finite loss) and sees another loss than the uniform run.
#[test]
fn workspace_rays_draw_from_the_workspace_pixels() {
    use hdvpd_runtime::encode::{workspace_mask, Camera, Depth, Intrinsics};
    use hdvpd_trainer::model::workspace_pixels;
    let run = run_config("wsrays", 2, 1000, 1e-3);
    let t = Trainer::new(run.clone()).unwrap();
    let c = t.params.config().clone();
    let sn = run.source().unwrap().get(0).unwrap();
    let frames = &sn.frames[0];
    let pixels = workspace_pixels(&c, frames).unwrap();
    let mut expected = Vec::new();
    let mut offset = 0;
    for (ci, fr) in frames.iter().enumerate() {
        let cam = Camera {
            width: fr.width,
            height: fr.height,
            intrinsics: Intrinsics::from_matrix(ci, fr.k).unwrap(),
            camera_to_world: fr.cam_to_world,
        };
        let e = &c.encoder;
        let m = workspace_mask(
            &cam,
            Depth::Meters(&fr.depth),
            e.max_depth,
            e.workspace_min,
            e.workspace_max,
        )
        .unwrap();
        expected.extend((0..m.len()).filter(|&i| m[i]).map(|i| offset + i));
        offset += fr.width * fr.height;
    }
    assert_eq!(pixels, expected);
    assert!(
        !pixels.is_empty() && pixels.len() < offset,
        "{} of {offset}",
        pixels.len()
    );
    let mut ws = run.clone();
    ws.workspace_rays = true;
    let (mut a, mut b) = (Trainer::new(run).unwrap(), Trainer::new(ws).unwrap());
    let (la, lb) = (a.train_step().unwrap().loss, b.train_step().unwrap().loss);
    assert!(la.is_finite() && lb.is_finite() && la != lb, "{la} vs {lb}");
}

/// `validate_every` writes the validation loss of the `val` split to its own log at
/// every such step and the last; it needs an episodes source.
#[test]
fn validate_every_logs_the_val_split_during_training() {
    let mut run = run_config("validate-every", 2, 1000, 1e-3);
    run.data = sample_episodes();
    run.validate_every = Some(1);
    run.validate_count = 2;
    let _ = std::fs::remove_file(run.out_dir.join("validate-every-validation.jsonl"));
    let mut t = Trainer::new(run.clone()).unwrap();
    t.run_until(true, 2).unwrap();
    let text =
        std::fs::read_to_string(run.out_dir.join("validate-every-validation.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2, "{text}");
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["step"].as_u64(), Some(i as u64 + 1));
        assert!(l["loss"].as_f64().unwrap().is_finite());
        assert_eq!(l["snippets"].as_u64(), Some(2), "{l}");
    }
    let mut synthetic = run_config("validate-synthetic", 2, 1000, 1e-3);
    synthetic.validate_every = Some(1);
    let e = Trainer::new(synthetic).err().expect("refused").to_string();
    assert!(e.contains("validate_every"), "{e}");
}

/// The run objective `poses` (docs/model.md §7, "Dynamics pre-training"): a step
/// updates the dynamics' weights and leaves every encoder and renderer weight bit for
/// bit as it was; its log has the object motion and no per-timestep pixel MSE; it is
/// refused without the pose term.
#[test]
fn the_poses_objective_trains_the_dynamics_alone() {
    let mut run = run_config("poses-objective", 2, 1000, 1e-3);
    run.data = sample_episodes();
    run.objective = Objective::Poses;
    let mut refused = run.clone();
    refused.pose_supervision = 0.0;
    let e = Trainer::new(refused).err().expect("refused").to_string();
    assert!(e.contains("pose_supervision"), "{e}");
    run.pose_supervision = 100.0;
    let mut t = Trainer::new(run).unwrap();
    let values = |t: &Trainer| -> Vec<(String, Vec<f32>)> {
        t.params
            .names()
            .iter()
            .map(|n| {
                let v = t.params.get(n).unwrap();
                let v = v
                    .flatten_all()
                    .unwrap()
                    .to_dtype(candle_core::DType::F32)
                    .unwrap();
                (n.clone(), v.to_vec1::<f32>().unwrap())
            })
            .collect()
    };
    let before = values(&t);
    let mut logs = Vec::new();
    for _ in 0..2 {
        logs.push(t.train_step().unwrap());
    }
    let after = values(&t);
    let mut moved = 0;
    for ((n, a), (_, b)) in before.iter().zip(&after) {
        if n.starts_with("dynamics.") {
            moved += usize::from(a != b);
        } else {
            assert_eq!(a, b, "{n} changed under the poses objective");
        }
    }
    assert!(moved > 0, "no dynamics weight moved");
    for log in &logs {
        assert!(log.per_step.is_empty(), "{:?}", log.per_step);
        assert!(log.loss.is_finite() && log.loss > 0.0, "{}", log.loss);
    }
    assert!(
        logs.iter().any(|l| l.object_motion.is_some()),
        "no labelled snippet drawn"
    );
}

/// `Checkpoint::average` (`hdvpd-train average`): every parameter is the mean of the
/// checkpoints' (f64 sum, one rounding), the optimizer moments, steps and run config
/// are the last one's, and the average resumes; one checkpoint or another model config
/// is refused.
#[test]
fn averaged_checkpoints_hold_the_mean_parameters_and_the_last_optimizer_state() {
    let run = run_config("average", 3, 1, 1e-2);
    let mut t = Trainer::new(run.clone()).unwrap();
    t.run_until(true, 3).unwrap();
    let cks: Vec<Checkpoint> = (1..=3)
        .map(|s| Checkpoint::load(&run.checkpoint_path(s)).unwrap())
        .collect();
    let avg = Checkpoint::average(&cks).unwrap();
    assert_eq!((avg.step, avg.adam_t), (cks[2].step, cks[2].adam_t));
    assert_eq!(avg.run_json, cks[2].run_json);
    let mut moved = 0;
    for (name, (shape, v)) in &avg.tensors {
        assert_eq!(shape, &cks[2].tensors[name].0);
        if name.starts_with("adam.") {
            assert_eq!(v, &cks[2].tensors[name].1, "{name}: the last one's moments");
            continue;
        }
        for (i, &got) in v.iter().enumerate() {
            let want = cks.iter().map(|c| c.tensors[name].1[i] as f64).sum::<f64>() / 3.0;
            assert_eq!(got, want as f32, "{name}[{i}]");
        }
        moved += usize::from(v != &cks[2].tensors[name].1);
    }
    assert!(moved > 0, "the average equals the last checkpoint");
    // It saves and resumes like a checkpoint.
    let path = run.out_dir.join("average-mean.safetensors");
    let (p, opt) = avg.restore(run.weight_decay).unwrap();
    hdvpd_trainer::checkpoint::save(&path, &p, &opt, avg.step, &avg.run_json).unwrap();
    let mut more = run.clone();
    more.steps = 4;
    Trainer::resume(more, &path).unwrap().train_step().unwrap();

    let e = Checkpoint::average(&cks[..1]).err().expect("refused");
    assert!(e.contains("at least 2"), "{e}");
    let mut other = Checkpoint::load(&run.checkpoint_path(1)).unwrap();
    other.config.dynamics.trunk_blocks += 1;
    let e = Checkpoint::average(&[other, Checkpoint::load(&run.checkpoint_path(2)).unwrap()])
        .err()
        .expect("refused");
    assert!(e.contains("model config"), "{e}");
}

/// `long_windows`: every `every`-th step trains on windows of the long K (its per-step
/// MSE has 2 + that many entries), the others on the run's K; a run that resumes between
/// them continues with the same steps; a long K not above the run's is refused.
#[test]
fn long_windows_train_every_nth_step_on_the_longer_windows() {
    use hdvpd_trainer::train::LongWindows;
    let mut run = run_config("longwin", 4, 2, 1e-3);
    run.data = sample_episodes();
    run.long_windows = Some(LongWindows {
        predicted: 3,
        every: 2,
    });
    let mut t = Trainer::new(run.clone()).unwrap();
    let lens: Vec<usize> = (0..4)
        .map(|_| t.train_step().unwrap())
        .map(|l| {
            assert!(l.loss.is_finite());
            l.per_step.len()
        })
        .collect();
    assert_eq!(lens, [3, 5, 3, 5]);
    // Resume at step 2 (a checkpoint written by `every` = 2) and take steps 3, 4 again.
    let (mut a, path) = trained_two_steps(&run);
    let mut b = Trainer::resume(run.clone(), &path).unwrap();
    for _ in 0..2 {
        let (la, lb) = (a.train_step().unwrap(), b.train_step().unwrap());
        assert_eq!(la.loss, lb.loss);
        assert_eq!(la.per_step.len(), lb.per_step.len());
    }
    let mut bad = run.clone();
    bad.long_windows = Some(LongWindows {
        predicted: 1,
        every: 2,
    });
    let e = Trainer::new(bad).err().expect("refused").to_string();
    assert!(e.contains("long_windows.predicted"), "{e}");
    let mut bad = run;
    bad.step_weights = Some(vec![1.0; 3]);
    let e = Trainer::new(bad).err().expect("refused").to_string();
    assert!(e.contains("step_weights"), "{e}");
}

/// A run of a wider U-Net, a wider NeRF MLP and one more renderer kernel resumes a
/// checkpoint of the narrower model: the grown model computes the same function, so the
/// first resumed step has the loss the ungrown run has (to f32 rounding), and training
/// goes on (finite losses, the new weights move). A denser run resumes the same weights;
/// narrowing is refused.
#[test]
fn a_grown_model_resumes_with_the_same_function() {
    let run = run_config("grow", 4, 2, 1e-3);
    let (mut a, path) = trained_two_steps(&run);
    let old = a.params.config().clone();
    let mut c = old.clone();
    c.renderer.kernels.push([0.0, 0.003]);
    c.encoder.channels = [12, 16, 24, 16, 20, 16, 12, 16];
    c.renderer.mlp_width = 48;
    let mut b = Trainer::resume(with_model(&run, &c, "model-grown"), &path).unwrap();
    assert_eq!(b.params.config(), &c);
    let (la, lb) = (a.train_step().unwrap().loss, b.train_step().unwrap().loss);
    assert!((la - lb).abs() <= 1e-5 * la.abs(), "{la} vs {lb}");
    assert!(b.train_step().unwrap().loss.is_finite());
    // A weight from a new unit into an old one started at 0 and has been trained.
    let w = b.params.get("renderer.mlp.1.weight").unwrap();
    let w = w.to_vec2::<f32>().unwrap();
    assert!(w[0][40] != 0.0, "{}", w[0][40]);
    // Another particle count is the same parameters: the run's count from here on.
    let mut d = old.clone();
    d.particles *= 2;
    let mut t = Trainer::resume(with_model(&run, &d, "model-denser"), &path).unwrap();
    assert_eq!(t.params.config().particles, 2 * old.particles);
    assert!(t.train_step().unwrap().loss.is_finite());
    // Narrowing is refused.
    let refused = |c: &hdvpd_runtime::ModelConfig, name: &str| {
        Trainer::resume(with_model(&run, c, name), &path)
            .err()
            .expect("refused")
            .to_string()
    };
    let mut n = old.clone();
    n.renderer.kernels.truncate(3);
    let e = refused(&n, "model-3-kernels");
    assert!(e.contains("only kernels appended"), "{e}");
    let mut n = old;
    n.encoder.channels[0] -= 1;
    let e = refused(&n, "model-narrow");
    assert!(e.contains("can only grow"), "{e}");
}
