//! The drivers' stress knobs (docs/scenarios.md): speeders, a share of drivers faster than the
//! shield's unseen-traffic speed, and drivers who do not yield to an ego.
//!
//! Who is a speeder or a non-yielder, and a speeder's factor, are counter-based draws keyed by
//! (episode seed, vehicle id), never draws of the world's named streams: a knob at its default
//! draws nothing, and a knob turned on moves no other source of randomness.

use super::rng::UnitHash;
use crate::scenario::{Scenario, SpeedersSpec};

/// Salt of the speeder draws (see [`UnitHash`]).
const SPEEDER_SALT: u64 = 0x005b_eed0;
/// Salt of the non-yielding draws.
const YIELD_SALT: u64 = 0x001e_1d00;

/// The driver knobs of a scenario, derived once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drivers {
    speeders: SpeedersSpec,
    non_yielding: f64,
    emergency_decel: f64,
}

impl Drivers {
    pub(crate) fn new(sc: &Scenario) -> Self {
        let t = &sc.traffic;
        Self { speeders: t.speeders, non_yielding: t.non_yielding, emergency_decel: t.idm.emergency_decel }
    }

    /// Whether vehicle `id` of episode `seed` is a speeder (`traffic.speeders.share`).
    pub fn is_speeder(&self, seed: u64, id: u32) -> bool {
        self.speeders.share > 0.0 && UnitHash::new(seed, SPEEDER_SALT).at(id as u64, 0) < self.speeders.share
    }

    /// The speed factor of vehicle `id`: `drawn` (from `traffic.speed_factor`), or for a speeder
    /// a uniform draw from `[traffic.speeders.min, traffic.speeders.max]`.
    #[inline]
    pub(crate) fn speed_factor(&self, seed: u64, id: u32, drawn: f64) -> f64 {
        if !self.is_speeder(seed, id) {
            return drawn;
        }
        let u = UnitHash::new(seed, SPEEDER_SALT).at(id as u64, 1);
        self.speeders.min + (self.speeders.max - self.speeders.min) * u
    }

    /// Whether vehicle `id` of episode `seed` yields to egos (all do unless
    /// `traffic.non_yielding` > 0).
    #[inline]
    pub fn yields(&self, seed: u64, id: u32) -> bool {
        self.non_yielding <= 0.0 || UnitHash::new(seed, YIELD_SALT).at(id as u64, 0) >= self.non_yielding
    }

    /// Whether a driver who does not yield takes an ego ahead as its leader now: only once its
    /// gap to the ego's rear is within what its hardest braking needs to get down to the ego's
    /// speed `u` from its own `v`, plus one step of travel (`v·dt + (v² − u²)/(2·emergency_decel)`):
    /// the last step at which physics, not the IDM's comfort, still lets it avoid the ego.
    #[inline]
    pub(crate) fn must_brake(&self, v: f64, u: f64, gap: f64, dt: f64) -> bool {
        let closing = (v * v - u * u).max(0.0);
        gap <= v * dt + closing / (2.0 * self.emergency_decel)
    }
}
