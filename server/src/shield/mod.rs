//! The prediction shield: predicts every tracked vehicle and every go profile of the ego, and
//! masks the go actions whose predicted regions overlap (the paper's contribution).
//!
//! Traffic: constant velocity along its lane from the Kalman estimate; region = its footprint
//! grown along the lane by `detection_margin + traffic_quadratic(t) + extra_margin` and sideways
//! by `lateral_margin`. Ego: along its path for each go profile, footprint grown by
//! `ego_quadratic(t)`. The check runs at every step until the ego completes the manoeuvre
//! (past every conflict zone at its target speed).
//!
//! A track whose information is old (it coasted through missed detections, `sensing.coast_steps`,
//! or is read ahead of a late detection, `sensing.compensate_latency`; see
//! [`Track::staleness`]) is the constant-velocity prediction from its last measurement, so at
//! horizon t it is checked with the margin of horizon t + its staleness. With either fix on, the
//! phantom for unseen traffic stands that much further in (see `ShieldPlan::unseen_clear`).
//! With `shield.occlusion_phantoms`, traffic hidden by `sensing.occluders` gets phantoms too
//! (see `ShieldPlan::occluded_clear`).

pub mod certificate;
pub(crate) mod overlap;

use crate::scenario::{ActionKind, Scenario, ShieldSpec, ACCEL_GRID};
use crate::sensing::stress::hidden_runs;
use crate::sensing::Track;
use crate::world::ego::{Ego, EgoMotion};
use crate::world::footprint::Footprint;
use crate::world::road::{EgoId, EgoPath, LaneId, Road};
use crate::world::World;
use certificate::kappa_n;
use overlap::{clipped_span, spans_meet};

/// Most go profiles per ego: the scenario allows 1 to 8 `go_accels`, the continuous variant
/// plans its grid of [`ACCEL_GRID`] accelerations.
pub(crate) const MAX_GO: usize = ACCEL_GRID;
/// Most actions per ego: wait plus the go profiles.
pub(crate) const MAX_ACTIONS: usize = MAX_GO + 1;

fn quadratic(q: &[f64; 3], t: f64) -> f64 {
    q[0] + q[1] * t + q[2] * t * t
}

/// One step of a go plan where the ego covers a lane (public so the renderer can draw what was
/// checked).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LaneStep {
    /// Prediction horizon, s.
    pub(crate) t: f64,
    /// Along-lane extent of the ego's inflated footprint inside the traffic band.
    pub(crate) lo: f64,
    pub(crate) hi: f64,
    /// Traffic margin along the lane at this horizon.
    pub(crate) margin: f64,
}

/// Bounds over a plan's steps on one lane, for a test that rules a vehicle out without
/// checking each step (see `ShieldPlan::track_clear`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct StepBounds {
    t_first: f64,
    t_last: f64,
    lo_min: f64,
    hi_max: f64,
    margin_max: f64,
}

impl StepBounds {
    fn of(steps: &[LaneStep]) -> Option<Self> {
        let first = steps.first()?;
        Some(steps.iter().fold(
            Self {
                t_first: first.t,
                t_last: first.t,
                lo_min: first.lo,
                hi_max: first.hi,
                margin_max: first.margin,
            },
            |b, s| Self {
                t_first: b.t_first.min(s.t),
                t_last: b.t_last.max(s.t),
                lo_min: b.lo_min.min(s.lo),
                hi_max: b.hi_max.max(s.hi),
                margin_max: b.margin_max.max(s.margin),
            },
        ))
    }

    /// Whether a vehicle of `length` whose front is at `front` and moves forward at `v` (≥ 0)
    /// surely meets none of the steps under constant velocity: it is past the plan's span at
    /// the first step, or short of it at the last. Exact in floating point, because rounding is
    /// monotone: every step's `front + v·t` lies between the first's and the last's, so the
    /// per-step comparisons of `spans_meet` fail whenever these fail.
    #[inline]
    fn rule_out(&self, front: f64, v: f64, length: f64) -> bool {
        front + v * self.t_first - length - self.margin_max > self.hi_max
            || front + v * self.t_last + self.margin_max < self.lo_min
    }
}

