//! Sensing: noisy detections of the traffic in range, and one Kalman track per detected vehicle.
//!
//! Detections are the true centre plus Gaussian noise; association is by vehicle identity (the
//! paper's tracker is not the subject). The shield and the observation read only these tracks.

pub mod kalman;

use crate::scenario::Scenario;
use crate::world::geometry::Vec2;
use crate::world::rng::UnitHash;
use crate::world::road::LaneId;
use crate::world::traffic::VehicleId;
use crate::world::World;
use kalman::{CvModel, Gains, Kalman};
use nalgebra::Vector2;
use std::sync::Arc;

/// What the ego believes about one traffic vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    /// The lane the vehicle was detected on.
    pub lane: LaneId,
    /// The true vehicle behind the track (detections are associated by id).
    pub vehicle: VehicleId,
    /// The filter's estimate of the vehicle's position and velocity.
    pub filter: Kalman,
    /// Steps since the track was created (0 on its first detection).
    pub age: u32,
}

impl Track {
    /// Estimated position of the vehicle's centre, m.
    pub fn position(&self) -> Vec2 {
        let p = self.filter.position();
        Vec2::new(p.x, p.y)
    }
    /// Estimated velocity, m/s.
    pub fn velocity(&self) -> Vec2 {
        let v = self.filter.velocity();
        Vec2::new(v.x, v.y)
    }
    /// Heading of the estimated velocity, radians (0 = east, counter-clockwise).
    pub fn heading(&self) -> f64 {
        self.filter.heading()
    }
}

/// The ego's sensor and tracker. Tracks are kept in (lane, vehicle) order, which is the order
/// of vehicles on their lanes, so each step is a merge of two sorted lists without allocation:
/// the new list is written after the old one in the same buffer, which then drops the old part.
/// One buffer, not two, because a server holds thousands of sensors and each allocation costs
/// resident pages beyond its used part.
#[derive(Debug, Clone)]
pub struct Sensor {
    model: CvModel,
    range: f64,
    noise: f64,
    initial_speed_std: f64,
    /// The current tracks, in (lane, vehicle) order.
    pub tracks: Vec<Track>,
    /// Whose sensor this is: each ego's detections have their own noise.
    ego: u16,
    /// The covariances and gains every track goes through (shared by the sensors of a scenario).
    gains: Arc<Gains>,
}

/// Salt of the detection-noise draws (see [`UnitHash`]).
const SENSOR_SALT: u64 = 0x5e_9507;

/// The two uniform sources of an ego's detection noise in an episode.
fn noise_sources(seed: u64, ego: u16) -> (UnitHash, UnitHash) {
    let salt = SENSOR_SALT + 2 * ego as u64 * 0x1_0000;
    (UnitHash::new(seed, salt), UnitHash::new(seed, salt + 1))
}

/// Two independent standard normals from counter-based uniforms (Box–Muller).
#[inline]
fn normal_pair((h1, h2): (UnitHash, UnitHash), vehicle: u32, step: u64) -> (f64, f64) {
    let u1 = h1.at(vehicle as u64, step);
    let u2 = h2.at(vehicle as u64, step);
    let r = (-2.0 * (1.0 - u1).ln()).sqrt();
    let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
    (r * c, r * s)
}

impl Sensor {
    pub(crate) fn new(world: &World, ego: u16) -> Self {
        let gains = Arc::new(Self::gains_for(&world.scenario));
        Self::with_gains(world, ego, gains)
    }

    /// The gain table of a scenario's sensors (see [`Gains`]), to share between them.
    pub(crate) fn gains_for(sc: &Scenario) -> Gains {
        let s = &sc.sensing;
        Gains::new(&CvModel::new(sc.time.dt, s.process_noise, s.position_noise), s.initial_speed_std)
    }

    /// [`Sensor::new`] with a gain table made by [`Sensor::gains_for`] for the same scenario.
    pub(crate) fn with_gains(world: &World, ego: u16, gains: Arc<Gains>) -> Self {
        let s = &world.scenario.sensing;
        // Room for every vehicle that fits, nearly bumper to bumper, in the sensed stretch of each
        // lane (±range): tracks never outgrow it in practice, and a handle of many envs does not
        // hold a whole jammed road's worth per env (a Vec would still grow, once, if they did).
        let t = &world.scenario.traffic;
        let spacing = t.length + t.idm.min_gap / 2.0;
        let in_range = ((2.0 * s.range + t.length) / spacing).ceil() as usize + 1;
        let cap = world.lanes.iter().map(|l| l.vehicles.capacity().min(in_range)).sum::<usize>();
        Self {
            model: CvModel::new(world.params.dt, s.process_noise, s.position_noise),
            range: s.range,
            noise: s.position_noise,
            initial_speed_std: s.initial_speed_std,
            // The old list and the new one side by side during `observe`.
            tracks: Vec::with_capacity(2 * cap),
            ego,
            gains,
        }
    }

    /// The gain table this sensor uses (shared with the env's other sensors and replicas).
    pub(crate) fn gains(&self) -> &Arc<Gains> {
        &self.gains
    }

    /// Drops every track (a new episode's sensor starts blind).
    pub fn reset(&mut self) {
        self.tracks.clear();
    }

    /// Detects every vehicle in range and updates, creates or drops tracks.
    pub fn observe(&mut self, world: &World) {
        let length = world.scenario.traffic.length;
        let n_old = self.tracks.len();
        let mut old = 0;
        let noise = noise_sources(world.seed, self.ego);
        for (lane, traffic) in world.road.lanes.iter().zip(&world.lanes) {
            for v in &traffic.vehicles {
                let centre = v.pos - length / 2.0;
                if (centre - lane.centre_s).abs() > self.range {
                    continue;
                }
                let key = (lane.id, v.id);
                while old < n_old && (self.tracks[old].lane, self.tracks[old].vehicle) < key {
                    old += 1; // its vehicle left the range: dropped
                }
                let truth = lane.start + lane.dir.scale(centre);
                let (nx, ny) = normal_pair(noise, v.id.0, world.step);
                let z = Vector2::new(truth.x + self.noise * nx, truth.y + self.noise * ny);
                if old < n_old && (self.tracks[old].lane, self.tracks[old].vehicle) == key {
                    // Copied to its place in the new list and updated there.
                    self.tracks.extend_from_within(old..old + 1);
                    old += 1;
                    if let Some(t) = self.tracks.last_mut() {
                        t.filter.predict_update(&self.model, z, &self.gains, t.age);
                        t.age += 1;
                    }
                } else {
                    // Prior: moving along the lane at its speed limit.
                    let v_prior = lane.dir.scale(lane.speed_limit);
                    self.tracks.push(Track {
                        lane: lane.id,
                        vehicle: v.id,
                        filter: Kalman::start(
                            &self.model,
                            z,
                            Vector2::new(v_prior.x, v_prior.y),
                            self.initial_speed_std,
                        ),
                        age: 0,
                    });
                }
            }
        }
        self.tracks.drain(..n_old);
    }
}
