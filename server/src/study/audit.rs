//! Shield audit at scale: plays a policy inside the shield for many episodes and checks the
//! shield's promise empirically.
//!
//! For every go the shield offered and the policy took, each traffic vehicle the shield checked
//! against that go profile is followed along its lane: at every step the plan covers the
//! vehicle's lane, its true front bumper must lie within the predicted envelope
//! `[front + v·t − margin(t), front + v·t + margin(t)]` (constant velocity from the Kalman
//! estimate at decision time, `margin(t) = detection_margin + traffic_quadratic(t) +
//! extra_margin`, exactly the margins the shield checked). Equivalently, the vehicle's true
//! footprint stays inside the predicted region `[front − len − margin, front + margin]`. The
//! share of vehicles (and of decisions) that left their envelope is set beside the δ the shield
//! stated for that go. Collisions are counted too: with the shield on there must be none.
//!
//! Vehicles the sensor did not track at the decision (beyond its range) are followed too: an
//! *unseen intrusion* is one whose true footprint reaches the ego's predicted footprint on a
//! lane the plan covers, at a step it checks. The shield cannot see those, and the stated δ does
//! not count them.
//!
//! A track whose information is old (`sensing.coast_steps`, `sensing.compensate_latency`; see
//! `Track::staleness`) is followed with the margin the shield checked it with: that of the
//! horizon plus its staleness.
//!
//! The envelope is the paper's constant-velocity one. In scenarios with
//! `shield.acceleration_allowance` > 0, or where another committed ego obstructs a vehicle, the
//! shield checks a wider region than this envelope, so the audit is stricter than the shield.

use crate::env::{Env, EnvError, EpisodeMetrics, Moment, Outcome};
use crate::scenario::{CostTerm, Scenario};
use crate::shield::certificate::{kappa_n, union_delta};
use crate::shield::Decision;
use crate::study::interval::clopper_pearson;
use crate::study::play::{play_episode_with, Policy};
use crate::world::ego::EgoMotion;
use crate::world::traffic::VehicleId;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;

/// Collision seeds kept in a report (enough to reproduce them; the count is exact).
const MAX_SEEDS: usize = 100;

/// Episodes one worker plays with one env before results are merged (fixed, so the report does
/// not depend on the thread count).
const CHUNK: u64 = 256;

/// One vehicle on the road when the shield offered a go, as the shield saw it (if tracked).
#[derive(Debug, Clone)]
struct Watched {
    lane: usize,
    vehicle: VehicleId,
    /// The ego's sensor tracked it; if not, `front0` and `speed` are unknown (NaN).
    tracked: bool,
    /// Predicted front bumper at t = 0 (arc length along the lane) and speed along the lane.
    front0: f64,
    speed: f64,
    /// The shield skipped it: it follows the waiting ego on the ego's own lane.
    follower: bool,
    /// Its track's staleness (s, 0 for a fresh track): its margins are the shield's at the
    /// horizon plus this.
    shift: f64,
    /// True front bumper after 1, 2, … world steps (NaN once the vehicle has left the road).
    fronts: Vec<f64>,
}

/// A decision moment of one agent: what the shield saw, followed while it may matter.
#[derive(Debug, Clone)]
struct Watch {
    agent: usize,
    /// World step at the decision.
    start: u64,
    decision: Decision,
    vehicles: Vec<Watched>,
    /// The go profile taken (index into the agent's plans), once known.
    profile: Option<usize>,
}

