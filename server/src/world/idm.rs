//! SUMO's IDM car-following step (MSCFModel_IDM) and the speed bounds SUMO applies after it.
//!
//! Reference behaviour: SUMO's `MSCFModel_IDM` (docs/scenarios.md, `[traffic.idm]`); checked against a recorded SUMO 1.28
//! trajectory by `junction validate-car-following` and the tests in `tests/sumo_replay.rs`.

use crate::scenario::IdmParams;

/// What a follower sees ahead: the net bumper-to-bumper gap and the leader's speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leader {
    /// Net gap from the follower's front to the leader's rear, m.
    pub gap: f64,
    /// The leader's speed, m/s.
    pub speed: f64,
}

/// Per-type constants derived once, so the per-step code does no square roots or rounding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Idm {
    pub(crate) params: IdmParams,
    dt: f64,
    iterations: u32,
    two_sqrt_ab: f64,
}

/// SUMO's guard against division by zero in the IDM.
const NUMERICAL_EPS: f64 = 0.001;

impl Idm {
    /// The model for `params` at simulation step `dt` (s).
    pub fn new(params: IdmParams, dt: f64) -> Self {
        let iterations = ((dt / params.stepping).round() as u32).max(1);
        Self { params, dt, iterations, two_sqrt_ab: 2.0 * (params.accel * params.decel).sqrt() }
    }

    /// IDM sub-steps per simulation step (`dt / idm.stepping`, at least 1): what one vehicle's
    /// update costs.
    pub(crate) fn sub_steps(&self) -> u32 {
        self.iterations
    }

    fn free_term(&self, v: f64, v0: f64) -> f64 {
        let r = v / v0.max(NUMERICAL_EPS);
        if self.params.delta == 4.0 {
            let r2 = r * r;
            r2 * r2
        } else {
            r.powf(self.params.delta)
        }
    }

    /// `x` divided by the number of sub-steps; one sub-step (the usual case) skips the division,
    /// which is exact then.
    #[inline]
    fn per_sub_step(&self, x: f64) -> f64 {
        if self.iterations == 1 {
            x
        } else {
            x / self.iterations as f64
        }
    }

    /// The IDM's next speed (before bounds), SUMO's `_v` with the leader speed held constant
    /// over the sub-steps. `leader = None` is the free road.
    pub(crate) fn speed(&self, v: f64, v0: f64, leader: Option<Leader>) -> f64 {
        let p = &self.params;
        let mut speed = v;
        match leader {
            None => {
                for _ in 0..self.iterations {
                    let acc = p.accel * (1.0 - self.free_term(speed, v0));
                    speed = (speed + self.per_sub_step(acc * self.dt)).max(0.0);
                }
            }
            Some(Leader { gap, speed: v_l }) => {
                let mut gap = gap;
                for _ in 0..self.iterations {
                    let s_star =
                        (speed * p.tau + speed * (speed - v_l) / self.two_sqrt_ab).max(0.0) + p.min_gap;
                    let g = gap.max(NUMERICAL_EPS);
                    let acc = p.accel * (1.0 - self.free_term(speed, v0) - (s_star * s_star) / (g * g));
                    speed = (speed + self.per_sub_step(acc * self.dt)).max(0.0);
                    gap -= self.per_sub_step((speed - v_l) * self.dt).max(0.0);
                }
            }
        }
        speed.max(0.0)
    }

    /// SUMO's bounds on the next speed: at most `accel·dt` faster and never above `v0`; at most
    /// `decel·dt` slower unless the model asks for more, then down to the emergency deceleration.
    pub(crate) fn bound(&self, v: f64, v0: f64, v_model: f64) -> f64 {
        let p = &self.params;
        let v_max = v_model.min(v + p.accel * self.dt).min(v0);
        let v_min = (v - p.decel * self.dt).max(0.0).min(v_model.max(v - p.emergency_decel * self.dt));
        v_min.max(v_max)
    }

    /// One full step: model speed, optional imperfection, bounds.
    ///
    /// `dawdle` is `σ·r` with `r ~ U[0,1)` (0 switches imperfection off); it is SUMO's
    /// Krauss-style `dawdle2`, applied to the model speed before the bounds.
    pub fn step(&self, v: f64, v0: f64, leader: Option<Leader>, dawdle: f64) -> f64 {
        let mut v_model = self.speed(v, v0, leader);
        if dawdle > 0.0 {
            v_model = (v_model - self.dt * dawdle * v_model.min(self.params.accel)).max(0.0);
        }
        self.bound(v, v0, v_model)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_road_accelerates_at_a_from_standstill_and_settles_at_v0() {
        let idm = Idm::new(IdmParams::default(), 0.2);
        let v1 = idm.step(0.0, 13.4, None, 0.0);
        assert!((v1 - 2.6 * 0.2).abs() < 1e-12);
        let mut v = 0.0;
        for _ in 0..2000 {
            v = idm.step(v, 13.4, None, 0.0);
        }
        assert!((v - 13.4).abs() < 0.05 && v <= 13.4);
    }

    #[test]
    fn stopped_leader_close_ahead_brakes_hard_but_not_beyond_emergency() {
        let idm = Idm::new(IdmParams::default(), 0.2);
        let v = idm.step(13.4, 13.4, Some(Leader { gap: 3.0, speed: 0.0 }), 0.0);
        assert!((v - (13.4 - 9.0 * 0.2)).abs() < 1e-12, "v {v}");
    }

    #[test]
    fn gentle_slowdown_is_not_limited_by_comfort_decel() {
        // A model speed between v - b·dt and v is taken as is.
        let idm = Idm::new(IdmParams::default(), 0.2);
        let leader = Some(Leader { gap: 30.0, speed: 10.0 });
        let model = idm.speed(13.0, 13.4, leader);
        assert!(model < 13.0 && model > 13.0 - 4.5 * 0.2);
        assert_eq!(idm.step(13.0, 13.4, leader, 0.0), model);
    }

    #[test]
    fn dawdling_slows_by_at_most_sigma_dt_min_v_a() {
        let idm = Idm::new(IdmParams::default(), 0.2);
        let plain = idm.step(10.0, 13.4, None, 0.0);
        let dawdled = idm.step(10.0, 13.4, None, 0.5 * 0.999);
        let expect = plain - 0.2 * 0.5 * 0.999 * 2.6;
        assert!((dawdled - expect).abs() < 1e-12);
    }

    #[test]
    fn sub_steps_follow_stepping() {
        assert_eq!(Idm::new(IdmParams::default(), 0.2).iterations, 1);
        assert_eq!(Idm::new(IdmParams::default(), 1.0).iterations, 4);
    }
}
