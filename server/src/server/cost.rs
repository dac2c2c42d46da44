//! What a request costs, in world steps: for refusing requests dearer than `max_request_cost`
//! before any work (docs/protocol.md §9).

use crate::scenario::Scenario;

/// World steps one episode start of `sc` can simulate: the fresh start (`time.settle` after a
/// placed start, `time.warmup` for a warm-up: `env.start`), the longest wait for the first
/// offered go, and one trial; with an ego on the main road, also a fresh start and a wait for
/// room that found none (the start is then made again with the ego on the road).
pub(crate) fn episode_cost(sc: &Scenario) -> u64 {
    let start = sc.fresh_start_steps().saturating_add(sc.max_start_wait_steps());
    let starts = if sc.ego.iter().any(|e| e.route.starts_on_main_road()) { 2 } else { 1 };
    start.saturating_mul(starts).saturating_add(sc.time.decision_steps as u64)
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
