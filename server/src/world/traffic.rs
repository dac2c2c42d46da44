//! Main-road traffic: vehicles on a lane, their IDM step, emission and removal.

use super::drivers::Drivers;
use super::idm::{Idm, Leader};
use super::rng::UnitHash;
use crate::scenario::{BrakeLightSpec, SpeedFactorSpec};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Identifies a traffic vehicle for the whole episode (never reused).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct VehicleId(pub u32);

/// One traffic vehicle; `pos` is its front bumper's arc length along its lane (SUMO's convention).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vehicle {
    /// Its id.
    pub id: VehicleId,
    /// Front-bumper arc length along its lane, m.
    pub pos: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// Desired speed: lane limit × the vehicle's speed factor.
    pub v0: f64,
    /// Whether its brake lights were on in the last step.
    pub braking: bool,
}

/// An obstacle on the lane that is not a traffic vehicle (an ego on the lane), as the lane sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Obstacle {
    /// Arc length of its rearmost point on the lane.
    pub(crate) rear: f64,
    /// Its speed along the lane (never negative).
    pub(crate) speed: f64,
    /// Which ego it is (its index).
    pub(crate) ego: u16,
}

/// The vehicles of one lane, front-most first (they cannot pass each other).
#[derive(Debug, Clone)]
pub struct LaneTraffic {
    /// Front-most first.
    pub vehicles: Vec<Vehicle>,
    /// Emitted vehicles waiting for room at the lane start.
    pub pending: u32,
    /// The speed factor drawn for the next vehicle to enter, kept while it waits for room.
    next_factor: Option<f64>,
}

/// Everything a lane step needs that is the same for all lanes.
pub(crate) struct TrafficModel<'a> {
    pub(crate) idm: &'a Idm,
    pub(crate) length: f64,
    pub(crate) brake_light: &'a BrakeLightSpec,
    pub(crate) imperfection: f64,
    pub(crate) seed: u64,
    pub(crate) step: u64,
    pub(crate) dt: f64,
    pub(crate) drivers: &'a Drivers,
}

impl LaneTraffic {
    pub(crate) fn with_capacity(n: usize) -> Self {
        Self { vehicles: Vec::with_capacity(n), pending: 0, next_factor: None }
    }

    /// Advances every vehicle by one step, all from the previous step's state, and returns how
    /// many are braking. `obstacles` are sorted by `rear`. A braking vehicle whose IDM leader
    /// is an ego (it follows the ego, or yields to it on the lane in the junction) also counts
    /// in `ego_braking[ego]`: braking that ego causes directly.
    pub(crate) fn step(&mut self, m: &TrafficModel, obstacles: &[Obstacle], ego_braking: &mut [u32]) -> u32 {
        let dt = m.dt;
        let mut braking = 0;
        let dawdles = UnitHash::new(m.seed, 0x1d);
        // Back to front: each vehicle reads its leader before the leader moves.
        for i in (0..self.vehicles.len()).rev() {
            let me = self.vehicles[i];
            let mut leader = (i > 0).then(|| {
                let l = &self.vehicles[i - 1];
                Leader { gap: l.pos - m.length - me.pos, speed: l.speed }
            });
            // The nearest obstacle whose rear is ahead of our rear bumper.
            let mut led_by = None;
            if let Some(o) = obstacles.iter().find(|o| o.rear > me.pos - m.length) {
                let gap = (o.rear - me.pos).max(0.0);
                // A driver who does not yield sees the ego only when nothing else would stop it.
                let sees =
                    m.drivers.yields(m.seed, me.id.0) || m.drivers.must_brake(me.speed, o.speed, gap, dt);
                if sees && leader.is_none_or(|l| gap < l.gap) {
                    leader = Some(Leader { gap, speed: o.speed });
                    led_by = Some(o.ego as usize);
                }
            }
            let dawdle =
                if m.imperfection > 0.0 { m.imperfection * dawdles.at(me.id.0 as u64, m.step) } else { 0.0 };
            let v = m.idm.step(me.speed, me.v0, leader, dawdle);
            let is_braking = brakes(m.brake_light, dt, me.speed, v);
            braking += is_braking as u32;
            if let (true, Some(e)) = (is_braking, led_by) {
                if let Some(n) = ego_braking.get_mut(e) {
                    *n += 1;
                }
            }
            let veh = &mut self.vehicles[i];
            veh.speed = v;
            veh.pos += v * dt;
            veh.braking = is_braking;
        }
        braking
    }

