//! `hdvpd inspect --dataset DIR`: dataset inspection with the model's loss (the
//! paper's appendix "Dataset inspection"). Every snippet (2 input steps + K predicted
//! steps; windows of `2 + K` steps every `stride`) is encoded, rolled along its
//! recorded skeletons and rendered from every camera; every frame (camera × step:
//! the inputs reconstructed, then the predicted steps) is compared with the frame as
//! the trainer scores it (`target_color`): its mean MSE (the training loss) and its
//! largest MSE over 16 × 16-pixel tiles, so that a fault covering a small part of an
//! image is not averaged away. Data the model cannot explain
//! — a miscalibrated camera, a wrong exposure, an object that appears from nowhere —
//! scores far above the rest.
//!
//! Frames are compared per camera and kind (a wrist camera's loss is naturally
//! higher than a fixed overhead camera's, a prediction's than a reconstruction's): a
//! frame's robust z-score is `(tile-max MSE − median) / MAD` over all frames of the
//! same camera and kind. A snippet's **score is its worst frame's z**
//! (one bad image must not be averaged away by the good ones); that frame (camera,
//! step, input or predicted) is the reason column. Outlier threshold: `median + k ·
//! MAD` over the snippet scores, MAD scaled by 1.4826 (the standard deviation for
//! normal data), k = 3 by default. Outliers are ranked by score, each with a
//! thumbnail (truth | prediction) of its worst frame; the mean MSE of the snippet
//! (the training loss) is reported beside it.

use std::path::Path;

use hdvpd_data::{Dataset, Episode, SnippetSpec};
use hdvpd_runtime::atomic_file::{check_target, prepare, Prepared};
use hdvpd_runtime::dynamics::{AnchorChoice, Dynamics};
use hdvpd_runtime::encode::{Encoder, Observation};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::render::{Renderer, RgbImage, DEFAULT_GRID_CELLS};
use hdvpd_runtime::Weights;
use serde_json::json;

use crate::episode_frames::{frames, target, Frame};
use crate::plan_cmd::render_view;
use crate::state::{check_particles, CliResult, State};

pub struct InspectArgs<'a> {
    pub weights: &'a Path,
    pub dataset: &'a Path,
    pub output: &'a Path,
    /// A split name, or `all` (every episode of the manifest).
    pub split: &'a str,
    pub predicted: usize,
    pub stride: usize,
    pub max_snippets: Option<usize>,
    pub k: f64,
    pub thumbnails: usize,
    pub particles: Option<usize>,
    pub seed: u64,
    pub threads: usize,
}

/// One frame's loss inside a snippet.
#[derive(Clone, Copy)]
struct Cell {
    step: usize,
    camera: usize,
    input: bool,
    /// Mean over the frame (the training loss).
    mean: f64,
    /// Largest tile MSE ([`tile_max_mse`]): what the z-scores compare.
    mse: f64,
}

struct SnippetLoss {
    episode: usize,
    start: usize,
    /// Mean frame MSE (the training loss).
    loss: f64,
    cells: Vec<Cell>,
    /// The worst frame (by per-camera z) and its z: the snippet's score.
    worst: Cell,
    score: f64,
}

fn mse(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        / a.len().max(1) as f64
}

/// Side of the tiles of [`tile_max_mse`] (pixels).
pub const TILE: usize = 16;

/// The largest MSE over the frame's `TILE × TILE` tiles (RGB `[H·W·3]`): a fault that
/// covers a small part of the image (an object from nowhere) is not averaged away by
/// the rest of the frame.
pub fn tile_max_mse(a: &[f32], b: &[f32], width: usize, height: usize) -> f64 {
    let mut best = 0f64;
    for ty in (0..height).step_by(TILE) {
        for tx in (0..width).step_by(TILE) {
            let (mut sum, mut count) = (0f64, 0usize);
            for y in ty..(ty + TILE).min(height) {
                for x in tx..(tx + TILE).min(width) {
                    for k in 0..3 {
                        let i = 3 * (y * width + x) + k;
                        sum += ((a[i] - b[i]) as f64).powi(2);
                        count += 1;
                    }
                }
            }
            best = best.max(sum / count.max(1) as f64);
        }
    }
    best
}

