//! `hdvpd rollout --episode`: the main job on a recorded episode (docs/data.md format).
//! Encode the two input timesteps from every camera, roll the dynamics along the
//! episode's recorded skeleton (the robot's plan), render each predicted state from
//! every camera at that timestep's pose, and put it next to the ground truth and the
//! static baseline (the last input particles, not moved). Prints per-step latency and
//! PSNR (of the 8-bit images); writes one PNG strip and a JSONL log.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use hdvpd_data::Episode;
use hdvpd_runtime::atomic_file::{check_target, prepare};
use hdvpd_runtime::dynamics::{AnchorChoice, Runtime};
use hdvpd_runtime::encode::{target_color, Camera, Depth, Encoder, Intrinsics, Observation};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::{psnr, Renderer, RgbImage, DEFAULT_GRID_CELLS};
use hdvpd_runtime::Weights;

use crate::cli_vision::State;

type CliResult<T = ()> = Result<T, Box<dyn std::error::Error>>;

/// What `rollout_episode` reads and writes.
pub struct EpisodeRollout<'a> {
    pub weights: &'a Path,
    pub episode: &'a Path,
    /// First input timestep (inputs `start`, `start + 1`).
    pub start: usize,
    /// Predicted steps; `None` = to the end of the episode.
    pub horizon: Option<usize>,
    /// Particles; `None` = the model config's count.
    pub particles: Option<usize>,
    pub seed: u64,
    pub threads: usize,
    pub precision: MatmulPrecision,
    pub out_dir: &'a Path,
}

struct Frame {
    camera: Camera,
    rgb: Vec<u8>,
    depth: Vec<f32>,
}

fn frame(ep: &Episode, t: usize, c: usize) -> CliResult<Frame> {
    let cam = ep.camera(t, c)?;
    Ok(Frame {
        camera: Camera {
            width: ep.width(),
            height: ep.height(),
            intrinsics: Intrinsics::from_matrix(c, cam.k)?,
            camera_to_world: cam.cam_to_world,
        },
        rgb: ep.rgb(t, c)?.to_vec(),
        depth: ep.depth_m(t, c)?,
    })
}

