//! Scenarios: every number the simulator uses, read from TOML and validated.
//!
//! A scenario file either lists every field or names a built-in scenario to start from with
//! `extends = "NAME"` and overrides what differs. Field documentation: `docs/scenarios.md`.

mod builtin;
mod check;
mod cover;
mod overrides;

pub use builtin::{builtin, builtin_names};
pub use cover::SpeedCover;
pub(crate) use overrides::resolve_alias;
pub use overrides::{overrides_table, parse_override};

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Why a scenario could not be loaded; each message names the scenario, file or key at fault.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The name is neither a built-in nor a path to a `.toml` file.
    #[error("unknown scenario '{name}' (built-in: {known}; or give a path to a .toml file)")]
    Unknown {
        /// The name given.
        name: String,
        /// The built-in names, comma-separated.
        known: String,
    },
    /// The scenario file could not be read.
    #[error("cannot read scenario file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why it could not be read.
        source: std::io::Error,
    },
    /// The text is not TOML.
    #[error("scenario is not valid TOML: {0}")]
    Syntax(String),
    /// A key has the wrong type, an unknown name or is missing (serde's message).
    #[error("scenario key '{key}': {message}")]
    Field {
        /// The dotted key (`traffic.density`).
        key: String,
        /// What is wrong with it.
        message: String,
    },
    /// Values out of range or inconsistent with each other, one message each.
    #[error("scenario is invalid:\n  {}", .0.join("\n  "))]
    Invalid(Vec<String>),
}

/// The stress knobs (docs/scenarios.md; docs/safety.md, "When the assumptions break"): the
/// scenario fields that break an assumption of the shield, each off by default. `junction
/// audit --stress KNOB=VALUE` takes these names and no others.
pub const STRESS_KNOBS: [&str; 8] = [
    "sensing.occluders",
    "sensing.p_detect",
    "sensing.clutter",
    "sensing.latency",
    "traffic.speeders.share",
    "traffic.speeders.min",
    "traffic.speeders.max",
    "traffic.non_yielding",
];

/// The fixes for the stress knobs (docs/safety.md §8.1, "Fixes"), each off by default: scenario
/// fields that `junction audit --stress` takes beside the knobs.
pub const STRESS_FIXES: [&str; 4] = [
    "sensing.coast_steps",
    "sensing.compensate_latency",
    "shield.occlusion_phantoms",
    "shield.unseen_speed_factor",
];

/// Every number the simulator uses, in the sections of a scenario file (docs/scenarios.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// The scenario's name (a built-in is loaded by it).
    pub name: String,
    /// One line for `junction scenarios`.
    pub description: String,
    /// `[time]`: step, trial length and warm-up.
    pub time: TimeSpec,
    /// `[road]`: the junction's geometry and speed limit.
    pub road: RoadSpec,
    /// `[traffic]`: emission, vehicle size and the car-following model.
    pub traffic: TrafficSpec,
    /// `[[ego]]`: one entry per agent, in agent order.
    pub ego: Vec<EgoSpec>,
    /// `[sensing]`: what the ego's sensors detect and how noisily.
    pub sensing: SensingSpec,
    /// `[shield]`: the prediction shield's margins and horizon.
    pub shield: ShieldSpec,
    /// `[observation]`: the occupancy grid's resolution and reach.
    pub observation: ObservationSpec,
    /// `[reward]`: which reward the env pays and its constants.
    pub reward: RewardSpec,
    /// `[env]`: the rules the env follows when an agent acts and between episodes.
    pub env: EnvRules,
    /// `[metrics]`: how episode metrics are capped.
    pub metrics: MetricsSpec,
    /// `[cost]`: the safety costs reported beside the reward (absent: every term at weight 1,
    /// indicator costs, a 10 m near-miss gap).
    #[serde(default)]
    pub cost: CostSpec,
}

/// One source of safety cost, in the order the env reports them (`EnvSpec::cost_terms`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CostTerm {
    /// The agent's footprint met a traffic vehicle's or another ego's in this world step.
    Collision,
    /// The agent is driving into or through its conflict zones with a footprint gap below
    /// `cost.near_miss_gap` to traffic on a lane it still has to clear.
    NearMiss,
    /// The action the agent sent was not carried out: it was not offered (mask), or the shield
    /// found it unsafe and carried out wait instead (replace).
    Intervention,
}

