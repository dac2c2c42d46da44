//! The environment: what an RL agent sees and gets. One `Env` is one intersection with one or
//! more egos (agents), reused across episodes without allocating per step.
//!
//! Episode: reset warms traffic up, then advances to the first moment the shield offers some
//! ego a go; each agent's 100-step clock starts at the first go offered to it. An agent's trial
//! ends in success (past every conflict zone at target speed), collision, or timeout (its clock
//! ran out while waiting); all three are `terminated`. A finished agent leaves; the episode ends
//! when every agent has finished.

pub(crate) mod cost;
mod episode;
mod meter;
pub mod observe;
pub(crate) mod reward;
pub mod size;
pub(crate) mod spec;

use crate::scenario::{
    ActionKind, CostTerm, InvalidAction, Scenario, ScenarioError, ShieldMode, StartMethod,
    TrafficBetweenEpisodes,
};
use crate::sensing::kalman::Gains;
use crate::sensing::Sensor;
use crate::shield::{Decision, GoPlan, ShieldPlan, MAX_ACTIONS};
use crate::world::ego::EgoMotion;
use crate::world::road::{EgoId, Road};
use crate::world::World;
pub use episode::{Moment, Outcome};
use meter::Meter;
use observe::{encode, EgoFeatures, Grid};
use serde::Serialize;
pub use spec::EnvSpec;
use std::sync::Arc;

/// Why the env refused a call; the message says what to send instead.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EnvError {
    /// The action list must have one entry per agent.
    #[error("expected {expected} actions (one per agent), got {got}")]
    ActionCount {
        /// Agents in the env.
        expected: usize,
        /// Actions sent.
        got: usize,
    },
    /// An action index is outside the agent's action space.
    #[error("agent {agent}: action {action} is outside Discrete({n})")]
    ActionRange {
        /// The agent (index).
        agent: usize,
        /// The action sent.
        action: i64,
        /// Size of the agent's action space.
        n: usize,
    },
    /// A continuous action that is not a finite float32 in [-1, 1] (or is subnormal).
    #[error("agent {agent}: action {action:e} {why}")]
    ContinuousRange {
        /// The agent (index).
        agent: usize,
        /// The action sent.
        action: f32,
        /// What is wrong with it ([`continuous_action_fault`]).
        why: &'static str,
    },
    /// Actions of the other variant: integer actions to a continuous env, or continuous ones to
    /// a discrete env.
    #[error("this env takes {expected} actions (env.action = \"{kind}\")")]
    ActionKind {
        /// What it takes.
        expected: &'static str,
        /// Its `env.action`.
        kind: &'static str,
    },
    /// The action is masked off and `env.invalid_action = "error"`.
    #[error("agent {agent}: action {action} is not offered by the shield (mask {mask:?})")]
    NotOffered {
        /// The agent (index).
        agent: usize,
        /// The action sent.
        action: usize,
        /// The mask the shield gave (1 = offered).
        mask: Vec<u8>,
    },
    /// `step` after every agent's trial ended, before a `reset`.
    #[error("the episode is over: call reset")]
    EpisodeOver,
    /// The scenario (or a reset's options) did not validate.
    #[error("{0}")]
    Scenario(String),
    /// The reset or step would do more work than its budget ([`Env::set_work_budget`]): it
    /// stopped where the budget ran out, and the env needs a reset.
    #[error("work budget of {budget} units spent ({used} used): the env must be reset")]
    WorkExceeded {
        /// Units spent when it stopped.
        used: u64,
        /// The budget.
        budget: u64,
    },
}

/// What is wrong with continuous action `a`, or `None` if it is one: a finite float32 in
/// [-1, 1] that is not subnormal. (A subnormal float32 is what an int32 action of 1 … 2²³ − 1
/// reads as: a client that sent the discrete variant's actions to a continuous env is refused,
/// not carried out as a go of 10⁻⁴⁰ m/s².)
pub fn continuous_action_fault(a: f32) -> Option<&'static str> {
    if !a.is_finite() || !(-1.0..=1.0).contains(&a) {
        Some("is outside Box(-1, 1, (1,), float32): a continuous action must be a finite number in [-1, 1]")
    } else if a.is_subnormal() {
        Some(
            "is a subnormal float32 (|a| < 1.2e-38), which is what an int32 action reads as: a continuous \
             env takes float32 actions in [-1, 1]",
        )
    } else {
        None
    }
}

/// One step's actions, one per agent (env-major over a batch): the discrete variant's action
/// indices, or the continuous variant's values in [-1, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepActions<'a> {
    /// Discrete(`n_actions`): 0 = wait, k ≥ 1 = go with `go_accels[k − 1]`.
    Discrete(&'a [i64]),
    /// Box(-1, 1): a ≤ 0 waits, a > 0 asks for a go at a × `ego.max_accel`.
    Continuous(&'a [f32]),
}

impl<'a> StepActions<'a> {
    /// Actions given.
    pub fn len(&self) -> usize {
        match self {
            StepActions::Discrete(a) => a.len(),
            StepActions::Continuous(a) => a.len(),
        }
    }
    /// No actions given.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The actions `range` (one env's of a batch).
    pub fn part(&self, range: std::ops::Range<usize>) -> StepActions<'a> {
        match self {
            StepActions::Discrete(a) => StepActions::Discrete(&a[range]),
            StepActions::Continuous(a) => StepActions::Continuous(&a[range]),
        }
    }
}

impl From<ScenarioError> for EnvError {
    fn from(e: ScenarioError) -> Self {
        EnvError::Scenario(e.to_string())
    }
}