/// A go profile predicted from the stop line, computed once per scenario.
#[derive(Debug, Clone)]
pub struct GoPlan {
    pub(crate) accel: f64,
    /// Steps until the manoeuvre is complete; `None` if it cannot complete within the horizon.
    pub steps: Option<u32>,
    /// Per lane, the steps at which the ego covers it.
    pub(crate) lane_steps: Vec<Vec<LaneStep>>,
    /// Per lane, bounds over `lane_steps` (`None` where the plan does not cover the lane).
    bounds: Vec<Option<StepBounds>>,
    /// The ego's inflated footprint at each step 1..=steps (for checks against other egos).
    footprints: Vec<Footprint>,
    /// Smallest k = margin / σ_M over the steps in conflict (∞ if σ_M is 0 there).
    pub k_min: f64,
}

impl GoPlan {
    /// The ego's inflated footprint at each predicted step 1..=steps, as checked against other
    /// egos (and drawn by the renderer).
    pub fn footprints(&self) -> &[Footprint] {
        &self.footprints
    }

    /// The steps at which this plan covers `lane`, with the traffic margin checked there.
    pub(crate) fn lane_steps(&self, lane: LaneId) -> &[LaneStep] {
        self.lane_steps.get(lane.0 as usize).map_or(&[], Vec::as_slice)
    }
}

/// Per-scenario shield data shared by every env of that scenario.
#[derive(Debug, Clone)]
pub struct ShieldPlan {
    /// The scenario's shield section the plan was built from.
    pub spec: ShieldSpec,
    /// `plans[ego][profile]`.
    pub plans: Vec<Vec<GoPlan>>,
    traffic_length: f64,
    emergency_decel: f64,
    dt: f64,
    half_band: f64,
    /// The plans are the continuous variant's grid, not actions: a committed ego's go is
    /// none of them.
    grid: bool,
    /// How far inside the range the phantom for unseen traffic starts, in seconds of its
    /// travel: `sensing.coast_steps` steps plus, with `sensing.compensate_latency`, the latency
    /// (0 with both fixes off).
    unseen_advance: f64,
    /// With `shield.occlusion_phantoms`: `hidden[ego][lane]`, the stretches of the lane within
    /// the range hidden from that ego's eye while it waits at its stop line (centre arc
    /// lengths); empty without the fix or without occluders.
    hidden: Vec<Vec<Vec<(f64, f64)>>>,
}

/// The shield's verdict for one ego at one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// `mask[a]`: action `a` is offered (0 = wait, then the go profiles).
    pub mask: [bool; MAX_ACTIONS],
    /// Actions of the ego: wait plus its go profiles; `mask` beyond this is false.
    pub n_actions: usize,
    /// Union-bound δ of each go profile from the margins it was checked with (NaN if unchecked).
    pub delta: [f64; MAX_GO],
    /// Traffic vehicles and other egos the check covered (the union bound's m).
    pub agents_checked: u32,
}

impl Decision {
    /// Nothing offered, nothing checked: a placeholder until the shield decides.
    pub(crate) fn none() -> Self {
        Self { mask: [false; MAX_ACTIONS], n_actions: 0, delta: [f64::NAN; MAX_GO], agents_checked: 0 }
    }

    /// The shield offers at least one go.
    pub fn any_go(&self) -> bool {
        self.mask[1..self.n_actions].iter().any(|&m| m)
    }
    /// Action `action` is in range and offered.
    pub fn offered(&self, action: usize) -> bool {
        action < self.n_actions && self.mask[action]
    }
}

/// What a go plan is built from: the shield's margins and the world's step (a
/// [`ShieldPlan`]'s own, so a plan built later for any acceleration matches the precomputed ones
/// bit for bit).
#[derive(Debug, Clone, Copy)]
struct PlanParams {
    spec: ShieldSpec,
    dt: f64,
    /// Half the traffic band's width: half a vehicle plus the lateral margin.
    half_band: f64,
}

