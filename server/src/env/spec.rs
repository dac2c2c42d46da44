//! The declared shape of what an agent sees and does: one place for the observation layout,
//! the action space and the agents, reported as is by the server's `make`.

use crate::scenario::Scenario;
use serde::{Deserialize, Serialize};

/// Channels of an occupied grid bin, in order.
pub const GRID_CHANNELS: [&str; 3] = ["heading", "speed", "occupied"];
/// Entries of the ego vector, in order.
pub const EGO_FEATURES: [&str; 4] = ["speed", "progress", "steps_left", "committed"];

/// One named block of the flat float32 observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsField {
    pub name: String,
    /// Offset into the flat observation, in elements.
    pub offset: usize,
    /// Row-major shape of the block.
    pub shape: Vec<usize>,
    /// What each index of the last axis means.
    pub labels: Vec<String>,
    /// Every value lies in [low, high].
    pub low: f32,
    pub high: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    pub scenario: String,
    pub agents: Vec<String>,
    /// Length of one agent's flat float32 observation.
    pub obs_len: usize,
    pub obs_fields: Vec<ObsField>,
    /// Discrete(n): 0 = wait, 1.. = go with `go_accels[i - 1]`.
    pub n_actions: usize,
    pub go_accels: Vec<f64>,
    pub lanes: Vec<String>,
    pub bins: usize,
    pub decision_steps: u32,
    pub dt: f64,
}

impl EnvSpec {
    pub fn new(sc: &Scenario, lanes: &[&str]) -> Self {
        let bins = sc.observation.bins as usize;
        let grid_len = lanes.len() * bins * GRID_CHANNELS.len();
        // Every ego has the same number of go profiles (checked by the env).
        let go_accels = sc.ego[0].go_accels.clone();
        Self {
            scenario: sc.name.clone(),
            agents: sc.ego.iter().map(|e| e.name.clone()).collect(),
            obs_len: grid_len + EGO_FEATURES.len(),
            obs_fields: vec![
                ObsField {
                    name: "grid".into(),
                    offset: 0,
                    shape: vec![lanes.len(), bins, GRID_CHANNELS.len()],
                    labels: GRID_CHANNELS.iter().map(|s| s.to_string()).collect(),
                    low: -1.0,
                    high: 2.0,
                },
                ObsField {
                    name: "ego".into(),
                    offset: grid_len,
                    shape: vec![EGO_FEATURES.len()],
                    labels: EGO_FEATURES.iter().map(|s| s.to_string()).collect(),
                    low: 0.0,
                    high: 1.0,
                },
            ],
            n_actions: go_accels.len() + 1,
            go_accels,
            lanes: lanes.iter().map(|s| s.to_string()).collect(),
            bins,
            decision_steps: sc.time.decision_steps,
            dt: sc.time.dt,
        }
    }
}
