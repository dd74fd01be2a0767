//! `hdvpd rollout --episode`: the main job on a recorded episode (docs/data.md format).
//! Encode the two input timesteps from every camera, roll the dynamics along the
//! episode's recorded skeleton (the robot's plan), render each predicted state from
//! every camera at that timestep's pose, and put it next to the ground truth and the
//! static baseline (the last input particles, not moved). Scores every rendering with
//! `hdvpd_runtime::metrics` (docs/model.md "Metrics": workspace, moving-object and
//! full-frame PSNR / SSIM); prints per-step latency and scores; writes one PNG strip,
//! every frame as its own PNG (`frames/`) and a JSONL log. With `reconstruct`, the
//! input steps are rendered from their own particles and scored too.
//!
//! Object motion: where the episode has the evaluation-only object ids and poses,
//! each object's particles are picked at the last input (as `hdvpd plan` picks them)
//! and, per predicted step, their median displacement (per axis) is logged beside the
//! object's true displacement since the last input — whether the dynamics moves what
//! the robot touches, which the pixel scores show only indirectly.
//!
//! Object oracle (`object_oracle`): an evaluation-only upper baseline scored beside
//! the model and static — the last input's particles with each labelled object's
//! particles moved rigidly by that object's true pose change, the rest (the arm
//! included) static. What moving the objects is worth on the scores; it reads the
//! evaluation-only labels and never enters the model.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use hdvpd_data::Episode;
use hdvpd_runtime::atomic_file::{check_target, prepare};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::encode::{depth_is_valid, workspace_mask, Camera, Depth, Encoder, Observation};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::metrics::{
    moved_objects, moving_object_mask, score_frame, FrameMasks, RegionSums, Scores,
};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::plan::median_in_place;
use hdvpd_runtime::render::{Renderer, RgbImage, DEFAULT_GRID_CELLS};
use hdvpd_runtime::Weights;

use crate::episode_frames::{frame, frames, target, Frame};
use crate::state::State;

use crate::state::CliResult;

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
    /// Also render and score the two input steps (the reconstruction).
    pub reconstruct: bool,
    /// Also score the object oracle (module docs); needs the evaluation-only labels.
    pub object_oracle: bool,
    /// Diagnostic: render every predicted state with its predicted positions and the
    /// last input's features (the rollout itself unchanged), to measure how much of a
    /// prediction's image is motion (Δx) rather than recolouring (Δf).
    pub features_carried: bool,
    /// The renderer's early-termination threshold (0 = exact).
    pub transmittance_cutoff: f32,
    pub out_dir: &'a Path,
}

/// The scoring regions of camera `c` at step `t` (docs/model.md "Metrics"): the
/// workspace pixels of the model's box, and the pixels of the objects that moved
/// between the last input step `t_ref` and `t` (evaluation-only ids and poses; `None`
/// where the episode has none).
fn masks(
    ep: &Episode,
    fr: &Frame,
    t: usize,
    t_ref: usize,
    c: usize,
    config: &hdvpd_runtime::ModelConfig,
) -> CliResult<FrameMasks> {
    let e = &config.encoder;
    let workspace = workspace_mask(
        &fr.camera,
        Depth::Meters(&fr.depth),
        e.max_depth,
        e.workspace_min,
        e.workspace_max,
    )?;
    let labels = (
        ep.object_ids(t, c)?,
        ep.object_ids(t_ref, c)?,
        ep.object_poses(t)?,
        ep.object_poses(t_ref)?,
        ep.meta().robot_id,
    );
    let moving = match labels {
        (Some(ids), Some(ids_ref), Some(poses), Some(poses_ref), Some(robot)) => {
            let moved = moved_objects(&poses_ref, &poses)?;
            Some(moving_object_mask(ids, ids_ref, &moved, robot)?)
        }
        _ => None,
    };
    Ok(FrameMasks {
        width: fr.camera.width,
        height: fr.camera.height,
        workspace,
        moving,
    })
}