impl GoPlan {
    /// An empty plan with room for `lanes` lanes and `horizon` steps, so that [`GoPlan::fill`]
    /// never allocates.
    fn with_room(lanes: usize, horizon: usize) -> Self {
        Self {
            accel: 0.0,
            steps: None,
            lane_steps: (0..lanes).map(|_| Vec::with_capacity(horizon)).collect(),
            bounds: vec![None; lanes],
            footprints: Vec::with_capacity(horizon),
            k_min: f64::INFINITY,
        }
    }

    /// The plan of a go at `accel` from rest at the stop line of `path`, predicted step by step
    /// until the manoeuvre is complete (past every conflict zone at `target` speed) or the
    /// horizon ends, written over this plan's buffers: within their room it allocates nothing.
    fn fill(
        &mut self,
        p: &PlanParams,
        path: &EgoPath,
        lanes: &[crate::world::road::Lane],
        target: f64,
        accel: f64,
    ) {
        let spec = &p.spec;
        let sigma_m = |t: f64| quadratic(&spec.traffic_quadratic, t) / spec.quadratic_sigmas;
        self.accel = accel;
        self.steps = None;
        self.k_min = f64::INFINITY;
        self.footprints.clear();
        self.lane_steps.resize_with(lanes.len(), Vec::new);
        self.lane_steps.iter_mut().for_each(Vec::clear);
        let mut e = Ego::waiting(path.stop_s, target);
        e.commit(accel);
        for k in 1..=spec.horizon_steps {
            e.step(p.dt);
            let t = k as f64 * p.dt;
            let fp = path.footprint(e.s).inflated(quadratic(&spec.ego_quadratic, t));
            self.footprints.push(fp);
            let margin = spec.detection_margin + quadratic(&spec.traffic_quadratic, t) + spec.extra_margin;
            for lane in lanes {
                if let Some((lo, hi)) = clipped_span(lane, &fp, p.half_band) {
                    self.lane_steps[lane.id.0 as usize].push(LaneStep { t, lo, hi, margin });
                    if sigma_m(t) > 0.0 {
                        self.k_min = self.k_min.min(margin / sigma_m(t));
                    }
                }
            }
            if e.s >= path.clear_s && e.speed >= e.target_speed {
                self.steps = Some(k);
                break;
            }
        }
        self.bounds.resize(lanes.len(), None);
        for (b, steps) in self.bounds.iter_mut().zip(&self.lane_steps) {
            *b = StepBounds::of(steps);
        }
    }
}

impl ShieldPlan {
    /// Precomputes every ego's go profiles on `road` under the scenario's shield: its
    /// `go_accels`, or with `env.action = "continuous"` the accelerations of its grid
    /// ([`crate::scenario::EgoSpec::accel_grid`]).
    pub fn new(sc: &Scenario, road: &Road) -> Self {
        let params = PlanParams {
            spec: sc.shield,
            dt: sc.time.dt,
            half_band: sc.traffic.width / 2.0 + sc.shield.lateral_margin,
        };
        let plans = sc
            .ego
            .iter()
            .zip(&road.paths)
            .map(|(e, path)| {
                e.planned_accels(sc.env.action)
                    .into_iter()
                    .map(|accel| {
                        let mut plan = GoPlan::with_room(road.lanes.len(), 0);
                        plan.fill(&params, path, &road.lanes, e.target_speed, accel);
                        plan.footprints.shrink_to_fit();
                        plan
                    })
                    .collect()
            })
            .collect();
        Self {
            spec: sc.shield,
            plans,
            traffic_length: sc.traffic.length,
            emergency_decel: sc.traffic.idm.emergency_decel,
            dt: sc.time.dt,
            half_band: params.half_band,
            grid: sc.env.action == ActionKind::Continuous,
            unseen_advance: {
                let se = &sc.sensing;
                let latency =
                    if se.compensate_latency && se.latency_steps(sc.time.dt) > 0 { se.latency } else { 0.0 };
                se.coast_steps as f64 * sc.time.dt + latency
            },
            hidden: if sc.shield.occlusion_phantoms && !sc.sensing.occluders.is_empty() {
                road.paths
                    .iter()
                    .map(|path| {
                        // Where the sensor's eye is while the ego waits (its front at the stop line).
                        let eye = path.curve.pose(path.stop_s).pos;
                        road.lanes
                            .iter()
                            .map(|l| hidden_runs(l, eye, sc.sensing.range, &sc.sensing.occluders))
                            .collect()
                    })
                    .collect()
            } else {
                Vec::new()
            },
        }
    }

