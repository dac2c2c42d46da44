//! Whole episodes over the world with a built-in policy, and their summary (DESIGN §6 keys).
//!
//! Until the environment stage exists this runner has no shield: every go is allowed.

use crate::scenario::Scenario;
use crate::world::ego::EgoMotion;
use crate::world::rng::Stream;
use crate::world::road::Road;
use crate::world::World;
use rand::Rng;
use serde::Serialize;
use std::sync::Arc;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Policy {
    /// Uniform over wait and the go actions at every decision step.
    Random,
    /// Never go (every trial times out).
    Wait,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Success,
    Collision,
    Timeout,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EpisodeResult {
    pub outcome: Outcome,
    pub min_distance: f64,
    pub braking_steps: u64,
    pub decision_steps: u32,
    pub env_steps: u64,
}

/// Runs one episode of the first ego of the scenario.
pub fn run_episode(world: &mut World, policy: Policy, seed: u64) -> EpisodeResult {
    world.reset(seed);
    let sc = world.scenario.clone();
    let warmup = (sc.time.warmup / sc.time.dt).round() as u64;
    for _ in 0..warmup {
        world.step();
    }
    let mut rng = Stream::Policy { agent: 0 }.rng(seed);
    let path = &world.road.paths[0];
    let clear_s = path.clear_s;
    let n_actions = sc.ego[0].go_accels.len() + 1;
    let mut res = EpisodeResult {
        outcome: Outcome::Timeout,
        min_distance: world.truth[0].min_gap,
        braking_steps: 0,
        decision_steps: 0,
        env_steps: 0,
    };
    loop {
        if world.egos[0].motion == EgoMotion::Waiting {
            if res.decision_steps >= sc.time.decision_steps {
                res.outcome = Outcome::Timeout;
                break;
            }
            res.decision_steps += 1;
            let action = match policy {
                Policy::Random => rng.random_range(0..n_actions),
                Policy::Wait => 0,
            };
            if action > 0 {
                world.egos[0].commit(sc.ego[0].go_accels[action - 1]);
            }
        }
        world.step();
        res.env_steps += 1;
        res.braking_steps += world.braking as u64;
        res.min_distance = res.min_distance.min(world.truth[0].min_gap);
        if world.truth[0].collided {
            res.outcome = Outcome::Collision;
            break;
        }
        let e = &world.egos[0];
        if e.s >= clear_s && e.speed >= e.target_speed {
            res.outcome = Outcome::Success;
            break;
        }
    }
    res
}

/// Aggregate over episodes, with the key names of DESIGN §6.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Summary {
    pub episodes: u64,
    pub successes: u64,
    pub collisions: u64,
    pub timeouts: u64,
    pub mean_min_distance: f64,
    pub mean_braking_steps: f64,
    pub mean_decision_steps: f64,
    pub env_steps: u64,
    pub seconds: f64,
    pub env_steps_per_second: f64,
}

impl Summary {
    pub fn add(&mut self, r: &EpisodeResult) {
        let n = self.episodes as f64;
        let mean = |m: f64, x: f64| (m * n + x) / (n + 1.0);
        self.mean_min_distance = mean(self.mean_min_distance, r.min_distance);
        self.mean_braking_steps = mean(self.mean_braking_steps, r.braking_steps as f64);
        self.mean_decision_steps = mean(self.mean_decision_steps, r.decision_steps as f64);
        self.episodes += 1;
        match r.outcome {
            Outcome::Success => self.successes += 1,
            Outcome::Collision => self.collisions += 1,
            Outcome::Timeout => self.timeouts += 1,
        }
        self.env_steps += r.env_steps;
    }

    pub fn finish(&mut self, seconds: f64) {
        self.seconds = seconds;
        self.env_steps_per_second = if seconds > 0.0 { self.env_steps as f64 / seconds } else { 0.0 };
    }
}

/// A world for `scenario` with its road built once.
pub fn world_for(scenario: Scenario, seed: u64) -> World {
    let road = Arc::new(Road::build(&scenario));
    World::new(Arc::new(scenario), road, seed)
}