/// The masks as an image: green = workspace pixel, red = moving-object pixel, blue =
/// valid depth outside the workspace box (seen, but no particle can be there); black =
/// invalid depth.
fn mask_image(m: &FrameMasks, fr: &Frame, max_depth: f32) -> RgbImage {
    let data = (0..m.width * m.height)
        .flat_map(|i| {
            let moving = m.moving.as_ref().is_some_and(|v| v[i]);
            let outside = !m.workspace[i] && depth_is_valid(fr.depth[i], max_depth);
            [moving, m.workspace[i], outside].map(|b| if b { 255 } else { 0 })
        })
        .collect();
    RgbImage {
        width: m.width,
        height: m.height,
        data,
    }
}

/// Mean over steps of a region's PSNR and SSIM (steps without pixels skipped).
#[derive(Default)]
struct Mean {
    psnr: (f64, usize),
    ssim: (f64, usize),
}

impl Mean {
    fn add(&mut self, s: &RegionSums) {
        if let (Some(p), Some(q)) = (s.psnr(), s.ssim()) {
            self.psnr = (self.psnr.0 + p, self.psnr.1 + 1);
            self.ssim = (self.ssim.0 + q, self.ssim.1 + 1);
        }
    }

    fn text(&self) -> String {
        if self.psnr.1 == 0 {
            return "–".into();
        }
        format!(
            "{:.2} dB / {:.3} ({} steps)",
            self.psnr.0 / self.psnr.1 as f64,
            self.ssim.0 / self.ssim.1 as f64,
            self.psnr.1
        )
    }
}

/// An object's particles at the last input, for the object-motion log.
struct TrackedObject {
    index: usize,
    name: String,
    particles: Vec<u32>,
    /// The object's pose at the last input: position (m) and quaternion (w, x, y, z).
    pose_ref: [f32; 7],
}

/// The object oracle's positions: `x_ref` with each object's particles moved by the
/// rigid motion from its pose at the last input to `poses[index]`
/// (`p_t + R_t R_ref^T (x - p_ref)`).
fn object_oracle_positions(
    objects: &[TrackedObject],
    poses: &[[f32; 7]],
    x_ref: &[[f32; 3]],
    out: &mut [[f32; 3]],
) {
    out.copy_from_slice(x_ref);
    for o in objects {
        let to = poses[o.index];
        for &i in &o.particles {
            out[i as usize] = hdvpd_data::pose::move_with(o.pose_ref, to, x_ref[i as usize]);
        }
    }
}

/// The objects the evaluation-only labels name, with their particles in `x` (encoded
/// from step `t_ref`); empty where the episode has no ids or poses.
fn tracked_objects(ep: &Episode, t_ref: usize, x: &[[f32; 3]]) -> CliResult<Vec<TrackedObject>> {
    let Some(poses) = ep.object_poses(t_ref)? else {
        return Ok(Vec::new());
    };
    if ep.object_ids(t_ref, 0)?.is_none() {
        return Ok(Vec::new());
    }
    let frames = frames(ep, t_ref)?;
    let mut out = Vec::new();
    for (index, name) in ep.meta().objects.iter().enumerate() {
        let (particles, _) = crate::episode_frames::object_particles(ep, t_ref, &frames, x, name)?;
        out.push(TrackedObject {
            index,
            name: name.clone(),
            particles,
            pose_ref: poses[index],
        });
    }
    Ok(out)
}

