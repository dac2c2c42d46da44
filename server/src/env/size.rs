//! What an env of a scenario will take, computed from the scenario alone, before anything is
//! built: the server admits a scenario by it (docs/protocol.md §9, "Admission").

use super::spec::{EGO_FEATURES, GRID_CHANNELS};
use crate::scenario::{ActionKind, Scenario, ACCEL_GRID};
use crate::sensing::stress::{Detection, MAX_CLUTTER};
use crate::sensing::Track;
use crate::shield::MAX_ACTIONS;
use crate::world::traffic::Vehicle;

/// Main-road lanes of every layout (the stems carry no traffic).
const LANES: u64 = 2;

/// The sizes of an env of one scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvSize {
    /// Agents (egos).
    pub agents: u64,
    /// Floats of one agent's observation.
    pub obs_len: u64,
    /// Actions of one agent (wait and the go profiles).
    pub n_actions: u64,
    /// Bytes one env holds on its own: its lanes' vehicles (room for jammed lanes), every
    /// sensor's tracks of them, and its output buffers.
    pub env_bytes: u64,
    /// Bytes a handle's envs share: the free-flow profile and every go profile's steps.
    pub shared_bytes: u64,
    /// Bytes an env adds to a step reply (its blocks; infos not counted).
    pub reply_bytes: u64,
    /// World steps of `time.warmup`.
    pub warmup_steps: u64,
    /// IDM sub-steps per world step (`time.dt / traffic.idm.stepping`).
    pub idm_sub_steps: u64,
    /// Go-profile steps of the shield: egos × go profiles × `shield.horizon_steps`.
    pub plan_steps: u64,
}

fn steps(secs: f64, dt: f64) -> u64 {
    let s = (secs / dt).round();
    if s.is_finite() && s >= 0.0 {
        s.min(1e15) as u64
    } else {
        u64::MAX
    }
}

impl EnvSize {
    /// The sizes of an env of `sc` (validated).
    pub fn of(sc: &Scenario) -> Self {
        let agents = sc.ego.len() as u64;
        let continuous = sc.env.action == ActionKind::Continuous;
        // Go profiles per ego: its go_accels, or the continuous variant's grid.
        let profiles =
            |e: &crate::scenario::EgoSpec| if continuous { ACCEL_GRID } else { e.go_accels.len() } as u64;
        let n_actions = sc.ego.first().map_or(1, |e| profiles(e) + 1);
        let bins = sc.observation.bins as u64;
        // The continuous variant's observation ends with the verdict on its grid.
        let verdict = if continuous { ACCEL_GRID as u64 } else { 0 };
        let obs_len = LANES * bins * GRID_CHANNELS.len() as u64 + EGO_FEATURES.len() as u64 + verdict;
        let lane = 2.0 * sc.road.arm_length / (sc.traffic.length + sc.traffic.idm.min_gap).max(0.1);
        let per_lane = if lane.is_finite() { lane.ceil().min(1e12) as u64 + 1 } else { u64::MAX };
        let vehicles = per_lane.saturating_mul(LANES);
        let vehicle_bytes = vehicles.saturating_mul(std::mem::size_of::<Vehicle>() as u64);
        // With `sensing.coast_steps` and `sensing.clutter`, false detections' tracks coast too.
        let coasting =
            if sc.sensing.clutter > 0.0 { MAX_CLUTTER as u64 * sc.sensing.coast_steps as u64 } else { 0 };
        let track_bytes = vehicles
            .saturating_add(coasting)
            .saturating_mul(agents)
            .saturating_mul(std::mem::size_of::<Track>() as u64);
        // With `sensing.latency`: every sensor keeps that many steps of detections, each with
        // room for every vehicle and the most false detections of a step.
        let latency = sc.sensing.latency_steps(sc.time.dt);
        let delayed =
            if sc.sensing.clutter > 0.0 { vehicles.saturating_add(MAX_CLUTTER as u64) } else { vehicles };
        let delay_bytes = delayed
            .saturating_mul(latency)
            .saturating_mul(agents)
            .saturating_mul(std::mem::size_of::<Detection>() as u64);
        let outputs = agents * (obs_len * 4 + n_actions + 64) + LANES * bins * 8;
        let env_bytes = vehicle_bytes
            .saturating_add(track_bytes)
            .saturating_add(delay_bytes)
            .saturating_add(outputs)
            .saturating_add(16_384);
        let warmup_steps = steps(sc.time.warmup, sc.time.dt);
        // The continuous variant also plans each request, in one plan per env (counted here as
        // one more profile, shared or not).
        let plans: u64 = sc.ego.iter().map(profiles).sum::<u64>() + continuous as u64;
        let plan_steps = plans.saturating_mul(sc.shield.horizon_steps as u64);
        // Per plan step: a footprint (about 48 bytes) and a lane step on each lane (32 bytes).
        let shared_bytes =
            plan_steps.saturating_mul(48 + 32 * LANES).saturating_add(warmup_steps.saturating_mul(16));
        // Per agent: its observation (f32), mask, reward (f32) and three flags.
        let reply_bytes = agents * (obs_len * 4 + n_actions + 4 + 3);
        debug_assert!(n_actions as usize <= MAX_ACTIONS);
        Self {
            agents,
            obs_len,
            n_actions,
            env_bytes,
            shared_bytes,
            reply_bytes,
            warmup_steps,
            idm_sub_steps: steps(sc.time.dt, sc.traffic.idm.stepping).max(1),
            plan_steps,
        }
    }
}
