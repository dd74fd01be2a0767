//! `hdvpd synth-obs | encode | render | rollout` and `hdvpd bench --stage
//! encode|render`: the encoder and renderer from the command line.
//!
//! Observation directories: `hdvpd_runtime::encode::files` (cameras.json + PNGs).
//! Particle states: safetensors with `x [N,3]` and `f [N,F]` (f32); `render` also
//! reads a dynamics output (`x_next`/`f_next`) or input (`x_last`/`f_last`).

use std::path::{Path, PathBuf};

use hdvpd_runtime::atomic_file::check_target;
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::encode::bench::{bench_encode, synthetic_views, BenchRow};
use hdvpd_runtime::encode::files::{
    load_observations, read_skeleton_plan, save_observations, LoadedView,
};
use hdvpd_runtime::encode::{target_color, workspace_mask, Camera, Depth, Encoder};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::limits::{check_image_size, MAX_CAMERAS};
use hdvpd_runtime::metrics::{score_frame, FrameMasks};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::bench::{bench_render, encoded_scene};
use hdvpd_runtime::render::image::prepare_ply;
use hdvpd_runtime::render::{Renderer, RgbImage, DEFAULT_GRID_CELLS};
use hdvpd_runtime::Weights;

use crate::alloc_counter::allocations;

use crate::state::{check_particles, load_state, prepare_state, CliResult, State};

fn encode_dir(
    enc: &mut Encoder,
    pool: &ThreadPool,
    views: &[LoadedView],
    n: usize,
    seed: u64,
) -> CliResult<State> {
    let obs: Vec<_> = views.iter().map(LoadedView::observation).collect();
    let mut x = vec![[0f32; 3]; n];
    let mut f = vec![0f32; n * enc.feature_dim()];
    enc.encode(pool, &obs, seed, &mut x, &mut f)?;
    Ok(State { x, f })
}

fn max_size(views: &[LoadedView]) -> (usize, usize) {
    views.iter().fold((8, 8), |(h, w), v| {
        (h.max(v.camera.height), w.max(v.camera.width))
    })
}

/// `hdvpd synth-obs`: writes synthetic views of the table-top rig.
pub fn synth_obs(output: &Path, cameras: usize, height: usize, width: usize) -> CliResult {
    if cameras == 0 || cameras > MAX_CAMERAS {
        return Err(format!("--cameras {cameras}: need 1..={MAX_CAMERAS}").into());
    }
    check_image_size("synth-obs", height, width)?;
    let views = synthetic_views(cameras, height, width);
    let refs: Vec<(Camera, &[u8], &[f32])> = views
        .iter()
        .map(|v| (v.camera, &v.rgb[..], &v.depth[..]))
        .collect();
    save_observations(output, &refs)?;
    println!(
        "synth-obs: {cameras} cameras {height}×{width} -> {}",
        output.display()
    );
    Ok(())
}

