//! Where the lane grid and the ego vector sit in a flat observation (read from the env's spec).

use anyhow::{bail, Result};
use junction::env::EnvSpec;
use serde::{Deserialize, Serialize};

/// The observation layout the nets are built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObsLayout {
    pub obs_len: usize,
    pub n_actions: usize,
    /// Offset of the grid, stored lane-major as [lanes, bins, channels].
    pub grid_offset: usize,
    pub lanes: usize,
    pub bins: usize,
    pub channels: usize,
    pub ego_offset: usize,
    pub ego_len: usize,
    /// Index of the ego's `committed` flag in the observation.
    pub committed_index: usize,
}

impl ObsLayout {
    pub fn from_spec(spec: &EnvSpec) -> Result<Self> {
        let field = |name: &str| spec.obs_fields.iter().find(|f| f.name == name);
        let (Some(grid), Some(ego)) = (field("grid"), field("ego")) else {
            bail!("the observation has no 'grid' and 'ego' fields: {:?}", spec.obs_fields);
        };
        let [lanes, bins, channels] = grid.shape[..] else {
            bail!("grid shape {:?} is not [lanes, bins, channels]", grid.shape);
        };
        let [ego_len] = ego.shape[..] else {
            bail!("ego shape {:?} is not a vector", ego.shape);
        };
        let Some(committed) = ego.labels.iter().position(|l| l == "committed") else {
            bail!("the ego vector has no 'committed' entry: {:?}", ego.labels);
        };
        let layout = Self {
            obs_len: spec.obs_len,
            n_actions: spec.n_actions,
            grid_offset: grid.offset,
            lanes,
            bins,
            channels,
            ego_offset: ego.offset,
            ego_len,
            committed_index: ego.offset + committed,
        };
        if layout.grid_offset + lanes * bins * channels > layout.obs_len
            || layout.ego_offset + ego_len > layout.obs_len
        {
            bail!("observation fields run past obs_len {}", layout.obs_len);
        }
        Ok(layout)
    }

    pub fn grid_len(&self) -> usize {
        self.lanes * self.bins * self.channels
    }

    /// The agent has committed to a go: its actions no longer matter.
    pub fn committed(&self, obs: &[f32]) -> bool {
        obs[self.committed_index] > 0.5
    }
}