impl CostTerm {
    /// Every term, in report order.
    pub const ALL: [CostTerm; 3] = [CostTerm::Collision, CostTerm::NearMiss, CostTerm::Intervention];
    /// Number of terms.
    pub const COUNT: usize = Self::ALL.len();

    /// Its name in `[cost.weights]`, in `EnvSpec::cost_terms` and in `cost_<name>` keys.
    pub fn name(self) -> &'static str {
        match self {
            CostTerm::Collision => "collision",
            CostTerm::NearMiss => "near_miss",
            CostTerm::Intervention => "intervention",
        }
    }
}

/// The scenario's `[cost]` section: which safety costs the env reports, and how they combine.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CostSpec {
    /// A world step costs 1 if any term of positive weight fired in it (Safety-Gymnasium's
    /// default); false: the weighted sum of the terms that fired.
    pub indicator: bool,
    /// `near_miss` fires below this footprint gap, m. 10 m is where reward M's success term
    /// `scale·(d − offset)` crosses 0 with the default offset: a go closer than that is one
    /// the margin reward already calls worse than none.
    pub near_miss_gap: f64,
    /// One weight per term; 0 turns a term off.
    pub weights: CostWeights,
}

impl Default for CostSpec {
    fn default() -> Self {
        Self { indicator: true, near_miss_gap: 10.0, weights: CostWeights::default() }
    }
}

/// `[cost.weights]`: the weight of each [`CostTerm`] (≥ 0; 0 = the term is off).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CostWeights {
    /// Weight of [`CostTerm::Collision`].
    pub collision: f64,
    /// Weight of [`CostTerm::NearMiss`].
    pub near_miss: f64,
    /// Weight of [`CostTerm::Intervention`].
    pub intervention: f64,
}

impl Default for CostWeights {
    fn default() -> Self {
        Self { collision: 1.0, near_miss: 1.0, intervention: 1.0 }
    }
}

impl CostWeights {
    /// The weight of `term`.
    pub fn of(&self, term: CostTerm) -> f64 {
        match term {
            CostTerm::Collision => self.collision,
            CostTerm::NearMiss => self.near_miss,
            CostTerm::Intervention => self.intervention,
        }
    }
}

/// What the shield does with its verdict (`shield.mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ShieldMode {
    /// The paper's shield: the mask offers only the safe actions; an unoffered action is
    /// carried out as wait (or refused, `env.invalid_action = "error"`).
    #[default]
    Mask,
    /// Every action is offered; an unsafe go is carried out as wait and counts an intervention.
    Replace,
    /// Every action is offered and carried out: collisions happen and end the trial. The
    /// verdict is still computed (the clock starts at its first offered go).
    Off,
}

impl ShieldMode {
    /// Its name in a scenario (`shield.mode = "replace"`).
    pub fn name(self) -> &'static str {
        match self {
            ShieldMode::Mask => "mask",
            ShieldMode::Replace => "replace",
            ShieldMode::Off => "off",
        }
    }
}

/// The scenario's `[observation]` section: the occupancy grid the agent sees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationSpec {
    /// Bins per lane row over the observation's reach (the paper's 26).
    pub bins: u32,
    /// Reach of the observation grid either way along the main road, m; absent = the sensing
    /// range. The shield may look further (`sensing.range`) than the agent sees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) range: Option<f64>,
}

impl ObservationSpec {
    /// The grid's reach for a sensor of range `sensing_range`.
    pub fn reach(&self, sensing_range: f64) -> f64 {
        self.range.unwrap_or(sensing_range)
    }
}

/// Which reward the env pays (`reward.kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardKind {
    /// Reward B: minimise the braking the ego causes.
    Braking,
    /// Reward M: maximise the minimum distance, with timeout penalty z.
    Margin,
}

/// The scenario's `[reward]` section: the reward paid and the constants of both kinds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardSpec {
    /// The reward paid.
    pub kind: RewardKind,
    /// Constants of reward B.
    pub braking: BrakingReward,
    /// Constants of reward M.
    pub margin: MarginReward,
}

/// Constants of reward B: the terminal rewards and the per-step braking cost.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BrakingReward {
    /// Paid when the ego clears the junction.
    pub success: f64,
    /// Added for every traffic vehicle braking in a step of the trial (negative).
    pub per_braking_step: f64,
    /// Paid when the trial runs out of decision steps.
    pub timeout: f64,
    /// Paid on a collision.
    pub collision: f64,
}