/// Ground truth as the trainer scores it (`target_color`).
fn target(fr: &Frame, max_depth: f32) -> Vec<f32> {
    (0..fr.depth.len())
        .flat_map(|i| target_color(&fr.rgb, fr.depth[i], i, max_depth))
        .collect()
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

pub fn rollout_episode(a: &EpisodeRollout) -> CliResult {
    let w = Weights::load(a.weights)?;
    let config = w.config().clone();
    let ep = Episode::open(a.episode)?;
    let steps = ep.steps();
    // Checked: --start / --horizon near usize::MAX used to wrap around.
    if a.start.checked_add(3).is_none_or(|e| e > steps) {
        return Err(format!(
            "{}: {steps} steps; inputs at {} and {} leave nothing to predict",
            a.episode.display(),
            a.start,
            a.start.saturating_add(1)
        )
        .into());
    }
    let horizon = a.horizon.unwrap_or(steps - a.start - 2);
    if horizon == 0 || (a.start + 2).checked_add(horizon).is_none_or(|e| e > steps) {
        return Err(format!(
            "horizon {horizon}: the episode has {} steps after the inputs",
            steps - a.start - 2
        )
        .into());
    }
    let n = a.particles.unwrap_or(config.particles);
    crate::cli_vision::check_particles(n, config.min_particles())?;
    let fdim = config.feature_dim;
    let cams = ep.cameras();
    let (h, wd) = (ep.height(), ep.width());
    let max_depth = config.encoder.max_depth;
    let png = a.out_dir.join("rollout.png");
    let log_path = a.out_dir.join("rollout.jsonl");
    if a.out_dir.exists() {
        if !a.out_dir.is_dir() {
            return Err(format!("{}: --output must be a folder", a.out_dir.display()).into());
        }
        for p in [&png, &log_path] {
            check_target(p).map_err(|e| format!("{}: {e}", p.display()))?;
        }
    }

    // Everything is validated and allocated before the output folder is touched.
    let pool = ThreadPool::try_new(a.threads)?;
    let mut enc = Encoder::try_new(&w, h, wd, cams, n, pool.threads())?;
    enc.set_matmul_precision(a.precision)?;
    let mut rt = Runtime::new(&w, n, pool.threads())?;
    rt.set_matmul_precision(a.precision)?;
    let mut renderer = Renderer::try_new(&w, n, pool.threads(), DEFAULT_GRID_CELLS)?;
    let mut state = |t: usize, seed: u64| -> CliResult<(State, f64)> {
        let frames: Vec<Frame> = (0..cams)
            .map(|c| frame(&ep, t, c))
            .collect::<CliResult<_>>()?;
        let obs: Vec<Observation> = frames
            .iter()
            .map(|f| Observation {
                camera: f.camera,
                rgb: &f.rgb,
                depth: Depth::Meters(&f.depth),
            })
            .collect();
        let mut s = State::zeros(n, fdim);
        let t0 = Instant::now();
        enc.encode(&pool, &obs, seed, &mut s.x, &mut s.f)?;
        Ok((s, ms(t0)))
    };
    let (mut prev, enc_a) = state(a.start, a.seed)?;
    let (mut last, enc_b) = state(a.start + 1, a.seed.wrapping_add(1))?;
    let static_state = last.clone();
    println!(
        "rollout: {} ({} cameras {h}×{wd}), {} variant, {n} particles, {horizon} steps from t={}",
        a.episode.display(),
        cams,
        config.dynamics.variant.name(),
        a.start
    );
    println!(
        "  encode t={} {enc_a:.0} ms, t={} {enc_b:.0} ms (first call includes warm-up)",
        a.start,
        a.start + 1
    );

    let mut rgb = vec![0f32; h * wd * 3];
    let mut depth = vec![0f32; h * wd];
    let mut render = |r: &mut Renderer, cam: &Camera, s: &State| -> CliResult<(Vec<f32>, f64)> {
        let t0 = Instant::now();
        r.render(&pool, cam, &s.x, &s.f, &mut rgb, &mut depth)?;
        Ok((rgb.clone(), ms(t0)))
    };
    let mut next = State::zeros(n, fdim);
    // Per camera: rows ground truth / prediction / static; a column per predicted step.
    let mut rows: Vec<Vec<RgbImage>> = (0..3 * cams).map(|_| Vec::new()).collect();
    // The log is kept in memory and written with the PNG at the end, atomically.
    let mut log = String::new();
    let (mut sum_model, mut sum_static) = (0.0, 0.0);
    let mut step_ms = Vec::new();
    for k in 0..horizon {
        let t = a.start + 2 + k;
        let skeletons = [ep.skeleton(t - 2)?, ep.skeleton(t - 1)?, ep.skeleton(t)?];
        let input = State::step_input(&prev, &last, &skeletons);
        let t0 = Instant::now();
        rt.step(
            &input,
            AnchorChoice::Seeded(a.seed.wrapping_add(100 + k as u64)),
            &mut next.x,
            &mut next.f,
        )?;
        let dyn_ms = ms(t0);
        step_ms.push(dyn_ms);
        let (mut p_model, mut p_static, mut render_ms) = (0.0, 0.0, 0.0);
        for c in 0..cams {
            let fr = frame(&ep, t, c)?;
            let gt = target(&fr, max_depth);
            let (pred, r_ms) = render(&mut renderer, &fr.camera, &next)?;
            let (base, _) = render(&mut renderer, &fr.camera, &static_state)?;
            render_ms += r_ms;
            let [gt, pred, base] = [&gt, &pred, &base].map(|v| RgbImage::from_f32(wd, h, v));
            let (gt, pred, base) = (gt?, pred?, base?);
            p_model += psnr(&pred, &gt) / cams as f64;
            p_static += psnr(&base, &gt) / cams as f64;
            for (row, img) in [gt, pred, base].into_iter().enumerate() {
                rows[3 * c + row].push(img);
            }
        }
        sum_model += p_model / horizon as f64;
        sum_static += p_static / horizon as f64;
        println!(
            "  t={t}: dynamics {dyn_ms:.1} ms, render {cams} views {render_ms:.0} ms | PSNR model {p_model:.2} dB, static {p_static:.2} dB"
        );
        writeln!(
            &mut log,
            "{{\"t\":{t},\"dynamics_ms\":{dyn_ms:.3},\"render_ms\":{render_ms:.3},\"psnr\":{p_model:.4},\"static_psnr\":{p_static:.4}}}"
        )?;
        std::mem::swap(&mut prev, &mut last);
        std::mem::swap(&mut last, &mut next);
    }
    let refs: Vec<Vec<&RgbImage>> = rows.iter().map(|r| r.iter().collect()).collect();
    let grid = RgbImage::grid(&refs)?;
    std::fs::create_dir_all(a.out_dir).map_err(|e| format!("{}: {e}", a.out_dir.display()))?;
    let png_out = grid.prepare_png(&png)?;
    let log_out = prepare(&log_path, |w| w.write_all(log.as_bytes()))
        .map_err(|e| format!("{}: {e}", log_path.display()))?;
    png_out.commit()?;
    log_out.commit()?;
    step_ms.sort_by(f64::total_cmp);
    println!(
        "  mean PSNR over {horizon} predicted steps: model {sum_model:.2} dB, static {sum_static:.2} dB; dynamics step median {:.1} ms",
        step_ms[step_ms.len() / 2]
    );
    println!(
        "  wrote {} (per camera: ground truth / prediction / static, one column per step) and {}",
        png.display(),
        log_path.display()
    );
    Ok(())
}
