//! An episode's steps as the CLI's episode commands (`rollout`, `plan`, `edit`,
//! `inspect`) read them: each camera's frame (camera, colour, depth) as the encoder
//! and the scores take it, the scored ground truth, and the evaluation-only object
//! selection by the episode's ids.

use hdvpd_data::Episode;
use hdvpd_runtime::encode::{target_color, Camera, Depth, Intrinsics, Observation};
use hdvpd_runtime::plan::{select_by_object_id, IdView};

use crate::state::CliResult;

/// A particle and a pixel agree when their depths are within this (m).
const ID_DEPTH_TOLERANCE: f32 = 0.015;

/// One camera's view of an episode step, as the encoder and the scores read it.
pub(crate) struct Frame {
    pub camera: Camera,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
}

impl Frame {
    pub fn observation(&self) -> Observation<'_> {
        Observation {
            camera: self.camera,
            rgb: &self.rgb,
            depth: Depth::Meters(&self.depth),
        }
    }
}

/// Every camera of step `t`.
pub(crate) fn frames(ep: &Episode, t: usize) -> CliResult<Vec<Frame>> {
    (0..ep.cameras()).map(|c| frame(ep, t, c)).collect()
}

pub(crate) fn frame(ep: &Episode, t: usize, c: usize) -> CliResult<Frame> {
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
pub(crate) fn target(fr: &Frame, max_depth: f32) -> Vec<f32> {
    (0..fr.depth.len())
        .flat_map(|i| target_color(&fr.rgb, fr.depth[i], i, max_depth))
        .collect()
}

/// [`object_particles`], refusing an empty selection; also returns a description.
pub(crate) fn select_object(
    ep: &Episode,
    t: usize,
    frames: &[Frame],
    x: &[[f32; 3]],
    name: &str,
) -> CliResult<(Vec<u32>, String)> {
    let (sel, id) = object_particles(ep, t, frames, x, name)?;
    if sel.is_empty() {
        return Err(format!(
            "object-id selection: no particle is seen with id {id} (`{name}`; of {} particles, {} views)",
            x.len(),
            frames.len()
        )
        .into());
    }
    Ok((
        sel,
        format!("object_ids == {id} (`{name}`, evaluation-only labels)"),
    ))
}

/// The particles of `x` (encoded from step `t` of `ep`, whose frames are `frames`)
/// that the episode's evaluation-only `object_ids` label as object `name` (empty where
/// none is seen), and the object's id. The ids only choose indices: they never reach
/// the model.
pub(crate) fn object_particles(
    ep: &Episode,
    t: usize,
    frames: &[Frame],
    x: &[[f32; 3]],
    name: &str,
) -> CliResult<(Vec<u32>, u8)> {
    let objects = &ep.meta().objects;
    let o = objects.iter().position(|s| s == name).ok_or_else(|| {
        format!("no object named `{name}` (objects: {objects:?}); or give --select-box / --select-sphere")
    })?;
    let id = u8::try_from(o + 1).map_err(|_| "object index beyond the u8 ids")?;
    let mut views = Vec::new();
    for (c, fr) in frames.iter().enumerate() {
        let ids = ep
            .object_ids(t, c)?
            .ok_or("no object_ids in the episode; give --select-box or --select-sphere")?;
        views.push(IdView {
            camera: fr.camera,
            ids,
            depth_m: &fr.depth,
        });
    }
    Ok((select_by_object_id(x, &views, id, ID_DEPTH_TOLERANCE)?, id))
}