/// On success `scale·(d − offset)`, d the trial's minimum gap capped at `metrics.distance_cap`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarginReward {
    pub(crate) scale: f64,
    pub(crate) offset: f64,
    /// The paper's z.
    pub timeout: f64,
    pub(crate) collision: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum InvalidAction {
    /// An action the shield does not offer is replaced by wait (and reported).
    Wait,
    /// It is an error.
    Error,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum TrafficBetweenEpisodes {
    /// Every episode starts from an empty road warmed up for `time.warmup`.
    Fresh,
    /// An episode that follows a finished one (autoreset, or reset without a seed) keeps the
    /// traffic running and puts the egos back at their stop lines: no warm-up per episode.
    Continue,
}

/// How a fresh episode's road gets its traffic (docs/environment.md, "Fresh traffic").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum StartMethod {
    /// The vehicles the emission process would have put on the road over the last
    /// `time.warmup` seconds are placed at their free-flow positions and speeds, then the road
    /// runs for `time.settle` seconds.
    #[default]
    Placed,
    /// An empty road simulated for `time.warmup` seconds.
    WarmUp,
}

/// The action space of every agent (`env.action`; docs/environment.md, "Actions and the mask").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionKind {
    /// Discrete(1 + `go_accels`): wait, or go with one of the scenario's go profiles (the
    /// paper's).
    #[default]
    Discrete,
    /// Box(-1, 1, (1,), float32): a ≤ 0 waits, a > 0 asks for a go at a × `ego.max_accel`,
    /// which the shield checks with its own plan; the observation gains the shield's verdict on
    /// [`ACCEL_GRID`] accelerations.
    Continuous,
}

impl ActionKind {
    fn is_discrete(&self) -> bool {
        *self == ActionKind::Discrete
    }

    /// Its name in a scenario and in `EnvSpec::action`.
    pub fn name(self) -> &'static str {
        match self {
            ActionKind::Discrete => "discrete",
            ActionKind::Continuous => "continuous",
        }
    }
}

/// Accelerations on which the continuous variant shows the shield's verdict: `ego.max_accel` ×
/// k / `ACCEL_GRID` for k = 1 … `ACCEL_GRID` (0.1, 0.2, …, 1.5 m/s² at the default 1.5).
pub const ACCEL_GRID: usize = 15;

/// The scenario's `[env]` section: the rules the env follows when an agent acts and between
/// episodes. Not the spaces the env declares, which are [`junction_protocol::EnvSpec`] (built by
/// `env::spec::build`, sent as is by `make`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvRules {
    pub(crate) invalid_action: InvalidAction,
    /// Single agent: after a go, simulate to the outcome inside the same step.
    pub fast_forward: bool,
    pub(crate) traffic: TrafficBetweenEpisodes,
    #[serde(default)]
    pub(crate) start: StartMethod,
    /// The agents' action space: `"discrete"` (the default, the paper's) or `"continuous"`.
    /// Written out only when continuous, so a discrete scenario's TOML is what it was.
    #[serde(default, skip_serializing_if = "ActionKind::is_discrete")]
    pub action: ActionKind,
}

/// Car-following parameters of one vehicle type (SUMO's names and defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdmParams {
    /// Maximum acceleration `a`, m/s².
    pub accel: f64,
    /// Comfortable deceleration `b`, m/s².
    pub decel: f64,
    /// Emergency deceleration, m/s²: the hardest a vehicle can brake.
    pub emergency_decel: f64,
    /// Desired time headway `τ`, s.
    pub tau: f64,
    /// Standstill gap, m.
    pub min_gap: f64,
    /// Acceleration exponent `δ`.
    pub delta: f64,
    /// SUMO's `idmStepping`, s: the IDM is integrated in `max(1, round(dt / stepping))` sub-steps.
    pub stepping: f64,
}

impl Default for IdmParams {
    fn default() -> Self {
        Self {
            accel: 2.6,
            decel: 4.5,
            emergency_decel: 9.0,
            tau: 1.0,
            min_gap: 2.5,
            delta: 4.0,
            stepping: 0.25,
        }
    }
}

