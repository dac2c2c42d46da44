//! The world: the truth of the traffic scene, stepped in a fixed order over plain data.
//!
//! Step order (all updates read the previous step's state):
//! 1. each lane sees the egos on it as obstacles;
//! 2. traffic: IDM + imperfection + SUMO bounds, brake lights;
//! 3. egos move along their paths;
//! 4. emission and insertion at lane starts, removal past lane ends;
//! 5. truth: collisions and footprint gaps between every ego and every vehicle.

pub mod drivers;
pub mod ego;
pub(crate) mod footprint;
pub mod geometry;
pub mod idm;
pub mod preempt;
pub mod rng;
pub mod road;
pub(crate) mod start;
pub mod traffic;

use crate::scenario::Scenario;
use drivers::Drivers;
use ego::Ego;
use footprint::Footprint;
use idm::Idm;
use rand_chacha::ChaCha8Rng;
use rng::Stream;
use road::{EgoId, Road};
use std::sync::Arc;
use traffic::{emits, Insertion, LaneTraffic, Obstacle, TrafficModel};

/// Lane-independent constants derived from the scenario once.
#[derive(Debug, Clone)]
pub struct WorldParams {
    pub(crate) dt: f64,
    pub(crate) idm: Idm,
    pub(crate) insertion: Insertion,
    /// Probability that a lane emits a vehicle in one step: `density · dt`.
    pub emit_per_step: f64,
    /// The drivers' stress knobs (speeders, non-yielding drivers).
    pub drivers: Drivers,
}

impl WorldParams {
    pub(crate) fn new(sc: &Scenario) -> Self {
        let t = &sc.traffic;
        Self {
            dt: sc.time.dt,
            idm: Idm::new(t.idm, sc.time.dt),
            insertion: Insertion::new(
                t.length,
                sc.road.speed_limit,
                t.depart_speed_factor,
                t.idm.min_gap,
                t.idm.tau,
                t.speed_factor,
            ),
            emit_per_step: t.density * sc.time.dt,
            drivers: Drivers::new(sc),
        }
    }
}

/// Most main-road lanes a road has (fixed so truth is plain data).
pub(crate) const MAX_LANES: usize = 4;

/// What is true about one ego after a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoTruth {
    /// Its footprint overlaps a traffic vehicle's or another ego's.
    pub collided: bool,
    /// Smallest footprint gap to any traffic vehicle, capped at `metrics.distance_cap`.
    pub min_gap: f64,
    /// The same per lane (the trial's distance d counts only lanes the ego still has to clear).
    pub lane_gap: [f64; MAX_LANES],
}

impl EgoTruth {
    fn clear(cap: f64) -> Self {
        Self { collided: false, min_gap: cap, lane_gap: [cap; MAX_LANES] }
    }
}

/// The scene. `road` and `scenario` are shared between all worlds made from one scenario.
#[derive(Debug, Clone)]
pub struct World {
    /// The scenario the world runs.
    pub scenario: Arc<Scenario>,
    /// The road built from it.
    pub road: Arc<Road>,
    /// Constants derived from the scenario.
    pub params: WorldParams,
    pub(crate) seed: u64,
    /// Steps simulated since reset.
    pub step: u64,
    /// Traffic on each main-road lane, by lane id.
    pub lanes: Vec<LaneTraffic>,
    /// The egos, by ego id.
    pub egos: Vec<Ego>,
    /// Per ego, whether it is not on the road yet: an ego that waits on a main-road lane is
    /// off the road through the warm-up, so no traffic queues behind it before it has arrived
    /// (see [`World::arrive`]).
    pub(crate) off_road: Vec<bool>,
    /// What is true about each ego after the last step, by ego id.
    pub truth: Vec<EgoTruth>,
    /// Traffic vehicles braking in the last step.
    pub braking: u32,
    /// Per ego, the traffic vehicles braking in the last step with that ego as their IDM leader
    /// (following it, or yielding to it on their lane): the braking it causes directly.
    pub ego_braking: Vec<u32>,
    emission_rng: Vec<ChaCha8Rng>,
    factor_rng: Vec<ChaCha8Rng>,
    next_id: u32,
    /// Per-lane obstacle lists, reused every step.
    obstacles: Vec<Vec<Obstacle>>,
    /// The egos' (s, speed, on the road), s and speed as bits, that `obstacles` were collected
    /// for (empty: not collected yet): the obstacles depend on nothing else, so a step whose
    /// egos have not moved, arrived or left keeps them.
    obstacles_for: Vec<(u64, u64, bool)>,
}