    /// The traffic margin the shield checks a track of staleness `shift` (s, see
    /// [`Track::staleness`]) with at plan step `s`: the margin of horizon `s.t + shift`
    /// (`s.margin` itself for a fresh track).
    pub(crate) fn traffic_margin(&self, s: &LaneStep, shift: f64) -> f64 {
        if shift == 0.0 {
            return s.margin;
        }
        self.spec.detection_margin
            + quadratic(&self.spec.traffic_quadratic, s.t + shift)
            + self.spec.extra_margin
    }

    /// A plan with room for any go of this scenario's egos on `road` (for
    /// [`ShieldPlan::accel_safe`], which rebuilds it in place without allocating).
    pub fn scratch_plan(&self, road: &Road) -> GoPlan {
        GoPlan::with_room(road.lanes.len(), self.spec.horizon_steps as usize)
    }

    /// Whether a go of waiting ego `me` at `accel` (any acceleration, not only a precomputed
    /// profile's) is safe now: its own plan, predicted into `scratch` (see
    /// [`ShieldPlan::scratch_plan`]), is checked exactly as a precomputed profile is (every
    /// track, unseen traffic, the other egos; it must complete within the horizon). With the
    /// shield disabled every go is safe. `scratch` holds the plan afterwards (its `k_min` gives
    /// the go's δ).
    pub fn accel_safe(
        &self,
        world: &World,
        me: EgoId,
        tracks: &[Track],
        accel: f64,
        scratch: &mut GoPlan,
    ) -> bool {
        let i = me.0 as usize;
        let params = PlanParams { spec: self.spec, dt: self.dt, half_band: self.half_band };
        scratch.fill(
            &params,
            &world.road.paths[i],
            &world.road.lanes,
            world.scenario.ego[i].target_speed,
            accel,
        );
        if !self.spec.enabled {
            return true;
        }
        scratch.steps.is_some() && self.plan_safe(world, i, scratch, tracks)
    }

    /// The union-bound δ of a go planned as `plan` when the check covered `agents_checked`
    /// vehicles and egos (a [`Decision`]'s).
    pub fn delta_of(&self, plan: &GoPlan, agents_checked: u32) -> f64 {
        certificate::union_delta(agents_checked, kappa_n(plan.k_min, self.spec.alpha_c, self.spec.kappa_c))
    }

    /// The verdict for ego `me` given the tracks its sensor holds.
    pub fn decide(&self, world: &World, me: EgoId, tracks: &[Track]) -> Decision {
        let i = me.0 as usize;
        let plans = &self.plans[i];
        let n_actions = plans.len() + 1;
        let mut d =
            Decision { mask: [false; MAX_ACTIONS], n_actions, delta: [f64::NAN; MAX_GO], agents_checked: 0 };
        let ego = &world.egos[i];
        if let EgoMotion::Driving { accel } = ego.motion {
            // Committed: only the committed action is offered (the grid offers nothing: its
            // plans are not actions).
            if let Some(j) = plans.iter().position(|p| p.accel == accel).filter(|_| !self.grid) {
                d.mask[j + 1] = true;
            }
            return d;
        }
        d.mask[0] = true;
        if !self.spec.enabled {
            d.mask[1..n_actions].iter_mut().for_each(|m| *m = true);
            return d;
        }
        let m = tracks
            .iter()
            .filter(|t| plans.iter().any(|p| !p.lane_steps[t.lane.0 as usize].is_empty()))
            .count()
            + world.egos.len()
            - 1;
        d.agents_checked = m as u32;
        for (j, plan) in plans.iter().enumerate() {
            let kn = kappa_n(plan.k_min, self.spec.alpha_c, self.spec.kappa_c);
            d.delta[j] = certificate::union_delta(m as u32, kn);
            if plan.steps.is_none() {
                continue;
            }
            d.mask[j + 1] = self.plan_safe(world, i, plan, tracks);
        }
        d
    }

