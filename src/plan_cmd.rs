//! `hdvpd plan --set DIR`: the paper's plan evaluation on a planning set of the
//! generator (docs/data.md "Planning sets"): every candidate starts from the same
//! settled scene at step 0; the planner (`hdvpd_runtime::plan`) encodes that scene
//! once, rolls each candidate's skeleton sequence (steps 1..T−1) from it, scores the
//! final state with the paper's cost for the set's family, and ranks. The manifest's
//! true outcomes then say how good the ranking was: Spearman's ρ between predicted
//! and true cost, the true error of the chosen plan, grasp success predicted vs true.
//!
//! Inputs: the step-0 observation is both input states (T−2 and T−1, encoded with two
//! seeds): the robot is at rest at step 0, and zero velocity is what the pair shows.
//! The object ("box" for push sets, "can" for grasp sets) is selected at step 0 from
//! the episode's evaluation-only `object_ids` (or by `--select-box/--select-sphere`);
//! the ids choose which particle indices the cost reads and never enter the model.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use hdvpd_data::{Dataset, Episode, PlanningSet};
use hdvpd_runtime::atomic_file::{check_target, prepare, Prepared};
use hdvpd_runtime::encode::{Encoder, Observation};
use hdvpd_runtime::kernels::MatmulPrecision;
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::plan::{centroid, GraspCost, Planner, Plans, PushCost, Region, Rolled};
use hdvpd_runtime::render::image::prepare_ply;
use hdvpd_runtime::render::{Renderer, RgbImage, DEFAULT_GRID_CELLS};
use hdvpd_runtime::Weights;
use serde_json::{json, Value};

use crate::episode_frames::{frames, select_object, target, Frame};
use crate::plot::{line_plot, Series, BLUE, RED};
use crate::state::{check_particles, CliResult};

/// Success thresholds of the generator (docs/data.md "Success").
const GRASP_SUCCESS_LIFT: f64 = 0.05;
const PUSH_SUCCESS_ERROR: f64 = 0.02;

/// `state` seen by `camera`.
pub(crate) fn render_view(
    renderer: &mut Renderer,
    pool: &ThreadPool,
    camera: &hdvpd_runtime::encode::Camera,
    x: &[[f32; 3]],
    f: &[f32],
) -> CliResult<RgbImage> {
    let (h, w) = (camera.height, camera.width);
    let (mut rgb, mut depth) = (vec![0f32; h * w * 3], vec![0f32; h * w]);
    renderer.render(pool, camera, x, f, &mut rgb, &mut depth)?;
    Ok(RgbImage::from_f32(w, h, &rgb)?)
}

pub struct PlanArgs<'a> {
    pub weights: &'a Path,
    pub set: &'a Path,
    pub output: &'a Path,
    /// Push: goal displacement along y (m); grasp: lift height (m).
    pub goal: Option<f32>,
    pub particles: Option<usize>,
    pub deadline_ms: Option<f64>,
    pub select: Option<Region>,
    pub seed: u64,
    pub threads: usize,
    pub precision: MatmulPrecision,
}

#[derive(Clone, Copy, PartialEq)]
enum Family {
    Push,
    Grasp,
}

/// The dataset that holds `dir` and the planning set it names: `dir` is a set's
/// folder (`ROOT/planning/NAME`), or a dataset root with exactly one planning set.
fn find_set(dir: &Path) -> CliResult<(Dataset, PlanningSet)> {
    let dir_s = dir.display().to_string();
    if dir.join("manifest.json").is_file() {
        let ds = Dataset::open(dir)?;
        return match ds.manifest().planning_sets.as_slice() {
            [one] => {
                let s = one.clone();
                Ok((ds, s))
            }
            sets => Err(format!(
                "{dir_s}: a dataset with {} planning sets; give one set's folder (e.g. {dir_s}/planning/NAME)",
                sets.len()
            )
            .into()),
        };
    }
    let name = dir
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| format!("{dir_s}: not a planning-set folder"))?;
    let root = dir
        .parent()
        .and_then(Path::parent)
        .filter(|r| r.join("manifest.json").is_file())
        .ok_or_else(|| {
            format!("{dir_s}: no manifest.json two levels up (expected DATASET/planning/NAME)")
        })?;
    let ds = Dataset::open(root)?;
    let set = ds
        .manifest()
        .planning_sets
        .iter()
        .find(|s| s.name == name)
        .cloned()
        .ok_or_else(|| format!("{}: no planning set named `{name}`", root.display()))?;
    Ok((ds, set))
}

