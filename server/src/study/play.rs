//! Whole episodes with a built-in policy, through the env (sensing, shield, rewards), and their
//! summary with the key names of docs/environment.md "Metrics".

use crate::env::{Env, EnvError, EpisodeMetrics, Moment, Outcome, StepActions};
use crate::scenario::{CostTerm, Scenario};
use crate::shield::Decision;
use crate::world::rng::Stream;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A built-in policy for `simulate`, the audits and the baselines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// Uniform over the offered actions (wait included) at every decision step.
    Random,
    /// The paper's rule-based agent: go with one profile the first moment it is offered.
    GoWhenSafe,
    /// Never go (every trial times out).
    Wait,
    /// The continuous variant (`env.action = "continuous"`): uniform in [-1, 1) at every
    /// decision step, so half the steps wait and half ask for a go at a uniform acceleration
    /// in (0, `ego.max_accel`), whatever the shield's verdict.
    RandomContinuous,
}

/// A built-in policy and its parameter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Policy {
    /// Which policy.
    pub kind: PolicyKind,
    /// Action index of `go-when-safe`'s profile (1 = the first go).
    pub go_action: usize,
}

impl Policy {
    /// The action the policy takes on the shield's verdict `d`, drawing from `rng` where it is random.
    pub fn act(&self, d: &Decision, rng: &mut ChaCha8Rng) -> usize {
        self.act_on(|a| d.mask[a], d.n_actions, rng)
    }

    /// The same choice from any view of the offered actions (an env's `masks()` row, or a mask
    /// that came over the wire), drawing from `rng` exactly as [`Policy::act`] does.
    pub fn act_on(&self, offered: impl Fn(usize) -> bool, n_actions: usize, rng: &mut ChaCha8Rng) -> usize {
        match self.kind {
            PolicyKind::Wait | PolicyKind::RandomContinuous => 0,
            PolicyKind::GoWhenSafe => {
                if self.go_action < n_actions && offered(self.go_action) {
                    self.go_action
                } else {
                    0
                }
            }
            PolicyKind::Random => {
                let n_offered = (0..n_actions).filter(|&a| offered(a)).count();
                let pick = rng.random_range(0..n_offered.max(1));
                (0..n_actions).filter(|&a| offered(a)).nth(pick).unwrap_or(0)
            }
        }
    }
}

impl Policy {
    /// The policy's continuous action (`env.action = "continuous"`), in [-1, 1]: the random
    /// continuous policy's uniform draw, or the discrete choice over the grid the shield
    /// shows (`offered`, `n_actions` = 1 + the grid) as k / grid (0 = wait).
    pub fn act_continuous(
        &self,
        offered: impl Fn(usize) -> bool,
        n_actions: usize,
        rng: &mut ChaCha8Rng,
    ) -> f32 {
        match self.kind {
            PolicyKind::RandomContinuous => rng.random::<f32>() * 2.0 - 1.0,
            _ => {
                let k = self.act_on(offered, n_actions, rng);
                (k as f64 / (n_actions.max(2) - 1) as f64) as f32
            }
        }
    }
}

/// The distance d a timed-out trial counts with in [`Summary::mean_min_distance_all`]: it never
/// went, so it earns no margin (below every d a go can have, which is at least ~4 m).
pub const TIMEOUT_DISTANCE: f64 = 0.0;

/// Aggregate over agent trials, with the key names of docs/environment.md "Metrics".
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Agent trials summarised.
    pub episodes: u64,
    /// Trials that cleared the junction.
    pub successes: u64,
    /// Trials that ended in a collision.
    pub collisions: u64,
    /// Trials that ran out of decision steps.
    pub timeouts: u64,
    /// Mean distance d over the trials that went (timeouts have no manoeuvre).
    pub mean_min_distance: f64,
    /// Mean d over all trials, a timeout counting [`TIMEOUT_DISTANCE`]: a policy cannot raise
    /// it by timing out in the hard cases.
    #[serde(default)]
    pub mean_min_distance_all: f64,
    /// The d a timeout counts with in `mean_min_distance_all`, m.
    #[serde(default)]
    pub timeout_distance: f64,
    /// All traffic's braking vehicle-steps per trial (the paper's measure).
    pub mean_braking_steps: f64,
    /// Braking vehicle-steps per trial of the vehicles whose IDM leader was the ego.
    #[serde(default)]
    pub mean_ego_braking_steps: f64,
    /// Per action (0 = wait, then the go profiles), the decision steps at which the shield
    /// offered it, over every agent's decision steps (empty where not counted).
    #[serde(default)]
    pub offered_steps: Vec<u64>,
    /// Per action, the decision steps at which it was taken (an action not offered counts as wait).
    #[serde(default)]
    pub chosen_steps: Vec<u64>,
    /// Mean decision steps per trial.
    pub mean_decision_steps: f64,
    /// World steps simulated, warm-ups included.
    pub env_steps: u64,
    /// Wall-clock time, s.
    pub seconds: f64,
    /// `env_steps / seconds`.
    pub env_steps_per_second: f64,
    /// Mean decision steps before the go, over trials that went.
    pub mean_time_to_go: f64,
    /// Largest δ the shield stated at a go.
    pub max_delta_at_go: f64,
    /// Mean return per trial.
    pub mean_return: f64,
    /// Mean cost per trial (docs/environment.md, "Costs").
    #[serde(default)]
    pub mean_cost: f64,
    /// Cost summed over every trial.
    #[serde(default)]
    pub cost: f64,
    /// The same per cost term (weighted), by term name.
    #[serde(default)]
    pub costs: BTreeMap<String, f64>,
    /// Trials with a positive cost.
    #[serde(default)]
    pub trials_with_cost: u64,
}