    /// `decide(world, me, tracks).any_go()`, stopping at the first safe go (the wait for the
    /// first offered go asks only this).
    pub fn offers_go(&self, world: &World, me: EgoId, tracks: &[Track]) -> bool {
        let i = me.0 as usize;
        let plans = &self.plans[i];
        if let EgoMotion::Driving { accel } = world.egos[i].motion {
            return self.grid || plans.iter().any(|p| p.accel == accel);
        }
        if !self.spec.enabled {
            return !plans.is_empty();
        }
        plans.iter().any(|plan| plan.steps.is_some() && self.plan_safe(world, i, plan, tracks))
    }

    /// Whether go `plan` of waiting ego `i` is clear of every track, of unseen traffic and of
    /// the other egos.
    fn plan_safe(&self, world: &World, i: usize, plan: &GoPlan, tracks: &[Track]) -> bool {
        tracks.iter().all(|t| self.track_clear(world, i, plan, t))
            && self.unseen_clear(world, plan)
            && self.occluded_clear(world, i, plan)
            && (0..world.egos.len()).filter(|&o| o != i).all(|o| self.ego_clear(world, plan, o))
    }

    /// Traffic not yet in range: on every lane the plan covers, a phantom vehicle centred just
    /// outside the sensing range and arriving at the speed limit × `unseen_speed_factor`. That
    /// speed is already a worst case, so only the fixed detection margin is added to it.
    ///
    /// With `sensing.coast_steps` = K, a vehicle that entered the range may still be untracked
    /// after K missed detections (the assumption coasting rests on: no vehicle in range is
    /// missed more than K steps in a row); with `sensing.compensate_latency`, one that entered
    /// less than the latency ago is not delivered yet. Either way it is at most that long's
    /// travel inside the range, so the phantom starts that far in (`unseen_advance`).
    fn unseen_clear(&self, world: &World, plan: &GoPlan) -> bool {
        let factor = self.spec.unseen_speed_factor;
        if factor <= 0.0 {
            return true;
        }
        let len = self.traffic_length;
        let range = world.scenario.sensing.range;
        world.road.lanes.iter().all(|lane| {
            let v = lane.speed_limit * factor;
            let mut front = lane.centre_s - range + len / 2.0;
            if self.unseen_advance > 0.0 {
                front += v * self.unseen_advance;
            }
            let margin = self.spec.detection_margin;
            !plan.lane_steps[lane.id.0 as usize]
                .iter()
                .any(|s| spans_meet(front + v * s.t, len, margin, s.lo, s.hi))
        })
    }

    /// Traffic hidden by an occluder (`shield.occlusion_phantoms`): the reachability treatment.
    /// A stretch `[a, b]` of a lane hidden from waiting ego `i` may hold vehicles, stopped or
    /// moving at up to the phantom's speed (the limit × `unseen_speed_factor`), so at horizon t
    /// their centres lie in `[a, b + v·t]`: a go whose span on the lane meets that region, grown
    /// by half a vehicle and the fixed detection margin, is unsafe. As for the phantom at the
    /// range's edge, a vehicle just out of the shadow may still be untracked for the fixes'
    /// `unseen_advance`, so the region's leading edge is that much further on.
    fn occluded_clear(&self, world: &World, i: usize, plan: &GoPlan) -> bool {
        let Some(lanes) = self.hidden.get(i) else {
            return true;
        };
        let (len, margin) = (self.traffic_length, self.spec.detection_margin);
        let factor = self.spec.unseen_speed_factor.max(0.0);
        world.road.lanes.iter().zip(lanes).all(|(lane, runs)| {
            let v = lane.speed_limit * factor;
            let steps = &plan.lane_steps[lane.id.0 as usize];
            runs.iter().all(|&(a, b)| {
                let rear = a - len / 2.0;
                !steps.iter().any(|s| {
                    let front = b + len / 2.0 + v * (s.t + self.unseen_advance);
                    spans_meet(front, front - rear, margin, s.lo, s.hi)
                })
            })
        })
    }