/// The scenario's `[sensing]` section: the detector and the Kalman tracker behind it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensingSpec {
    /// Vehicles whose centre is within this distance of the junction centre, along the main
    /// road, are detected, m.
    pub range: f64,
    /// σ of the detection noise on each position axis, m.
    pub position_noise: f64,
    /// σ of the white acceleration the Kalman filter assumes, m/s².
    pub(crate) process_noise: f64,
    /// σ of the velocity prior of a new track (which starts at the lane's speed limit), m/s.
    pub(crate) initial_speed_std: f64,
    /// The sensors run only during the last this-many seconds of the warm-up: enough for every
    /// track to converge, and the warm-up before it costs only the world.
    pub warmup: f64,
    /// Stress knob: probability that a vehicle in range (and in sight) is detected, per vehicle
    /// and step (1 = always, the default).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub p_detect: f64,
    /// Stress knob: mean number of false detections per step within range (Poisson; 0 = none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub clutter: f64,
    /// Stress knob: detections are delivered this many seconds late, s (whole steps; 0 = none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub latency: f64,
    /// Stress knob: static occluders, each a polygon of `[x, y]` corners (m), that block the
    /// line of sight from the ego's front bumper to a vehicle's centre (empty = none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub occluders: Vec<Vec<[f64; 2]>>,
    /// Fix for missed detections: a track not updated at a step is predicted forward (the
    /// Kalman predict without update) for up to this many consecutive steps instead of dropped,
    /// and the shield widens its margins by the horizon it has coasted (0 = off, the default:
    /// a missed vehicle loses its track). docs/safety.md §8.1, "Fixes".
    #[serde(default, skip_serializing_if = "is_zero_u32")]
    pub coast_steps: u32,
    /// Fix for latency: every track's estimate is predicted `latency` seconds ahead at its
    /// velocity when read (by the shield, the observation and the audit), and the shield widens
    /// its margins by that horizon (false = off, the default).
    #[serde(default, skip_serializing_if = "is_false")]
    pub compensate_latency: bool,
}

impl SensingSpec {
    /// `latency` in world steps of `dt`.
    pub fn latency_steps(&self, dt: f64) -> u64 {
        let s = (self.latency / dt).round();
        if s.is_finite() && s > 0.0 {
            s as u64
        } else {
            0
        }
    }
}

fn one() -> f64 {
    1.0
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

fn is_zero_u32(v: &u32) -> bool {
    *v == 0
}

fn is_false(v: &bool) -> bool {
    !*v
}

/// The scenario's `[shield]` section: the margins of the prediction shield and its certificate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShieldSpec {
    /// False: the shield is not consulted at all (every action is offered, the clock starts at
    /// once, δ is NaN): the older switch, kept for old scenarios; `mode = "off"` is the switch.
    pub(crate) enabled: bool,
    /// What the env does with the shield's verdict (default: mask).
    #[serde(default)]
    pub mode: ShieldMode,
    /// Fixed margin around each traffic vehicle for detection uncertainty, m (the paper's 2 m).
    pub(crate) detection_margin: f64,
    /// Growth of the traffic margin with the prediction horizon t: c0 + c1·t + c2·t², m.
    /// Fitted by `junction calibrate` to `quadratic_sigmas` standard deviations.
    pub traffic_quadratic: [f64; 3],
    /// How many standard deviations of the prediction error `traffic_quadratic` covers.
    pub(crate) quadratic_sigmas: f64,
    /// Lateral margin around traffic (they keep their lanes), m.
    pub(crate) lateral_margin: f64,
    /// The margin knob: added to every traffic margin, m (the rule-based margin sweep).
    pub(crate) extra_margin: f64,
    /// Beyond the paper: let a vehicle slower than the speed limit speed up to it at this rate
    /// (m/s²) in its predicted region's leading edge; 0 keeps pure constant velocity. For
    /// scenarios where other egos disturb traffic and it recovers faster than CV predicts.
    pub(crate) acceleration_allowance: f64,
    /// Traffic the sensor cannot see yet: a phantom vehicle just outside the sensing range on
    /// every lane a go covers, at the speed limit times this factor (0 = none). Without it a
    /// slow go that spends long in a lane can meet a car that was beyond the range.
    pub(crate) unseen_speed_factor: f64,
    /// Fix for `sensing.occluders`: traffic hidden by an occluder, like traffic beyond the
    /// range, is a phantom: on every lane a go covers, every stretch within the range hidden
    /// from the waiting ego may hold vehicles, the foremost at the stretch's far edge arriving
    /// at the speed limit × `unseen_speed_factor` (false = off, the default).
    #[serde(default, skip_serializing_if = "is_false")]
    pub occlusion_phantoms: bool,
    /// The ego's own margin with horizon t: c0 + c1·t + c2·t², m.
    pub(crate) ego_quadratic: [f64; 3],
    /// Longest prediction horizon, steps; a go that cannot complete within it is unsafe.
    pub horizon_steps: u32,
    /// σ_c / σ_M of the certificate: the share of the spread that is the traffic's control.
    pub alpha_c: f64,
    /// κ_c of the certificate: how far (in σ_c) traffic controls away from the ego.
    pub kappa_c: f64,
}