impl Summary {
    /// Adds one finished trial, updating the running means.
    pub fn add(&mut self, m: &EpisodeMetrics) {
        let n = self.episodes as f64;
        let mean = |acc: f64, x: f64| (acc * n + x) / (n + 1.0);
        if m.time_to_go.is_some() {
            // d is the manoeuvre's distance: averaged over the trials that went.
            let went = (self.successes + self.collisions) as f64;
            self.mean_min_distance = (self.mean_min_distance * went + m.min_distance) / (went + 1.0);
        }
        self.mean_braking_steps = mean(self.mean_braking_steps, m.braking_steps as f64);
        self.mean_ego_braking_steps = mean(self.mean_ego_braking_steps, m.ego_braking_steps as f64);
        let d = if m.time_to_go.is_some() { m.min_distance } else { TIMEOUT_DISTANCE };
        self.mean_min_distance_all = mean(self.mean_min_distance_all, d);
        self.timeout_distance = TIMEOUT_DISTANCE;
        self.mean_decision_steps = mean(self.mean_decision_steps, m.decision_steps as f64);
        self.mean_return = mean(self.mean_return, m.episode_return);
        self.mean_cost = mean(self.mean_cost, m.cost);
        self.cost += m.cost;
        self.trials_with_cost += (m.cost > 0.0) as u64;
        for (term, c) in CostTerm::ALL.iter().zip(m.costs) {
            *self.costs.entry(term.name().to_string()).or_insert(0.0) += c;
        }
        if let Some(t) = m.time_to_go {
            let went = (self.successes + self.collisions) as f64;
            self.mean_time_to_go = (self.mean_time_to_go * went + t as f64) / (went + 1.0);
        }
        if let Some(d) = m.delta_at_go {
            self.max_delta_at_go = self.max_delta_at_go.max(d);
        }
        self.episodes += 1;
        match m.outcome {
            Outcome::Success => self.successes += 1,
            Outcome::Collision => self.collisions += 1,
            Outcome::Timeout => self.timeouts += 1,
        }
    }

    /// Counts one decision step of one waiting agent: what the shield offered and what was taken.
    pub fn count_decision(&mut self, offered: impl Fn(usize) -> bool, n_actions: usize, action: usize) {
        if self.offered_steps.len() < n_actions {
            self.offered_steps.resize(n_actions, 0);
            self.chosen_steps.resize(n_actions, 0);
        }
        for a in 0..n_actions {
            self.offered_steps[a] += offered(a) as u64;
        }
        let taken = if action < n_actions && offered(action) { action } else { 0 };
        self.chosen_steps[taken] += 1;
    }

    /// Sets the timing fields once every trial is added.
    pub fn finish(&mut self, env_steps: u64, seconds: f64) {
        self.env_steps = env_steps;
        self.seconds = seconds;
        self.env_steps_per_second = if seconds > 0.0 { env_steps as f64 / seconds } else { 0.0 };
    }
}

/// Plays one episode to its end; every agent uses `policy` with its own random stream.
pub fn play_episode(
    env: &mut Env,
    policy: &Policy,
    seed: u64,
    on_trial: impl FnMut(&EpisodeMetrics),
) -> Result<u64, EnvError> {
    play_episode_with(env, policy, seed, on_trial, |_, _| {})
}

