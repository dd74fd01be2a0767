//! The runtime in a robot's control loop, through `hdvpd_runtime::Pipeline`: every
//! period, encode the cameras' new frames, predict where the plan takes the scene
//! over the next steps, and render what the overhead camera would see at the end.
//!
//! The "robot" here replays a recorded episode: its frames are the observations, its
//! recorded next skeletons stand in for the plan, and its recorded future frames say
//! how good the prediction was (PSNR on the workspace pixels, against leaving the
//! scene as observed: the static baseline).
//!
//! ```sh
//! cargo run --release --example control_loop -- \
//!     [WEIGHTS (weights/mujoco-16k-interlacer.safetensors)] \
//!     [EPISODE (data/sample/episodes/push_00000.safetensors)] [HORIZON (2)]
//! ```

use std::error::Error;
use std::path::Path;
use std::time::Instant;

use hdvpd_data::Episode;
use hdvpd_runtime::encode::{target_color, workspace_mask, Camera, Depth, Intrinsics, Observation};
use hdvpd_runtime::{Pipeline, PipelineOptions, Weights};

/// One camera's frame buffers, filled in place every period.
struct Frame {
    camera: Camera,
    rgb: Vec<u8>,
    depth: Vec<f32>,
}

fn load(ep: &Episode, t: usize, c: usize, into: &mut Frame) -> Result<(), Box<dyn Error>> {
    let cam = ep.camera(t, c)?;
    into.camera = Camera {
        width: ep.width(),
        height: ep.height(),
        intrinsics: Intrinsics::from_matrix(c, cam.k)?,
        camera_to_world: cam.cam_to_world,
    };
    into.rgb.copy_from_slice(ep.rgb(t, c)?);
    ep.depth_m_into(t, c, &mut into.depth)?;
    Ok(())
}

/// PSNR of `rgb` against the frame's target on its workspace pixels.
fn workspace_psnr(rgb: &[f32], truth: &Frame, mask: &[bool], max_depth: f32) -> f64 {
    let (mut se, mut n) = (0.0f64, 0usize);
    for (i, _) in mask.iter().enumerate().filter(|(_, &m)| m) {
        let want = target_color(&truth.rgb, truth.depth[i], i, max_depth);
        for (k, w) in want.iter().enumerate() {
            se += ((rgb[3 * i + k] - w) as f64).powi(2);
        }
        n += 3;
    }
    10.0 * (1.0 / (se / n.max(1) as f64).max(1e-12)).log10()
}

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let weights = args
        .first()
        .map_or("weights/mujoco-16k-interlacer.safetensors", |s| s);
    let episode = args
        .get(1)
        .map_or("data/sample/episodes/push_00000.safetensors", |s| s);
    let horizon: usize = args.get(2).map_or(Ok(2), |s| s.parse())?;

    // Everything is allocated here.
    let w = Weights::load(Path::new(weights))?;
    let cfg = w.config().clone();
    let ep = Episode::open(Path::new(episode))?;
    let (h, wd, cams) = (ep.height(), ep.width(), ep.cameras());
    let mut pipeline = Pipeline::new(&w, &PipelineOptions::new(cfg.particles, h, wd, cams))?;
    let blank = || Frame {
        camera: Camera {
            width: wd,
            height: h,
            intrinsics: Intrinsics::from_matrix(
                0,
                [[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]],
            )
            .expect("a valid placeholder"),
            camera_to_world: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
        },
        rgb: vec![0; h * wd * 3],
        depth: vec![0.0; h * wd],
    };
    let mut frames: Vec<Frame> = (0..cams).map(|_| blank()).collect();
    let mut future = blank();
    let (mut rgb, mut depth) = (vec![0f32; h * wd * 3], vec![0f32; h * wd]);
    println!(
        "{} particles, {} cameras {}×{}, horizon {horizon}; per period: encode, predict, render ms; \
         overhead workspace PSNR at t+{horizon}: model vs static",
        cfg.particles, cams, h, wd
    );

    for t in 0..ep.steps() {
        for (c, fr) in frames.iter_mut().enumerate() {
            load(&ep, t, c, fr)?;
        }
        let obs: Vec<Observation<'_>> = frames
            .iter()
            .map(|f| Observation {
                camera: f.camera,
                rgb: &f.rgb,
                depth: Depth::Meters(&f.depth),
            })
            .collect();
        let t0 = Instant::now();
        pipeline.observe(&obs, &ep.skeleton(t)?, t as u64)?;
        let encode_ms = t0.elapsed().as_secs_f64() * 1e3;
        if t == 0 || t + horizon >= ep.steps() {
            continue;
        }
        // The plan: the skeletons the robot will be measured at (a planner would
        // propose these; see `hdvpd plan`).
        let t1 = Instant::now();
        for k in 1..=horizon {
            pipeline.predict(&ep.skeleton(t + k)?, (t * 100 + k) as u64)?;
        }
        let predict_ms = t1.elapsed().as_secs_f64() * 1e3;
        // What the overhead camera (camera 0) will see at t + horizon, and what it sees.
        load(&ep, t + horizon, 0, &mut future)?;
        let mask = workspace_mask(
            &future.camera,
            Depth::Meters(&future.depth),
            cfg.encoder.max_depth,
            cfg.encoder.workspace_min,
            cfg.encoder.workspace_max,
        )?;
        let t2 = Instant::now();
        pipeline.render(&future.camera, &mut rgb, &mut depth)?;
        let render_ms = t2.elapsed().as_secs_f64() * 1e3;
        let model = workspace_psnr(&rgb, &future, &mask, cfg.encoder.max_depth);
        pipeline.clear_prediction();
        pipeline.render(&future.camera, &mut rgb, &mut depth)?;
        let stat = workspace_psnr(&rgb, &future, &mask, cfg.encoder.max_depth);
        println!(
            "t {t:2}: {encode_ms:7.1} {predict_ms:7.1} {render_ms:7.1}   {model:5.2} vs {stat:5.2} dB"
        );
    }
    Ok(())
}