/// Counts over go decisions; merged across workers.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Tally {
    /// Episodes played.
    pub episodes: u64,
    /// Agent trials (episodes × agents).
    pub(crate) trials: u64,
    pub(crate) successes: u64,
    /// Agent trials that ended in a collision.
    pub collisions: u64,
    pub(crate) timeouts: u64,
    /// Decision steps over all trials (each trial's `EpisodeMetrics::decision_steps`): the
    /// waiting a stricter shield costs, beside the timeouts.
    pub(crate) decision_steps: u64,
    /// Episode seeds of the first collisions (`junction simulate --seed S --episodes 1`
    /// replays one).
    pub collision_seeds: Vec<u64>,
    pub(crate) env_steps: u64,
    /// Cost summed over the trials (docs/environment.md, "Costs").
    pub cost: f64,
    /// The same per cost term (weighted), by term name.
    pub costs: BTreeMap<String, f64>,
    /// Gos the shield offered and the policy took.
    pub go_decisions: u64,
    /// Go decisions at which at least one checked vehicle left its envelope.
    pub(crate) decisions_with_exit: u64,
    /// Checked vehicles summed over go decisions (vehicle-decisions).
    pub vehicle_decisions: u64,
    /// Vehicle-decisions whose vehicle left its envelope at some checked step.
    pub vehicle_exits: u64,
    /// Of those, ahead of (earlier than) and behind (later than) the prediction.
    pub(crate) exits_ahead: u64,
    pub(crate) exits_behind: u64,
    /// Vehicle-decisions whose vehicle left its envelope towards the ego's predicted footprint
    /// (ahead of the prediction while the ego is ahead of it, behind it while the ego is
    /// behind): the one-sided event the certificate's Chebyshev bound is about.
    pub vehicle_exits_toward: u64,
    /// Go decisions with at least one such exit.
    pub(crate) decisions_with_exit_toward: u64,
    /// Vehicles not tracked at the decision that reached the ego's predicted footprint at a
    /// checked step (vehicle-decisions), and the go decisions with any.
    pub unseen_intrusions: u64,
    pub(crate) decisions_with_unseen_intrusion: u64,
    /// Go decisions, and those with an unseen intrusion, per go profile (action − 1).
    pub(crate) gos_by_profile: Vec<u64>,
    /// Of those, the go decisions with an unseen intrusion.
    pub unseen_by_profile: Vec<u64>,
    /// Vehicle-steps compared with the envelope, and those that could not be (the vehicle
    /// had left the road, or the trial ended first).
    pub checked_steps: u64,
    pub(crate) unobserved_steps: u64,
    /// Sums and maxima of the stated δ (union bound over m agents) and of the per-vehicle
    /// bound 1/(2κ_n²), over go decisions.
    pub(crate) sum_delta: f64,
    /// Largest stated δ at a go decision.
    pub max_delta: f64,
    pub(crate) sum_vehicle_bound: f64,
    pub(crate) max_vehicle_bound: f64,
    /// Largest |true − predicted| / margin seen (1 = on the envelope's edge).
    pub(crate) max_error_ratio: f64,
}

/// `acc[i] += more[i]`, growing `acc` as needed.
fn add_counts(acc: &mut Vec<u64>, more: &[u64]) {
    if acc.len() < more.len() {
        acc.resize(more.len(), 0);
    }
    acc.iter_mut().zip(more).for_each(|(a, b)| *a += b);
}

/// Adds one at index `i`.
fn bump(acc: &mut Vec<u64>, i: usize) {
    if acc.len() <= i {
        acc.resize(i + 1, 0);
    }
    acc[i] += 1;
}

impl Tally {
    fn merge(&mut self, o: &Tally) {
        self.episodes += o.episodes;
        self.trials += o.trials;
        self.successes += o.successes;
        self.collisions += o.collisions;
        self.timeouts += o.timeouts;
        self.decision_steps += o.decision_steps;
        let room = MAX_SEEDS.saturating_sub(self.collision_seeds.len());
        self.collision_seeds.extend(o.collision_seeds.iter().take(room));
        self.env_steps += o.env_steps;
        self.cost += o.cost;
        for (k, c) in &o.costs {
            *self.costs.entry(k.clone()).or_insert(0.0) += c;
        }
        self.go_decisions += o.go_decisions;
        self.decisions_with_exit += o.decisions_with_exit;
        self.vehicle_decisions += o.vehicle_decisions;
        self.vehicle_exits += o.vehicle_exits;
        self.exits_ahead += o.exits_ahead;
        self.exits_behind += o.exits_behind;
        self.vehicle_exits_toward += o.vehicle_exits_toward;
        self.unseen_intrusions += o.unseen_intrusions;
        self.decisions_with_unseen_intrusion += o.decisions_with_unseen_intrusion;
        add_counts(&mut self.gos_by_profile, &o.gos_by_profile);
        add_counts(&mut self.unseen_by_profile, &o.unseen_by_profile);
        self.decisions_with_exit_toward += o.decisions_with_exit_toward;
        self.checked_steps += o.checked_steps;
        self.unobserved_steps += o.unobserved_steps;
        self.sum_delta += o.sum_delta;
        self.max_delta = self.max_delta.max(o.max_delta);
        self.sum_vehicle_bound += o.sum_vehicle_bound;
        self.max_vehicle_bound = self.max_vehicle_bound.max(o.max_vehicle_bound);
        self.max_error_ratio = self.max_error_ratio.max(o.max_error_ratio);
    }