impl World {
    pub(crate) fn new(scenario: Arc<Scenario>, road: Arc<Road>, seed: u64) -> Self {
        let n_lanes = road.lanes.len();
        assert!(n_lanes <= MAX_LANES, "a road has at most {MAX_LANES} lanes");
        let n_egos = road.paths.len();
        // Room for a jammed lane: vehicles of length + min gap bumper to bumper.
        let cap = road.lanes.iter().map(|l| l.length).fold(0.0, f64::max)
            / (scenario.traffic.length + scenario.traffic.idm.min_gap);
        let mut w = Self {
            params: WorldParams::new(&scenario),
            seed,
            step: 0,
            lanes: (0..n_lanes).map(|_| LaneTraffic::with_capacity(cap.ceil() as usize + 1)).collect(),
            egos: Vec::with_capacity(n_egos),
            off_road: Vec::with_capacity(n_egos),
            truth: Vec::with_capacity(n_egos),
            braking: 0,
            ego_braking: vec![0; n_egos],
            emission_rng: Vec::new(),
            factor_rng: Vec::new(),
            next_id: 0,
            obstacles: (0..n_lanes).map(|_| Vec::with_capacity(n_egos)).collect(),
            obstacles_for: Vec::with_capacity(n_egos),
            scenario,
            road,
        };
        w.reset(seed);
        w
    }

