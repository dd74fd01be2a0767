//! What the cameras see that the model's particles can represent (docs/model.md,
//! "What the model covers"): per camera, over every step of the given episodes, the
//! share of the frame with valid depth inside the workspace box of a weights file and
//! of candidate boxes, what lies outside (robot or not, by the evaluation-only ids)
//! and where (percentiles of the outside points).
//!
//! `cargo run --release --example workspace_coverage -- WEIGHTS EPISODE...`

use std::path::Path;

use hdvpd_data::Episode;
use hdvpd_runtime::encode::{depth_is_valid, in_box, workspace_mask, Camera, Depth, Intrinsics};
use hdvpd_runtime::Weights;

type Boxes = [(&'static str, [f32; 3], [f32; 3])];

/// One camera's counts over all steps.
#[derive(Default)]
struct Stats {
    pixels: usize,
    valid: usize,
    /// Valid pixels inside each box.
    inside: Vec<usize>,
    /// Outside the weights' box and showing the robot.
    robot: usize,
    /// World points outside the weights' box.
    outside: Vec<[f32; 3]>,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [weights, episodes @ ..] = &args[..] else {
        return Err("usage: workspace_coverage WEIGHTS EPISODE...".into());
    };
    let w = Weights::load(Path::new(weights))?;
    let e = w.config().encoder.clone();
    // The table top spans x −0.37…0.73, y −0.25…1.05 (sim/hdvpd_sim/scene.py); the arm
    // bases stand at x −0.22; the arms reach ~1.2 m up.
    let boxes: &Boxes = &[
        ("weights", e.workspace_min, e.workspace_max),
        ("table+bases", [-0.4, -0.3, -0.05], [1.1, 1.1, 0.6]),
        ("table+arms", [-0.4, -0.3, -0.05], [1.1, 1.1, 1.3]),
    ];
    for (name, lo, hi) in boxes.iter() {
        println!("box {name}: {lo:?} .. {hi:?}");
    }
    let mut cams = 0;
    let mut names = Vec::new();
    let mut stats: Vec<Stats> = Vec::new();
    for path in episodes {
        let ep = Episode::open(Path::new(path))?;
        if cams == 0 {
            cams = ep.cameras();
            names = ep.meta().cameras.clone();
            stats = (0..cams)
                .map(|_| Stats {
                    inside: vec![0; boxes.len()],
                    ..Default::default()
                })
                .collect();
        }
        let robot = ep.meta().robot_id;
        for t in 0..ep.steps() {
            for (c, st) in stats.iter_mut().enumerate().take(ep.cameras()) {
                let cam = ep.camera(t, c)?;
                let camera = Camera {
                    width: ep.width(),
                    height: ep.height(),
                    intrinsics: Intrinsics::from_matrix(c, cam.k)?,
                    camera_to_world: cam.cam_to_world,
                };
                let depth = ep.depth_m(t, c)?;
                let ids = ep.object_ids(t, c)?;
                let inside = workspace_mask(
                    &camera,
                    Depth::Meters(&depth),
                    e.max_depth,
                    e.workspace_min,
                    e.workspace_max,
                )?;
                st.pixels += depth.len();
                for (i, &z) in depth.iter().enumerate() {
                    if !depth_is_valid(z, e.max_depth) {
                        continue;
                    }
                    st.valid += 1;
                    let p = camera.unproject(i % camera.width, i / camera.width, z);
                    for (k, (_, lo, hi)) in boxes.iter().enumerate() {
                        st.inside[k] += in_box(p, *lo, *hi) as usize;
                    }
                    if !inside[i] {
                        st.robot +=
                            matches!((ids, robot), (Some(ids), Some(r)) if ids[i] == r) as usize;
                        st.outside.push(p);
                    }
                }
            }
        }
    }
    let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
    for (c, st) in stats.iter_mut().enumerate() {
        let (px, valid, inside, robot) = (&st.pixels, &st.valid, &st.inside, &st.robot);
        let outside = &mut st.outside;
        println!(
            "camera {c} ({}): valid depth {:.1} % of the frame",
            names.get(c).map_or("?", String::as_str),
            pct(*valid, *px)
        );
        for (k, (name, ..)) in boxes.iter().enumerate() {
            println!(
                "  box {name:>12}: inside {:.1} %, valid depth outside {:.1} % of the frame",
                pct(inside[k], *px),
                pct(*valid - inside[k], *px)
            );
        }
        println!(
            "  outside the weights' box: {:.1} % of the frame robot pixels, {:.1} % other",
            pct(*robot, *px),
            pct(outside.len() - *robot, *px)
        );
        for (a, axis) in ["x", "y", "z"].iter().enumerate() {
            outside.sort_by(|p, q| p[a].total_cmp(&q[a]));
            let q = |f: f64| outside.get((f * (outside.len().max(1) - 1) as f64) as usize);
            if let (Some(p5), Some(p50), Some(p95)) = (q(0.05), q(0.5), q(0.95)) {
                println!(
                    "  outside points {axis}: 5 % {:.2}, median {:.2}, 95 % {:.2} m",
                    p5[a], p50[a], p95[a]
                );
            }
        }
    }
    Ok(())
}
