//! The declared shape of what an agent sees and does: one place for the observation layout,
//! the action space and the agents, reported as is by the server's `make` (the types are the
//! protocol's, so the clients read exactly this).

use crate::scenario::{ActionKind, CostTerm, Scenario};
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
        // Every ego has the same number of go profiles (checked by the env); in the continuous
        // variant they are the grid the observation's `safe_accels` shows the verdict on.
        let go_accels = sc.ego[0].planned_accels(sc.env.action);
        let continuous = sc.env.action == ActionKind::Continuous;
        let safe_accels = if continuous { go_accels.clone() } else { Vec::new() };
        let mut obs_fields = vec![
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
        ];
        if continuous {
            obs_fields.push(ObsField {
                name: "safe_accels".into(),
                offset: grid_len + EGO_FEATURES.len(),
                shape: vec![safe_accels.len()],
                labels: safe_accels.iter().map(|a| format!("{a}")).collect(),
                low: 0.0,
                high: 1.0,
            });
        }
        EnvSpec {
            scenario: sc.name.clone(),
            agents: sc.ego.iter().map(|e| e.name.clone()).collect(),
            obs_len: grid_len + EGO_FEATURES.len() + safe_accels.len(),
            obs_fields,
            n_actions: go_accels.len() + 1,
            go_accels,
            lanes: lanes.iter().map(|s| s.to_string()).collect(),
            bins,
            decision_steps: sc.time.decision_steps,
            dt: sc.time.dt,
            cost_terms: CostTerm::ALL.iter().map(|t| t.name().to_string()).collect(),
            action: sc.env.action.name().to_string(),
            max_accel: continuous.then_some(sc.ego[0].max_accel),
            safe_accels,
        }
    }
}