/// Median and scaled MAD.
pub fn median_mad(v: &[f64]) -> (f64, f64) {
    let med = |s: &mut Vec<f64>| -> f64 {
        s.sort_by(f64::total_cmp);
        let n = s.len();
        if n == 0 {
            f64::NAN
        } else if n % 2 == 1 {
            s[n / 2]
        } else {
            0.5 * (s[n / 2 - 1] + s[n / 2])
        }
    };
    let m = med(&mut v.to_vec());
    let mad = med(&mut v.iter().map(|x| (x - m).abs()).collect());
    (m, 1.4826 * mad)
}

/// A histogram of `values` (20 bins) with a red line at `threshold`.
fn histogram(values: &[f64], threshold: f64) -> RgbImage {
    let (w, h, m) = (480usize, 240usize, 16usize);
    let mut img = RgbImage {
        width: w,
        height: h,
        data: vec![255; w * h * 3],
    };
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max)
        .max(threshold);
    if !(lo.is_finite() && hi.is_finite()) {
        return img;
    }
    let span = (hi - lo).max(1e-12);
    let bins = 20;
    let mut count = vec![0usize; bins];
    for &v in values {
        count[(((v - lo) / span * bins as f64) as usize).min(bins - 1)] += 1;
    }
    let top = *count.iter().max().unwrap_or(&1) as f64;
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        if x < w && y < h {
            img.data[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&c);
        }
    };
    let bw = (w - 2 * m) / bins;
    for (b, &c) in count.iter().enumerate() {
        let bh = ((h - 2 * m) as f64 * c as f64 / top) as usize;
        for x in m + b * bw + 1..m + (b + 1) * bw {
            for y in h - m - bh..h - m {
                put(x, y, [60, 90, 200]);
            }
        }
    }
    let tx = m + (((threshold - lo) / span) * (bins * bw) as f64) as usize;
    for y in m..h - m {
        for dx in 0..2 {
            put(tx + dx, y, [220, 30, 30]);
        }
    }
    for x in m..w - m {
        put(x, h - m, [0, 0, 0]);
    }
    img
}

