//! Training snippets: windows of consecutive steps of an episode (docs/model.md §7: 8 steps,
//! 2 inputs + 6 predicted, 500 ms apart).

use crate::error::{DataError, Result};

/// Window length and stride (in steps).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SnippetSpec {
    pub len: usize,
    pub stride: usize,
}

impl Default for SnippetSpec {
    fn default() -> Self {
        SnippetSpec { len: 8, stride: 1 }
    }
}

impl SnippetSpec {
    pub fn new(len: usize, stride: usize) -> Result<Self> {
        if len == 0 || stride == 0 {
            return Err(DataError::Snippet(format!(
                "length and stride must be at least 1 (got length {len}, stride {stride})"
            )));
        }
        Ok(SnippetSpec { len, stride })
    }

    /// Start steps of the windows of an episode with `steps` steps (none when the
    /// episode is shorter than a window).
    pub fn starts(&self, steps: usize) -> impl Iterator<Item = usize> {
        let last = steps.checked_sub(self.len);
        let stride = self.stride;
        (0..=last.unwrap_or(0))
            .step_by(stride)
            .filter(move |_| last.is_some())
    }
}

/// One window: episode `episode` (index into a dataset's episode list), steps
/// `start .. start + len`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Snippet {
    pub episode: usize,
    pub start: usize,
    pub len: usize,
}

impl Snippet {
    /// Step numbers of the window.
    pub fn steps(&self) -> std::ops::Range<usize> {
        self.start..self.start + self.len
    }
}