fn num(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64)
}

/// Spearman's rank correlation (average ranks for ties); None under 3 pairs or when
/// one side is constant.
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    fn ranks(v: &[f64]) -> Vec<f64> {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
        let mut r = vec![0.0; v.len()];
        let mut i = 0;
        while i < idx.len() {
            let mut j = i;
            while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
                j += 1;
            }
            for &k in &idx[i..=j] {
                r[k] = (i + j) as f64 / 2.0;
            }
            i = j + 1;
        }
        r
    }
    if a.len() != b.len() || a.len() < 3 || a.iter().chain(b).any(|v| !v.is_finite()) {
        return None;
    }
    let (ra, rb) = (ranks(a), ranks(b));
    let n = a.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = ra.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = rb.iter().map(|y| (y - mb).powi(2)).sum();
    if va == 0.0 || vb == 0.0 {
        return None;
    }
    Some(cov / (va * vb).sqrt())
}

struct Row {
    param: f64,
    cost: Option<f64>,
    measure: Option<f64>,
    rank: Option<usize>,
    true_measure: Option<f64>,
    true_cost: Option<f64>,
    true_success: Option<bool>,
    predicted_success: Option<bool>,
}

fn fmt(v: Option<f64>, scale: f64, digits: usize) -> String {
    v.map_or("–".into(), |x| format!("{:.*}", digits, x * scale))
}