/// What a finished trial reports (names as in docs/environment.md "Metrics").
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EpisodeMetrics {
    /// How the trial ended.
    pub outcome: Outcome,
    /// The trial's distance d (docs/environment.md, "Metrics"), m, capped at `metrics.distance_cap`.
    pub min_distance: f64,
    /// Traffic vehicle-steps braking, all of the road's traffic (the paper's measure).
    pub braking_steps: u64,
    /// Of those, the vehicle-steps braking with this ego as their IDM leader (following it or
    /// yielding to it on their lane): the braking the ego causes directly.
    pub ego_braking_steps: u64,
    /// Decision steps used: the waits (replaced goes included) plus the go.
    pub decision_steps: u32,
    /// Decision steps before the go; None if it never went.
    pub time_to_go: Option<u32>,
    /// The shield's δ for the go that was taken.
    pub delta_at_go: Option<f64>,
    /// Sum of this agent's rewards over the trial.
    pub episode_return: f64,
    /// World steps since reset (warm-up included).
    pub env_steps: u64,
    /// Sum of this agent's step costs over the trial (docs/environment.md, "Costs").
    pub cost: f64,
    /// The same per term, in `CostTerm::ALL` order (weighted).
    pub costs: [f64; CostTerm::COUNT],
}

/// Per-agent information of the last step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AgentInfo {
    /// The chosen action was not offered and wait was taken instead.
    pub replaced: bool,
    /// Set on the step the agent's trial ended.
    pub episode: Option<EpisodeMetrics>,
}

#[derive(Debug, Clone, Copy)]
struct AgentState {
    active: bool,
    /// Its decision clock runs: the scenario's own shield has offered it a go (or it waited
    /// `time.max_start_wait` for one). Before that it waits for its trial: its steps are not
    /// decision steps and earn nothing.
    on_clock: bool,
    /// World steps it has waited for its clock to start.
    start_wait: u64,
    decision_steps: u32,
    /// Smallest distance d since the go (the manoeuvre's), and while waiting before it.
    min_gap: f64,
    wait_gap: f64,
    braking_steps: u64,
    ego_braking_steps: u64,
    time_to_go: Option<u32>,
    delta_at_go: Option<f64>,
    /// World steps since its go (`time.max_go_steps` bounds them).
    go_steps: u64,
    ret: f64,
    /// The trial's cost and its terms so far.
    cost: f64,
    costs: cost::Terms,
    /// This decision step's action was not carried out: an intervention, counted in its first
    /// world step.
    intervened: bool,
    decision: Decision,
}

/// Agent `i`'s distance to traffic now, for the trial's d: the lanes it still has to clear.
/// The plan that starts the decision clock: the scenario's shield without `extra_margin`. With
/// `shield.mode = "off"` none: the clock starts at once, as with `shield.enabled = false`, so
/// that the moment a trial starts tells an unshielded agent nothing the shield knows.
fn clock_plan(sc: &Scenario, road: &Road, shield: &Arc<ShieldPlan>) -> Arc<ShieldPlan> {
    let off = sc.shield.mode == ShieldMode::Off;
    if sc.shield.extra_margin == 0.0 && !off {
        return shield.clone();
    }
    let mut own = sc.clone();
    own.shield.extra_margin = 0.0;
    own.shield.enabled &= !off;
    Arc::new(ShieldPlan::new(&own, road))
}

fn trial_gap(world: &World, i: usize) -> f64 {
    let path = &world.road.paths[i];
    let s = world.egos[i].s;
    let t = &world.truth[i];
    (0..world.road.lanes.len())
        .filter(|&l| path.lane_counts_for_distance(l, s))
        .map(|l| t.lane_gap[l])
        .fold(world.scenario.metrics.distance_cap, f64::min)
}

/// One environment: the world, each ego's sensor, the shield, and the outputs of the last reset or step.
pub struct Env {
    /// The truth: road, traffic and egos.
    pub world: World,
    /// One sensor per ego (each with its own detection noise).
    pub sensors: Vec<Sensor>,
    /// The shield the agents act under (with a policy's `extra_margin`, if any).
    pub shield: Arc<ShieldPlan>,
    /// The scenario's own shield, without a policy's `extra_margin`: it starts the decision
    /// clock, so every policy is timed from the same moment whatever margin it adds (the same
    /// plan as `shield` when there is no extra margin).
    clock: Arc<ShieldPlan>,
    spec: Arc<EnvSpec>,
    /// The scenario as made (per-episode options apply on top of it).
    base: Arc<Scenario>,
    agents: Vec<AgentState>,
    grid: Grid,
    // Outputs of the last reset/step, agent-major.
    obs: Vec<f32>,
    mask: Vec<u8>,
    rewards: Vec<f64>,
    /// Costs of the last reset or step, one per agent, and per term (agent-major).
    step_cost: Vec<f64>,
    step_costs: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    infos: Vec<AgentInfo>,
    nearest: Vec<f64>,
    /// The continuous variant's plan of the go an agent asks for, rebuilt in place at each
    /// request (room for the shield's horizon on every lane: no allocation per step).
    scratch: GoPlan,
    /// Where an observation's `safe_accels` block starts (continuous variant).
    grid_and_ego: usize,
    needs_reset: bool,
    /// The work of the current request, against its budget.
    meter: Meter,
}

