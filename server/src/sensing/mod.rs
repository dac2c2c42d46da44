//! Sensing: noisy detections of the traffic in range, and one Kalman track per detected vehicle.
//!
//! Detections are the true centre plus Gaussian noise; association is by vehicle identity (the
//! paper's tracker is not the subject). The shield and the observation read only these tracks.
//!
//! Two fixes for the stress knobs, each off by default (docs/safety.md §8.1, "Fixes"): with
//! `sensing.coast_steps` a track without a detection is predicted forward instead of dropped
//! (it *coasts*), and with `sensing.compensate_latency` every track is read `sensing.latency`
//! ahead of its filter's (late) estimate.

pub mod kalman;
pub mod stress;

use crate::scenario::Scenario;
use crate::world::geometry::Vec2;
use crate::world::rng::UnitHash;
use crate::world::road::LaneId;
use crate::world::road::Road;
use crate::world::traffic::VehicleId;
use crate::world::World;
use kalman::{CvModel, Gains, Kalman};
use nalgebra::Vector2;
use std::sync::Arc;
use stress::{hidden, DelayLine, Detection, Stress, MAX_CLUTTER};

/// What the ego believes about one traffic vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    /// The lane the vehicle was detected on.
    pub lane: LaneId,
    /// The true vehicle behind the track (detections are associated by id).
    pub vehicle: VehicleId,
    /// The filter's estimate of the vehicle's position and velocity.
    pub filter: Kalman,
    /// Updates since the track was created (0 on its first detection).
    pub age: u32,
    /// Consecutive steps without a detection, for which the filter only predicted (coasted;
    /// 0 when the last step updated it). Above 0 only with `sensing.coast_steps`.
    pub missed: u16,
    /// How far behind now the filter's estimate is, s: the latency it was delivered with when
    /// `sensing.compensate_latency` is on (else 0). [`Track::position`] predicts it forward by
    /// this much. (An f32 so that a track takes no more room than before the fixes.)
    pub lead: f32,
}

impl Track {
    /// Estimated position of the vehicle's centre now, m: the filter's estimate, predicted
    /// [`Track::lead`] seconds ahead at its velocity (constant velocity, the filter's model).
    pub fn position(&self) -> Vec2 {
        let p = self.filter.position();
        if self.lead == 0.0 {
            return Vec2::new(p.x, p.y);
        }
        let (v, lead) = (self.filter.velocity(), self.lead as f64);
        Vec2::new(p.x + v.x * lead, p.y + v.y * lead)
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
    /// How old the information behind [`Track::position`] is, s: the steps it coasted and its
    /// lead. A constant-velocity prediction from it at horizon t is the prediction from its last
    /// measurement at horizon t + this, so the shield checks it with that horizon's margin.
    /// 0 for every track with both fixes off.
    pub fn staleness(&self, dt: f64) -> f64 {
        if self.missed == 0 && self.lead == 0.0 {
            return 0.0;
        }
        self.missed as f64 * dt + self.lead as f64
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
    /// With `sensing.latency` > 0: the detections not delivered yet.
    delay: Option<DelayLine>,
    /// `sensing.coast_steps`: most consecutive steps a track is kept without a detection.
    coast: u16,
    /// Every track's [`Track::lead`]: `sensing.latency` with `sensing.compensate_latency`.
    lead: f32,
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
        let latency = s.latency_steps(world.params.dt) as usize;
        let clutter = if s.clutter > 0.0 { MAX_CLUTTER as usize } else { 0 };
        // Coasting keeps a false detection's track too (the tracker cannot tell it from a
        // vehicle): up to `coast_steps + 1` steps' worth of them.
        let coasting = clutter * s.coast_steps as usize;
        Self {
            delay: (latency > 0).then(|| DelayLine::new(latency, cap + clutter)),
            model: CvModel::new(world.params.dt, s.process_noise, s.position_noise),
            range: s.range,
            noise: s.position_noise,
            initial_speed_std: s.initial_speed_std,
            // The old list and the new one side by side during `observe`.
            tracks: Vec::with_capacity(2 * (cap + coasting)),
            ego,
            gains,
            coast: s.coast_steps.min(u16::MAX as u32) as u16,
            lead: if s.compensate_latency && latency > 0 { s.latency as f32 } else { 0.0 },
        }
    }

    /// The gain table this sensor uses (shared with the env's other sensors and replicas).
    pub(crate) fn gains(&self) -> &Arc<Gains> {
        &self.gains
    }

    /// Drops every track (a new episode's sensor starts blind).
    pub fn reset(&mut self) {
        self.tracks.clear();
        if let Some(d) = &mut self.delay {
            d.reset();
        }
    }

    /// Detects every vehicle in range (and in sight, and not missed) and updates, creates,
    /// coasts (`sensing.coast_steps`) or drops tracks; with `sensing.latency`, from the
    /// detections of that many steps ago.
    pub fn observe(&mut self, world: &World) {
        let now = detections(world, self.ego, self.range, self.noise);
        let prior = Prior {
            model: &self.model,
            gains: &self.gains,
            speed_std: self.initial_speed_std,
            coast: self.coast,
            range: self.range,
            lead: self.lead,
        };
        match &mut self.delay {
            None => merge(&mut self.tracks, now, &world.road, &prior),
            Some(d) => {
                let late = if d.full() { d.oldest() } else { &[] };
                merge(&mut self.tracks, late.iter().copied(), &world.road, &prior);
                d.push(now);
            }
        }
    }

    /// Units of work of one [`Sensor::observe`] over `vehicles` vehicles (the env's meter):
    /// each vehicle is scanned (and tested against every occluder edge), each track updated,
    /// each false detection placed.
    pub(crate) fn observe_units(&self, sc: &Scenario, vehicles: u64) -> u64 {
        let s = &sc.sensing;
        let edges: u64 = s.occluders.iter().map(|p| p.len() as u64).sum();
        let clutter = if s.clutter > 0.0 { MAX_CLUTTER as u64 } else { 0 };
        vehicles * (1 + edges) + self.tracks.len() as u64 + clutter + 1
    }
}

/// What a new track starts from, the filter every track runs, and how long a track coasts.
struct Prior<'a> {
    model: &'a CvModel,
    gains: &'a Gains,
    speed_std: f64,
    /// `sensing.coast_steps` (0: a track without a detection is dropped).
    coast: u16,
    /// `sensing.range`: a coasting track predicted beyond it, past the junction, is dropped.
    range: f64,
    /// Every track's [`Track::lead`].
    lead: f32,
}

