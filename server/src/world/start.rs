//! Fresh traffic without simulating an empty road for the whole warm-up (`env.start = "placed"`).
//!
//! A lane's state after a long run is set by the vehicles emitted over the last crossing time:
//! each was inserted at the lane start (after waiting for room, like `LaneTraffic::try_insert`)
//! and has since driven at its free-flow speed unless it caught up with a slower vehicle ahead.
//! `World::place_traffic` draws that emission history from its own random streams, puts each
//! vehicle where a lone vehicle of its desired speed would be by now (the mean free-flow profile
//! below), keeps every follower at least its IDM desired gap behind its leader at no more than
//! the leader's speed, and leaves the rest to `time.settle` seconds of the real dynamics.
//! docs/environment.md ("Fresh traffic") holds the evidence that the result is the warm-up's
//! traffic.

use super::idm::Idm;
use super::rng::{unit_hash, Stream};
use super::traffic::{Vehicle, VehicleId};
use super::World;
use crate::scenario::Scenario;
use rand::Rng;

/// How far and how fast a lone vehicle drives after insertion, per m/s of desired speed, as a
/// mean over many dawdling vehicles: IDM with imperfection settles below the desired speed
/// (about 0.93 of it at `traffic.imperfection` = 0.5), so placing at the desired speed would
/// put vehicles too far and too fast.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct FreeFlow {
    /// `disp[m]`: mean distance after m moves, divided by the desired speed (s).
    disp: Vec<f64>,
    /// `speed[m]`: mean speed after m moves, divided by the desired speed.
    speed: Vec<f64>,
}

/// Lone vehicles averaged into the profile (fixed, so the profile is part of the scenario).
const PROFILE_RUNS: u64 = 64;

impl FreeFlow {
    /// The profile for `moves` steps (more are extrapolated at the last mean speed).
    pub(crate) fn new(sc: &Scenario, moves: usize) -> Self {
        let t = &sc.traffic;
        let dt = sc.time.dt;
        let idm = Idm::new(t.idm, dt);
        let v0 = sc.road.speed_limit;
        let mut disp = vec![0.0; moves + 1];
        let mut speed = vec![0.0; moves + 1];
        for r in 0..PROFILE_RUNS {
            let mut v = v0 * t.depart_speed_factor;
            let mut x = 0.0;
            speed[0] += v;
            for m in 1..=moves {
                let dawdle = if t.imperfection > 0.0 {
                    t.imperfection * unit_hash(0x5eed, 0x1d, r, m as u64)
                } else {
                    0.0
                };
                v = idm.step(v, v0, None, dawdle);
                x += v * dt;
                disp[m] += x;
                speed[m] += v;
                if m % 1024 == 0 {
                    super::preempt::tick(1024);
                }
            }
        }
        let scale = 1.0 / (PROFILE_RUNS as f64 * v0.max(1e-9));
        disp.iter_mut().chain(speed.iter_mut()).for_each(|d| *d *= scale);
        Self { disp, speed }
    }

    /// (distance, speed) of a lone vehicle of desired speed `v0` after `m` moves.
    fn at(&self, v0: f64, m: u64, dt: f64) -> (f64, f64) {
        let last = self.disp.len() - 1;
        let m = m as usize;
        if m <= last {
            (v0 * self.disp[m], v0 * self.speed[m])
        } else {
            let u = self.speed[last];
            (v0 * (self.disp[last] + u * dt * (m - last) as f64), v0 * u)
        }
    }
}

/// The next emission step at or after `from`: steps emit independently with probability `p`
/// (as `traffic::emits`), so the wait is geometric and one draw covers it.
fn next_emission(rng: &mut rand_chacha::ChaCha8Rng, p: f64, from: u64) -> u64 {
    if p >= 1.0 {
        return from;
    }
    let u: f64 = rng.random::<f64>();
    // P(wait >= k) = (1 - p)^k; 1 - u is in (0, 1].
    let k = ((1.0 - u).ln() / (1.0 - p).ln()).floor();
    from.saturating_add(if k.is_finite() { k as u64 } else { u64::MAX / 2 })
}