impl Env {
    /// Builds an env of `scenario`; it needs a `reset` before its first step.
    pub fn new(scenario: Scenario) -> Result<Self, EnvError> {
        let n_go = scenario.ego[0].go_accels.len();
        if scenario.ego.iter().any(|e| e.go_accels.len() != n_go) {
            return Err(EnvError::Scenario("every ego must have the same number of go_accels".into()));
        }
        let base = Arc::new(scenario);
        let road = Arc::new(Road::build(&base));
        let shield = Arc::new(ShieldPlan::new(&base, &road));
        let clock = clock_plan(&base, &road, &shield);
        let spec = Arc::new(spec::build(&base, &road.lanes.iter().map(|l| l.name).collect::<Vec<_>>()));
        let gains = Arc::new(Sensor::gains_for(&base));
        Ok(Self::from_parts(base, road, shield, clock, spec, gains))
    }

    /// Another env of the same scenario, in its initial state (reset it before use), sharing the
    /// read-only parts: the road, the shield's precomputed go plans and the spec. A server
    /// handle of many envs holds those once (they are most of an env's memory).
    pub(crate) fn replica(&self) -> Self {
        if Arc::ptr_eq(&self.world.scenario, &self.base) {
            let gains = match self.sensors.first() {
                Some(s) => s.gains().clone(),
                None => Arc::new(Sensor::gains_for(&self.base)),
            };
            Self::from_parts(
                self.base.clone(),
                self.world.road.clone(),
                self.shield.clone(),
                self.clock.clone(),
                self.spec.clone(),
                gains,
            )
        } else {
            // Rebuilt by per-episode options: the shared parts are of another scenario.
            let road = Arc::new(Road::build(&self.base));
            let shield = Arc::new(ShieldPlan::new(&self.base, &road));
            let clock = clock_plan(&self.base, &road, &shield);
            let gains = Arc::new(Sensor::gains_for(&self.base));
            Self::from_parts(self.base.clone(), road, shield, clock, self.spec.clone(), gains)
        }
    }

    fn from_parts(
        base: Arc<Scenario>,
        road: Arc<Road>,
        shield: Arc<ShieldPlan>,
        clock: Arc<ShieldPlan>,
        spec: Arc<EnvSpec>,
        gains: Arc<Gains>,
    ) -> Self {
        let scratch = shield.scratch_plan(&road);
        let world = World::new(base.clone(), road, 0);
        let mut env = Self {
            scratch,
            grid_and_ego: 0,
            sensors: (0..base.ego.len())
                .map(|i| Sensor::with_gains(&world, i as u16, gains.clone()))
                .collect(),
            spec,
            grid: Grid { lanes: 0, bins: 0, range: 0.0, speed_limit: 0.0 },
            world,
            shield,
            clock,
            agents: Vec::new(),
            obs: Vec::new(),
            mask: Vec::new(),
            rewards: Vec::new(),
            step_cost: Vec::new(),
            step_costs: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
            infos: Vec::new(),
            nearest: Vec::new(),
            needs_reset: true,
            meter: Meter::UNBOUNDED,
            base,
        };
        env.size_buffers();
        env
    }

    fn size_buffers(&mut self) {
        let n = self.world.egos.len().max(self.base.ego.len());
        let sc = &self.world.scenario;
        self.grid = Grid {
            lanes: self.world.road.lanes.len(),
            bins: sc.observation.bins as usize,
            range: sc.observation.reach(sc.sensing.range),
            speed_limit: sc.road.speed_limit,
        };
        self.obs = vec![0.0; n * self.spec.obs_len];
        self.mask = vec![0; n * self.spec.n_actions];
        self.rewards = vec![0.0; n];
        self.step_cost = vec![0.0; n];
        self.step_costs = vec![0.0; n * CostTerm::COUNT];
        self.terminated = vec![false; n];
        self.truncated = vec![false; n];
        self.infos = vec![AgentInfo { replaced: false, episode: None }; n];
        self.nearest = vec![0.0; self.grid.lanes * self.grid.bins];
        self.grid_and_ego =
            self.grid.lanes * self.grid.bins * spec::GRID_CHANNELS.len() + spec::EGO_FEATURES.len();
    }

