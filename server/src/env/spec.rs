//! The declared shape of what an agent sees and does: one place for the observation layout,
//! the action space and the agents, reported as is by the server's `make` (the types are the
//! protocol's, so the clients read exactly this).

use crate::scenario::{CostTerm, Scenario};
/// The wire's types, re-exported rather than mirrored: the env declares its spaces in exactly
/// the type `make` sends, so no conversion can drift. (The scenario's `[env]` section is
/// another thing, [`EnvRules`](crate::scenario::EnvRules).)
pub use junction_protocol::EnvSpec;
use junction_protocol::ObsField;

/// Channels of an occupied grid bin, in order.
pub(crate) const GRID_CHANNELS: [&str; 3] = ["heading", "speed", "occupied"];
/// Entries of the ego vector, in order.
pub(crate) const EGO_FEATURES: [&str; 4] = ["speed", "progress", "steps_left", "committed"];

/// The spec of an env of `sc` whose main road has `lanes`.
pub(crate) fn build(sc: &Scenario, lanes: &[&str]) -> EnvSpec {
    {
        let bins = sc.observation.bins as usize;
        let grid_len = lanes.len() * bins * GRID_CHANNELS.len();
        // Every ego has the same number of go profiles (checked by the env).
        let go_accels = sc.ego[0].go_accels.clone();
        EnvSpec {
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
            cost_terms: CostTerm::ALL.iter().map(|t| t.name().to_string()).collect(),
        }
    }
}