pub fn run(a: &InspectArgs) -> CliResult {
    if !(a.k.is_finite() && a.k >= 0.0) {
        return Err(format!("--k {}: must be finite and ≥ 0", a.k).into());
    }
    if a.predicted == 0 {
        return Err("--predicted 0: need at least one predicted step".into());
    }
    let out = a.output;
    if out.exists() && !out.is_dir() {
        return Err(format!("{}: --output must be a folder", out.display()).into());
    }
    let json_path = out.join("inspect.json");
    let hist_path = out.join("histogram.png");
    if out.exists() {
        for p in [&json_path, &hist_path] {
            check_target(p).map_err(|e| format!("{}: {e}", p.display()))?;
        }
    }
    let ds = Dataset::open(a.dataset)?;
    let episodes: Vec<usize> = if a.split == "all" {
        (0..ds.manifest().episodes.len()).collect()
    } else {
        ds.split(a.split)?
    };
    let len = 2 + a.predicted;
    let spec = SnippetSpec::new(len, a.stride)?;
    let mut snippets: Vec<(usize, usize)> = episodes
        .iter()
        .flat_map(|&e| {
            spec.starts(ds.manifest().episodes[e].steps)
                .map(move |s| (e, s))
        })
        .collect();
    if let Some(m) = a.max_snippets {
        snippets.truncate(m);
    }
    if snippets.is_empty() {
        return Err(format!(
            "{}: no snippet of {len} steps in split `{}`",
            a.dataset.display(),
            a.split
        )
        .into());
    }
    let w = Weights::load(a.weights)?;
    let config = w.config().clone();
    let n = a.particles.unwrap_or(config.particles);
    check_particles(n, config.min_particles())?;
    let fdim = config.feature_dim;
    let max_depth = config.encoder.max_depth;
    let pool = ThreadPool::try_new(a.threads)?;
    let mut rt = Dynamics::new(&w, n, pool.threads())?;
    let mut renderer = Renderer::try_new(&w, n, pool.threads(), DEFAULT_GRID_CELLS)?;
    // Encoders are sized per image size / camera count (datasets may mix them).
    let mut encoders: Vec<((usize, usize, usize), Encoder)> = Vec::new();

    let mut losses: Vec<SnippetLoss> = Vec::new();
    let mut open: Option<(usize, Episode)> = None;
    let total = snippets.len();
    for (i, &(e, start)) in snippets.iter().enumerate() {
        eprint!("\rinspect: snippet {}/{total}", i + 1);
        if open.as_ref().is_none_or(|(oe, _)| *oe != e) {
            open = Some((e, ds.episode(e)?));
        }
        let ep = &open.as_ref().expect("opened").1;
        let key = (ep.height(), ep.width(), ep.cameras());
        let enc_i = match encoders.iter().position(|(k, _)| *k == key) {
            Some(j) => j,
            None => {
                let enc = Encoder::try_new(&w, key.0, key.1, key.2, n, pool.threads())?;
                encoders.push((key, enc));
                encoders.len() - 1
            }
        };
        let enc = &mut encoders[enc_i].1;
        let mut states = Vec::new();
        for t in [start, start + 1] {
            let fr = frames(ep, t)?;
            let obs: Vec<Observation> = fr.iter().map(Frame::observation).collect();
            let mut s = State::zeros(n, fdim);
            enc.encode(
                &pool,
                &obs,
                a.seed.wrapping_add(t as u64),
                &mut s.x,
                &mut s.f,
            )?;
            states.push(s);
        }
        let mut cells = Vec::new();
        let score =
            |renderer: &mut Renderer, s: &State, t: usize, input: bool| -> CliResult<Vec<Cell>> {
                let mut v = Vec::new();
                for (c, fr) in frames(ep, t)?.iter().enumerate() {
                    let img = render_view(renderer, &pool, &fr.camera, &s.x, &s.f)?.to_f32();
                    let truth = target(fr, max_depth);
                    v.push(Cell {
                        step: t,
                        camera: c,
                        input,
                        mean: mse(&img, &truth),
                        mse: tile_max_mse(&img, &truth, fr.camera.width, fr.camera.height),
                    });
                }
                Ok(v)
            };
        for (j, s) in states.iter().enumerate() {
            cells.extend(score(&mut renderer, s, start + j, true)?);
        }
        for k in 0..a.predicted {
            let t = start + 2 + k;
            let skeletons = [ep.skeleton(t - 2)?, ep.skeleton(t - 1)?, ep.skeleton(t)?];
            let mut next = State::zeros(n, fdim);
            let (prev, last) = (&states[states.len() - 2], &states[states.len() - 1]);
            rt.step(
                &State::step_input(prev, last, &skeletons),
                AnchorChoice::Seeded(a.seed.wrapping_add(100 + t as u64)),
                &mut next.x,
                &mut next.f,
            )?;
            cells.extend(score(&mut renderer, &next, t, false)?);
            states.push(next);
        }
        let loss = cells.iter().map(|c| c.mean).sum::<f64>() / cells.len() as f64;
        losses.push(SnippetLoss {
            episode: e,
            start,
            loss,
            worst: cells[0],
            score: 0.0,
            cells,
        });
    }
    eprintln!();

    // Per camera and kind (reconstructed input / predicted: a prediction's loss is
    // naturally higher): median and MAD of the frame losses; a snippet scores its
    // worst frame's z.
    let cameras = losses
        .iter()
        .flat_map(|l| l.cells.iter().map(|c| c.camera + 1))
        .max()
        .unwrap_or(0);
    let per_camera: Vec<[(f64, f64); 2]> = (0..cameras)
        .map(|c| {
            [true, false].map(|input| {
                let v: Vec<f64> = losses
                    .iter()
                    .flat_map(|l| {
                        l.cells
                            .iter()
                            .filter(|x| x.camera == c && x.input == input)
                            .map(|x| x.mse)
                    })
                    .collect();
                median_mad(&v)
            })
        })
        .collect();
    let z = |c: &Cell| {
        let (m, mad) = per_camera[c.camera][usize::from(!c.input)];
        (c.mse - m) / mad.max(1e-12)
    };
    for l in &mut losses {
        let worst = *l
            .cells
            .iter()
            .max_by(|x, y| z(x).total_cmp(&z(y)))
            .expect("cells");
        l.worst = worst;
        l.score = z(&worst);
    }
    let values: Vec<f64> = losses.iter().map(|l| l.score).collect();
    let (median, mad) = median_mad(&values);
    let threshold = median + a.k * mad;
    let mut order: Vec<usize> = (0..losses.len()).collect();
    order.sort_by(|&x, &y| values[y].total_cmp(&values[x]));
    let outliers: Vec<usize> = order
        .iter()
        .copied()
        .filter(|&i| values[i] > threshold)
        .collect();

    // Thumbnails of the top outliers' worst frames: truth | prediction (re-run).
    let thumbs_dir = out.join("outliers");
    let mut prepared: Vec<Prepared> = Vec::new();
    std::fs::create_dir_all(&thumbs_dir).map_err(|e| format!("{}: {e}", thumbs_dir.display()))?;
    let mut thumb_names = vec![None; losses.len()];
    for (rank, &i) in outliers.iter().take(a.thumbnails).enumerate() {
        let l = &losses[i];
        let ep = ds.episode(l.episode)?;
        let key = (ep.height(), ep.width(), ep.cameras());
        let enc = &mut encoders
            .iter_mut()
            .find(|(k, _)| *k == key)
            .expect("encoder of a scored episode")
            .1;
        let mut states = Vec::new();
        for t in [l.start, l.start + 1] {
            let fr = frames(&ep, t)?;
            let obs: Vec<Observation> = fr.iter().map(Frame::observation).collect();
            let mut s = State::zeros(n, fdim);
            enc.encode(
                &pool,
                &obs,
                a.seed.wrapping_add(t as u64),
                &mut s.x,
                &mut s.f,
            )?;
            states.push(s);
        }
        for t in l.start + 2..=l.worst.step {
            let skeletons = [ep.skeleton(t - 2)?, ep.skeleton(t - 1)?, ep.skeleton(t)?];
            let mut next = State::zeros(n, fdim);
            let (prev, last) = (&states[states.len() - 2], &states[states.len() - 1]);
            rt.step(
                &State::step_input(prev, last, &skeletons),
                AnchorChoice::Seeded(a.seed.wrapping_add(100 + t as u64)),
                &mut next.x,
                &mut next.f,
            )?;
            states.push(next);
        }
        let s = &states[l.worst.step - l.start];
        let fr = crate::episode_frames::frame(&ep, l.worst.step, l.worst.camera)?;
        let pred = render_view(&mut renderer, &pool, &fr.camera, &s.x, &s.f)?;
        let truth = RgbImage::from_f32(fr.camera.width, fr.camera.height, &target(&fr, max_depth))?;
        let stem = Path::new(&ds.manifest().episodes[l.episode].file)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("episode")
            .to_string();
        let name = format!(
            "rank{rank:02}_{stem}_s{}_c{}_t{}.png",
            l.start, l.worst.camera, l.worst.step
        );
        prepared
            .push(RgbImage::grid(&[vec![&truth, &pred]])?.prepare_png(&thumbs_dir.join(&name))?);
        thumb_names[i] = Some(format!("outliers/{name}"));
    }

    let row = |i: usize| {
        let l = &losses[i];
        json!({
            "episode": ds.manifest().episodes[l.episode].file,
            "start": l.start,
            "score": l.score,
            "mean_mse": l.loss,
            "worst_camera": l.worst.camera,
            "worst_step": l.worst.step,
            "worst_kind": if l.worst.input { "input (reconstruction)" } else { "predicted" },
            "worst_tile_mse": l.worst.mse,
            "worst_frame_mse": l.worst.mean,
            "thumbnail": thumb_names[i],
        })
    };
    let doc = json!({
        "dataset": a.dataset.display().to_string(),
        "weights": a.weights.display().to_string(),
        "split": a.split,
        "snippet_steps": len,
        "stride": a.stride,
        "particles": n,
        "score": "max over the snippet's frames (cameras x steps: 2 inputs reconstructed + predicted) of the frame's largest 16x16-tile MSE as a robust z within its camera and kind: (mse - median) / MAD",
        "per_camera_median_mad_input_predicted": per_camera.iter().map(|p| json!({"input": p[0], "predicted": p[1]})).collect::<Vec<_>>(),
        "median": median,
        "mad_scaled": mad,
        "k": a.k,
        "threshold": threshold,
        "snippets": order.iter().map(|&i| row(i)).collect::<Vec<_>>(),
        "outliers": outliers.iter().map(|&i| row(i)).collect::<Vec<_>>(),
    });
    prepared.push(histogram(&values, threshold).prepare_png(&hist_path)?);
    let text = serde_json::to_string_pretty(&doc)?;
    prepared.push(
        prepare(&json_path, |f| f.write_all(text.as_bytes()))
            .map_err(|e| format!("{}: {e}", json_path.display()))?,
    );
    for p in prepared {
        p.commit()?;
    }
    println!(
        "inspect: {total} snippets of {len} steps; score (worst frame's z in its camera) median {median:.2}, MAD {mad:.2}, threshold median + {}·MAD = {threshold:.2}; {} outliers",
        a.k,
        outliers.len()
    );
    println!(
        "  {:>4} {:>8} {:>9} {:>6} {:>6} {:>5}  episode (start)",
        "rank", "score", "mean MSE", "camera", "step", "kind"
    );
    for (r, &i) in order.iter().take(outliers.len().max(5)).enumerate() {
        let l = &losses[i];
        println!(
            "  {r:>4} {:>8.1} {:>9.5} {:>6} {:>6} {:>5}  {} ({}){}",
            l.score,
            l.loss,
            l.worst.camera,
            l.worst.step,
            if l.worst.input { "input" } else { "pred" },
            ds.manifest().episodes[l.episode].file,
            l.start,
            if values[i] > threshold { " *" } else { "" }
        );
    }
    println!(
        "  wrote {}/{{inspect.json, histogram.png (red: threshold), outliers/*.png (truth | prediction)}}",
        out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::median_mad;

    #[test]
    fn tile_max_finds_a_small_patch() {
        let (w, h) = (64, 32);
        let a = vec![0.5f32; w * h * 3];
        let mut b = a.clone();
        for y in 0..4 {
            for x in 40..44 {
                b[3 * (y * w + x)] = 1.5;
            }
        }
        // 16 of 2048 pixels differ by 1 in one channel: 1/3 · 16/256 in their tile.
        let t = super::tile_max_mse(&a, &b, w, h);
        assert!((t - 16.0 / 256.0 / 3.0).abs() < 1e-9, "{t}");
        assert!(super::mse(&a, &b) < t / 5.0);
    }

    #[test]
    fn median_and_mad() {
        let (m, mad) = median_mad(&[1.0, 2.0, 3.0, 4.0, 100.0]);
        assert_eq!(m, 3.0);
        assert!((mad - 1.4826).abs() < 1e-12);
    }
}
