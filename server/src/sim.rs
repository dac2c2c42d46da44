//! Whole episodes of the first ego with a built-in policy, through sensing and the shield, and
//! their summary (DESIGN §6 keys). The environment stage builds on the same sequence.

use crate::scenario::Scenario;
use crate::sensing::Sensor;
use crate::shield::{Decision, ShieldPlan};
use crate::world::ego::EgoMotion;
use crate::world::rng::Stream;
use crate::world::road::{EgoId, Road};
use crate::world::World;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::sync::Arc;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// Uniform over the offered actions (wait included) at every decision step.
    Random,
    /// The paper's rule-based agent: go with one profile the first moment it is offered.
    GoWhenSafe,
    /// Never go (every trial times out).
    Wait,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Policy {
    pub kind: PolicyKind,
    /// Action index of `go-when-safe`'s profile (1 = the first go).
    pub go_action: usize,
}

impl Policy {
    fn act(&self, d: &Decision, rng: &mut ChaCha8Rng) -> usize {
        match self.kind {
            PolicyKind::Wait => 0,
            PolicyKind::GoWhenSafe => {
                if d.offered(self.go_action) {
                    self.go_action
                } else {
                    0
                }
            }
            PolicyKind::Random => {
                let n = d.mask[..d.n_actions].iter().filter(|m| **m).count();
                let mut pick = rng.random_range(0..n.max(1));
                for a in 0..d.n_actions {
                    if d.mask[a] {
                        if pick == 0 {
                            return a;
                        }
                        pick -= 1;
                    }
                }
                0
            }
        }
    }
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
    /// Smallest footprint gap to traffic during the trial (capped).
    pub min_distance: f64,
    /// Braking traffic vehicle-steps during the trial.
    pub braking_steps: u64,
    pub decision_steps: u32,
    /// Steps simulated in the episode, warm-up and the wait for the first go included.
    pub env_steps: u64,
    /// Decision steps before the go (None if it never went).
    pub time_to_go: Option<u32>,
    /// The shield's δ for the chosen go at the moment of going.
    pub delta_at_go: Option<f64>,
}

/// World, sensor and shield of one ego's episodes, reusing storage across episodes.
pub struct Runner {
    pub world: World,
    pub sensor: Sensor,
    pub shield: Arc<ShieldPlan>,
}

impl Runner {
    pub fn new(scenario: Scenario, seed: u64) -> Self {
        let road = Arc::new(Road::build(&scenario));
        let shield = Arc::new(ShieldPlan::new(&scenario, &road));
        let world = World::new(Arc::new(scenario), road, seed);
        let sensor = Sensor::new(&world);
        Self { world, sensor, shield }
    }

    /// One world step followed by the sensor's update.
    pub fn step(&mut self) {
        self.world.step();
        self.sensor.observe(&self.world);
    }

    pub fn decide(&self) -> Decision {
        self.shield.decide(&self.world, EgoId(0), &self.sensor.tracks)
    }

    /// Resets to episode `seed`, warms traffic up and waits for the shield's first offered go
    /// (at most `time.max_start_wait`); returns the steps simulated.
    pub fn start_episode(&mut self, seed: u64) -> u64 {
        self.world.reset(seed);
        self.sensor.reset();
        let t = &self.world.scenario.time;
        let warmup = (t.warmup / t.dt).round() as u64;
        let max_wait = (t.max_start_wait / t.dt).round() as u64;
        for _ in 0..warmup {
            self.step();
        }
        let mut steps = warmup;
        for _ in 0..max_wait {
            if self.decide().any_go() {
                break;
            }
            self.step();
            steps += 1;
        }
        steps
    }

    pub fn run_episode(&mut self, policy: &Policy, seed: u64) -> EpisodeResult {
        let mut env_steps = self.start_episode(seed);
        let mut rng = Stream::Policy { agent: 0 }.rng(seed);
        let sc = self.world.scenario.clone();
        let clear_s = self.world.road.paths[0].clear_s;
        let mut res = EpisodeResult {
            outcome: Outcome::Timeout,
            min_distance: self.world.truth[0].min_gap,
            braking_steps: 0,
            decision_steps: 0,
            env_steps: 0,
            time_to_go: None,
            delta_at_go: None,
        };
        loop {
            if self.world.egos[0].motion == EgoMotion::Waiting {
                if res.decision_steps >= sc.time.decision_steps {
                    break;
                }
                let d = self.decide();
                let action = policy.act(&d, &mut rng);
                res.decision_steps += 1;
                if action > 0 && d.offered(action) {
                    self.world.egos[0].commit(sc.ego[0].go_accels[action - 1]);
                    res.time_to_go = Some(res.decision_steps - 1);
                    res.delta_at_go = Some(d.delta[action - 1]);
                }
            }
            self.step();
            env_steps += 1;
            res.braking_steps += self.world.braking as u64;
            res.min_distance = res.min_distance.min(self.world.truth[0].min_gap);
            if self.world.truth[0].collided {
                res.outcome = Outcome::Collision;
                break;
            }
            let e = &self.world.egos[0];
            if e.s >= clear_s && e.speed >= e.target_speed {
                res.outcome = Outcome::Success;
                break;
            }
        }
        res.env_steps = env_steps;
        res
    }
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
    /// Mean decision steps before the go, over episodes that went.
    pub mean_time_to_go: f64,
    /// Largest δ the shield stated at a go.
    pub max_delta_at_go: f64,
}

impl Summary {
    pub fn add(&mut self, r: &EpisodeResult) {
        let n = self.episodes as f64;
        let mean = |m: f64, x: f64| (m * n + x) / (n + 1.0);
        self.mean_min_distance = mean(self.mean_min_distance, r.min_distance);
        self.mean_braking_steps = mean(self.mean_braking_steps, r.braking_steps as f64);
        self.mean_decision_steps = mean(self.mean_decision_steps, r.decision_steps as f64);
        if let Some(t) = r.time_to_go {
            let went = (self.successes + self.collisions) as f64;
            self.mean_time_to_go = (self.mean_time_to_go * went + t as f64) / (went + 1.0);
        }
        if let Some(d) = r.delta_at_go {
            self.max_delta_at_go = self.max_delta_at_go.max(d);
        }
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

/// Runs `episodes` episodes (seeds `seed`, `seed + 1`, …) and summarises them.
pub fn simulate(
    scenario: Scenario,
    policy: &Policy,
    episodes: u64,
    seed: u64,
    mut each: impl FnMut(),
) -> Summary {
    let mut runner = Runner::new(scenario, seed);
    let mut summary = Summary::default();
    let t0 = std::time::Instant::now();
    for i in 0..episodes {
        let r = runner.run_episode(policy, seed.wrapping_add(i));
        summary.add(&r);
        each();
    }
    summary.finish(t0.elapsed().as_secs_f64());
    summary
}

/// A world for `scenario` with its road built once.
pub fn world_for(scenario: Scenario, seed: u64) -> World {
    let road = Arc::new(Road::build(&scenario));
    World::new(Arc::new(scenario), road, seed)
}