    /// Whether another committed ego is, or will be, on this vehicle's lane ahead of it, so
    /// that it may brake for that ego, which constant velocity does not foresee.
    fn obstructed(&self, world: &World, me: usize, t: &Track, front: f64) -> bool {
        world.egos.iter().enumerate().any(|(o, e)| {
            if o == me || e.motion == EgoMotion::Waiting {
                return false;
            }
            world.road.paths[o]
                .conflicts
                .iter()
                .any(|c| c.lane == t.lane && (c.joins || e.s < c.ego_exit) && front <= c.lane_hi)
        })
    }

    fn track_clear(&self, world: &World, me: usize, plan: &GoPlan, t: &Track) -> bool {
        let steps = &plan.lane_steps[t.lane.0 as usize];
        if steps.is_empty() {
            return true;
        }
        let lane = &world.road.lanes[t.lane.0 as usize];
        let len = self.traffic_length;
        let front = lane.along(t.position()) + len / 2.0;
        let v = t.velocity().dot(lane.dir).max(0.0);
        // On the lane the ego waits in, the vehicles behind it follow it (it is their IDM
        // leader) and it only pulls away from them.
        let path = &world.road.paths[me];
        let ego = &world.egos[me];
        if path.conflicts.iter().any(|c| c.lane == t.lane && c.ego_enter <= path.stop_s) {
            if let Some((rear, _)) = lane.occupancy(&path.footprint(ego.s)) {
                if front <= rear {
                    return true;
                }
            }
        }
        let a = self.spec.acceleration_allowance;
        let obstructed = self.obstructed(world, me, t, front);
        // How old the track's information is: its prediction at t is one from t + shift.
        let shift = t.staleness(self.dt);
        if !obstructed && (a == 0.0 || v >= lane.speed_limit) {
            // The paper's case: constant velocity, symmetric margins.
            if shift == 0.0 {
                if plan.bounds[t.lane.0 as usize].is_some_and(|b| b.rule_out(front, v, len)) {
                    return true;
                }
                return !steps.iter().any(|s| spans_meet(front + v * s.t, len, s.margin, s.lo, s.hi));
            }
            return !steps
                .iter()
                .any(|s| spans_meet(front + v * s.t, len, self.traffic_margin(s, shift), s.lo, s.hi));
        }
        let (dv, t_up) =
            (lane.speed_limit - v, if a > 0.0 { (lane.speed_limit - v).max(0.0) / a } else { 0.0 });
        // Extra distance if it speeds up at `a` to the limit, then holds it.
        let ahead = |t: f64| {
            if a == 0.0 || dv <= 0.0 {
                0.0 // constant velocity: no allowance
            } else if t < t_up {
                a * t * t / 2.0
            } else {
                dv * t_up / 2.0 + dv * (t - t_up)
            }
        };
        // An obstructed vehicle may brake as hard as it can: it can lag CV by up to this.
        let b = self.emergency_decel;
        let lag = |t: f64| {
            if !obstructed {
                0.0
            } else if t < v / b {
                b * t * t / 2.0
            } else {
                v * t - v * v / (2.0 * b)
            }
        };
        // From its last measurement, `shift` before now, the vehicle may have sped up or braked.
        !steps.iter().any(|s| {
            let x = front + v * s.t;
            let (margin, since) = (self.traffic_margin(s, shift), s.t + shift);
            x + margin + ahead(since) >= s.lo && x - lag(since) - len - margin <= s.hi
        })
    }