impl Prior<'_> {
    /// Track `t` had no detection this step: with coasting, predicted one step and kept at the
    /// end of `tracks` while it has missed at most `coast` steps in a row and its predicted
    /// centre is not beyond the sensed stretch past the junction (traffic only moves on, and
    /// no detection could confirm it there); otherwise dropped.
    fn coast_or_drop(&self, tracks: &mut Vec<Track>, i: usize, road: &Road) {
        if self.coast == 0 || tracks[i].missed >= self.coast {
            return;
        }
        let mut t = tracks[i];
        t.filter.predict(self.model);
        t.missed += 1;
        let lane = &road.lanes[t.lane.0 as usize];
        let p = t.filter.position();
        if lane.along(Vec2::new(p.x, p.y)) - lane.centre_s > self.range {
            return;
        }
        tracks.push(t);
    }
}

/// The detections of ego `ego`'s sensor now, in (lane, vehicle) order: every vehicle whose
/// centre is within `range` of the junction along its lane, not hidden by an occluder and not
/// missed (`sensing.p_detect`), its true centre plus noise; then, per lane, the step's false
/// detections on it (`sensing.clutter`).
fn detections(world: &World, ego: u16, range: f64, noise: f64) -> impl Iterator<Item = Detection> + '_ {
    let sc = &*world.scenario;
    let length = sc.traffic.length;
    let sources = noise_sources(world.seed, ego);
    let stress = Stress::new(sc, world.seed, ego);
    let step = world.step;
    let eye = stress.occluded.then(|| {
        let i = ego as usize;
        world.road.paths[i].curve.pose(world.egos[i].s).pos
    });
    let n_clutter = stress.clutter_count(step);
    let n_lanes = world.road.lanes.len();
    world.road.lanes.iter().zip(&world.lanes).enumerate().flat_map(move |(l, (lane, traffic))| {
        let real = traffic.vehicles.iter().filter_map(move |v| {
            let centre = v.pos - length / 2.0;
            if (centre - lane.centre_s).abs() > range {
                return None;
            }
            let truth = lane.start + lane.dir.scale(centre);
            if eye.is_some_and(|e| hidden(e, truth, &sc.sensing.occluders)) || !stress.detects(v.id, step) {
                return None;
            }
            let (nx, ny) = normal_pair(sources, v.id.0, step);
            let z = Vector2::new(truth.x + noise * nx, truth.y + noise * ny);
            Some(Detection { lane: lane.id, vehicle: v.id, z })
        });
        let fake = (0..n_clutter).filter_map(move |k| {
            let (on, u) = stress.clutter_at(k, step, n_lanes);
            (on == l).then(|| {
                let p = lane.start + lane.dir.scale(lane.centre_s + range * (2.0 * u - 1.0));
                Detection {
                    lane: lane.id,
                    vehicle: VehicleId(stress::CLUTTER_ID + k),
                    z: Vector2::new(p.x, p.y),
                }
            })
        });
        real.chain(fake)
    })
}

/// Updates, creates, coasts or drops tracks from one step's detections (in (lane, vehicle)
/// order): the tracks are kept in that order, so this is a merge of two sorted lists, the new
/// one written after the old one in the same buffer, which then drops the old part. A
/// detection continues its vehicle's track; a vehicle not detected loses its track, or with
/// `sensing.coast_steps` keeps it, predicted, for a while (see [`Prior::coast_or_drop`]); a false
/// detection always starts a new one.
fn merge(tracks: &mut Vec<Track>, dets: impl Iterator<Item = Detection>, road: &Road, p: &Prior) {
    let n_old = tracks.len();
    let mut old = 0;
    for d in dets {
        let key = (d.lane, d.vehicle);
        while old < n_old && (tracks[old].lane, tracks[old].vehicle) < key {
            p.coast_or_drop(tracks, old, road); // not detected: dropped, or kept coasting
            old += 1;
        }
        if !d.is_clutter() && old < n_old && (tracks[old].lane, tracks[old].vehicle) == key {
            // Copied to its place in the new list and updated there.
            tracks.extend_from_within(old..old + 1);
            old += 1;
            if let Some(t) = tracks.last_mut() {
                t.filter.predict_update(p.model, d.z, p.gains, t.age);
                t.age += 1;
                t.missed = 0;
            }
        } else {
            // Prior: moving along the lane at its speed limit.
            let lane = &road.lanes[d.lane.0 as usize];
            let v_prior = lane.dir.scale(lane.speed_limit);
            tracks.push(Track {
                lane: d.lane,
                vehicle: d.vehicle,
                filter: Kalman::start(p.model, d.z, Vector2::new(v_prior.x, v_prior.y), p.speed_std),
                age: 0,
                missed: 0,
                lead: p.lead,
            });
        }
    }
    while old < n_old {
        p.coast_or_drop(tracks, old, road);
        old += 1;
    }
    tracks.drain(..n_old);
}
