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
use hdvpd_runtime::metrics::masked_psnr;
use hdvpd_runtime::{Pipeline, PipelineOptions, Weights};

/// One camera's frame buffers, filled in place every period.
struct Frame {
    camera: Camera,
    rgb: Vec<u8>,
    depth: Vec<f32>,
}

impl Frame {
    /// Camera `c` of step `t`, in new buffers.
    fn read(ep: &Episode, t: usize, c: usize) -> Result<Frame, Box<dyn Error>> {
        let mut f = Frame {
            camera: camera(ep, t, c)?,
            rgb: vec![0; ep.height() * ep.width() * 3],
            depth: vec![0.0; ep.height() * ep.width()],
        };
        f.load(ep, t, c)?;
        Ok(f)
    }

    /// Camera `c` of step `t`, into these buffers.
    fn load(&mut self, ep: &Episode, t: usize, c: usize) -> Result<(), Box<dyn Error>> {
        self.camera = camera(ep, t, c)?;
        self.rgb.copy_from_slice(ep.rgb(t, c)?);
        ep.depth_m_into(t, c, &mut self.depth)?;
        Ok(())
    }

    fn observation(&self) -> Observation<'_> {
        Observation {
            camera: self.camera,
            rgb: &self.rgb,
            depth: Depth::Meters(&self.depth),
        }
    }

    /// The frame as the model is scored against it (docs/model.md §8).
    fn target(&self, max_depth: f32) -> Vec<f32> {
        (0..self.depth.len())
            .flat_map(|i| target_color(&self.rgb, self.depth[i], i, max_depth))
            .collect()
    }
}

fn camera(ep: &Episode, t: usize, c: usize) -> Result<Camera, Box<dyn Error>> {
    let cam = ep.camera(t, c)?;
    Ok(Camera {
        width: ep.width(),
        height: ep.height(),
        intrinsics: Intrinsics::from_matrix(c, cam.k)?,
        camera_to_world: cam.cam_to_world,
    })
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
    let mut frames: Vec<Frame> = (0..cams)
        .map(|c| Frame::read(&ep, 0, c))
        .collect::<Result<_, _>>()?;
    let mut future = Frame::read(&ep, 0, 0)?;
    let (mut rgb, mut depth) = (vec![0f32; h * wd * 3], vec![0f32; h * wd]);
    println!(
        "{} particles, {} cameras {}×{}, horizon {horizon}; per period: encode, predict, render ms; \
         overhead workspace PSNR at t+{horizon}: model vs static",
        cfg.particles, cams, h, wd
    );

    for t in 0..ep.steps() {
        for (c, fr) in frames.iter_mut().enumerate() {
            fr.load(&ep, t, c)?;
        }
        let obs: Vec<Observation<'_>> = frames.iter().map(Frame::observation).collect();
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
        future.load(&ep, t + horizon, 0)?;
        let truth = future.target(cfg.encoder.max_depth);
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
        let model = masked_psnr(&rgb, &truth, Some(&mask), wd, h)?.unwrap_or(f64::NAN);
        pipeline.clear_prediction();
        pipeline.render(&future.camera, &mut rgb, &mut depth)?;
        let stat = masked_psnr(&rgb, &truth, Some(&mask), wd, h)?.unwrap_or(f64::NAN);
        println!(
            "t {t:2}: {encode_ms:7.1} {predict_ms:7.1} {render_ms:7.1}   {model:5.2} vs {stat:5.2} dB"
        );
    }
    Ok(())
}