    /// The spaces this env declares (what `make` sends).
    pub fn spec(&self) -> &Arc<EnvSpec> {
        &self.spec
    }
    /// The scenario the env was made with (per-episode options apply on top of it).
    pub(crate) fn base_scenario(&self) -> &Arc<Scenario> {
        &self.base
    }
    /// The scenario the current episode runs (the made one, with the reset's options applied).
    pub fn scenario(&self) -> &Arc<Scenario> {
        &self.world.scenario
    }
    /// Agents (egos) in every episode.
    pub fn n_agents(&self) -> usize {
        self.spec.agents.len()
    }
    /// Flat observations of every agent, agent-major.
    pub fn observations(&self) -> &[f32] {
        &self.obs
    }
    /// Action masks of every agent (1 = offered), agent-major.
    pub fn masks(&self) -> &[u8] {
        &self.mask
    }
    /// Rewards of the last reset or step, one per agent.
    pub fn rewards(&self) -> &[f64] {
        &self.rewards
    }
    /// Costs of the last reset or step, one per agent (0 after a reset; docs/environment.md,
    /// "Costs").
    pub fn costs(&self) -> &[f64] {
        &self.step_cost
    }
    /// The same per term, agent-major: `[agent][term]` in `CostTerm::ALL` order (weighted).
    pub fn cost_terms(&self) -> &[f64] {
        &self.step_costs
    }
    /// Whether agent `agent` is shown action `action` as offered: the shield's mask in
    /// `shield.mode = "mask"`, every action of a waiting ego otherwise.
    pub fn offers(&self, agent: usize, action: usize) -> bool {
        // Waiting (wait is offered): every action; committed: only the committed go.
        shown(self.world.scenario.shield.mode, &self.agents[agent].decision, action)
    }
    /// Agents whose trial ended in the last step, one per agent: success, collision and timeout
    /// are all terminal (the time left is observed, so a timeout is a true terminal state).
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    /// Always false, one per agent: the env never truncates (kept for limits set outside it).
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }
    /// Per-agent infos of the last reset or step (the episode's metrics once its trial ends).
    pub fn infos(&self) -> &[AgentInfo] {
        &self.infos
    }
    /// Agents still in their trial.
    pub fn active(&self, agent: usize) -> bool {
        self.agents.get(agent).is_some_and(|a| a.active)
    }
    /// Agent `agent`'s decision clock runs: its trial has started at the first go the
    /// scenario's own shield offered it. Before that its steps are not decision steps.
    pub fn on_clock(&self, agent: usize) -> bool {
        self.agents.get(agent).is_some_and(|a| a.active && a.on_clock)
    }
    /// The most world steps the next `step` can run on beyond its own while an agent waits for
    /// its clock (step 6 of docs/environment.md's `step`): 0 unless some active agent is off it.
    pub fn run_on_bound(&self) -> u64 {
        let max_wait = self.world.scenario.max_start_wait_steps();
        self.agents
            .iter()
            .filter(|a| a.active && !a.on_clock)
            .map(|a| max_wait.saturating_sub(a.start_wait))
            .max()
            .unwrap_or(0)
    }
    /// Every agent's trial has ended since the last reset: the next call must be `reset`.
    pub fn done(&self) -> bool {
        !self.needs_reset && self.agents.iter().all(|a| !a.active)
    }
    /// The shield's current verdict for an agent.
    pub fn decision(&self, agent: usize) -> &Decision {
        &self.agents[agent].decision
    }

    /// Meters the work that follows against `budget` units (see [`meter::Meter`]; the server's
    /// `max_request_work`): a reset or step that would spend more stops where the budget ran
    /// out, with [`EnvError::WorkExceeded`], and leaves the env needing a reset. `u64::MAX`:
    /// no budget (the default).
    pub fn set_work_budget(&mut self, budget: u64) {
        self.meter = Meter { used: 0, budget };
    }

    /// Work units spent since the last [`Env::set_work_budget`].
    pub fn work_used(&self) -> u64 {
        self.meter.used
    }

    /// The budget of the last [`Env::set_work_budget`] was spent: the work was cut.
    pub fn work_cut(&self) -> bool {
        self.meter.used > self.meter.budget
    }

    /// Charges `units`; past the budget the env is left needing a reset.
    #[inline]
    fn charge(&mut self, units: u64) -> Result<(), EnvError> {
        crate::world::preempt::tick(units);
        if self.meter.add(units) {
            return Ok(());
        }
        self.needs_reset = true;
        Err(EnvError::WorkExceeded { used: self.meter.used, budget: self.meter.budget })
    }

    /// The work of one world step: every vehicle through every IDM sub-step, and the egos.
    fn world_units(&self) -> u64 {
        let vehicles = self.world.vehicle_count() as u64;
        vehicles * (self.world.params.idm.sub_steps() as u64) + self.world.egos.len() as u64 + 1
    }

    /// The work of one update of every sensor: each scans every vehicle (against every
    /// occluder edge) and updates its tracks.
    fn sensor_units(&self) -> u64 {
        let vehicles = self.world.vehicle_count() as u64;
        self.sensors.iter().map(|s| s.observe_units(&self.world.scenario, vehicles)).sum()
    }

    /// The work of one shield verdict for agent `i`: its tracks, the other egos and the lanes'
    /// unseen traffic, each against every go profile.
    fn shield_units(&self, i: usize) -> u64 {
        let checks = self.sensors[i].tracks.len() + self.world.egos.len() + self.world.road.lanes.len();
        (checks * self.spec.n_actions) as u64
    }

    /// [`Env::advance`], metered.
    fn metered_advance(&mut self) -> Result<(), EnvError> {
        self.advance();
        self.charge(self.world_units() + self.sensor_units())
    }

    /// [`Env::advance_waiting`], metered.
    fn metered_advance_waiting(&mut self) -> Result<(), EnvError> {
        self.advance_waiting();
        self.charge(self.world_units() + self.sensor_units())
    }

    /// One step of the world's waiting fast path without the sensors, metered.
    fn metered_step_waiting(&mut self) -> Result<(), EnvError> {
        self.world.step_waiting();
        self.charge(self.world_units())
    }

    /// One world step, then every ego's sensor.
    pub fn advance(&mut self) {
        self.world.step();
        for s in &mut self.sensors {
            s.observe(&self.world);
        }
    }

    /// [`Env::advance`] while every ego waits (`World::step_waiting`; the caller ends the
    /// waiting with `World::end_waiting`).
    fn advance_waiting(&mut self) {
        self.world.step_waiting();
        for s in &mut self.sensors {
            s.observe(&self.world);
        }
    }

    /// The shield's verdict for `ego` now, from its own sensor's tracks.
    pub fn decide(&self, ego: EgoId) -> Decision {
        self.shield.decide(&self.world, ego, &self.sensors[ego.0 as usize].tracks)
    }

    /// Whether the scenario's own shield (no extra margin) offers ego `ego` a go now: the
    /// moment the decision clock starts.
    pub(crate) fn clock_offers_go(&self, ego: EgoId) -> bool {
        self.clock.offers_go(&self.world, ego, &self.sensors[ego.0 as usize].tracks)
    }

    /// Starts episode `seed`. `options` are scenario overrides for this episode only (dotted
    /// keys, validated like the TOML); without them the env's own scenario is used.
    pub fn reset(&mut self, seed: u64, options: Option<&toml::Table>) -> Result<(), EnvError> {
        let wanted = match options {
            Some(o) if !o.is_empty() => Arc::new(self.base.with_overrides(o.clone())?),
            _ => self.base.clone(),
        };
        if *wanted != *self.world.scenario {
            self.rebuild(wanted)?;
        }
        if !self.warm_up(seed, true)? {
            // Saturated flow: no room for a main-road ego in `max_start_wait`. The same episode
            // again with the egos on the road from the first step (the traffic queues behind).
            self.warm_up(seed, false)?;
        }
        self.begin_trial()
    }

    /// What building an env of `sc` costs in work units beside its episodes: its road's
    /// free-flow profile (64 lone vehicles over `time.warmup`, each through every IDM
    /// sub-step) and its go profiles (every ego's, over the shield's horizon, on every lane).
    pub fn build_work(sc: &Scenario) -> u64 {
        let moves = (sc.time.warmup / sc.time.dt).round();
        let moves = if moves.is_finite() && moves >= 0.0 { moves.min(1e15) as u64 } else { u64::MAX };
        let sub_steps = ((sc.time.dt / sc.traffic.idm.stepping).round().clamp(1.0, 1e6)) as u64;
        let lanes = if sc.road.layout == crate::scenario::Layout::FourWay { 4 } else { 2 };
        let plans: u64 = sc.ego.iter().map(|e| e.planned_accels(sc.env.action).len() as u64).sum();
        let go = plans.saturating_mul(sc.shield.horizon_steps as u64).saturating_mul(lanes + 1);
        moves.saturating_mul(64).saturating_mul(sub_steps).saturating_add(go).saturating_add(25_000)
    }

    /// Fresh traffic for episode `seed`, up to the wait for the first go: a placed road that
    /// settles, or an empty road that warms up; the sensors run over its last
    /// `sensing.warmup` seconds. With `arrive`, an ego that waits on a lane is off the road
    /// until its sensor starts, then pulls up at its stop line at the first step with room for
    /// it (`World::arrive`); false if there was none within `time.max_start_wait`.
    fn warm_up(&mut self, seed: u64, arrive: bool) -> Result<bool, EnvError> {
        self.world.reset(seed);
        if !arrive {
            self.world.off_road.fill(false);
        }
        for s in &mut self.sensors {
            s.reset();
        }
        let t = self.world.scenario.time.clone();
        if self.world.scenario.env.start == StartMethod::Placed {
            // Placing walks each lane's emission over `time.warmup`.
            let lanes = self.world.road.lanes.len() as u64;
            self.charge(lanes.saturating_mul((t.warmup / t.dt).round() as u64) + 1)?;
            self.world.place_traffic();
        }
        let warmup = self.world.scenario.fresh_start_steps();
        let sensed = ((self.world.scenario.sensing.warmup / t.dt).round() as u64).min(warmup);
        // Every ego waits until the trial starts: the world's waiting fast path (exact).
        self.world.begin_waiting();
        for _ in 0..warmup - sensed {
            self.metered_step_waiting()?;
        }
        let max_wait = self.world.scenario.max_start_wait_steps();
        let mut waited = 0;
        while !self.world.arrive() {
            if waited >= max_wait {
                return Ok(false);
            }
            self.metered_step_waiting()?;
            waited += 1;
        }
        self.world.begin_waiting();
        for _ in 0..sensed {
            self.metered_advance_waiting()?;
        }
        Ok(true)
    }

    /// The next episode of a finished one. With `env.traffic = "continue"` the traffic keeps
    /// running and only the egos go back to their stop lines (no warm-up: the road is already
    /// in its steady state); otherwise, or when an ego's stop line is occupied, or before the
    /// first episode, it is `reset(seed, None)`.
    pub fn next_episode(&mut self, seed: u64) -> Result<(), EnvError> {
        let continuing = self.world.scenario.env.traffic == TrafficBetweenEpisodes::Continue
            && self.world.scenario == self.base
            && !self.needs_reset
            && self.done();
        if continuing && self.world.respawn_egos() {
            return self.begin_trial();
        }
        self.reset(seed, None)
    }

    /// Waits for the first go offered by the scenario's own shield (without a policy's extra
    /// margin: one clock for every policy), starts the clock of every agent offered a go then
    /// and writes the first observations. A policy that widens the margin may then have to wait, on the clock.
    fn begin_trial(&mut self) -> Result<(), EnvError> {
        let max_wait = self.world.scenario.max_start_wait_steps();
        let n = self.n_agents();
        let cap = self.world.scenario.metrics.distance_cap;
        self.agents.clear();
        for _ in 0..n {
            self.agents.push(AgentState {
                active: true,
                on_clock: false,
                start_wait: 0,
                decision_steps: 0,
                min_gap: cap,
                wait_gap: cap,
                braking_steps: 0,
                ego_braking_steps: 0,
                time_to_go: None,
                delta_at_go: None,
                go_steps: 0,
                ret: 0.0,
                cost: 0.0,
                costs: [0.0; CostTerm::COUNT],
                intervened: false,
                // Decided once the wait below is over.
                decision: Decision::none(),
            });
        }
        let mut waited = 0;
        let waiting = self.world.begin_waiting();
        // The first agent offered a go; `start_clocks` asks the others below.
        let first = loop {
            let checks = (0..n).map(|i| self.shield_units(i)).sum();
            self.charge(checks)?;
            if let Some(j) = (0..n).find(|&i| self.clock_offers_go(EgoId(i as u16))) {
                break j;
            }
            if waited >= max_wait {
                break n;
            }
            if waiting {
                self.metered_advance_waiting()?;
            } else {
                self.metered_advance()?;
            }
            waited += 1;
        };
        if waiting {
            self.world.end_waiting();
        }
        for i in 0..n {
            let gap = self.trial_gap(i);
            let decision = self.decide(EgoId(i as u16));
            let a = &mut self.agents[i];
            a.start_wait = waited;
            a.decision = decision;
            a.on_clock = i == first;
            a.wait_gap = gap;
        }
        // The others (all of them after `max_start_wait`) by the rule of every later step.
        self.start_clocks();
        self.rewards.fill(0.0);
        self.step_cost.fill(0.0);
        self.step_costs.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.infos.fill(AgentInfo { replaced: false, episode: None });
        self.needs_reset = false;
        self.write_observations();
        Ok(())
    }

    fn rebuild(&mut self, scenario: Arc<Scenario>) -> Result<(), EnvError> {
        // Charged before anything is built: a rebuild too dear for the budget builds nothing.
        self.charge(Self::build_work(&scenario))?;
        let fresh = Env::new((*scenario).clone())?;
        if fresh.spec.obs_len != self.spec.obs_len
            || fresh.spec.n_actions != self.spec.n_actions
            || fresh.spec.action != self.spec.action
            || fresh.spec.agents != self.spec.agents
        {
            return Err(EnvError::Scenario(
                "per-episode options must not change the agents or the observation or action space".into(),
            ));
        }
        let (base, meter) = (self.base.clone(), self.meter);
        *self = fresh;
        self.base = base;
        self.meter = meter;
        Ok(())
    }

    /// One decision step: one action per agent (finished agents' actions are ignored).
    pub fn step(&mut self, actions: &[i64]) -> Result<(), EnvError> {
        self.step_actions_with(StepActions::Discrete(actions), |_| {})
    }

    /// One decision step of the continuous variant (`env.action = "continuous"`): one action
    /// in [-1, 1] per agent; a ≤ 0 waits, a > 0 asks for a go at a × `ego.max_accel`, which the
    /// shield checks with that acceleration's own plan (docs/environment.md, "The continuous
    /// variant").
    pub fn step_continuous(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        self.step_actions_with(StepActions::Continuous(actions), |_| {})
    }

    /// [`Env::step`], calling `each_world_step` after every world step inside it (a go that is
    /// fast-forwarded spans many), so a renderer can draw every simulation step. The env it
    /// sees is mid-step: the world and the sensors have moved, the decisions and observations
    /// are still those of the last decision step.
    pub(crate) fn step_with(
        &mut self,
        actions: &[i64],
        each_world_step: impl FnMut(&Env),
    ) -> Result<(), EnvError> {
        self.step_actions_with(StepActions::Discrete(actions), each_world_step)
    }

    /// Checks a step's actions against the env's variant before anything changes.
    fn check_actions(&self, actions: StepActions<'_>) -> Result<(), EnvError> {
        let n = self.n_agents();
        if actions.len() != n {
            return Err(EnvError::ActionCount { expected: n, got: actions.len() });
        }
        let n_actions = self.spec.n_actions;
        match (actions, self.world.scenario.env.action) {
            (StepActions::Discrete(actions), ActionKind::Discrete) => {
                for (i, &a) in actions.iter().enumerate() {
                    if !self.agents[i].active {
                        continue;
                    }
                    if a < 0 || a as usize >= n_actions {
                        return Err(EnvError::ActionRange { agent: i, action: a, n: n_actions });
                    }
                    if !self.offers(i, a as usize)
                        && self.world.scenario.env.invalid_action == InvalidAction::Error
                    {
                        return Err(EnvError::NotOffered {
                            agent: i,
                            action: a as usize,
                            mask: (0..n_actions).map(|k| self.offers(i, k) as u8).collect(),
                        });
                    }
                }
                Ok(())
            }
            (StepActions::Continuous(actions), ActionKind::Continuous) => {
                for (i, &a) in actions.iter().enumerate() {
                    if let Some(why) = continuous_action_fault(a).filter(|_| self.agents[i].active) {
                        return Err(EnvError::ContinuousRange { agent: i, action: a, why });
                    }
                }
                Ok(())
            }
            (StepActions::Discrete(_), kind @ ActionKind::Continuous) => {
                Err(EnvError::ActionKind { expected: "continuous (float32 in [-1, 1])", kind: kind.name() })
            }
            (StepActions::Continuous(_), kind @ ActionKind::Discrete) => {
                Err(EnvError::ActionKind { expected: "discrete (integer)", kind: kind.name() })
            }
        }
    }

    /// [`Env::step_with`] for either variant's actions.
    pub(crate) fn step_actions_with(
        &mut self,
        actions: StepActions<'_>,
        mut each_world_step: impl FnMut(&Env),
    ) -> Result<(), EnvError> {
        if self.needs_reset || self.done() {
            return Err(EnvError::EpisodeOver);
        }
        let n = self.n_agents();
        // Validate everything before changing anything, so a refused step loses nothing.
        self.check_actions(actions)?;
        self.rewards.fill(0.0);
        self.step_cost.fill(0.0);
        self.step_costs.fill(0.0);
        let mode = self.world.scenario.shield.mode;
        for i in 0..n {
            self.infos[i] = AgentInfo { replaced: false, episode: None };
            let a = &mut self.agents[i];
            if !a.active || self.world.egos[i].motion != EgoMotion::Waiting {
                continue;
            }
            // The go carried out, if any: its acceleration and δ.
            let go = match actions {
                StepActions::Discrete(actions) => {
                    let mut action = actions[i] as usize;
                    let mut offered = a.decision.offered(action);
                    if action > 0 && i > 0 {
                        // Egos commit in agent order: a go must still be safe given the goes
                        // committed by earlier agents in this same step (they were waiting when
                        // it was offered); it must have been offered too (the new verdict never
                        // widens the mask seen).
                        a.decision =
                            self.shield.decide(&self.world, EgoId(i as u16), &self.sensors[i].tracks);
                        offered &= a.decision.offered(action);
                    }
                    // Off: the verdict is not applied (it still starts the clock and states δ).
                    if !offered && mode != ShieldMode::Off {
                        self.infos[i].replaced = true;
                        a.intervened = true;
                        action = 0;
                    }
                    (action > 0).then(|| {
                        (self.world.scenario.ego[i].go_accels[action - 1], a.decision.delta[action - 1])
                    })
                }
                StepActions::Continuous(actions) if actions[i] > 0.0 => {
                    let sc = &self.world.scenario;
                    let accel = actions[i] as f64 * sc.ego[i].max_accel;
                    // Its own plan, checked against the world as it is now (with the goes that
                    // earlier agents committed in this step).
                    let tracks = &self.sensors[i].tracks;
                    let safe = self.shield.accel_safe(
                        &self.world,
                        EgoId(i as u16),
                        tracks,
                        accel,
                        &mut self.scratch,
                    );
                    if safe || mode == ShieldMode::Off {
                        let delta = if sc.shield.enabled {
                            self.shield.delta_of(&self.scratch, a.decision.agents_checked)
                        } else {
                            f64::NAN
                        };
                        Some((accel, delta))
                    } else {
                        self.infos[i].replaced = true;
                        a.intervened = true;
                        None
                    }
                }
                StepActions::Continuous(_) => None,
            };
            if !a.on_clock {
                if go.is_none() {
                    // Waiting for its trial (its shield offers no go): not a decision step.
                    continue;
                }
                // A go offered under a policy's margin is offered by the scenario's own shield
                // too, so this does not happen in the discrete variant; if it did (a continuous
                // request between the grid's safe accelerations), the go starts the clock.
                a.on_clock = true;
                a.wait_gap = trial_gap(&self.world, i);
            }
            a.decision_steps += 1;
            if let Some((accel, delta)) = go {
                a.time_to_go = Some(a.decision_steps.saturating_sub(1));
                a.delta_at_go = Some(delta);
                self.world.egos[i].commit(accel);
                self.start_gap(i);
            }
        }
        let fast = self.world.scenario.env.fast_forward && n == 1;
        loop {
            self.metered_advance()?;
            self.account();
            each_world_step(self);
            let any_waiting =
                (0..n).any(|i| self.agents[i].active && self.world.egos[i].motion == EgoMotion::Waiting);
            if !fast || any_waiting || self.done() {
                break;
            }
        }
        // Timeouts: an agent that used its last decision step waiting.
        let cap = self.world.scenario.time.decision_steps;
        for i in 0..n {
            let a = &self.agents[i];
            if a.active && a.decision_steps >= cap && self.world.egos[i].motion == EgoMotion::Waiting {
                self.finish(i, Outcome::Timeout);
            }
        }
        self.tick_clocks()?;
        // No agent left on its clock (the others have finished): as at the trial's start, the
        // wait for a go is not shown; the env runs on until some agent's clock starts.
        while !self.done() && !self.agents.iter().any(|a| a.active && a.on_clock) {
            self.metered_advance()?;
            self.account();
            each_world_step(self);
            self.tick_clocks()?;
        }
        for i in 0..n {
            if self.agents[i].active {
                self.charge(self.shield_units(i))?;
                self.agents[i].decision = self.decide(EgoId(i as u16));
            }
        }
        self.write_observations();
        Ok(())
    }

    fn trial_gap(&self, i: usize) -> f64 {
        trial_gap(&self.world, i)
    }

    /// One world step more waited by every agent still waiting for its trial, then
    /// [`Env::start_clocks`].
    fn tick_clocks(&mut self) -> Result<(), EnvError> {
        for a in self.agents.iter_mut().filter(|a| a.active && !a.on_clock) {
            a.start_wait += 1;
        }
        // Each agent still waiting for its trial asks its own shield (`start_clocks`).
        let checks = (0..self.agents.len())
            .filter(|&i| self.agents[i].active && !self.agents[i].on_clock)
            .map(|i| self.shield_units(i))
            .sum();
        self.charge(checks)?;
        self.start_clocks();
        Ok(())
    }

    /// Starts the clock of every agent still waiting for its trial whose own shield (the
    /// scenario's, without a policy's extra margin) now offers a go, or that has waited
    /// `time.max_start_wait` for one: each agent's trial starts at its own first offered go.
    fn start_clocks(&mut self) {
        let max_wait = self.world.scenario.max_start_wait_steps();
        for i in 0..self.n_agents() {
            let a = &self.agents[i];
            if !a.active || a.on_clock {
                continue;
            }
            if a.start_wait >= max_wait || self.clock_offers_go(EgoId(i as u16)) {
                let gap = self.trial_gap(i);
                let a = &mut self.agents[i];
                a.on_clock = true;
                a.wait_gap = gap;
            }
        }
    }

    /// Starts the manoeuvre's distance d at the moment of the go.
    fn start_gap(&mut self, i: usize) {
        let gap = trial_gap(&self.world, i);
        self.agents[i].min_gap = gap;
    }

    /// Metrics, step rewards and costs, and collision/success after one world step.
    fn account(&mut self) {
        let spec = self.world.scenario.reward;
        let cost_spec = self.world.scenario.cost;
        let braking = self.world.braking;
        for i in 0..self.n_agents() {
            let a = &mut self.agents[i];
            if !a.active {
                continue;
            }
            // Costs first: they count in every world step of an active agent, its last included.
            let gap = trial_gap(&self.world, i);
            let fired = cost::Fired {
                collision: self.world.truth[i].collided,
                near_miss: cost::near_miss(&cost_spec, &self.world, i, gap),
                intervention: std::mem::take(&mut a.intervened),
            };
            let (c, terms) = cost::world_step(&cost_spec, fired);
            a.cost += c;
            self.step_cost[i] += c;
            for (k, t) in terms.into_iter().enumerate() {
                a.costs[k] += t;
                self.step_costs[i * CostTerm::COUNT + k] += t;
            }
            if !a.on_clock {
                // Before its trial only a collision (which the shield cannot prevent for an ego
                // that has not gone) would end it.
                if self.world.truth[i].collided {
                    self.finish(i, Outcome::Collision);
                }
                continue;
            }
            a.braking_steps += braking as u64;
            a.ego_braking_steps += self.world.ego_braking.get(i).copied().unwrap_or(0) as u64;
            if a.time_to_go.is_some() {
                a.min_gap = a.min_gap.min(gap);
            } else {
                a.wait_gap = a.wait_gap.min(gap);
            }
            let r = reward::per_step(&spec, braking);
            a.ret += r;
            self.rewards[i] += r;
            let went = a.time_to_go.is_some();
            a.go_steps += went as u64;
            let overrun = went && a.go_steps >= self.world.scenario.time.max_go_steps;
            let e = &self.world.egos[i];
            if self.world.truth[i].collided {
                self.finish(i, Outcome::Collision);
            } else if e.s >= self.world.road.paths[i].clear_s && e.speed >= e.target_speed {
                self.finish(i, Outcome::Success);
            } else if overrun {
                // The go has run `time.max_go_steps` without clearing: the trial ends (this also
                // ends a fast-forwarded step, which would otherwise never return).
                self.finish(i, Outcome::Timeout);
            }
        }
    }

    fn finish(&mut self, i: usize, outcome: Outcome) {
        if outcome == Outcome::Timeout {
            // A timed-out ego would stand where it waits for the rest of the episode; on a lane
            // it would block the traffic (and the other egos' trials) for good: it leaves.
            self.world.leave_road(EgoId(i as u16));
        }
        let spec = self.world.scenario.reward;
        let a = &mut self.agents[i];
        let r = reward::terminal(&spec, outcome, a.min_gap);
        a.ret += r;
        a.active = false;
        self.rewards[i] += r;
        self.terminated[i] = true;
        self.infos[i].episode = Some(EpisodeMetrics {
            outcome,
            min_distance: if a.time_to_go.is_some() { a.min_gap } else { a.wait_gap },
            braking_steps: a.braking_steps,
            ego_braking_steps: a.ego_braking_steps,
            decision_steps: a.decision_steps,
            time_to_go: a.time_to_go,
            delta_at_go: a.delta_at_go,
            episode_return: a.ret,
            env_steps: self.world.step,
            cost: a.cost,
            costs: a.costs,
        });
    }

    fn write_observations(&mut self) {
        let mode = self.world.scenario.shield.mode;
        let (len, na) = (self.spec.obs_len, self.spec.n_actions);
        let cap = self.world.scenario.time.decision_steps as f64;
        for i in 0..self.n_agents() {
            let a = &self.agents[i];
            let path = &self.world.road.paths[i];
            let ego = &self.world.egos[i];
            let features = EgoFeatures {
                speed: ego.speed,
                target_speed: ego.target_speed,
                progress: (ego.s - path.stop_s) / (path.clear_s - path.stop_s).max(1e-9),
                steps_left: (cap - a.decision_steps as f64) / cap,
                committed: ego.motion != EgoMotion::Waiting,
            };
            encode(
                &mut self.obs[i * len..(i + 1) * len],
                &mut self.nearest,
                &self.sensors[i].tracks,
                &self.grid,
                &features,
            );
            if self.spec.is_continuous() {
                // The shield's verdict on the grid of accelerations (not what the mode shows):
                // 1 where a go at that acceleration is safe now, 0 once the agent has gone.
                let waiting = a.active && ego.motion == EgoMotion::Waiting;
                let verdict = &mut self.obs[i * len + self.grid_and_ego..(i + 1) * len];
                for (k, v) in verdict.iter_mut().enumerate() {
                    *v = (waiting && a.decision.mask[k + 1]) as u8 as f32;
                }
            }
            let m = &mut self.mask[i * na..(i + 1) * na];
            for (k, slot) in m.iter_mut().enumerate() {
                *slot = (a.active && shown(mode, &a.decision, k)) as u8;
            }
        }
        debug_assert!(na <= MAX_ACTIONS);
    }
}

/// Whether action `k` is shown offered under `mode` given the shield's verdict `d` (see
/// [`Env::offers`]).
fn shown(mode: ShieldMode, d: &Decision, k: usize) -> bool {
    match mode {
        ShieldMode::Mask => d.offered(k),
        ShieldMode::Replace | ShieldMode::Off if d.mask[0] => k < d.n_actions,
        ShieldMode::Replace | ShieldMode::Off => d.offered(k),
    }
}
