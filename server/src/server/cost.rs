//! What a request costs, in world steps: for refusing requests dearer than `max_request_cost`
//! before any work (docs/protocol.md §9), and for running large ones off the serving loop so
//! that the other clients keep being answered meanwhile.

use crate::env::Env;
use crate::scenario::Scenario;
use std::sync::Arc;

/// World steps above which a request runs off the serving loop (a few hundred ms of work at
/// most; an episode start's bound is mostly its longest wait for a go, rarely all spent).
pub(crate) const OFFLOAD_COST: u64 = 100_000;

/// What building an env (a `make`, a reset with options, the first restart after one) costs
/// beside its world steps, counted as world steps: its road and shield plans take about 13 ms
/// for `t-junction-left`, as long as 25,000 waiting world steps.
pub(crate) const REBUILD_COST: u64 = 25_000;

/// What one step of the road's free-flow profile costs, in world steps (64 runs of a lone
/// vehicle over `time.warmup`: 3 s for an hour at dt 0.01).
const PROFILE_STEP_COST: u64 = 16;

/// What building an env of `sc` costs, counted as world steps: only where the work runs
/// depends on it, never whether it is accepted.
pub(crate) fn build_cost(sc: &Scenario) -> u64 {
    let t = &sc.time;
    let moves = (t.warmup / t.dt).round();
    let moves = if moves.is_finite() && moves >= 0.0 { moves.min(u64::MAX as f64) as u64 } else { u64::MAX };
    REBUILD_COST.saturating_add(moves.saturating_mul(PROFILE_STEP_COST))
}

/// World steps one episode start of `sc` can simulate: the fresh start (`time.settle` after a
/// placed start, `time.warmup` for a warm-up: `env.start`), the longest wait for the first
/// offered go, and one trial; with an ego on the main road, also a fresh start and a wait for
/// room that found none (the start is then made again with the ego on the road).
pub(crate) fn episode_cost(sc: &Scenario) -> u64 {
    let start = sc.fresh_start_steps().saturating_add(sc.max_start_wait_steps());
    let starts = if sc.ego.iter().any(|e| e.route.starts_on_main_road()) { 2 } else { 1 };
    start.saturating_mul(starts).saturating_add(sc.time.decision_steps as u64)
}

/// Whether the env's next start without options rebuilds it (its episode ran with options).
pub(crate) fn rebuilds(env: &Env) -> bool {
    let (now, base) = (env.scenario(), env.base_scenario());
    !Arc::ptr_eq(now, base) && **now != **base
}

/// What restarting the env in its handle's own scenario (an autoreset, a reset without
/// options) can cost, for deciding where it runs.
pub(crate) fn restart_cost(env: &Env) -> u64 {
    let rebuild = if rebuilds(env) { build_cost(env.base_scenario()) } else { 0 };
    episode_cost(env.base_scenario()).saturating_add(rebuild)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bound covers the longest start an env can make: a main-road ego's second start
    /// after its wait for room found none is counted (docs/protocol.md, `max_request_cost`).
    #[test]
    fn an_episode_start_with_a_main_road_ego_counts_the_start_twice() {
        let left = Scenario::load("t-junction-left").unwrap();
        assert_eq!(episode_cost(&left), 150 + 3000 + 100);
        let two = Scenario::load("t-junction-two-egos").unwrap();
        assert_eq!(episode_cost(&two), 2 * (300 + 3000) + 100);
        let four = Scenario::load("four-way-two-egos").unwrap();
        assert_eq!(episode_cost(&four), 300 + 3000 + 100);
    }
}
