//! Training snippets from a dataset folder of the episode format (crate `hdvpd-data`,
//! docs/data.md): windows of 2 + K consecutive steps of one split.

use std::path::{Path, PathBuf};

use hdvpd_data::{Dataset, SnippetSpec};

use crate::data::{CameraFrame, Labels, Snippet, SnippetSource};
use crate::error::{Result, TrainError};

fn data_err(e: hdvpd_data::DataError) -> TrainError {
    TrainError::Data(e.to_string())
}

/// Every window of `len` steps (start stride `stride`) of a split.
pub struct EpisodeSource {
    dataset: Dataset,
    windows: Vec<hdvpd_data::Snippet>,
    pub root: PathBuf,
}

impl EpisodeSource {
    pub fn open(dir: &Path, split: &str, len: usize, stride: usize) -> Result<Self> {
        let dataset = Dataset::open(dir).map_err(data_err)?;
        let spec = SnippetSpec::new(len, stride).map_err(data_err)?;
        let windows = dataset.snippets(split, spec).map_err(data_err)?;
        if windows.is_empty() {
            return Err(TrainError::Data(format!(
                "{}: split `{split}` has no window of {len} steps",
                dir.display()
            )));
        }
        Ok(EpisodeSource {
            dataset,
            windows,
            root: dir.to_path_buf(),
        })
    }
}

impl SnippetSource for EpisodeSource {
    fn len(&self) -> usize {
        self.windows.len()
    }

    fn get(&self, index: usize) -> Result<Snippet> {
        let w = self.windows.get(index).ok_or_else(|| {
            TrainError::Data(format!(
                "snippet {index} out of range ({})",
                self.windows.len()
            ))
        })?;
        let ep = self.dataset.episode(w.episode).map_err(data_err)?;
        let (width, height) = (ep.width(), ep.height());
        let mut frames = Vec::with_capacity(w.len);
        let mut skeleton = Vec::with_capacity(w.len);
        let (mut ids, mut poses) = (Vec::new(), Vec::new());
        let mut labelled = ep.meta().robot_id.is_some();
        for t in w.steps() {
            let mut row = Vec::with_capacity(ep.cameras());
            for c in 0..ep.cameras() {
                row.push(CameraFrame {
                    width,
                    height,
                    rgb: ep.rgb(t, c).map_err(data_err)?.to_vec(),
                    depth: ep.depth_m(t, c).map_err(data_err)?,
                    k: ep.intrinsics(c).map_err(data_err)?,
                    cam_to_world: ep.extrinsic(t, c).map_err(data_err)?,
                });
            }
            frames.push(row);
            skeleton.push(ep.skeleton(t).map_err(data_err)?);
            if labelled {
                let mut step_ids = Vec::with_capacity(ep.cameras());
                for c in 0..ep.cameras() {
                    match ep.object_ids(t, c).map_err(data_err)? {
                        Some(v) => step_ids.push(v.to_vec()),
                        None => labelled = false,
                    }
                }
                ids.push(step_ids);
                match ep.object_poses(t).map_err(data_err)? {
                    Some(p) => poses.push(p),
                    None => labelled = false,
                }
            }
        }
        let labels = labelled.then(|| Labels {
            ids,
            poses,
            robot_id: ep.meta().robot_id.unwrap_or(255),
        });
        Ok(Snippet {
            frames,
            skeleton,
            labels,
        })
    }
}