    fn trial(&mut self, m: &EpisodeMetrics, seed: u64) {
        self.trials += 1;
        self.decision_steps += u64::from(m.decision_steps);
        self.cost += m.cost;
        for (term, c) in CostTerm::ALL.iter().zip(m.costs) {
            *self.costs.entry(term.name().to_string()).or_insert(0.0) += c;
        }
        match m.outcome {
            Outcome::Success => self.successes += 1,
            Outcome::Collision => {
                self.collisions += 1;
                if self.collision_seeds.len() < MAX_SEEDS && self.collision_seeds.last() != Some(&seed) {
                    self.collision_seeds.push(seed);
                }
            }
            Outcome::Timeout => self.timeouts += 1,
        }
    }
}

/// The audit of one scenario: the tally and the rates derived from it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AuditReport {
    /// The counts the rates come from.
    #[serde(flatten)]
    pub tally: Tally,
    /// Envelope exits per vehicle-decision, to set beside `mean_vehicle_bound` (and δ).
    pub exit_rate_per_vehicle: f64,
    /// Go decisions with any exit, per go decision: the event δ bounds.
    pub exit_rate_per_decision: f64,
    /// The same counting only exits towards the ego (see `Tally::vehicle_exits_toward`).
    pub(crate) toward_rate_per_vehicle: f64,
    /// Go decisions with an exit towards the ego, per go decision.
    pub toward_rate_per_decision: f64,
    /// Mean stated δ over go decisions: the bound to set beside `exit_rate_per_decision`.
    pub mean_delta: f64,
    /// Mean per-vehicle bound 1/(2κ_n²) over go decisions.
    pub mean_vehicle_bound: f64,
    pub(crate) mean_vehicles_per_decision: f64,
    /// Mean decision steps per agent trial.
    pub mean_decision_steps: f64,
    /// Collisions per 10⁶ go decisions (agent trials that collided ÷ go decisions × 10⁶).
    pub collisions_per_million_gos: f64,
    /// Its two-sided 95 % Clopper–Pearson interval, per 10⁶ go decisions.
    pub collisions_per_million_gos_ci95: [f64; 2],
    /// Wall-clock time of the audit, s.
    pub seconds: f64,
}

impl AuditReport {
    pub(crate) fn new(tally: Tally, seconds: f64) -> Self {
        let per = |a: u64, b: u64| if b > 0 { a as f64 / b as f64 } else { 0.0 };
        let mean = |s: f64, n: u64| if n > 0 { s / n as f64 } else { 0.0 };
        let ci = clopper_pearson(tally.collisions, tally.go_decisions, 0.05);
        Self {
            exit_rate_per_vehicle: per(tally.vehicle_exits, tally.vehicle_decisions),
            exit_rate_per_decision: per(tally.decisions_with_exit, tally.go_decisions),
            toward_rate_per_vehicle: per(tally.vehicle_exits_toward, tally.vehicle_decisions),
            toward_rate_per_decision: per(tally.decisions_with_exit_toward, tally.go_decisions),
            mean_delta: mean(tally.sum_delta, tally.go_decisions),
            mean_vehicle_bound: mean(tally.sum_vehicle_bound, tally.go_decisions),
            mean_vehicles_per_decision: per(tally.vehicle_decisions, tally.go_decisions),
            mean_decision_steps: per(tally.decision_steps, tally.trials),
            collisions_per_million_gos: per(tally.collisions, tally.go_decisions) * 1e6,
            collisions_per_million_gos_ci95: [ci.0 * 1e6, ci.1 * 1e6],
            seconds,
            tally,
        }
    }

    /// Agent trials that ended in a timeout.
    pub fn timeouts(&self) -> u64 {
        self.tally.timeouts
    }

    /// Several reports as one (e.g. all densities of a sweep).
    pub fn combine<'a>(reports: impl IntoIterator<Item = &'a AuditReport>) -> Self {
        let mut t = Tally::default();
        let mut seconds = 0.0;
        for r in reports {
            t.merge(&r.tally);
            seconds += r.seconds;
        }
        Self::new(t, seconds)
    }
}

/// Watches one env through an episode (the observer of [`play_episode_with`]).
struct Auditor {
    /// Decision moments whose action is not known yet (one per waiting agent offered a go).
    pending: Vec<Watch>,
    /// Gos taken, followed until every step their plan checks has passed.
    open: Vec<Watch>,
    tally: Tally,
}

impl Auditor {
    fn new() -> Self {
        Self { pending: Vec::new(), open: Vec::new(), tally: Tally::default() }
    }