    /// Another ego: along its committed plan, or standing at its stop line while it waits.
    /// A standing ego is where it stands, so it keeps only the constant part of
    /// `ego_quadratic`: the growth with time is a moving ego's tracking error. If it goes
    /// later, its own shield checks that go against this one's committed plan.
    fn ego_clear(&self, world: &World, plan: &GoPlan, other: usize) -> bool {
        if !world.on_road(EgoId(other as u16)) {
            return true;
        }
        let path = &world.road.paths[other];
        let mut e = world.egos[other];
        if e.motion == EgoMotion::Waiting {
            let standing = path.footprint(e.s).inflated(self.spec.ego_quadratic[0]);
            return !plan.footprints.iter().any(|mine| mine.overlaps(&standing));
        }
        for (k, mine) in plan.footprints.iter().enumerate() {
            e.step(self.dt);
            let t = (k + 1) as f64 * self.dt;
            let theirs = path.footprint(e.s).inflated(quadratic(&self.spec.ego_quadratic, t));
            if mine.overlaps(&theirs) {
                return false;
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::rng::unit_hash;

    /// Wherever the bounds rule a vehicle out, no step of the plan meets it (so the per-step
    /// loop would have said the same), and they rule out most vehicles far from the plan.
    #[test]
    fn step_bounds_rule_out_only_vehicles_no_step_meets() {
        let sc = Scenario::load("t-junction-left").unwrap();
        let road = Road::build(&sc);
        let shield = ShieldPlan::new(&sc, &road);
        let len = sc.traffic.length;
        let (mut ruled_out, mut checked) = (0, 0);
        for plan in &shield.plans[0] {
            for (steps, bounds) in plan.lane_steps.iter().zip(&plan.bounds) {
                let Some(b) = bounds else { continue };
                for k in 0..20_000u64 {
                    let u = |salt: u64| unit_hash(7, salt, k, plan.accel.to_bits());
                    // Fronts around the plan's span, some exactly at the bounds' edges.
                    let front = match k % 4 {
                        0 => b.hi_max + len + b.margin_max - b.t_first * u(2),
                        1 => b.lo_min - b.margin_max - 300.0 * u(2),
                        _ => b.lo_min - 400.0 + 500.0 * u(2),
                    };
                    let v = if k % 8 == 0 { 0.0 } else { 20.0 * u(3) };
                    let meets = steps.iter().any(|s| spans_meet(front + v * s.t, len, s.margin, s.lo, s.hi));
                    if b.rule_out(front, v, len) {
                        assert!(!meets, "front {front}, v {v}: ruled out but a step meets");
                        ruled_out += 1;
                    }
                    checked += 1;
                }
            }
        }
        assert!(ruled_out > checked / 4, "{ruled_out} of {checked} ruled out");
    }

    /// A fresh track is checked with the plan's own margins, to the bit; a stale one with the
    /// margin of the later horizon, which is wider (every `traffic_quadratic` term is ≥ 0).
    #[test]
    fn a_stale_track_is_checked_with_the_margin_of_its_later_horizon() {
        let sc = Scenario::load("t-junction-left").unwrap();
        let road = Road::build(&sc);
        let shield = ShieldPlan::new(&sc, &road);
        assert_eq!(shield.unseen_advance, 0.0);
        let spec = &shield.spec;
        let mut n = 0;
        for s in shield.plans[0].iter().flat_map(|p| p.lane_steps.iter().flatten()) {
            assert_eq!(shield.traffic_margin(s, 0.0).to_bits(), s.margin.to_bits());
            for shift in [0.2, 0.6, 1.6] {
                let m = shield.traffic_margin(s, shift);
                let later = spec.detection_margin
                    + quadratic(&spec.traffic_quadratic, s.t + shift)
                    + spec.extra_margin;
                assert_eq!(m, later);
                assert!(m > s.margin, "t {}: {m} at +{shift} s, {} fresh", s.t, s.margin);
            }
            n += 1;
        }
        assert!(n > 10, "{n} plan steps");
        // The fixes move the phantom in by their time: coasting steps, and the latency only
        // where it is compensated.
        let with = |o: &[(&str, toml::Value)]| {
            let t: toml::Table = o.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
            let sc = sc.clone().with_overrides(t).unwrap();
            ShieldPlan::new(&sc, &road).unseen_advance
        };
        let coast = [("sensing.coast_steps", toml::Value::Integer(3))];
        assert!((with(&coast) - 0.6).abs() < 1e-12);
        let late = [("sensing.latency", toml::Value::Float(0.4))];
        assert_eq!(with(&late), 0.0);
        let compensated = [late[0].clone(), ("sensing.compensate_latency", toml::Value::Boolean(true))];
        assert!((with(&compensated) - 0.4).abs() < 1e-12);
    }
}