/// Per-axis median displacement of `sel`'s particles from `x_ref` to `x`.
fn median_displacement(
    sel: &[u32],
    x_ref: &[[f32; 3]],
    x: &[[f32; 3]],
    buf: &mut Vec<f32>,
) -> [f32; 3] {
    std::array::from_fn(|a| {
        buf.clear();
        buf.extend(sel.iter().map(|&i| x[i as usize][a] - x_ref[i as usize][a]));
        median_in_place(buf)
    })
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
    crate::state::check_particles(n, config.min_particles())?;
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
    let mut rt = Dynamics::new(&w, n, pool.threads())?;
    rt.set_matmul_precision(a.precision)?;
    let mut renderer = Renderer::try_new(&w, n, pool.threads(), DEFAULT_GRID_CELLS)?;
    renderer.set_transmittance_cutoff(a.transmittance_cutoff)?;
    let mut state = |t: usize, seed: u64| -> CliResult<(State, f64)> {
        let frames = frames(&ep, t)?;
        let obs: Vec<Observation> = frames.iter().map(Frame::observation).collect();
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

    let t_ref = a.start + 1;
    let objects = tracked_objects(&ep, t_ref, &last.x)?;
    if a.object_oracle && objects.is_empty() {
        return Err(format!(
            "{}: --object-oracle needs the episode's evaluation-only object ids and poses (docs/data.md)",
            a.episode.display()
        )
        .into());
    }
    // The diagnostics' states, only where asked for.
    let mut oracle_state = a.object_oracle.then(|| static_state.clone());
    let mut carried = a.features_carried.then(|| static_state.clone());
    let mut median_buf = Vec::new();
    let frames_dir = a.out_dir.join("frames");
    std::fs::create_dir_all(&frames_dir)?;
    let frame_png =
        |kind: &str, c: usize, t: usize| frames_dir.join(format!("{kind}_c{c}_t{t}.png"));
    // What the model can cover: per camera, the workspace pixels of the last input.
    for c in 0..cams {
        let fr = frame(&ep, t_ref, c)?;
        let m = masks(&ep, &fr, t_ref, t_ref, c, &config)?;
        let valid = fr
            .depth
            .iter()
            .filter(|&&z| depth_is_valid(z, max_depth))
            .count();
        let inside = m.workspace.iter().filter(|&&b| b).count();
        println!(
            "  camera {c}: workspace pixels {:.1} % of the frame; valid depth outside the workspace box {:.1} % of the frame (t={t_ref})",
            100.0 * inside as f64 / (h * wd) as f64,
            100.0 * (valid - inside) as f64 / (h * wd) as f64
        );
    }

    let mut rgb = vec![0f32; h * wd * 3];
    let mut depth = vec![0f32; h * wd];
    let mut render = |r: &mut Renderer, cam: &Camera, s: &State| -> CliResult<(Vec<f32>, f64)> {
        let t0 = Instant::now();
        r.render(&pool, cam, &s.x, &s.f, &mut rgb, &mut depth)?;
        Ok((rgb.clone(), ms(t0)))
    };
    let log_path = a.out_dir.join("rollout.jsonl");
    // The log is kept in memory and written with the strip at the end, atomically.
    let mut log = String::new();
    // Per camera: the model, and for predicted steps static and the object oracle.
    let camera_json = |per: &[(Scores, Option<Scores>, Option<Scores>)]| -> String {
        let items: Vec<String> = per
            .iter()
            .enumerate()
            .map(|(c, (m, st, or))| {
                let mut item = format!("{{\"camera\":{c},\"model\":{}", m.to_json());
                if let Some(st) = st {
                    item += &format!(",\"static\":{}", st.to_json());
                }
                if let Some(or) = or {
                    item += &format!(",\"object_oracle\":{}", or.to_json());
                }
                item + "}"
            })
            .collect();
        format!("[{}]", items.join(","))
    };

    // The input steps: ground truth always; with `reconstruct`, each input rendered
    // from its own particles and scored.
    for (t, s) in [(a.start, &prev), (a.start + 1, &last)] {
        let mut total = Scores::default();
        let mut per = Vec::new();
        let mut render_ms = 0.0;
        for c in 0..cams {
            let fr = frame(&ep, t, c)?;
            let gt = target(&fr, max_depth);
            RgbImage::from_f32(wd, h, &gt)?.write_png(&frame_png("truth", c, t))?;
            let m = masks(&ep, &fr, t, t_ref, c, &config)?;
            mask_image(&m, &fr, max_depth).write_png(&frame_png("masks", c, t))?;
            if a.reconstruct {
                let (img, r_ms) = render(&mut renderer, &fr.camera, s)?;
                render_ms += r_ms;
                let img = RgbImage::from_f32(wd, h, &img)?;
                img.write_png(&frame_png("model", c, t))?;
                let sc = score_frame(&img.to_f32(), &RgbImage::from_f32(wd, h, &gt)?.to_f32(), &m)?;
                total.add(&sc);
                per.push((sc, None, None));
            }
        }
        if a.reconstruct {
            println!(
                "  t={t} (input, reconstruction): render {cams} views {render_ms:.0} ms | {}",
                total.summary()
            );
            writeln!(
                &mut log,
                "{{\"t\":{t},\"kind\":\"input\",\"render_ms\":{render_ms:.3},\"model\":{},\"cameras\":{}}}",
                total.to_json(),
                camera_json(&per)
            )?;
        }
    }

    let mut next = State::zeros(n, fdim);
    // Per camera: rows ground truth / prediction / static; a column per predicted step.
    let mut rows: Vec<Vec<RgbImage>> = (0..3 * cams).map(|_| Vec::new()).collect();
    // model, static, object oracle
    let mut means: Vec<[Mean; 3]> = (0..3).map(|_| Default::default()).collect();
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
        // Diagnostic: render the predicted positions with the last input's features
        // (the rollout itself keeps its Δf: the features also carry its state).
        let shown = match carried.as_mut() {
            Some(c) => {
                c.x.copy_from_slice(&next.x);
                &*c
            }
            None => &next,
        };
        let (mut s_model, mut s_static, mut s_oracle, mut render_ms) =
            (Scores::default(), Scores::default(), Scores::default(), 0.0);
        let mut per = Vec::new();
        let poses = ep.object_poses(t)?;
        let oracle = match (oracle_state.as_mut(), poses.as_deref()) {
            (Some(o), Some(p)) => {
                object_oracle_positions(&objects, p, &static_state.x, &mut o.x);
                Some(&*o)
            }
            _ => None,
        };
        for c in 0..cams {
            let fr = frame(&ep, t, c)?;
            let gt = target(&fr, max_depth);
            let m = masks(&ep, &fr, t, t_ref, c, &config)?;
            let (pred, r_ms) = render(&mut renderer, &fr.camera, shown)?;
            let (base, _) = render(&mut renderer, &fr.camera, &static_state)?;
            render_ms += r_ms;
            let [gt, pred, base] = [&gt, &pred, &base].map(|v| RgbImage::from_f32(wd, h, v));
            let (gt, pred, base) = (gt?, pred?, base?);
            let gt_f = gt.to_f32();
            let sm = score_frame(&pred.to_f32(), &gt_f, &m)?;
            let ss = score_frame(&base.to_f32(), &gt_f, &m)?;
            s_model.add(&sm);
            s_static.add(&ss);
            let so = match oracle {
                Some(o) => {
                    let (img, _) = render(&mut renderer, &fr.camera, o)?;
                    let img = RgbImage::from_f32(wd, h, &img)?;
                    img.write_png(&frame_png("oracle", c, t))?;
                    let so = score_frame(&img.to_f32(), &gt_f, &m)?;
                    s_oracle.add(&so);
                    Some(so)
                }
                None => None,
            };
            per.push((sm, Some(ss), so));
            mask_image(&m, &fr, max_depth).write_png(&frame_png("masks", c, t))?;
            for (row, (kind, img)) in [("truth", gt), ("model", pred), ("static", base)]
                .into_iter()
                .enumerate()
            {
                img.write_png(&frame_png(kind, c, t))?;
                rows[3 * c + row].push(img);
            }
        }
        for (mean, sc) in means.iter_mut().zip([&s_model, &s_static, &s_oracle]) {
            for (slot, (_, r)) in mean.iter_mut().zip(sc.regions()) {
                slot.add(&r);
            }
        }
        println!("  t={t}: dynamics {dyn_ms:.1} ms, render {cams} views {render_ms:.0} ms");
        println!("    model:  {}", s_model.summary());
        println!("    static: {}", s_static.summary());
        if oracle.is_some() {
            println!("    object oracle: {}", s_oracle.summary());
        }
        // Object motion since the last input: true (pose) and predicted (particles).
        let mut motion = Vec::new();
        let mut line = Vec::new();
        for o in &objects {
            let Some(p) = poses.as_ref().map(|p| p[o.index]) else {
                continue;
            };
            let truth: [f32; 3] = std::array::from_fn(|i| p[i] - o.pose_ref[i]);
            let model = if o.particles.is_empty() {
                None
            } else {
                Some(median_displacement(
                    &o.particles,
                    &static_state.x,
                    &next.x,
                    &mut median_buf,
                ))
            };
            let norm = |v: &[f32; 3]| 100.0 * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            let v3 = |v: &[f32; 3]| format!("[{:.5},{:.5},{:.5}]", v[0], v[1], v[2]);
            motion.push(format!(
                "{{\"object\":\"{}\",\"particles\":{},\"true_m\":{},\"model_m\":{}}}",
                o.name,
                o.particles.len(),
                v3(&truth),
                model.as_ref().map_or("null".to_string(), v3)
            ));
            line.push(match model {
                Some(m) => format!("{} {:.1} cm (model {:.1})", o.name, norm(&truth), norm(&m)),
                None => format!("{} {:.1} cm (no particles)", o.name, norm(&truth)),
            });
        }
        if !line.is_empty() {
            println!("    objects moved since t={t_ref}: {}", line.join(", "));
        }
        let mut extra_json = if oracle.is_some() {
            format!(",\"object_oracle\":{}", s_oracle.to_json())
        } else {
            String::new()
        };
        if a.features_carried {
            // Marks the model scores as the positions-only diagnostic's.
            extra_json += ",\"positions_only\":true";
        }
        writeln!(
            &mut log,
            "{{\"t\":{t},\"kind\":\"predicted\",\"dynamics_ms\":{dyn_ms:.3},\"render_ms\":{render_ms:.3},\"model\":{},\"static\":{}{extra_json},\"cameras\":{},\"objects\":[{}]}}",
            s_model.to_json(),
            s_static.to_json(),
            camera_json(&per),
            motion.join(",")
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
        "  mean over {horizon} predicted steps (PSNR / SSIM; all cameras pooled per step); dynamics step median {:.1} ms",
        step_ms[step_ms.len() / 2]
    );
    for (i, region) in ["workspace", "moving", "full"].iter().enumerate() {
        // `regions()` order: full, workspace, moving.
        let j = [1, 2, 0][i];
        let oracle = if a.object_oracle {
            format!(", object oracle {}", means[2][j].text())
        } else {
            String::new()
        };
        println!(
            "    {region:>9}: model {}, static {}{oracle}",
            means[0][j].text(),
            means[1][j].text()
        );
    }
    println!(
        "  wrote {} (per camera: ground truth / prediction / static, one column per step), {}/{{truth,model,static,masks}}_c{{camera}}_t{{step}}.png and {}",
        png.display(),
        frames_dir.display(),
        log_path.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() < 1e-6)
    }

    #[test]
    fn the_object_oracle_moves_only_the_objects_particles_rigidly() {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let objects = [TrackedObject {
            index: 1,
            name: "box".into(),
            particles: vec![0, 2],
            // at (1, 0, 0), rotated 90° about z
            pose_ref: [1.0, 0.0, 0.0, h, 0.0, 0.0, h],
        }];
        // Object 1 moves to (1, 1, 0) with its rotation undone.
        let poses = [[9.0; 7], [1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0]];
        let x_ref = [[1.0, 0.1, 0.0], [5.0, 5.0, 5.0], [1.0, 0.0, 0.2]];
        let mut out = [[0.0; 3]; 3];
        object_oracle_positions(&objects, &poses, &x_ref, &mut out);
        // (0, 0.1, 0) from the centre in the world = (0.1, 0, 0) in the body frame.
        assert!(close(out[0], [1.1, 1.0, 0.0]), "{:?}", out[0]);
        assert_eq!(out[1], x_ref[1]);
        assert!(close(out[2], [1.0, 1.0, 0.2]), "{:?}", out[2]);
        // The same pose at both steps leaves every particle where it was.
        object_oracle_positions(&objects, &[[0.0; 7], objects[0].pose_ref], &x_ref, &mut out);
        assert!((0..3).all(|i| close(out[i], x_ref[i])));
    }
}