    /// A fresh scene for episode `seed`: empty road, egos at their stop lines. Reuses storage.
    pub fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.step = 0;
        self.braking = 0;
        self.ego_braking.clear();
        self.ego_braking.resize(self.road.paths.len(), 0);
        self.next_id = 0;
        self.obstacles_for.clear();
        for l in &mut self.lanes {
            l.vehicles.clear();
            l.pending = 0;
            l.clear_next_factor();
        }
        let n = self.road.lanes.len() as u16;
        // Refilled in place: a reset allocates nothing.
        self.emission_rng.clear();
        self.emission_rng.extend((0..n).map(|lane| Stream::Emission { lane }.rng(seed)));
        self.factor_rng.clear();
        self.factor_rng.extend((0..n).map(|lane| Stream::SpeedFactor { lane }.rng(seed)));
        self.egos.clear();
        self.truth.clear();
        self.off_road.clear();
        for (spec, path) in self.scenario.ego.iter().zip(&self.road.paths) {
            self.egos.push(Ego::waiting(path.stop_s, spec.target_speed));
            self.truth.push(EgoTruth::clear(self.scenario.metrics.distance_cap));
            self.off_road.push(spec.route.starts_on_main_road());
        }
        self.update_truth();
    }

    /// Whether ego `i`, standing at its stop line, leaves room on every lane it stands in: no
    /// vehicle overlaps it, and the vehicle behind it needs to brake no harder than the IDM's
    /// comfortable deceleration to stop for it (SUMO inserts a vehicle only where its follower
    /// can brake safely; this is that rule for an ego that pulls up at its stop line).
    fn room_at_stop_line(&self, i: usize) -> bool {
        let fp = self.ego_footprint(EgoId(i as u16));
        let len = self.scenario.traffic.length;
        let idm = &self.params.idm;
        let dt = self.params.dt;
        self.road.lanes.iter().zip(&self.lanes).all(|(lane, traffic)| {
            let Some((rear, front)) = lane.occupancy(&fp) else { return true };
            // Front-most first: the first vehicle whose front is behind our rear follows us.
            let mut behind = traffic.vehicles.iter().skip_while(|v| v.pos - len >= front);
            match behind.next() {
                None => true,
                Some(v) if v.pos > rear => false,
                Some(v) => {
                    let leader = idm::Leader { gap: rear - v.pos, speed: 0.0 };
                    idm.speed(v.speed, v.v0, Some(leader)) >= v.speed - idm.params.decel * dt
                }
            }
        })
    }

    /// Puts the egos that are still off the road at their stop lines where there is room for
    /// them. Returns whether every ego is on the road.
    pub fn arrive(&mut self) -> bool {
        let mut changed = false;
        for i in 0..self.egos.len() {
            if self.off_road[i] && self.room_at_stop_line(i) {
                self.off_road[i] = false;
                changed = true;
            }
        }
        if changed {
            // The waiting fast path steps on without collecting: the lanes see it from now on.
            self.collect_obstacles();
            self.update_truth();
        }
        !self.off_road.iter().any(|&o| o)
    }

    /// Ego `i` is on the road (not waiting to arrive, and has not left).
    pub fn on_road(&self, i: EgoId) -> bool {
        !self.off_road.get(i.0 as usize).copied().unwrap_or(true)
    }

    /// Takes a waiting ego that stands on a lane off the road (its trial timed out); other
    /// egos stay, since they block no lane.
    pub(crate) fn leave_road(&mut self, i: EgoId) {
        let i = i.0 as usize;
        if self.scenario.ego[i].route.starts_on_main_road() && !self.off_road[i] {
            self.off_road[i] = true;
            self.update_truth();
        }
    }

    /// Puts every ego back at its stop line, waiting, in the running traffic. Returns false
    /// (and leaves the egos where they were) if a stop line is occupied by traffic.
    pub(crate) fn respawn_egos(&mut self) -> bool {
        let before = self.egos.clone();
        for ((e, spec), path) in self.egos.iter_mut().zip(&self.scenario.ego).zip(&self.road.paths) {
            *e = Ego::waiting(path.stop_s, spec.target_speed);
        }
        // Every ego is back on the road (one that timed out had left it).
        let left = self.off_road.clone();
        self.off_road.fill(false);
        self.update_truth();
        let no_room = (0..self.egos.len())
            .any(|i| self.scenario.ego[i].route.starts_on_main_road() && !self.room_at_stop_line(i));
        if no_room || self.truth.iter().any(|t| t.collided) {
            self.egos = before;
            self.off_road = left;
            self.update_truth();
            return false;
        }
        true
    }

    /// Footprint of ego `i` now.
    pub fn ego_footprint(&self, i: EgoId) -> Footprint {
        self.road.paths[i.0 as usize].footprint(self.egos[i.0 as usize].s)
    }

    /// Advances the scene by one step.
    pub fn step(&mut self) {
        self.collect_obstacles();
        self.move_traffic();
        self.collect_obstacles();
        self.insert_pending();
        self.update_truth();
    }

    /// Prepares [`World::step_waiting`]: every ego must be waiting (as in the warm-up and the
    /// wait for the first go); returns false, and prepares nothing, if one is not.
    pub(crate) fn begin_waiting(&mut self) -> bool {
        if self.egos.iter().any(|e| e.motion != ego::EgoMotion::Waiting) {
            return false;
        }
        self.collect_obstacles();
        true
    }

    /// One step while every ego waits (after [`World::begin_waiting`]): the same traffic, egos
    /// and random streams as [`World::step`], cheaper, because a waiting ego never moves (the
    /// lanes' obstacles stay as they are) and the truth (collisions, gaps) is left as it was
    /// until [`World::end_waiting`]. Sensors and the shield do not read the truth.
    pub(crate) fn step_waiting(&mut self) {
        debug_assert!(self.egos.iter().all(|e| e.motion == ego::EgoMotion::Waiting));
        self.move_traffic();
        self.insert_pending();
    }

    /// The truth after the waiting steps.
    pub(crate) fn end_waiting(&mut self) {
        self.update_truth();
    }

    /// `steps` steps, exactly as that many [`World::step`] calls; the waiting fast path when
    /// every ego waits.
    pub fn run(&mut self, steps: u64) {
        if steps == 0 {
            return;
        }
        if !self.begin_waiting() {
            for _ in 0..steps {
                self.step();
            }
            return;
        }
        for _ in 0..steps {
            self.step_waiting();
        }
        self.end_waiting();
    }

    /// Traffic (IDM, imperfection, brake lights), egos, emission and removal; `step` + 1.
    fn move_traffic(&mut self) {
        let t = &self.scenario.traffic;
        let model = TrafficModel {
            idm: &self.params.idm,
            length: t.length,
            brake_light: &t.brake_light,
            imperfection: t.imperfection,
            seed: self.seed,
            step: self.step,
            dt: self.params.dt,
            drivers: &self.params.drivers,
        };
        let mut braking = 0;
        self.ego_braking.fill(0);
        for (lane, obstacles) in self.lanes.iter_mut().zip(&self.obstacles) {
            braking += lane.step(&model, obstacles, &mut self.ego_braking);
        }
        self.braking = braking;
        for e in &mut self.egos {
            e.step(self.params.dt);
        }
        for (i, lane) in self.lanes.iter_mut().enumerate() {
            if emits(&mut self.emission_rng[i], self.params.emit_per_step) {
                lane.pending += 1;
            }
            lane.remove_finished(self.road.lanes[i].length, t.length);
        }
        self.step += 1;
    }

    /// Insertion at the lane starts, against the obstacles as collected.
    fn insert_pending(&mut self) {
        for (i, lane) in self.lanes.iter_mut().enumerate() {
            lane.try_insert(
                &self.params.insertion,
                &mut self.factor_rng[i],
                &mut self.next_id,
                &self.obstacles[i],
                (&self.params.drivers, self.seed),
            );
        }
    }

    /// For every lane, the egos whose footprints are on it, sorted by their rear on the lane.
    pub(crate) fn collect_obstacles(&mut self) {
        let key = |(e, off): (&Ego, &bool)| (e.s.to_bits(), e.speed.to_bits(), !off);
        if !self.obstacles_for.is_empty()
            && self.obstacles_for.len() == self.egos.len()
            && self.egos.iter().zip(&self.off_road).zip(&self.obstacles_for).all(|(e, k)| key(e) == *k)
        {
            return;
        }
        self.obstacles.iter_mut().for_each(Vec::clear);
        // Ego by ego (each footprint once), so each lane's list is in ego order, as sorted below.
        for (i, ego) in self.egos.iter().enumerate() {
            if self.off_road[i] {
                continue;
            }
            let path = &self.road.paths[i];
            let fp = path.footprint(ego.s);
            let mut heading = None;
            for (lane, obs) in self.road.lanes.iter().zip(self.obstacles.iter_mut()) {
                if let Some((rear, _)) = lane.occupancy(&fp) {
                    let heading =
                        *heading.get_or_insert_with(|| path.curve.pose(ego.s - path.length / 2.0).heading);
                    let along = crate::world::geometry::Vec2::from_heading(heading).dot(lane.dir);
                    obs.push(Obstacle { rear, speed: (ego.speed * along).max(0.0), ego: i as u16 });
                }
            }
        }
        for obs in &mut self.obstacles {
            obs.sort_by(|a, b| a.rear.total_cmp(&b.rear));
        }
        self.obstacles_for.clear();
        self.obstacles_for.extend(self.egos.iter().zip(&self.off_road).map(key));
    }

    pub(crate) fn update_truth(&mut self) {
        let cap = self.scenario.metrics.distance_cap;
        let len = self.scenario.traffic.length;
        let width = self.scenario.traffic.width;
        for i in 0..self.egos.len() {
            let mut t = EgoTruth::clear(cap);
            if self.off_road[i] {
                self.truth[i] = t;
                continue;
            }
            let fp = self.ego_footprint(EgoId(i as u16));
            let reach = cap + fp.bounding_radius() + len.hypot(width) / 2.0;
            for (l, (lane, traffic)) in self.road.lanes.iter().zip(&self.lanes).enumerate() {
                // Along the lane first: most vehicles are far beyond the cap.
                let ego_u = lane.along(fp.centre);
                for v in &traffic.vehicles {
                    if (v.pos - len / 2.0 - ego_u).abs() >= reach {
                        continue;
                    }
                    let other = lane.vehicle_footprint(v.pos, len, width);
                    t.lane_gap[l] = t.lane_gap[l].min(fp.gap_capped(&other, cap));
                }
                t.min_gap = t.min_gap.min(t.lane_gap[l]);
            }
            t.collided = t.min_gap == 0.0;
            for j in 0..self.egos.len() {
                if j != i && !self.off_road[j] && fp.overlaps(&self.ego_footprint(EgoId(j as u16))) {
                    t.collided = true;
                }
            }
            self.truth[i] = t;
        }
    }

    /// Number of traffic vehicles on the road.
    pub fn vehicle_count(&self) -> usize {
        self.lanes.iter().map(|l| l.vehicles.len()).sum()
    }
}