/// `hdvpd encode`: observation directory → particle state (+ optional PLY).
pub fn encode(
    weights: &Path,
    obs: &Path,
    particles: usize,
    seed: u64,
    threads: usize,
    output: &Path,
    ply: Option<&Path>,
) -> CliResult {
    check_particles(particles, 1)?;
    for p in std::iter::once(output).chain(ply) {
        check_target(p).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    let w = Weights::load(weights)?;
    let views = load_observations(obs)?;
    let (h, wd) = max_size(&views);
    let pool = ThreadPool::try_new(threads)?;
    let mut enc = Encoder::try_new(&w, h, wd, views.len(), particles, pool.threads())?;
    let t = std::time::Instant::now();
    let s = encode_dir(&mut enc, &pool, &views, particles, seed)?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let fdim = w.config().feature_dim;
    // Both outputs are written and synced before either replaces an old file.
    let state = prepare_state(output, &s, fdim)?;
    let cloud = ply
        .map(|p| prepare_ply(p, &s.x, &s.f, fdim, None))
        .transpose()?;
    state.commit()?;
    if let Some(c) = cloud {
        c.commit()?;
    }
    println!(
        "encode: {} cameras -> {particles} particles in {ms:.0} ms (cold) -> {}",
        views.len(),
        output.display()
    );
    Ok(())
}

/// Renders `state` from `cam`; returns (RGB image, depth image colour-mapped).
fn render_images(
    r: &mut Renderer,
    pool: &ThreadPool,
    cam: &Camera,
    s: &State,
) -> CliResult<(RgbImage, RgbImage, Vec<f32>)> {
    let (h, w) = (cam.height, cam.width);
    let mut rgb = vec![0f32; h * w * 3];
    let mut depth = vec![0f32; h * w];
    r.render(pool, cam, &s.x, &s.f, &mut rgb, &mut depth)?;
    let img = RgbImage::from_f32(w, h, &rgb)?;
    let dimg = RgbImage::from_depth(w, h, &depth, 0.1, 2.0);
    Ok((img, dimg, depth))
}

/// Ground truth of a view as it is scored (`target_color`: white where depth is
/// invalid) and its depth colour-mapped.
fn gt_images(v: &LoadedView, max_depth: f32) -> CliResult<(RgbImage, RgbImage)> {
    let (h, w) = (v.camera.height, v.camera.width);
    let d: Vec<f32> = v.depth_mm.iter().map(|&z| z as f32 * 1e-3).collect();
    if v.rgb.len() != h * w * 3 || d.len() != h * w {
        return Err(format!("view {h}×{w}: RGB or depth has the wrong size").into());
    }
    let target: Vec<f32> = (0..h * w)
        .flat_map(|i| target_color(&v.rgb, d[i], i, max_depth))
        .collect();
    Ok((
        RgbImage::from_f32(w, h, &target)?,
        RgbImage::from_depth(w, h, &d, 0.1, 2.0),
    ))
}

/// `hdvpd render`: a state seen by camera `camera` of `obs`, as a strip
/// [prediction | ground truth | predicted depth | ground-truth depth], scored with
/// `hdvpd_runtime::metrics` (docs/model.md "Metrics"; an observation directory has no
/// object ids, so there is no moving-object score).
pub fn render(
    weights: &Path,
    state: &Path,
    obs: &Path,
    camera: usize,
    threads: usize,
    output: &Path,
) -> CliResult {
    check_target(output).map_err(|e| format!("{}: {e}", output.display()))?;
    let w = Weights::load(weights)?;
    let e = w.config().encoder.clone();
    let s = load_state(state, w.config().feature_dim)?;
    let views = load_observations(obs)?;
    let v = views
        .get(camera)
        .ok_or_else(|| format!("camera {camera} not in {} cameras", views.len()))?;
    let pool = ThreadPool::try_new(threads)?;
    let mut r = Renderer::try_new(&w, s.x.len(), pool.threads(), DEFAULT_GRID_CELLS)?;
    let t = std::time::Instant::now();
    let (img, dimg, _) = render_images(&mut r, &pool, &v.camera, &s)?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let (gt, gtd) = gt_images(v, e.max_depth)?;
    let masks = FrameMasks {
        width: v.camera.width,
        height: v.camera.height,
        workspace: workspace_mask(
            &v.camera,
            Depth::Millimeters(&v.depth_mm),
            e.max_depth,
            e.workspace_min,
            e.workspace_max,
        )?,
        moving: None,
    };
    let scores = score_frame(&img.to_f32(), &gt.to_f32(), &masks)?;
    RgbImage::grid(&[vec![&img, &gt, &dimg, &gtd]])?.write_png(output)?;
    println!(
        "render: {} particles, camera {camera} {}×{} in {ms:.0} ms -> {}",
        s.x.len(),
        v.camera.height,
        v.camera.width,
        output.display()
    );
    println!("  PSNR / SSIM: {}", scores.summary());
    Ok(())
}

/// `hdvpd rollout`: encode two timesteps, roll the dynamics along a skeleton plan and
/// render every state from camera 0 into one PNG (a row per timestep), plus a PLY of
/// the last state.
#[allow(clippy::too_many_arguments)]
pub fn rollout(
    weights: &Path,
    obs_prev: &Path,
    obs_last: &Path,
    plan: &Path,
    particles: usize,
    seed: u64,
    threads: usize,
    output: &Path,
) -> CliResult {
    let ply: PathBuf = output.with_extension("ply");
    if ply == output {
        return Err(format!(
            "{}: the output PNG needs another extension than .ply (the PLY goes beside it)",
            output.display()
        )
        .into());
    }
    for p in [output, &ply] {
        check_target(p).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    let w = Weights::load(weights)?;
    let fdim = w.config().feature_dim;
    check_particles(particles, w.config().min_particles())?;
    let skel = read_skeleton_plan(plan)?;
    if skel.len() < 3 {
        return Err("the plan needs at least 3 skeletons (T−2, T−1, one step)".into());
    }
    let (vp, vl) = (load_observations(obs_prev)?, load_observations(obs_last)?);
    let (h, wd) = max_size(&vp);
    let (hl, wl) = max_size(&vl);
    let (h, wd) = (h.max(hl), wd.max(wl));
    let pool = ThreadPool::try_new(threads)?;
    let mut enc = Encoder::try_new(&w, h, wd, vp.len().max(vl.len()), particles, pool.threads())?;
    let mut rt = Dynamics::new(&w, particles, pool.threads())?;
    let mut r = Renderer::try_new(&w, particles, pool.threads(), DEFAULT_GRID_CELLS)?;
    let mut prev = encode_dir(&mut enc, &pool, &vp, particles, seed)?;
    let mut last = encode_dir(&mut enc, &pool, &vl, particles, seed.wrapping_add(1))?;
    let cam = vl[0].camera;
    let (gt, gtd) = gt_images(&vl[0], w.config().encoder.max_depth)?;
    let mut rows = vec![];
    let (img, dimg, _) = render_images(&mut r, &pool, &cam, &last)?;
    rows.push((img, dimg));
    let mut next = State::zeros(particles, fdim);
    for step in 0..skel.len() - 2 {
        let skeletons = [skel[step], skel[step + 1], skel[step + 2]];
        let input = State::step_input(&prev, &last, &skeletons);
        rt.step(
            &input,
            AnchorChoice::Seeded(seed.wrapping_add(100 + step as u64)),
            &mut next.x,
            &mut next.f,
        )?;
        let (img, dimg, _) = render_images(&mut r, &pool, &cam, &next)?;
        rows.push((img, dimg));
        std::mem::swap(&mut prev, &mut last);
        std::mem::swap(&mut last, &mut next);
    }
    let grid: Vec<Vec<&RgbImage>> = rows
        .iter()
        .enumerate()
        .map(|(i, (a, b))| {
            if i == 0 {
                vec![a, b, &gt, &gtd]
            } else {
                vec![a, b]
            }
        })
        .collect();
    let png = RgbImage::grid(&grid)?.prepare_png(output)?;
    let cloud = prepare_ply(&ply, &last.x, &last.f, fdim, None)?;
    png.commit()?;
    cloud.commit()?;
    println!(
        "rollout: {} steps of {particles} particles -> {} (+ {})",
        skel.len() - 2,
        output.display(),
        ply.display()
    );
    Ok(())
}

/// `hdvpd bench --stage encode|render`: the table of docs/perf-vision.md.
pub fn bench(
    stage: &str,
    weights: &Path,
    threads: usize,
    iterations: usize,
    json: bool,
    precision: MatmulPrecision,
    transmittance_cutoff: f32,
) -> CliResult {
    let w = Weights::load(weights)?;
    let pool = ThreadPool::try_new(threads)?;
    let count = || allocations();
    let mut rows: Vec<BenchRow> = Vec::new();
    match stage {
        "encode" => {
            for (h, wd) in [(240, 320), (480, 640)] {
                rows.push(bench_encode(
                    &pool, &w, 2, h, wd, 65536, iterations, precision, &count,
                )?);
                print_set_row(rows.last().expect("row"), json, rows.len() == 1, "");
            }
        }
        "render" => {
            let (x, f) = encoded_scene(&pool, &w, 131072)?;
            for (h, wd) in [(120, 160), (480, 640)] {
                rows.push(bench_render(
                    &pool,
                    &w,
                    &x,
                    &f,
                    h,
                    wd,
                    iterations,
                    transmittance_cutoff,
                    &count,
                )?);
                print_set_row(
                    rows.last().expect("row"),
                    json,
                    rows.len() == 1,
                    &format!("\"transmittance_cutoff\":{transmittance_cutoff}"),
                );
            }
        }
        other => {
            return Err(format!(
                "unknown stage `{other}` (dynamics, encode, render, control, plan)"
            )
            .into())
        }
    }
    Ok(())
}

/// [`print_row`] with, in JSON, the kernel set the kernels ran (`kernel_set`, first
/// key) and the stage's own settings (`extra`: `"key":value` pairs, or empty).
fn print_set_row(r: &BenchRow, json: bool, header: bool, extra: &str) {
    if json {
        let row = r.to_json();
        let fields = row.strip_prefix('{').expect("a JSON object");
        let set = hdvpd_runtime::kernels::KernelSet::best().name();
        let sep = if extra.is_empty() { "" } else { "," };
        println!("{{\"kernel_set\":\"{set}\"{sep}{extra},{fields}");
        return;
    }
    print_row(r, json, header);
}

fn print_row(r: &BenchRow, json: bool, header: bool) {
    if json {
        println!("{}", r.to_json());
        return;
    }
    if header {
        println!(
            "{:>7} {:>4} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>8} {:>7}",
            "stage",
            "cams",
            "size",
            "particles",
            "p50 ms",
            "p99 ms",
            "cpu ms",
            "allocs",
            "GFLOP",
            "GFLOP/s"
        );
    }
    println!(
        "{:>7} {:>4} {:>9} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>7} {:>8.2} {:>7.1}",
        r.stage,
        r.cameras,
        format!("{}x{}", r.height, r.width),
        r.particles,
        r.p50_ms,
        r.p99_ms,
        r.cpu_ms_per_call,
        r.allocs_per_call,
        r.flops as f64 / 1e9,
        r.gflops
    );
}

/// The vision subcommands (flattened into `hdvpd`'s command list).
#[derive(clap::Subcommand)]
pub enum VisionCommand {
    /// Write synthetic RGB-D views of a table-top scene as an observation directory.
    SynthObs {
        #[arg(long)]
        output: PathBuf,
        #[arg(long, default_value_t = 2)]
        cameras: usize,
        #[arg(long, default_value_t = 240)]
        height: usize,
        #[arg(long, default_value_t = 320)]
        width: usize,
    },
    /// Observation directory (cameras.json + PNGs) → particle state (safetensors x, f).
    Encode {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        obs: PathBuf,
        #[arg(long, default_value_t = 65536)]
        particles: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[arg(long)]
        output: PathBuf,
        /// Also write the particles as a PLY point cloud.
        #[arg(long)]
        ply: Option<PathBuf>,
    },
    /// Render a particle state from a camera of an observation directory: PNG strip
    /// [prediction | ground truth | predicted depth | ground-truth depth].
    Render {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        state: PathBuf,
        #[arg(long)]
        obs: PathBuf,
        #[arg(long, default_value_t = 0)]
        camera: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[arg(long)]
        output: PathBuf,
    },
    /// Predict a plan's outcome. With --episode: encode two timesteps of a recorded
    /// episode, roll the dynamics along its skeleton, write ground truth / prediction /
    /// static baseline per camera and step into the --output folder (rollout.png,
    /// frames/{truth,model,static,masks}_c{camera}_t{step}.png, rollout.jsonl) and
    /// print per-step latency and PSNR / SSIM on workspace, moving-object and
    /// full-frame pixels (docs/model.md "Metrics"). With --obs-prev/--obs-last/
    /// --plan: observation folders and a skeleton plan (JSON); --output is one PNG (a
    /// row per timestep, camera 0) and the last state is saved as PLY beside it.
    Rollout {
        #[arg(long)]
        weights: PathBuf,
        /// An episode file (docs/data.md).
        #[arg(long, conflicts_with_all = ["obs_prev", "obs_last", "plan"])]
        episode: Option<PathBuf>,
        /// First input timestep of the episode.
        #[arg(long, default_value_t = 0, requires = "episode")]
        start: usize,
        /// Predicted steps (default: to the end of the episode).
        #[arg(long, requires = "episode")]
        horizon: Option<usize>,
        #[arg(long, required_unless_present = "episode")]
        obs_prev: Option<PathBuf>,
        #[arg(long, required_unless_present = "episode")]
        obs_last: Option<PathBuf>,
        #[arg(long, required_unless_present = "episode")]
        plan: Option<PathBuf>,
        /// Default: the model config's particle count with --episode, else 65536.
        #[arg(long)]
        particles: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Matmul arithmetic of the encoder and dynamics (with --episode): f32, or
        /// bf16 on AMX (Sapphire Rapids or later).
        #[arg(long, default_value = "f32")]
        precision: MatmulPrecision,
        /// With --episode: also render the two input steps from their own particles
        /// (the reconstruction), write them to frames/ and score them.
        #[arg(long, requires = "episode")]
        reconstruct: bool,
        /// With --episode: also score an evaluation-only upper baseline, the
        /// "object oracle": the last input's particles with each labelled object's
        /// particles moved rigidly by the object's true pose change (from the episode's
        /// evaluation-only ids and poses), everything else static. It measures what
        /// moving the objects is worth on the scores; it never enters the model.
        #[arg(long, requires = "episode")]
        object_oracle: bool,
        /// With --episode, a diagnostic: render every predicted state with its
        /// predicted positions and the last input's features (the rollout itself is
        /// unchanged), to measure how much of the prediction is motion (Δx) rather than
        /// recolouring (Δf).
        #[arg(long, requires = "episode")]
        features_carried: bool,
        /// With --episode: the renderer's early ray termination (docs/model.md
        /// "Early ray termination"; each colour channel within this of the exact
        /// composite); 0 renders exactly.
        #[arg(long, requires = "episode", default_value_t = hdvpd_runtime::render::DEFAULT_TRANSMITTANCE_CUTOFF)]
        transmittance_cutoff: f32,
        #[arg(long)]
        output: PathBuf,
    },
}

pub fn run(cmd: VisionCommand) -> CliResult {
    match cmd {
        VisionCommand::SynthObs {
            output,
            cameras,
            height,
            width,
        } => synth_obs(&output, cameras, height, width),
        VisionCommand::Encode {
            weights,
            obs,
            particles,
            seed,
            threads,
            output,
            ply,
        } => encode(
            &weights,
            &obs,
            particles,
            seed,
            threads,
            &output,
            ply.as_deref(),
        ),
        VisionCommand::Render {
            weights,
            state,
            obs,
            camera,
            threads,
            output,
        } => render(&weights, &state, &obs, camera, threads, &output),
        VisionCommand::Rollout {
            weights,
            episode,
            start,
            horizon,
            obs_prev,
            obs_last,
            plan,
            particles,
            seed,
            threads,
            precision,
            reconstruct,
            object_oracle,
            features_carried,
            transmittance_cutoff,
            output,
        } => match (episode, obs_prev, obs_last, plan) {
            (Some(episode), ..) => {
                crate::episode_rollout::rollout_episode(&crate::episode_rollout::EpisodeRollout {
                    weights: &weights,
                    episode: &episode,
                    start,
                    horizon,
                    particles,
                    seed,
                    threads,
                    precision,
                    reconstruct,
                    object_oracle,
                    features_carried,
                    transmittance_cutoff,
                    out_dir: &output,
                })
            }
            (None, Some(obs_prev), Some(obs_last), Some(plan)) => rollout(
                &weights,
                &obs_prev,
                &obs_last,
                &plan,
                particles.unwrap_or(65536),
                seed,
                threads,
                &output,
            ),
            _ => Err("rollout needs --episode, or --obs-prev, --obs-last and --plan".into()),
        },
    }
}