/// The scenario's `[time]` section: the step and the lengths of a trial and its warm-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimeSpec {
    /// Simulation step, s.
    pub dt: f64,
    /// Decision steps per trial, counted from the first offered go.
    pub decision_steps: u32,
    /// Traffic simulated before a trial so the road reaches its steady state, s.
    pub warmup: f64,
    /// Longest wait after warm-up for the shield's first offered go before the trial clock
    /// starts anyway, s.
    pub(crate) max_start_wait: f64,
    /// With `env.start = "placed"`: traffic simulated after the vehicles are placed, so their
    /// interactions resolve, s (the sensors run in its last `sensing.warmup` seconds).
    #[serde(default = "default_settle")]
    pub(crate) settle: f64,
    /// Most world steps from an agent's go to the end of its trial: a go that has neither
    /// cleared the junction nor collided by then ends the trial as a timeout. It bounds the
    /// fast-forward of one `step` (a go whose ego never reaches its target speed would run on
    /// for ever), and each decision step's world steps with it.
    #[serde(default = "default_max_go_steps")]
    pub max_go_steps: u64,
}

fn default_settle() -> f64 {
    30.0
}

/// Far above any go a built-in scenario makes (at most `shield.horizon_steps` ≤ 10,000 world
/// steps under an enabled shield; 150 in the paper's scenario).
fn default_max_go_steps() -> u64 {
    10_000
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum Layout {
    /// Main road east–west, one minor stem to the south.
    TJunction,
    /// Main road east–west, minor stems to the south and the north.
    FourWay,
}

/// The scenario's `[road]` section: the junction's geometry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoadSpec {
    pub(crate) layout: Layout,
    /// Width of every lane, m (one lane per direction).
    pub lane_width: f64,
    /// Length of each main-road arm from the junction centre, m.
    pub arm_length: f64,
    /// Speed limit of the main road, m/s.
    pub speed_limit: f64,
    /// Length of an ego path before the junction box, m.
    pub approach_length: f64,
    /// Length of an ego path after its turn, m.
    pub exit_length: f64,
}

/// The scenario's `[traffic]` section: how main-road traffic is emitted and drives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrafficSpec {
    /// Emission probability per second per main-road lane.
    pub density: f64,
    /// Vehicle length, m.
    pub length: f64,
    /// Vehicle width, m; also the width of a lane's traffic band.
    pub width: f64,
    /// Insertion speed as a fraction of the vehicle's desired speed.
    pub(crate) depart_speed_factor: f64,
    /// Car-following parameters of every traffic vehicle.
    pub idm: IdmParams,
    /// How each vehicle's desired speed is drawn.
    pub speed_factor: SpeedFactorSpec,
    /// Krauss-style dawdling σ (SUMO's dawdle2); 0 gives SUMO's deterministic IDM.
    pub(crate) imperfection: f64,
    /// When a traffic vehicle counts as braking (reward B and the braking metrics).
    pub brake_light: BrakeLightSpec,
    /// Stress knob: a share of drivers faster than the shield's unseen-traffic speed.
    #[serde(default, skip_serializing_if = "SpeedersSpec::is_off")]
    pub speeders: SpeedersSpec,
    /// Stress knob: the share of drivers that do not yield to an ego: they ignore it until
    /// only their hardest braking could still stop them (0 = every driver yields, the default).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub non_yielding: f64,
}

/// `[traffic.speeders]`: a share of drivers whose speed factor is drawn, instead of from
/// `traffic.speed_factor`, uniformly from `[min, max]` (by default above the phantom's 1.4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpeedersSpec {
    /// Share of drivers that are speeders, in [0, 1] (0 = none, the default).
    pub share: f64,
    /// Lowest speed factor of a speeder.
    pub min: f64,
    /// Highest speed factor of a speeder.
    pub max: f64,
}

impl Default for SpeedersSpec {
    fn default() -> Self {
        Self { share: 0.0, min: 1.5, max: 2.0 }
    }
}

