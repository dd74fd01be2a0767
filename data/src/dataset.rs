//! A dataset folder: `manifest.json` + episode files (docs/data.md).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::episode::Episode;
use crate::error::{DataError, Result};
use crate::snippet::{Snippet, SnippetSpec};

pub const MANIFEST: &str = "manifest.json";
pub const MANIFEST_FORMAT: &str = "hdvpd-dataset";
/// Most steps a manifest entry may claim. `snippets` enumerates windows from the
/// manifest's counts without opening files: an unchecked `steps` of 2⁶⁴ − 1 made it
/// loop for ever (found by the fuzz harness, docs/fuzzing.md).
pub const MAX_EPISODE_STEPS: usize = 1 << 16;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeEntry {
    /// Path relative to the dataset folder.
    pub file: String,
    /// Number of steps (the reader checks it against the file).
    pub steps: usize,
    #[serde(default)]
    pub task: String,
    #[serde(default)]
    pub plan: serde_json::Value,
    #[serde(default)]
    pub outcome: serde_json::Value,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// Candidate plans of one family rolled out from one initial scene.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PlanningSet {
    pub name: String,
    /// "push" (distances) or "grasp" (offsets).
    pub family: String,
    /// Episode files, one per candidate plan, all starting from the same scene.
    pub candidates: Vec<String>,
    pub plans: Vec<serde_json::Value>,
    pub outcomes: Vec<serde_json::Value>,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub episodes: Vec<EpisodeEntry>,
    /// Split name -> episode files (each listed in `episodes`).
    pub splits: HashMap<String, Vec<String>>,
    #[serde(default)]
    pub planning_sets: Vec<PlanningSet>,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// An opened dataset; episodes are opened (mapped and validated) on demand.
pub struct Dataset {
    root: PathBuf,
    manifest: Manifest,
}

impl Dataset {
    /// Reads and checks `dir/manifest.json`: format, splits naming known episodes,
    /// planning sets with one plan and outcome per candidate, files present.
    pub fn open(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        let p = path.display().to_string();
        let bad = |reason: String| DataError::Manifest {
            path: p.clone(),
            reason,
        };
        let text =
            hdvpd_format::read_text(&path, hdvpd_format::MAX_TEXT_FILE_BYTES).map_err(|e| {
                DataError::Io {
                    path: p.clone(),
                    reason: e.to_string(),
                }
            })?;
        let manifest: Manifest =
            serde_json::from_str(&text).map_err(|e| bad(format!("invalid JSON: {e}")))?;
        if manifest.format != MANIFEST_FORMAT {
            return Err(bad(format!(
                "format is `{}`, expected `{MANIFEST_FORMAT}`",
                manifest.format
            )));
        }
        if manifest.format_version != crate::meta::FORMAT_VERSION {
            return Err(bad(format!(
                "format_version {} is not supported",
                manifest.format_version
            )));
        }
        let known: HashSet<&str> = manifest.episodes.iter().map(|e| e.file.as_str()).collect();
        if known.len() != manifest.episodes.len() {
            return Err(bad("an episode file is listed twice".into()));
        }
        for (split, files) in &manifest.splits {
            if let Some(f) = files.iter().find(|f| !known.contains(f.as_str())) {
                return Err(bad(format!(
                    "split `{split}` names `{f}`, which is not in `episodes`"
                )));
            }
        }
        if let Some(e) = manifest
            .episodes
            .iter()
            .find(|e| e.steps > MAX_EPISODE_STEPS)
        {
            return Err(bad(format!(
                "`{}` claims {} steps, more than the limit of {MAX_EPISODE_STEPS}",
                e.file, e.steps
            )));
        }
        for ps in &manifest.planning_sets {
            if ps.plans.len() != ps.candidates.len() || ps.outcomes.len() != ps.candidates.len() {
                return Err(bad(format!(
                    "planning set `{}`: {} candidates, {} plans, {} outcomes",
                    ps.name,
                    ps.candidates.len(),
                    ps.plans.len(),
                    ps.outcomes.len()
                )));
            }
        }
        let all = manifest.episodes.iter().map(|e| &e.file).chain(
            manifest
                .planning_sets
                .iter()
                .flat_map(|p| p.candidates.iter()),
        );
        for f in all {
            if Path::new(f).is_absolute() || f.split('/').any(|c| c == "..") {
                return Err(bad(format!(
                    "`{f}` must be a path inside the dataset folder"
                )));
            }
            if !dir.join(f).is_file() {
                return Err(bad(format!("`{f}` does not exist")));
            }
        }
        Ok(Dataset {
            root: dir.to_path_buf(),
            manifest,
        })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Indices into `manifest().episodes` of a split (e.g. "train", "val").
    pub fn split(&self, name: &str) -> Result<Vec<usize>> {
        let files = self
            .manifest
            .splits
            .get(name)
            .ok_or_else(|| DataError::Manifest {
                path: self.root.join(MANIFEST).display().to_string(),
                reason: format!("no split `{name}`"),
            })?;
        let index: HashMap<&str, usize> = self
            .manifest
            .episodes
            .iter()
            .enumerate()
            .map(|(i, e)| (e.file.as_str(), i))
            .collect();
        Ok(files.iter().map(|f| index[f.as_str()]).collect())
    }

    /// Opens episode `i` of the manifest, checking its step count against the entry.
    pub fn episode(&self, i: usize) -> Result<Episode> {
        let entry = self.manifest.episodes.get(i).ok_or(DataError::OutOfRange {
            what: "episode",
            index: i,
            len: self.manifest.episodes.len(),
        })?;
        let ep = self.open_file(&entry.file)?;
        if ep.steps() != entry.steps {
            return Err(DataError::Manifest {
                path: self.root.join(MANIFEST).display().to_string(),
                reason: format!(
                    "`{}` has {} steps, the manifest says {}",
                    entry.file,
                    ep.steps(),
                    entry.steps
                ),
            });
        }
        Ok(ep)
    }

    /// Opens any file of the dataset by its relative path (e.g. a planning candidate).
    pub fn open_file(&self, file: &str) -> Result<Episode> {
        Episode::open(&self.root.join(file))
    }

    /// All training snippets of a split, in manifest order: episode by episode, window
    /// starts ascending. Uses the manifest's step counts (no file is opened).
    pub fn snippets(&self, split: &str, spec: SnippetSpec) -> Result<Vec<Snippet>> {
        let mut out = Vec::new();
        for i in self.split(split)? {
            let steps = self.manifest.episodes[i].steps;
            out.extend(spec.starts(steps).map(|start| Snippet {
                episode: i,
                start,
                len: spec.len,
            }));
        }
        Ok(out)
    }
}