/// Counts, into `summary`, what the shield offers each waiting agent on its clock and what it
/// takes, at the decision step about to be played with `actions` (an agent still waiting for
/// its trial to start is at no decision step).
pub fn count_decisions(summary: &mut Summary, env: &Env, actions: &[i64]) {
    for (i, &a) in actions.iter().enumerate() {
        if env.on_clock(i) && env.world.egos[i].motion == crate::world::ego::EgoMotion::Waiting {
            let d = env.decision(i);
            summary.count_decision(|k| d.offered(k), d.n_actions, a.max(0) as usize);
        }
    }
}

/// [`play_episode`], showing the env to `observe` after the reset, after every world step and
/// after every decision step (renderers and recorders watch an episode through it).
pub fn play_episode_with(
    env: &mut Env,
    policy: &Policy,
    seed: u64,
    on_trial: impl FnMut(&EpisodeMetrics),
    observe: impl FnMut(&Env, Moment<'_>),
) -> Result<u64, EnvError> {
    play_episode_counted(env, policy, seed, on_trial, observe, |_, _| {})
}

/// [`play_episode_with`], also showing `before_step` the env and the actions about to be
/// played at every decision step (to count what was offered and chosen).
pub fn play_episode_counted(
    env: &mut Env,
    policy: &Policy,
    seed: u64,
    mut on_trial: impl FnMut(&EpisodeMetrics),
    mut observe: impl FnMut(&Env, Moment<'_>),
    mut before_step: impl FnMut(&Env, &[i64]),
) -> Result<u64, EnvError> {
    env.reset(seed, None)?;
    observe(env, Moment::Reset);
    let n = env.n_agents();
    let mut rngs: Vec<ChaCha8Rng> = (0..n).map(|i| Stream::Policy { agent: i as u16 }.rng(seed)).collect();
    let continuous = env.spec().is_continuous();
    // In the continuous variant the discrete policies pick from the grid the shield shows;
    // the random continuous policy needs a continuous env.
    if policy.kind == PolicyKind::RandomContinuous && !continuous {
        return Err(EnvError::ActionKind { expected: "discrete (integer)", kind: "discrete" });
    }
    let mut actions = vec![0i64; if continuous { 0 } else { n }];
    let mut accels = vec![0f32; if continuous { n } else { 0 }];
    while !env.done() {
        for (i, a) in actions.iter_mut().enumerate() {
            // What the agent is shown offered: the shield's mask, or everything (replace, off).
            let n_actions = env.decision(i).n_actions;
            *a = if env.active(i) {
                policy.act_on(|k| env.offers(i, k), n_actions, &mut rngs[i]) as i64
            } else {
                0
            };
        }
        for (i, a) in accels.iter_mut().enumerate() {
            let n_actions = env.decision(i).n_actions;
            *a = if env.active(i) {
                policy.act_continuous(|k| env.offers(i, k), n_actions, &mut rngs[i])
            } else {
                0.0
            };
        }
        before_step(env, &actions);
        let step =
            if continuous { StepActions::Continuous(&accels) } else { StepActions::Discrete(&actions) };
        env.step_actions_with(step, |e| observe(e, Moment::World))?;
        observe(env, Moment::Decision { actions: &actions, accels: &accels });
        for info in env.infos() {
            if let Some(m) = &info.episode {
                on_trial(m);
            }
        }
    }
    Ok(env.world.step)
}

/// Runs `episodes` episodes (seeds `seed`, `seed + 1`, …) and summarises every agent's trials.
pub fn simulate(
    scenario: Scenario,
    policy: &Policy,
    episodes: u64,
    seed: u64,
    mut each: impl FnMut(),
) -> Result<Summary, EnvError> {
    let mut env = Env::new(scenario)?;
    let mut summary = Summary::default();
    let mut steps = 0;
    let t0 = std::time::Instant::now();
    for i in 0..episodes {
        let mut trials = Vec::new();
        let mut counts = std::mem::take(&mut summary);
        steps += play_episode_counted(
            &mut env,
            policy,
            seed.wrapping_add(i),
            |m| trials.push(*m),
            |_, _| {},
            |e, a| count_decisions(&mut counts, e, a),
        )?;
        summary = counts;
        for m in &trials {
            summary.add(m);
        }
        each();
    }
    summary.finish(steps, t0.elapsed().as_secs_f64());
    Ok(summary)
}

/// A world for `scenario` with its road built once.
pub fn world_for(scenario: Scenario, seed: u64) -> crate::world::World {
    let road = std::sync::Arc::new(crate::world::road::Road::build(&scenario));
    crate::world::World::new(std::sync::Arc::new(scenario), road, seed)
}