impl SpeedersSpec {
    fn is_off(&self) -> bool {
        *self == Self::default()
    }
}

/// Desired speed = `road.speed_limit × f`, f normal, clipped to `[min, max]` (SUMO's `speedFactor`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpeedFactorSpec {
    /// Mean of f.
    pub mean: f64,
    /// Standard deviation of f (0: every vehicle drives at the limit).
    pub dev: f64,
    /// Lower clip of f.
    pub min: f64,
    /// Upper clip of f.
    pub max: f64,
}

/// A vehicle brakes in a step when its speed drops by more than
/// `dt·(base + per_speed·v)·v`, or (with `when_stopped`) when it stands still.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BrakeLightSpec {
    /// Constant part of the threshold, 1/s.
    pub base: f64,
    /// Speed-proportional part of the threshold, s/m.
    pub per_speed: f64,
    /// A standing vehicle counts as braking (SUMO keeps its lights on).
    pub when_stopped: bool,
}

/// An ego's route through the junction; the road builds its path from it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Route {
    /// From the south stem, left across the eastbound lane into the westbound lane.
    SouthLeft,
    /// From the south stem, right into the eastbound lane.
    SouthRight,
    /// From the north stem (four-way only), left into the eastbound lane.
    NorthLeft,
    /// From the north stem (four-way only), right into the westbound lane.
    NorthRight,
    /// Westbound on the main road, left into the south stem.
    EastLeft,
    /// Eastbound on the main road, left into the north stem (four-way only).
    WestLeft,
}

impl Route {
    /// It starts on a main-road lane, so the ego waits in traffic (and arrives at its stop line
    /// only when its sensor starts: docs/environment.md, "The episode").
    pub fn starts_on_main_road(self) -> bool {
        matches!(self, Route::EastLeft | Route::WestLeft)
    }
}

/// One `[[ego]]` entry: an agent's vehicle and its actions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoSpec {
    /// The agent's name, unique among the egos (its key in multi-agent APIs).
    pub name: String,
    /// Where it comes from and where it turns.
    pub route: Route,
    /// Footprint length, m.
    pub length: f64,
    /// Footprint width, m.
    pub width: f64,
    /// Distance from the stop line back to the junction box edge, m.
    pub stop_gap: f64,
    /// Speed held once reached through and after the turn, m/s.
    pub target_speed: f64,
    /// Accelerations of the go actions, m/s² (action 0 is wait).
    pub go_accels: Vec<f64>,
    /// The continuous variant's largest acceleration, m/s²: action a > 0 asks for a go at
    /// a × `max_accel` (absent: 1.5, the paper's fastest go).
    #[serde(default = "default_max_accel", skip_serializing_if = "is_default_max_accel")]
    pub max_accel: f64,
}

fn default_max_accel() -> f64 {
    1.5
}

// Written out only when set otherwise, so a scenario's TOML (and a recording of it) is what it
// was before the field existed.
fn is_default_max_accel(v: &f64) -> bool {
    v.to_bits() == default_max_accel().to_bits()
}

impl EgoSpec {
    /// The accelerations the continuous variant shows the shield's verdict on, m/s²:
    /// `max_accel` × k / [`ACCEL_GRID`], k = 1 … [`ACCEL_GRID`].
    pub fn accel_grid(&self) -> impl Iterator<Item = f64> + '_ {
        (1..=ACCEL_GRID).map(|k| self.max_accel * k as f64 / ACCEL_GRID as f64)
    }

    /// The go accelerations the shield plans for: `go_accels` (discrete), the grid (continuous).
    pub fn planned_accels(&self, action: ActionKind) -> Vec<f64> {
        match action {
            ActionKind::Discrete => self.go_accels.clone(),
            ActionKind::Continuous => self.accel_grid().collect(),
        }
    }
}

/// The scenario's `[metrics]` section.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsSpec {
    /// Gaps larger than this are reported as this, m.
    pub distance_cap: f64,
}