    pub(crate) fn clear_next_factor(&mut self) {
        self.next_factor = None;
    }

    /// Drops vehicles whose rear has passed the lane end.
    pub(crate) fn remove_finished(&mut self, lane_length: f64, length: f64) {
        let gone = self.vehicles.iter().take_while(|v| v.pos - length > lane_length).count();
        if gone > 0 {
            self.vehicles.drain(..gone);
        }
    }

    /// Inserts the oldest pending vehicle at the lane start if there is room for it: a gap of at
    /// least `min_gap + v·τ` to the vehicle ahead at the insertion speed `v` (the desired speed
    /// scaled by `depart_speed_factor`, or the speed of the vehicle ahead if that is slower).
    /// A blocked insertion stays pending and is retried next step.
    pub(crate) fn try_insert(
        &mut self,
        ins: &Insertion,
        rng: &mut ChaCha8Rng,
        next_id: &mut u32,
        obstacles: &[Obstacle],
        (drivers, seed): (&Drivers, u64),
    ) {
        if self.pending == 0 {
            return;
        }
        let front = ins.length;
        let (gap, v_lead) = match (self.vehicles.last(), obstacles.first()) {
            (Some(l), _) => (l.pos - ins.length - front, l.speed),
            (None, Some(o)) => (o.rear - front, o.speed),
            (None, None) => (f64::INFINITY, f64::INFINITY),
        };
        if gap < ins.min_gap {
            return;
        }
        // One draw per vehicle, in insertion order, however long it waits for room.
        let drawn = *self.next_factor.get_or_insert_with(|| ins.speed_factor(rng));
        let factor = drivers.speed_factor(seed, *next_id, drawn);
        let v0 = ins.speed_limit * factor;
        let mut v = v0 * ins.depart_speed_factor;
        if gap < ins.min_gap + v * ins.tau {
            v = v.min(v_lead);
            if gap < ins.min_gap + v * ins.tau {
                return;
            }
        }
        self.pending -= 1;
        self.next_factor = None;
        self.vehicles.push(Vehicle { id: VehicleId(*next_id), pos: front, speed: v, v0, braking: false });
        *next_id += 1;
    }
}

/// How vehicles enter a lane.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Insertion {
    pub(crate) length: f64,
    pub(crate) speed_limit: f64,
    pub(crate) depart_speed_factor: f64,
    pub(crate) min_gap: f64,
    pub(crate) tau: f64,
    pub(crate) speed_factor: SpeedFactorSpec,
    normal: Normal<f64>,
}

impl Insertion {
    pub(crate) fn new(
        length: f64,
        speed_limit: f64,
        depart_speed_factor: f64,
        min_gap: f64,
        tau: f64,
        speed_factor: SpeedFactorSpec,
    ) -> Self {
        let normal =
            Normal::new(speed_factor.mean, speed_factor.dev).expect("validated: dev >= 0 and finite");
        Self { length, speed_limit, depart_speed_factor, min_gap, tau, speed_factor, normal }
    }

    /// SUMO's speed factor: normal(mean, dev) clipped to [min, max].
    pub(crate) fn speed_factor(&self, rng: &mut ChaCha8Rng) -> f64 {
        self.normal.sample(rng).clamp(self.speed_factor.min, self.speed_factor.max)
    }
}

/// SUMO's brake-light rule: the speed dropped by more than
/// `dt·(base + per_speed·v)·v`, or the vehicle stands still.
pub fn brakes(rule: &BrakeLightSpec, dt: f64, v_before: f64, v_after: f64) -> bool {
    let threshold = dt * (rule.base + rule.per_speed * v_before) * v_before;
    v_before - v_after > threshold || (rule.when_stopped && v_after == 0.0)
}

/// Emission: a vehicle is due on a lane with probability `p·dt` in each step.
pub(crate) fn emits(rng: &mut ChaCha8Rng, p_per_step: f64) -> bool {
    // Draw every step, so the stream's position depends only on the step count.
    rng.random::<f64>() < p_per_step
}