    fn observe(&mut self, env: &Env, moment: Moment<'_>) {
        match moment {
            Moment::Reset => {
                // A new episode: what was still open ended with the last one.
                for w in std::mem::take(&mut self.open) {
                    self.evaluate(env, &w);
                }
                self.pending.clear();
                self.snapshot(env);
            }
            Moment::World => {
                for w in self.pending.iter_mut().chain(self.open.iter_mut()) {
                    record(env, w);
                }
            }
            Moment::Decision { actions, .. } => {
                // A continuous go is planned for its own acceleration, not a profile: its
                // envelope is not followed (collisions and costs are still counted).
                for mut w in std::mem::take(&mut self.pending) {
                    let Some(&a) = actions.get(w.agent) else { continue };
                    let took_go = a > 0 && w.decision.offered(a as usize) && !env.infos()[w.agent].replaced;
                    if took_go {
                        w.profile = Some(a as usize - 1);
                        self.open.push(w);
                    }
                }
                let (done, open): (Vec<Watch>, Vec<Watch>) =
                    std::mem::take(&mut self.open).into_iter().partition(|w| finished(env, w));
                self.open = open;
                for w in &done {
                    self.evaluate(env, w);
                }
                self.snapshot(env);
            }
        }
    }

    /// Records what the shield sees for every waiting agent it offers a go.
    fn snapshot(&mut self, env: &Env) {
        let world = &env.world;
        let len = world.scenario.traffic.length;
        for agent in 0..env.n_agents() {
            let decision = *env.decision(agent);
            if !env.active(agent) || world.egos[agent].motion != EgoMotion::Waiting || !decision.any_go() {
                continue;
            }
            let path = &world.road.paths[agent];
            let ego_fp = path.footprint(world.egos[agent].s);
            let tracks = &env.sensors[agent].tracks;
            let mut vehicles = Vec::new();
            for (l, traffic) in world.lanes.iter().enumerate() {
                let lane = &world.road.lanes[l];
                for v in &traffic.vehicles {
                    let mut w = Watched {
                        lane: l,
                        vehicle: v.id,
                        tracked: false,
                        front0: f64::NAN,
                        speed: f64::NAN,
                        follower: false,
                        shift: 0.0,
                        fronts: Vec::new(),
                    };
                    if let Some(t) = tracks.iter().find(|t| t.lane.0 as usize == l && t.vehicle == v.id) {
                        w.tracked = true;
                        w.front0 = lane.along(t.position()) + len / 2.0;
                        w.speed = t.velocity().dot(lane.dir).max(0.0);
                        w.shift = t.staleness(world.params.dt);
                        // The shield's rule for the waiting ego's own lane (see `track_clear`).
                        w.follower =
                            path.conflicts.iter().any(|c| c.lane == t.lane && c.ego_enter <= path.stop_s)
                                && lane.occupancy(&ego_fp).is_some_and(|(rear, _)| w.front0 <= rear);
                    }
                    vehicles.push(w);
                }
            }
            self.pending.push(Watch { agent, start: world.step, decision, vehicles, profile: None });
        }
    }