impl World {
    /// Fills the empty road (after `reset`) with the traffic of the last `time.warmup` seconds
    /// of emission, as described in the module doc. Egos standing on a lane are stopped
    /// leaders: the vehicles behind them queue.
    pub fn place_traffic(&mut self) {
        let sc = self.scenario.clone();
        let dt = self.params.dt;
        let p = self.params.emit_per_step;
        let horizon = (sc.time.warmup / dt).round() as u64;
        if p <= 0.0 || horizon == 0 {
            return;
        }
        self.collect_obstacles();
        let ins = self.params.insertion;
        let len = ins.length;
        for l in 0..self.lanes.len() {
            let lane_length = self.road.lanes[l].length;
            let mut em = Stream::StartEmission { lane: l as u16 }.rng(self.seed);
            let mut fr = Stream::StartSpeedFactor { lane: l as u16 }.rng(self.seed);
            let traffic = &mut self.lanes[l];
            // (insertion step, desired speed) of the previous vehicle inserted on this lane.
            let mut prev: Option<(u64, f64)> = None;
            let mut e = next_emission(&mut em, p, 0);
            while e < horizon {
                let drawn = ins.speed_factor(&mut fr);
                let v0 = ins.speed_limit * self.params.drivers.speed_factor(self.seed, self.next_id, drawn);
                // At most one insertion per step, in emission order, once there is room.
                let mut s = e.max(prev.map_or(0, |(sp, _)| sp + 1));
                let inserted = loop {
                    if s >= horizon {
                        break None;
                    }
                    let Some((sp, v0p)) = prev else { break Some(s) };
                    let (d, v_lead) = self.road.free_flow.at(v0p, s - sp, dt);
                    let gap = d - len;
                    if gap >= ins.min_gap {
                        let v = v0 * ins.depart_speed_factor;
                        if gap >= ins.min_gap + v * ins.tau || gap >= ins.min_gap + v.min(v_lead) * ins.tau {
                            break Some(s);
                        }
                    }
                    s += 1;
                };
                match inserted {
                    Some(s) => {
                        let (d, v) = self.road.free_flow.at(v0, horizon - 1 - s, dt);
                        traffic.vehicles.push(Vehicle {
                            id: VehicleId(self.next_id),
                            pos: len + d,
                            speed: v,
                            v0,
                            braking: false,
                        });
                        self.next_id += 1;
                        prev = Some((s, v0));
                    }
                    None => traffic.pending += 1,
                }
                e = next_emission(&mut em, p, e + 1);
            }
            // Nobody passes: each vehicle keeps its desired gap behind the one ahead (or a
            // standing ego), at no more than its speed.
            let mut ahead = self.obstacles[l].first().map(|o| (o.rear, o.speed));
            for v in traffic.vehicles.iter_mut() {
                if let Some((rear, speed)) = ahead {
                    let lead_speed = speed.min(v.speed);
                    let limit = rear - (ins.min_gap + lead_speed * ins.tau);
                    if v.pos > limit {
                        v.pos = limit;
                        v.speed = lead_speed;
                    }
                }
                ahead = Some((v.pos - len, v.speed));
            }
            traffic.vehicles.retain(|v| v.pos - len <= lane_length && v.pos >= len);
        }
        self.update_truth();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometric_waits_match_the_per_step_rate() {
        let mut rng = Stream::StartEmission { lane: 0 }.rng(1);
        let p = 0.02;
        let n = 200_000u64;
        let mut sum = 0u64;
        for _ in 0..n {
            sum += next_emission(&mut rng, p, 0);
        }
        // Mean wait (1 - p) / p = 49 ± 0.11 (1σ) over 200,000 draws; allow 5σ.
        let mean = sum as f64 / n as f64;
        assert!((mean - 49.0).abs() < 0.55, "mean {mean}");
        assert_eq!(next_emission(&mut rng, 1.0, 7), 7);
    }

    #[test]
    fn lone_vehicles_settle_below_their_desired_speed() {
        let sc = Scenario::load("t-junction-left").unwrap();
        let ff = FreeFlow::new(&sc, 300);
        let (_, v) = ff.at(10.0, 300, 0.2);
        assert!(v > 8.5 && v < 9.8, "v {v}");
        let (d, _) = ff.at(10.0, 400, 0.2);
        let (d2, _) = ff.at(10.0, 300, 0.2);
        assert!((d - d2 - 100.0 * 0.2 * v).abs() < 1e-9);
        let sc0 = sc.with_overrides(toml::toml! { "traffic.imperfection" = 0.0 }).unwrap();
        // Without imperfection a lone vehicle at its desired speed keeps it: 10 steps of 0.2 s
        // at 10 m/s (up to the rounding of summing the steps).
        let (d, v) = FreeFlow::new(&sc0, 10).at(10.0, 10, 0.2);
        assert!((d - 20.0).abs() < 1e-9 && (v - 10.0).abs() < 1e-9, "({d}, {v})");
    }
}