impl Scenario {
    /// A built-in scenario by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        if let Some(text) = builtin(name_or_path) {
            return Self::from_toml(text);
        }
        let path = Path::new(name_or_path);
        if path.extension().is_some_and(|e| e == "toml") || path.exists() {
            let text = std::fs::read_to_string(path)
                .map_err(|source| ScenarioError::Io { path: name_or_path.to_string(), source })?;
            return Self::from_toml(&text);
        }
        Err(ScenarioError::Unknown {
            name: name_or_path.to_string(),
            known: builtin_names().collect::<Vec<_>>().join(", "),
        })
    }

    /// Parses a scenario from TOML text, resolving `extends`, and validates it.
    pub fn from_toml(text: &str) -> Result<Self, ScenarioError> {
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| ScenarioError::Syntax(e.to_string().trim_end().to_string()))?;
        Self::from_table(table)
    }

    /// Builds a scenario from a parsed table, resolving `extends`, and validates it.
    pub(crate) fn from_table(table: toml::Table) -> Result<Self, ScenarioError> {
        let table = resolve_extends(table)?;
        let scenario: Scenario =
            serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| {
                ScenarioError::Field { key: e.path().to_string(), message: e.inner().to_string() }
            })?;
        scenario.validate()?;
        Ok(scenario)
    }

    /// World steps of `time.max_start_wait`: the longest wait for a first offered go (and for
    /// room for an ego that pulls up on a lane).
    pub fn max_start_wait_steps(&self) -> u64 {
        (self.time.max_start_wait / self.time.dt).round() as u64
    }

    /// World steps a fresh episode simulates before the wait for the first go: `time.settle`
    /// after a placed start, `time.warmup` for a warm-up (`env.start`).
    pub fn fresh_start_steps(&self) -> u64 {
        let t = &self.time;
        let secs = match self.env.start {
            StartMethod::Placed => t.settle,
            StartMethod::WarmUp => t.warmup,
        };
        (secs / t.dt).round() as u64
    }

    /// Applies overrides given as dotted keys (`traffic.density = 0.2`) and re-validates.
    pub fn with_overrides(&self, overrides: toml::Table) -> Result<Self, ScenarioError> {
        let mut table = toml::Table::try_from(self).map_err(|e| ScenarioError::Syntax(e.to_string()))?;
        for (key, value) in overrides {
            let mut nested = toml::Table::new();
            overrides::insert_dotted(&mut nested, resolve_alias(&key), value);
            merge(&mut table, nested);
        }
        Self::from_table(table)
    }

    /// The scenario as TOML, with every field written out (`junction scenarios --show`).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    /// Checks every range and cross-field constraint (docs/scenarios.md); what `from_toml` runs.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        check::validate(self)
    }

    /// What is valid but breaks an assumption of the guarantee, one message each naming the
    /// keys at fault (`junction audit` and `certificate --measure` print them): speeders faster
    /// than the phantom beyond the sensing range.
    pub fn warnings(&self) -> Vec<String> {
        check::warnings(self)
    }

    /// The share of drivers' speed factors the phantom beyond the sensing range covers.
    pub fn unseen_speed_cover(&self) -> SpeedCover {
        SpeedCover::of(self)
    }
}

/// The table with its `extends` chain resolved: the named built-in (itself resolved, since a
/// built-in may extend another) with `table` merged over it. The chain is at most as long as
/// there are built-ins; a cycle is refused by name.
fn resolve_extends(mut table: toml::Table) -> Result<toml::Table, ScenarioError> {
    let mut chain: Vec<(String, toml::Table)> = Vec::new();
    while let Some(base) = table.remove("extends") {
        let base_name = base.as_str().ok_or_else(|| ScenarioError::Field {
            key: "extends".into(),
            message: "must be the name of a built-in scenario (a string)".into(),
        })?;
        if chain.iter().any(|(n, _)| n == base_name) {
            let names: Vec<&str> = chain.iter().map(|(n, _)| n.as_str()).collect();
            return Err(ScenarioError::Field {
                key: "extends".into(),
                message: format!("'{base_name}' extends itself through {}", names.join(" -> ")),
            });
        }
        let text = builtin(base_name).ok_or_else(|| ScenarioError::Field {
            key: "extends".into(),
            message: format!(
                "unknown built-in scenario '{base_name}' (built-in: {})",
                builtin_names().collect::<Vec<_>>().join(", ")
            ),
        })?;
        let parsed: toml::Table =
            text.parse().map_err(|e: toml::de::Error| ScenarioError::Syntax(e.to_string()))?;
        chain.push((base_name.to_string(), std::mem::replace(&mut table, parsed)));
    }
    // `table` is now the root built-in; each extension is merged over what it extends.
    while let Some((_, over)) = chain.pop() {
        merge(&mut table, over);
    }
    Ok(table)
}

/// Deep-merges `over` into `base`: tables merge key by key, everything else replaces.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}