    /// Compares the recorded truth of one taken go with its envelopes.
    fn evaluate(&mut self, env: &Env, w: &Watch) {
        let Some(j) = w.profile else { return };
        let shield = &env.shield;
        let plan = &shield.plans[w.agent][j];
        let dt = env.world.scenario.time.dt;
        let t = &mut self.tally;
        t.go_decisions += 1;
        let delta = w.decision.delta[j];
        let bound = union_delta(1, kappa_n(plan.k_min, shield.spec.alpha_c, shield.spec.kappa_c));
        t.sum_delta += delta;
        t.max_delta = t.max_delta.max(delta);
        t.sum_vehicle_bound += bound;
        t.max_vehicle_bound = t.max_vehicle_bound.max(bound);
        let len = env.world.scenario.traffic.length;
        let (mut any, mut any_toward, mut any_unseen) = (false, false, false);
        for v in &w.vehicles {
            let steps = &plan.lane_steps[v.lane];
            if steps.is_empty() || v.follower {
                continue;
            }
            if !v.tracked {
                let reached = steps.iter().any(|s| {
                    let k = (s.t / dt).round() as usize;
                    let truth = v.fronts.get(k.wrapping_sub(1)).copied().unwrap_or(f64::NAN);
                    truth >= s.lo && truth - len <= s.hi
                });
                t.unseen_intrusions += reached as u64;
                any_unseen |= reached;
                continue;
            }
            t.vehicle_decisions += 1;
            let (mut ahead, mut behind, mut toward) = (false, false, false);
            for s in steps {
                let k = (s.t / dt).round() as usize;
                let truth = v.fronts.get(k.wrapping_sub(1)).copied().unwrap_or(f64::NAN);
                if truth.is_nan() {
                    t.unobserved_steps += 1;
                    continue;
                }
                t.checked_steps += 1;
                let predicted = v.front0 + v.speed * s.t;
                let error = truth - predicted;
                let margin = shield.traffic_margin(s, v.shift);
                t.max_error_ratio = t.max_error_ratio.max(error.abs() / margin);
                ahead |= error > margin;
                behind |= error < -margin;
                // The offered go kept the ego's span [lo, hi] clear of the predicted region on
                // one side: the dangerous error is the one towards that side.
                let ego_ahead = predicted + margin < s.lo;
                let ego_behind = predicted - len - margin > s.hi;
                toward |= (ego_ahead && error > margin) || (ego_behind && error < -margin);
            }
            if ahead || behind {
                t.vehicle_exits += 1;
                t.exits_ahead += ahead as u64;
                t.exits_behind += behind as u64;
                t.vehicle_exits_toward += toward as u64;
                any = true;
                any_toward |= toward;
            }
        }
        t.decisions_with_exit += any as u64;
        t.decisions_with_exit_toward += any_toward as u64;
        t.decisions_with_unseen_intrusion += any_unseen as u64;
        bump(&mut t.gos_by_profile, j);
        if any_unseen {
            bump(&mut t.unseen_by_profile, j);
        }
    }
}

/// The true front bumper of every watched vehicle after this world step.
fn record(env: &Env, w: &mut Watch) {
    let k = env.world.step.saturating_sub(w.start) as usize;
    for v in &mut w.vehicles {
        if v.fronts.len() >= k {
            continue;
        }
        let front =
            env.world.lanes[v.lane].vehicles.iter().find(|x| x.id == v.vehicle).map_or(f64::NAN, |x| x.pos);
        v.fronts.resize(k - 1, f64::NAN);
        v.fronts.push(front);
    }
}

/// Every step the go's plan checks has passed, or its agent's trial is over.
fn finished(env: &Env, w: &Watch) -> bool {
    let Some(j) = w.profile else { return true };
    if !env.active(w.agent) {
        return true;
    }
    let dt = env.world.scenario.time.dt;
    let plan = &env.shield.plans[w.agent][j];
    let last = plan.lane_steps.iter().flatten().map(|s| (s.t / dt).round() as u64).max().unwrap_or(0);
    env.world.step.saturating_sub(w.start) >= last
}

/// Plays episodes `first .. first + n` (seeds `seed + i`) in one env.
fn run_chunk(
    scenario: &Scenario,
    policy: &Policy,
    seed: u64,
    first: u64,
    n: u64,
    each: &(dyn Fn() + Sync),
) -> Result<Tally, EnvError> {
    let mut env = Env::new(scenario.clone())?;
    let mut auditor = Auditor::new();
    let mut trials = Tally::default();
    for i in first..first + n {
        let s = seed.wrapping_add(i);
        let steps =
            play_episode_with(&mut env, policy, s, |m| trials.trial(m, s), |e, m| auditor.observe(e, m))?;
        for w in std::mem::take(&mut auditor.open) {
            auditor.evaluate(&env, &w);
        }
        auditor.pending.clear();
        trials.episodes += 1;
        trials.env_steps += steps;
        each();
    }
    auditor.tally.merge(&trials);
    Ok(auditor.tally)
}

/// Audits `episodes` episodes of `scenario` (episode i has seed `seed + i`) played by `policy`,
/// in parallel on the current rayon pool; `each` is called after every episode (progress).
/// The result does not depend on the number of threads.
pub fn audit(
    scenario: &Scenario,
    policy: &Policy,
    episodes: u64,
    seed: u64,
    each: &(dyn Fn() + Sync),
) -> Result<AuditReport, EnvError> {
    let t0 = std::time::Instant::now();
    let chunks: Vec<u64> = (0..episodes.div_ceil(CHUNK)).collect();
    let tallies = chunks
        .par_iter()
        .map(|&c| {
            let first = c * CHUNK;
            run_chunk(scenario, policy, seed, first, CHUNK.min(episodes - first), each)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut total = Tally::default();
    for t in &tallies {
        total.merge(t);
    }
    Ok(AuditReport::new(total, t0.elapsed().as_secs_f64()))
}
