//! `hdvpd edit`: scene editing in 3D on a recorded episode. Encode step `t`, select
//! an object's particles (by the episode's evaluation-only object ids, or by a box /
//! sphere), apply one edit (`hdvpd_runtime::plan::Edit`: move, rotate about z,
//! delete, duplicate), render original and edited from every camera at `t`, and with
//! `--horizon H` roll both forward along the episode's recorded skeletons and render
//! step `t + H`. Like the planner, the encoded step is both input states (the scene
//! at rest), so the particle counts of the two inputs agree after a delete or
//! duplicate.

use std::path::Path;

use hdvpd_data::Episode;
use hdvpd_runtime::atomic_file::{check_target, prepare, Prepared};
use hdvpd_runtime::encode::{Encoder, Observation};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::plan::{apply_edit, Edit, Planner, Region};
use hdvpd_runtime::render::image::prepare_ply;
use hdvpd_runtime::render::{Renderer, RgbImage, DEFAULT_GRID_CELLS};
use hdvpd_runtime::Weights;
use serde_json::json;

use crate::episode_frames::select_object;
use crate::episode_frames::{frames, target, Frame};
use crate::plan_cmd::render_view;
use crate::state::{check_particles, CliResult, State};

pub struct EditArgs<'a> {
    pub weights: &'a Path,
    pub episode: &'a Path,
    pub step: usize,
    /// Object name in the episode's metadata (`box`, `can`, …), when no region.
    pub object: Option<&'a str>,
    pub region: Option<Region>,
    pub edit: Edit,
    pub horizon: Option<usize>,
    pub particles: Option<usize>,
    pub seed: u64,
    pub threads: usize,
    pub output: &'a Path,
}

/// Per-pixel largest channel difference, as a grey image.
fn diff_image(a: &RgbImage, b: &RgbImage) -> RgbImage {
    let data = a
        .data
        .chunks_exact(3)
        .zip(b.data.chunks_exact(3))
        .flat_map(|(p, q)| {
            let d = (0..3).map(|k| p[k].abs_diff(q[k])).max().unwrap_or(0);
            [d; 3]
        })
        .collect();
    RgbImage {
        width: a.width,
        height: a.height,
        data,
    }
}

