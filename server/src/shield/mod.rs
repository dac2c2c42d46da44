//! The prediction shield: predicts every tracked vehicle and every go profile of the ego, and
//! masks the go actions whose predicted regions overlap (the paper's contribution).
//!
//! Traffic: constant velocity along its lane from the Kalman estimate; region = its footprint
//! grown along the lane by `detection_margin + traffic_quadratic(t) + extra_margin` and sideways
//! by `lateral_margin`. Ego: along its path for each go profile, footprint grown by
//! `ego_quadratic(t)`. The check runs at every step until the ego completes the manoeuvre
//! (past every conflict zone at its target speed).

pub mod certificate;
pub(crate) mod overlap;

use crate::scenario::{Scenario, ShieldSpec};
use crate::sensing::Track;
use crate::world::ego::{Ego, EgoMotion};
use crate::world::footprint::Footprint;
use crate::world::road::{EgoId, EgoPath, LaneId, Road};
use crate::world::World;
use certificate::kappa_n;
use overlap::{clipped_span, spans_meet};

/// Most go profiles per ego (the scenario allows 1 to 8).
pub(crate) const MAX_GO: usize = 8;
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

/// Steps at which a profile from rest at the stop line completes, with the ego's state per step.
fn drive(path: &EgoPath, target: f64, accel: f64, dt: f64, horizon: u32) -> (Vec<Ego>, Option<u32>) {
    let mut e = Ego::waiting(path.stop_s, target);
    e.commit(accel);
    let mut states = Vec::new();
    for k in 1..=horizon {
        e.step(dt);
        states.push(e);
        if e.s >= path.clear_s && e.speed >= e.target_speed {
            return (states, Some(k));
        }
    }
    (states, None)
}

impl ShieldPlan {
    /// Precomputes every ego's go profiles on `road` under the scenario's shield.
    pub fn new(sc: &Scenario, road: &Road) -> Self {
        let spec = sc.shield;
        let dt = sc.time.dt;
        let half_band = sc.traffic.width / 2.0 + spec.lateral_margin;
        let sigma_m = |t: f64| quadratic(&spec.traffic_quadratic, t) / spec.quadratic_sigmas;
        let plans = sc
            .ego
            .iter()
            .zip(&road.paths)
            .map(|(e, path)| {
                e.go_accels
                    .iter()
                    .map(|&accel| {
                        let (states, steps) = drive(path, e.target_speed, accel, dt, spec.horizon_steps);
                        let mut lane_steps = vec![Vec::new(); road.lanes.len()];
                        let mut footprints = Vec::with_capacity(states.len());
                        let mut k_min = f64::INFINITY;
                        for (i, st) in states.iter().enumerate() {
                            let t = (i + 1) as f64 * dt;
                            let fp = path.footprint(st.s).inflated(quadratic(&spec.ego_quadratic, t));
                            footprints.push(fp);
                            let margin = spec.detection_margin
                                + quadratic(&spec.traffic_quadratic, t)
                                + spec.extra_margin;
                            for lane in &road.lanes {
                                if let Some((lo, hi)) = clipped_span(lane, &fp, half_band) {
                                    lane_steps[lane.id.0 as usize].push(LaneStep { t, lo, hi, margin });
                                    if sigma_m(t) > 0.0 {
                                        k_min = k_min.min(margin / sigma_m(t));
                                    }
                                }
                            }
                        }
                        let bounds = lane_steps.iter().map(|l| StepBounds::of(l)).collect();
                        GoPlan { accel, steps, lane_steps, bounds, footprints, k_min }
                    })
                    .collect()
            })
            .collect();
        Self {
            spec,
            plans,
            traffic_length: sc.traffic.length,
            emergency_decel: sc.traffic.idm.emergency_decel,
            dt,
        }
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
            // Committed: only the committed action is offered.
            if let Some(j) = plans.iter().position(|p| p.accel == accel) {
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
            return plans.iter().any(|p| p.accel == accel);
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
            && (0..world.egos.len()).filter(|&o| o != i).all(|o| self.ego_clear(world, plan, o))
    }

    /// Traffic not yet in range: on every lane the plan covers, a phantom vehicle centred just
    /// outside the sensing range and arriving at the speed limit × `unseen_speed_factor`. That
    /// speed is already a worst case, so only the fixed detection margin is added to it.
    fn unseen_clear(&self, world: &World, plan: &GoPlan) -> bool {
        let factor = self.spec.unseen_speed_factor;
        if factor <= 0.0 {
            return true;
        }
        let len = self.traffic_length;
        let range = world.scenario.sensing.range;
        world.road.lanes.iter().all(|lane| {
            let v = lane.speed_limit * factor;
            let front = lane.centre_s - range + len / 2.0;
            let margin = self.spec.detection_margin;
            !plan.lane_steps[lane.id.0 as usize]
                .iter()
                .any(|s| spans_meet(front + v * s.t, len, margin, s.lo, s.hi))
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
        if !obstructed && (a == 0.0 || v >= lane.speed_limit) {
            // The paper's case: constant velocity, symmetric margins.
            if plan.bounds[t.lane.0 as usize].is_some_and(|b| b.rule_out(front, v, len)) {
                return true;
            }
            return !steps.iter().any(|s| spans_meet(front + v * s.t, len, s.margin, s.lo, s.hi));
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
        !steps.iter().any(|s| {
            let x = front + v * s.t;
            x + s.margin + ahead(s.t) >= s.lo && x - lag(s.t) - len - s.margin <= s.hi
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
}