pub fn run(a: &PlanArgs) -> CliResult {
    let (ds, set) = find_set(a.set)?;
    let family = match set.family.as_str() {
        "push" => Family::Push,
        "grasp" => Family::Grasp,
        other => {
            return Err(format!(
                "planning set `{}`: family `{other}` has no cost (push, grasp)",
                set.name
            )
            .into())
        }
    };
    let m = set.candidates.len();
    if m == 0 {
        return Err(format!("planning set `{}` has no candidates", set.name).into());
    }
    let goal = a.goal.unwrap_or(match family {
        Family::Push => 0.075,
        Family::Grasp => 0.2,
    });
    if !goal.is_finite() {
        return Err(format!("--goal {goal}: must be finite").into());
    }
    if let Some(d) = a.deadline_ms {
        if !(d.is_finite() && d >= 0.0) {
            return Err(format!("--deadline-ms {d}: must be ≥ 0").into());
        }
    }
    let out = a.output;
    if out.exists() && !out.is_dir() {
        return Err(format!("{}: --output must be a folder", out.display()).into());
    }
    let names = [
        "plan.json",
        "plan.png",
        "best.png",
        "worst.png",
        "best.ply",
        "worst.ply",
    ];
    let paths: Vec<PathBuf> = names.iter().map(|n| out.join(n)).collect();
    for p in &paths {
        if out.exists() {
            check_target(p).map_err(|e| format!("{}: {e}", p.display()))?;
        }
    }

    let w = Weights::load(a.weights)?;
    let config = w.config().clone();
    let n = a.particles.unwrap_or(config.particles);
    check_particles(n, config.min_particles())?;
    let eps: Vec<Episode> = set
        .candidates
        .iter()
        .map(|f| ds.open_file(f))
        .collect::<Result<_, _>>()?;
    let first = &eps[0];
    let steps = first.steps();
    if steps < 2 {
        return Err(format!(
            "{}: {steps} steps; a plan needs at least 1 step after step 0",
            set.candidates[0]
        )
        .into());
    }
    let horizon = steps - 1;
    let skel0 = first.skeleton(0)?;
    let mut skeletons = Vec::with_capacity(m * horizon);
    for (k, ep) in eps.iter().enumerate() {
        if ep.steps() != steps
            || ep.cameras() != first.cameras()
            || (ep.height(), ep.width()) != (first.height(), first.width())
        {
            return Err(format!(
                "{}: steps, cameras or image size differ from candidate 0",
                set.candidates[k]
            )
            .into());
        }
        if ep.skeleton(0)? != skel0 {
            return Err(format!("{}: step 0 differs from candidate 0 (a planning set's candidates share their start)", set.candidates[k]).into());
        }
        for t in 1..steps {
            skeletons.push(ep.skeleton(t)?);
        }
    }
    let plans = Plans::new(&skeletons, horizon)?;

    // Everything above is read and checked; now the model.
    let pool = ThreadPool::try_new(a.threads)?;
    let (h, wd, cams) = (first.height(), first.width(), first.cameras());
    let mut enc = Encoder::try_new(&w, h, wd, cams, n, pool.threads())?;
    enc.set_matmul_precision(a.precision)?;
    let mut planner = Planner::new(&w, n, m, pool.threads())?;
    planner.set_matmul_precision(a.precision)?;
    planner.set_seed(a.seed);
    let start_frames = frames(first, 0)?;
    let obs: Vec<Observation> = start_frames.iter().map(Frame::observation).collect();
    let t0 = Instant::now();
    planner.encode_inputs(&mut enc, &pool, &obs, &obs, a.seed, [skel0, skel0])?;
    let encode_ms = t0.elapsed().as_secs_f64() * 1e3;

    // The object's particles at the input step.
    let object = match family {
        Family::Push => "box",
        Family::Grasp => "can",
    };
    let (selection, selected_by) = match a.select {
        Some(r) => (r.select(planner.initial_x())?, format!("{r:?}")),
        None => select_object(first, 0, &start_frames, planner.initial_x(), object)
            .map_err(|e| format!("{}: {e}", set.candidates[0]))?,
    };
    let c0 = centroid(planner.initial_x(), &selection);
    let selected = selection.len();

    // The cost, recording the predicted displacement / lift beside it.
    let mut measure = vec![f64::NAN; m];
    let mut push;
    let mut grasp;
    let mut cost: Box<dyn FnMut(&Rolled<'_>) -> f32 + '_> = match family {
        Family::Push => {
            push = PushCost::new(selection, [0.0, 1.0, 0.0], goal)?;
            Box::new(|r: &Rolled<'_>| {
                let d = push.displacement(r.initial_x, r.final_x);
                measure[r.candidate] = d as f64;
                (d - goal).abs()
            })
        }
        Family::Grasp => {
            let g = [c0[0], c0[1], c0[2] + goal];
            grasp = GraspCost::new(selection, g)?;
            Box::new(|r: &Rolled<'_>| {
                let l = grasp.lift(r.initial_x, r.final_x);
                measure[r.candidate] = l as f64;
                hdvpd_runtime::plan::Cost::cost(&mut grasp, r)
            })
        }
    };
    let t1 = Instant::now();
    let deadline = a.deadline_ms.map(|d| t1 + Duration::from_secs_f64(d / 1e3));
    let ev = planner.evaluate(&plans, &mut cost, deadline)?;
    let evaluate_ms = t1.elapsed().as_secs_f64() * 1e3;
    let (evaluated, deadline_hit) = (ev.evaluated, ev.deadline_hit);
    let costs: Vec<f64> = ev.costs.iter().map(|&c| c as f64).collect();
    let ranking: Vec<usize> = ev.ranking.iter().map(|&k| k as usize).collect();
    let cand_ms: Vec<f64> = ev.candidate_seconds.iter().map(|s| s * 1e3).collect();
    drop(cost);

    let rows: Vec<Row> = (0..m)
        .map(|k| {
            let plan = &set.plans[k];
            let outcome = &set.outcomes[k];
            let param = match family {
                Family::Push => num(plan, "distance").unwrap_or(f64::NAN),
                Family::Grasp => num(plan, "offset").unwrap_or(f64::NAN),
            };
            let true_measure = match family {
                Family::Push => outcome
                    .get("box_displacement")
                    .and_then(|v| v.get(1))
                    .and_then(Value::as_f64),
                Family::Grasp => num(outcome, "can_lift_height"),
            };
            let done = k < evaluated;
            let meas = done.then(|| measure[k]);
            let predicted_success = meas.map(|v| match family {
                Family::Push => (v - param).abs() <= PUSH_SUCCESS_ERROR,
                Family::Grasp => v >= GRASP_SUCCESS_LIFT,
            });
            Row {
                param,
                cost: done.then(|| costs[k]),
                measure: meas,
                rank: ranking.iter().position(|&r| r == k),
                true_measure,
                true_cost: true_measure.map(|t| (t - goal as f64).abs()),
                true_success: outcome.get("success").and_then(Value::as_bool),
                predicted_success,
            }
        })
        .collect();

    // Scores against the simulator's truth, over the evaluated candidates.
    let pairs: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| Some((r.cost?, r.true_cost?)))
        .collect();
    let (pc, tc): (Vec<f64>, Vec<f64>) = pairs.iter().copied().unzip();
    let rho = spearman(&pc, &tc);
    let best = ranking.first().copied();
    let worst = ranking.last().copied();
    let chosen_true_error = best.and_then(|k| rows[k].true_cost);
    let oracle = rows
        .iter()
        .take(evaluated)
        .filter_map(|r| r.true_cost)
        .min_by(f64::total_cmp);
    let success_pairs: Vec<(bool, bool)> = rows
        .iter()
        .filter_map(|r| Some((r.predicted_success?, r.true_success?)))
        .collect();
    let success_agree = success_pairs.iter().filter(|(p, t)| p == t).count();

    let (unit, what) = match family {
        Family::Push => ("distance cm", "disp y cm"),
        Family::Grasp => ("offset mm", "lift cm"),
    };
    let pscale = if family == Family::Push {
        100.0
    } else {
        1000.0
    };
    println!(
        "plan: {} ({} family, {m} candidates × {horizon} steps), {} variant, {n} particles; object: {selected} particles by {selected_by}",
        set.name,
        set.family,
        config.dynamics.variant.name()
    );
    println!(
        "  goal: {}; encode {encode_ms:.0} ms (2 states), evaluate {evaluate_ms:.0} ms ({evaluated} of {m} candidates{})",
        match family {
            Family::Push => format!("box displacement {:+.1} cm along y", goal * 100.0),
            Family::Grasp => format!("can particles {:.0} cm above where they start", goal * 100.0),
        },
        if deadline_hit { ", deadline hit" } else { "" }
    );
    println!(
        "  {:>3} {:>11} {:>10} {:>10} {:>5} {:>10} {:>10} {:>9} {:>9}",
        "k", unit, "cost cm", what, "rank", "true", "true cost", "pred ok", "true ok"
    );
    let yn = |b: Option<bool>| b.map_or("–", |b| if b { "yes" } else { "no" });
    for (k, r) in rows.iter().enumerate() {
        println!(
            "  {k:>3} {:>11} {:>10} {:>10} {:>5} {:>10} {:>10} {:>9} {:>9}",
            fmt(Some(r.param), pscale, 1),
            fmt(r.cost, 100.0, 2),
            fmt(r.measure, 100.0, 2),
            r.rank.map_or("–".into(), |x| x.to_string()),
            fmt(r.true_measure, 100.0, 2),
            fmt(r.true_cost, 100.0, 2),
            yn(r.predicted_success),
            yn(r.true_success)
        );
    }
    println!(
        "  Spearman ρ (predicted vs true cost) {}; chosen plan {} true error {} cm (best possible {} cm); success predicted = true in {success_agree} of {}",
        rho.map_or("–".into(), |r| format!("{r:.3}")),
        best.map_or("–".into(), |k| k.to_string()),
        fmt(chosen_true_error, 100.0, 2),
        fmt(oracle, 100.0, 2),
        success_pairs.len()
    );

    // Outputs: the plot, renders + PLY of the best and worst candidates' final states.
    let plot = line_plot(
        480,
        320,
        &[
            Series {
                points: &rows
                    .iter()
                    .filter_map(|r| Some((r.param, r.cost?)))
                    .collect::<Vec<_>>(),
                color: RED,
            },
            Series {
                points: &rows
                    .iter()
                    .filter_map(|r| Some((r.param, r.true_cost?)))
                    .collect::<Vec<_>>(),
                color: BLUE,
            },
        ],
    );
    let mut renderer = Renderer::try_new(&w, n, pool.threads(), DEFAULT_GRID_CELLS)?;
    let fdim = config.feature_dim;
    let mut final_view = |k: usize| -> CliResult<(RgbImage, Vec<[f32; 3]>, Vec<f32>)> {
        let (x, f) = planner.rollout_candidate(plans.candidate(k))?;
        let (x, f) = (x.to_vec(), f.to_vec());
        let mut rows_img = Vec::new();
        for fr in frames(&eps[k], steps - 1)? {
            let pred = render_view(&mut renderer, &pool, &fr.camera, &x, &f)?;
            let truth = RgbImage::from_f32(wd, h, &target(&fr, config.encoder.max_depth))?;
            rows_img.push(vec![pred, truth]);
        }
        let refs: Vec<Vec<&RgbImage>> = rows_img.iter().map(|r| r.iter().collect()).collect();
        Ok((RgbImage::grid(&refs)?, x, f))
    };
    let mut prepared: Vec<Prepared> = Vec::new();
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    prepared.push(plot.prepare_png(&paths[1])?);
    if let (Some(b), Some(wst)) = (best, worst) {
        for (k, png, ply) in [(b, &paths[2], &paths[4]), (wst, &paths[3], &paths[5])] {
            let (img, x, f) = final_view(k)?;
            prepared.push(img.prepare_png(png)?);
            prepared.push(prepare_ply(ply, &x, &f, fdim, None)?);
        }
    }
    let json_rows: Vec<Value> = rows
        .iter()
        .enumerate()
        .map(|(k, r)| {
            json!({
                "candidate": k,
                "file": set.candidates[k],
                "plan": set.plans[k],
                "param": r.param,
                "predicted_cost": r.cost,
                "predicted_measure": r.measure,
                "rank": r.rank,
                "candidate_ms": cand_ms.get(k),
                "true_measure": r.true_measure,
                "true_cost": r.true_cost,
                "predicted_success": r.predicted_success,
                "true_success": r.true_success,
            })
        })
        .collect();
    let doc = json!({
        "set": set.name,
        "family": set.family,
        "weights": a.weights.display().to_string(),
        "variant": config.dynamics.variant.name(),
        "particles": n,
        "horizon": horizon,
        "candidates": m,
        "evaluated": evaluated,
        "deadline_ms": a.deadline_ms,
        "deadline_hit": deadline_hit,
        "goal": goal,
        "goal_meaning": match family {
            Family::Push => "box displacement along +y (m); cost = |median y displacement of box particles - goal|",
            Family::Grasp => "lift (m); cost = mean distance of can particles to (their step-0 centroid + goal·z)",
        },
        "measure": match family {
            Family::Push => "median y displacement of the box particles (m)",
            Family::Grasp => "median z displacement of the can particles (m)",
        },
        "selection": {"by": selected_by, "particles": selected, "centroid": c0},
        "encode_ms": encode_ms,
        "evaluate_ms": evaluate_ms,
        "best": best,
        "worst": worst,
        "spearman": rho,
        "chosen_true_error": chosen_true_error,
        "best_possible_true_error": oracle,
        "success_agreement": {"agree": success_agree, "of": success_pairs.len()},
        "rows": json_rows,
    });
    let text = serde_json::to_string_pretty(&doc)?;
    prepared.push(
        prepare(&paths[0], |f| f.write_all(text.as_bytes()))
            .map_err(|e| format!("{}: {e}", paths[0].display()))?,
    );
    for p in prepared {
        p.commit()?;
    }
    println!(
        "  wrote {}/{{plan.json, plan.png (cost vs {}: red predicted, blue true), best.png, worst.png (per camera: prediction | truth at step {}), best.ply, worst.ply}}",
        out.display(),
        unit,
        steps - 1
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::spearman;

    #[test]
    fn spearman_of_monotone_reversed_and_ties() {
        let a = [1.0, 2.0, 3.0, 4.0];
        assert!((spearman(&a, &[10.0, 20.0, 30.0, 40.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((spearman(&a, &[4.0, 3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        assert!(spearman(&a, &[1.0, 1.0, 1.0, 1.0]).is_none());
        assert!(spearman(&a[..2], &a[..2]).is_none());
        let r = spearman(&a, &[1.0, 1.0, 2.0, 3.0]).unwrap();
        assert!(r > 0.9 && r < 1.0);
    }
}