pub fn run(a: &EditArgs) -> CliResult {
    let out = a.output;
    if out.exists() && !out.is_dir() {
        return Err(format!("{}: --output must be a folder", out.display()).into());
    }
    let names = [
        "edit.png",
        "edit.json",
        "original.ply",
        "edited.ply",
        "rolled_original.ply",
        "rolled_edited.ply",
    ];
    let paths: Vec<_> = names.iter().map(|n| out.join(n)).collect();
    if out.exists() {
        for p in &paths {
            check_target(p).map_err(|e| format!("{}: {e}", p.display()))?;
        }
    }
    let w = Weights::load(a.weights)?;
    let config = w.config().clone();
    let fdim = config.feature_dim;
    let n = a.particles.unwrap_or(config.particles);
    check_particles(n, config.min_particles())?;
    let ep = Episode::open(a.episode)?;
    let steps = ep.steps();
    if a.step >= steps {
        return Err(format!("--step {}: the episode has {steps} steps", a.step).into());
    }
    if let Some(h) = a.horizon {
        if h == 0 || a.step.checked_add(h).is_none_or(|e| e >= steps) {
            return Err(format!(
                "--horizon {h}: the episode has {} steps after step {}",
                steps - 1 - a.step,
                a.step
            )
            .into());
        }
    }
    let pool = ThreadPool::try_new(a.threads)?;
    let (h, wd, cams) = (ep.height(), ep.width(), ep.cameras());
    let mut enc = Encoder::try_new(&w, h, wd, cams, n, pool.threads())?;
    let fr = frames(&ep, a.step)?;
    let obs: Vec<Observation> = fr.iter().map(Frame::observation).collect();
    let mut original = State::zeros(n, fdim);
    enc.encode(&pool, &obs, a.seed, &mut original.x, &mut original.f)?;
    let (selection, by) = match (a.region, a.object) {
        (Some(r), _) => (r.select(&original.x)?, format!("{r:?}")),
        (None, Some(name)) => select_object(&ep, a.step, &fr, &original.x, name)?,
        (None, None) => {
            return Err("give --object NAME, --select-box or --select-sphere".into());
        }
    };
    let mut edited = original.clone();
    apply_edit(&mut edited.x, &mut edited.f, fdim, &selection, &a.edit)?;
    let n_edited = edited.x.len();
    check_particles(n_edited, config.min_particles())
        .map_err(|e| format!("after the edit: {e}"))?;

    let capacity = n.max(n_edited);
    let mut renderer = Renderer::try_new(&w, capacity, pool.threads(), DEFAULT_GRID_CELLS)?;
    let mut rows: Vec<Vec<RgbImage>> = Vec::new();
    let mut changed = Vec::new();
    for f in &fr {
        let truth = RgbImage::from_f32(wd, h, &target(f, config.encoder.max_depth))?;
        let a_img = render_view(&mut renderer, &pool, &f.camera, &original.x, &original.f)?;
        let b_img = render_view(&mut renderer, &pool, &f.camera, &edited.x, &edited.f)?;
        let d = diff_image(&a_img, &b_img);
        changed.push(d.data.chunks_exact(3).filter(|p| p[0] > 8).count());
        rows.push(vec![truth, a_img, b_img, d]);
    }
    let mut rolled = None;
    if let Some(hz) = a.horizon {
        let mut planner = Planner::new(&w, capacity, 1, pool.threads())?;
        planner.set_seed(a.seed);
        let skel = ep.skeleton(a.step)?;
        let plan: Vec<_> = (a.step + 1..=a.step + hz)
            .map(|t| ep.skeleton(t))
            .collect::<Result<_, _>>()?;
        let mut finals = Vec::new();
        for s in [&original, &edited] {
            planner.set_state(&s.x, &s.f, &s.x, &s.f, [skel, skel])?;
            let (x, f) = planner.rollout_candidate(&plan)?;
            finals.push(State {
                x: x.to_vec(),
                f: f.to_vec(),
            });
        }
        for f in frames(&ep, a.step + hz)? {
            let truth = RgbImage::from_f32(wd, h, &target(&f, config.encoder.max_depth))?;
            let imgs: Vec<RgbImage> = finals
                .iter()
                .map(|s| render_view(&mut renderer, &pool, &f.camera, &s.x, &s.f))
                .collect::<CliResult<_>>()?;
            let d = diff_image(&imgs[0], &imgs[1]);
            let mut row = vec![truth];
            row.extend(imgs);
            row.push(d);
            rows.push(row);
        }
        rolled = Some(finals);
    }

    let refs: Vec<Vec<&RgbImage>> = rows.iter().map(|r| r.iter().collect()).collect();
    let grid = RgbImage::grid(&refs)?;
    let doc = json!({
        "episode": a.episode.display().to_string(),
        "step": a.step,
        "edit": format!("{:?}", a.edit),
        "selection": {"by": by, "particles": selection.len()},
        "particles": {"before": n, "after": n_edited},
        "changed_pixels_per_camera": changed,
        "horizon": a.horizon,
    });
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut prepared: Vec<Prepared> = vec![
        grid.prepare_png(&paths[0])?,
        prepare(&paths[1], |w| {
            w.write_all(serde_json::to_string_pretty(&doc)?.as_bytes())
        })
        .map_err(|e| format!("{}: {e}", paths[1].display()))?,
        prepare_ply(&paths[2], &original.x, &original.f, fdim, None)?,
        prepare_ply(&paths[3], &edited.x, &edited.f, fdim, None)?,
    ];
    if let Some(finals) = &rolled {
        for (s, p) in finals.iter().zip(&paths[4..]) {
            prepared.push(prepare_ply(p, &s.x, &s.f, fdim, None)?);
        }
    }
    for p in prepared {
        p.commit()?;
    }
    println!(
        "edit: {} step {}: {:?} on {} particles ({by}); {n} -> {n_edited} particles; changed pixels per camera {changed:?}",
        a.episode.display(),
        a.step,
        a.edit,
        selection.len()
    );
    println!(
        "  wrote {}/edit.png (per camera: truth | original | edited | difference{}), edit.json, original.ply, edited.ply{}",
        out.display(),
        if rolled.is_some() { "; then the same at step t+H, rolled forward" } else { "" },
        if rolled.is_some() { ", rolled_original.ply, rolled_edited.ply" } else { "" }
    );
    Ok(())
}
