//! Can the Interlacer's graph carry the robot's motion to the objects it pushes?
//! (docs/results.md, "Can the dynamics move objects when told where they go?")
//!
//! For the first predicted step of every window of a labelled dataset, with the
//! trunk Neighbor-Attender's graph exactly as training builds it (docs/model.md §4.3,
//! §4.5: N particles per input step, 78 kinematic points, anchors 1 in 4, 16 nearest
//! neighbours), it counts the T−1 particles whose nearest trunk anchor has a
//! kinematic point among its neighbours: the only particles the NA hands the robot's
//! position to (the Performer blocks mix all tokens globally, without positions in
//! their weights). Particles are split by the evaluation-only labels into moving
//! object particles (true motion over 5 mm at the predicted step), still object
//! particles and the rest; for the moving ones it also gives the distance to the
//! nearest skeleton point at the predicted step.
//!
//! `cargo run --release -p hdvpd-trainer --example contact_routing -- DATASET [SPLIT]
//! [PARTICLES] [NEIGHBORS]` (defaults: `train`, 16384, the preset's 16 neighbours; every
//! window of 6 steps).
use candle_core::DType;
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_trainer::data::SnippetSource;
use hdvpd_trainer::dynamics::StepPlan;
use hdvpd_trainer::episodes::EpisodeSource;
use hdvpd_trainer::model::{encode_plan, sub_seed, MotionTargets};
use hdvpd_trainer::params::Params;
use std::path::Path;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = args
        .first()
        .ok_or("usage: contact_routing DATASET [SPLIT] [PARTICLES]")?;
    let split = args.get(1).map_or("train", String::as_str);
    let n: usize = args.get(2).map_or(Ok(16384), |s| s.parse())?;
    let mut c = ModelConfig::preset(Preset::Small, Variant::Interlacer);
    c.particles = n;
    if let Some(s) = args.get(3) {
        c.dynamics.neighbors = s.parse()?;
    }
    let p = Params::init(&c, 0, false, DType::F32)?;
    let source = EpisodeSource::open(Path::new(dir), split, 6, 1)?;
    // [moving object, still object, other]: particles, of them reached by the robot.
    let mut count = [[0usize; 2]; 3];
    let mut distances = Vec::new();
    let mut windows = 0;
    for i in 0..source.len() {
        let sn = source.get(i)?;
        let seed = sub_seed(7, &format!("window{i}"));
        let (plan0, plan1) = (
            encode_plan(&p, &sn, 0, seed)?,
            encode_plan(&p, &sn, 1, seed)?,
        );
        let Some(targets) = MotionTargets::build(&sn, &plan1, 1)? else {
            continue;
        };
        windows += 1;
        let kin = sn.kinematic_points(2);
        let step = StepPlan::build(&p, &plan0.positions, &plan1.positions, &kin, seed)?;
        let trunk = step.trunk.as_ref().ok_or("the interlacer has a trunk NA")?;
        let neighbors = trunk.neighbors.to_vec1::<u32>()?;
        let nearest = trunk.nearest_anchor.to_vec1::<u32>()?;
        let s = trunk.s;
        let reached = |a: usize| {
            neighbors[a * s..(a + 1) * s]
                .iter()
                .any(|&j| j as usize >= 2 * n)
        };
        for (k, x) in plan1.positions.iter().enumerate() {
            let y = targets.targets[0][k];
            let moved = (0..3).map(|a| (y[a] - x[a]).powi(2)).sum::<f32>().sqrt();
            let class = match (targets.object[k], moved > 0.005) {
                (true, true) => 0,
                (true, false) => 1,
                _ => 2,
            };
            let hit = reached(nearest[n + k] as usize);
            count[class][0] += 1;
            count[class][1] += usize::from(hit);
            if class == 0 {
                let d = kin[52..]
                    .iter()
                    .map(|q| (0..3).map(|a| (q[a] - x[a]).powi(2)).sum::<f32>().sqrt())
                    .fold(f32::INFINITY, f32::min);
                distances.push(d);
            }
        }
    }
    distances.sort_by(f32::total_cmp);
    let q = |f: f64| {
        distances
            .get(((distances.len() as f64 - 1.0) * f).round() as usize)
            .map_or(f32::NAN, |d| d * 100.0)
    };
    println!(
        "{windows} labelled windows of {dir} ({split}), N = {n}, {} neighbours, first predicted step",
        c.dynamics.neighbors
    );
    for (name, [all, hit]) in ["moving object", "still object", "other"].iter().zip(count) {
        println!(
            "{name:>14} particles: {all:>8}, nearest trunk anchor has a kinematic neighbour: {hit:>6} ({:.2} %)",
            100.0 * hit as f64 / all.max(1) as f64
        );
    }
    println!(
        "moving object particles' distance to the nearest skeleton point at the predicted step, cm: p10 {:.1}, median {:.1}, p90 {:.1}",
        q(0.1),
        q(0.5),
        q(0.9)
    );
    Ok(())
}
