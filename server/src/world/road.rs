//! The road network built from a scenario: main-road lanes, ego paths, and the conflict zones
//! between them, all derived from the geometry.

use super::footprint::Footprint;
use super::geometry::{Curve, CurveBuilder, Pose, Vec2};
use crate::scenario::{Route, Scenario};
use std::f64::consts::{FRAC_PI_2, PI};

/// Index of a main-road lane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct LaneId(pub u16);

/// Index of an ego (and of its path).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct EgoId(pub u16);

/// A straight main-road lane carrying traffic; positions on it are arc lengths from its start.
#[derive(Debug, Clone)]
pub struct Lane {
    /// Its index in `Road::lanes`.
    pub id: LaneId,
    /// A name for messages and figures ("eastbound", "westbound").
    pub name: &'static str,
    /// The lane's centre line.
    pub curve: Curve,
    /// Where the lane starts (its traffic enters here), m.
    pub start: Vec2,
    /// Unit direction of travel.
    pub dir: Vec2,
    /// Length, m.
    pub length: f64,
    /// Speed limit, m/s.
    pub speed_limit: f64,
    /// Arc length of the point nearest the junction centre.
    pub centre_s: f64,
    /// The strip traffic can occupy: the lane's length by the traffic width.
    pub band: Footprint,
}

impl Lane {
    fn straight(
        id: u16,
        name: &'static str,
        start: Vec2,
        heading: f64,
        length: f64,
        speed_limit: f64,
        traffic_width: f64,
    ) -> Self {
        let curve = CurveBuilder::start(start, heading).line(length).build();
        let dir = Vec2::from_heading(heading);
        let centre_s = (Vec2::default() - start).dot(dir);
        let band = Footprint::new(curve.pose(length / 2.0), length, traffic_width);
        Self { id: LaneId(id), name, curve, start, dir, length, speed_limit, centre_s, band }
    }

    /// Arc length of a point along the lane (unclamped).
    pub fn along(&self, p: Vec2) -> f64 {
        (p - self.start).dot(self.dir)
    }

    /// The `[rear, front]` arc-length span a footprint covers on this lane, if it is on the lane.
    pub fn occupancy(&self, fp: &Footprint) -> Option<(f64, f64)> {
        if !fp.overlaps(&self.band) {
            return None;
        }
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for c in fp.corners() {
            let u = self.along(c);
            lo = lo.min(u);
            hi = hi.max(u);
        }
        Some((lo, hi))
    }

    /// Footprint of a traffic vehicle whose front bumper is at `front` (no trigonometry).
    pub fn vehicle_footprint(&self, front: f64, length: f64, width: f64) -> Footprint {
        Footprint {
            centre: self.start + self.dir.scale(front - length / 2.0),
            axis: self.dir,
            half_length: length / 2.0,
            half_width: width / 2.0,
        }
    }

    /// Centre pose of a vehicle of `length` whose front bumper is at `front`.
    pub fn vehicle_pose(&self, front: f64, length: f64) -> Pose {
        let s = front - length / 2.0;
        Pose { pos: self.start + self.dir.scale(s), heading: self.dir.y.atan2(self.dir.x) }
    }
}

/// The stretch of an ego path on which the ego's footprint covers a lane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneConflict {
    /// The lane covered.
    pub lane: LaneId,
    /// Front-bumper arc length on the ego path where the overlap begins, m.
    pub ego_enter: f64,
    /// Front-bumper arc length on the ego path where it ends, m.
    pub ego_exit: f64,
    /// Lower end of the span of the lane (arc length along it) the ego covers in the conflict, m.
    pub lane_lo: f64,
    /// Upper end of that span, m.
    pub lane_hi: f64,
    /// The ego joins this lane (stays on it after the conflict) rather than crossing it.
    pub joins: bool,
}

/// The stretch of two ego paths on which their footprints can overlap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathConflict {
    /// The first ego of the pair.
    pub a: EgoId,
    /// The second ego (always a later id than `a`).
    pub b: EgoId,
    /// Front-bumper arc length on `a`'s path where the overlap can begin, m.
    pub a_enter: f64,
    /// Where it ends on `a`'s path, m.
    pub a_exit: f64,
    /// Where the overlap can begin on `b`'s path, m.
    pub b_enter: f64,
    /// Where it ends on `b`'s path, m.
    pub b_exit: f64,
}

/// An ego's route through the junction.
#[derive(Debug, Clone)]
pub struct EgoPath {
    /// The route the path follows.
    pub route: Route,
    /// The path's centre line, from the start of the approach to the end of the exit.
    pub curve: Curve,
    /// Length of the ego's footprint, m.
    pub length: f64,
    pub(crate) width: f64,
    /// Front-bumper arc length at the stop line, where the ego waits.
    pub stop_s: f64,
    /// Front-bumper arc length past which the ego has left every conflict zone.
    pub clear_s: f64,
    /// The lanes the path covers, and where.
    pub conflicts: Vec<LaneConflict>,
}

impl EgoPath {
    /// The trial's distance d to traffic on `lane` counts while the ego still has that lane's
    /// conflict ahead of or under it; a lane it has cleared, or never crosses, is only
    /// oncoming traffic passing alongside (1.7 m away with the default lanes).
    pub(crate) fn lane_counts_for_distance(&self, lane: usize, s: f64) -> bool {
        self.conflicts.iter().any(|c| c.lane.0 as usize == lane && s <= c.ego_exit)
    }

    /// Footprint of the ego whose front bumper is at arc length `s`.
    pub fn footprint(&self, s: f64) -> Footprint {
        Footprint::new(self.curve.pose(s - self.length / 2.0), self.length, self.width)
    }
}

/// The road of a scenario: its main-road lanes and the egos' paths, built once and shared.
#[derive(Debug, Clone)]
pub struct Road {
    /// The main-road lanes, by lane id.
    pub lanes: Vec<Lane>,
    /// The ego paths, by ego id.
    pub paths: Vec<EgoPath>,
    /// The stretches where two ego paths overlap (for pairs that do).
    pub path_conflicts: Vec<PathConflict>,
    /// Half the side of the square junction box, m.
    pub box_half: f64,
    /// How lone traffic vehicles drive, for placed starts (`world::start`).
    pub(crate) free_flow: super::start::FreeFlow,
}

/// Resolution of the conflict-zone search along ego paths, m.
const CONFLICT_STEP: f64 = 0.02;

impl Road {
    /// Builds the lanes and ego paths of `sc`'s road and finds where they conflict.
    pub fn build(sc: &Scenario) -> Self {
        let r = &sc.road;
        let w = r.lane_width;
        let a = r.arm_length;
        let tw = sc.traffic.width;
        // Main road along x, right-hand traffic: eastbound south of the centre line.
        let lanes = vec![
            Lane::straight(0, "eastbound", Vec2::new(-a, -w / 2.0), 0.0, 2.0 * a, r.speed_limit, tw),
            Lane::straight(1, "westbound", Vec2::new(a, w / 2.0), PI, 2.0 * a, r.speed_limit, tw),
        ];
        let box_half = w;
        let paths = sc
            .ego
            .iter()
            .map(|e| {
                let (heading, turn) = route_geometry(e.route);
                let d = Vec2::from_heading(heading);
                let right = d.left().scale(-1.0);
                let start = d.scale(-(box_half + r.approach_length)) + right.scale(w / 2.0);
                let (radius, sweep) = match turn {
                    Turn::Left => (box_half + w / 2.0, FRAC_PI_2),
                    Turn::Right => (box_half - w / 2.0, -FRAC_PI_2),
                };
                let curve = CurveBuilder::start(start, heading)
                    .line(r.approach_length)
                    .arc(radius, sweep)
                    .line(r.exit_length)
                    .build();
                let mut path = EgoPath {
                    route: e.route,
                    length: e.length,
                    width: e.width,
                    stop_s: r.approach_length - e.stop_gap,
                    clear_s: 0.0,
                    conflicts: Vec::new(),
                    curve,
                };
                let turn_end = r.approach_length + radius * sweep.abs();
                path.conflicts = lane_conflicts(&path, &lanes, turn_end);
                path.clear_s = path.conflicts.iter().map(|c| c.ego_exit).fold(path.stop_s, f64::max);
                path
            })
            .collect::<Vec<_>>();
        let mut path_conflicts = Vec::new();
        for i in 0..paths.len() {
            for j in i + 1..paths.len() {
                if let Some(c) = path_conflict(&paths, i, j) {
                    path_conflicts.push(c);
                }
            }
        }
        let free_flow = super::start::FreeFlow::new(sc, (sc.time.warmup / sc.time.dt).round() as usize);
        Self { lanes, paths, path_conflicts, box_half, free_flow }
    }
}

enum Turn {
    Left,
    Right,
}

fn route_geometry(route: Route) -> (f64, Turn) {
    match route {
        Route::SouthLeft => (FRAC_PI_2, Turn::Left),
        Route::SouthRight => (FRAC_PI_2, Turn::Right),
        Route::NorthLeft => (-FRAC_PI_2, Turn::Left),
        Route::NorthRight => (-FRAC_PI_2, Turn::Right),
        Route::EastLeft => (PI, Turn::Left),
        Route::WestLeft => (0.0, Turn::Left),
    }
}

fn samples(from: f64, to: f64) -> impl Iterator<Item = f64> {
    let n = ((to - from) / CONFLICT_STEP).ceil().max(1.0) as usize;
    (0..=n).map(move |i| from + (to - from) * i as f64 / n as f64)
}

/// Where the ego's footprint covers each lane. On the lane it joins the cover never ends; that
/// conflict ends when the ego's rear has finished the turn and it drives along the lane.
fn lane_conflicts(path: &EgoPath, lanes: &[Lane], turn_end: f64) -> Vec<LaneConflict> {
    let end = path.curve.length() + path.length;
    let aligned = turn_end + path.length;
    lanes
        .iter()
        .filter_map(|lane| {
            let mut c: Option<LaneConflict> = None;
            for s in samples(path.stop_s, end) {
                if let Some((lo, hi)) = lane.occupancy(&path.footprint(s)) {
                    let z = c.get_or_insert(LaneConflict {
                        lane: lane.id,
                        ego_enter: s,
                        ego_exit: s,
                        lane_lo: lo,
                        lane_hi: hi,
                        joins: false,
                    });
                    z.ego_exit = s;
                    z.lane_lo = z.lane_lo.min(lo);
                    z.lane_hi = z.lane_hi.max(hi);
                }
            }
            if let Some(z) = c.as_mut() {
                if z.ego_exit >= end - CONFLICT_STEP && aligned < z.ego_exit {
                    z.ego_exit = aligned.max(z.ego_enter);
                    z.joins = true;
                }
            }
            c
        })
        .collect()
}

fn path_conflict(paths: &[EgoPath], i: usize, j: usize) -> Option<PathConflict> {
    let (p, q) = (&paths[i], &paths[j]);
    let coarse = 0.25;
    let sample = |path: &EgoPath| {
        let n = ((path.curve.length() + path.length - path.stop_s) / coarse).ceil() as usize;
        (0..=n).map(|k| path.stop_s + k as f64 * coarse).map(|s| (s, path.footprint(s))).collect::<Vec<_>>()
    };
    let (ps, qs) = (sample(p), sample(q));
    let mut out: Option<PathConflict> = None;
    for (s, fp) in &ps {
        for (u, fq) in &qs {
            if fp.overlaps(fq) {
                let c = out.get_or_insert(PathConflict {
                    a: EgoId(i as u16),
                    b: EgoId(j as u16),
                    a_enter: *s,
                    a_exit: *s,
                    b_enter: *u,
                    b_exit: *u,
                });
                c.a_enter = c.a_enter.min(*s);
                c.a_exit = c.a_exit.max(*s);
                c.b_enter = c.b_enter.min(*u);
                c.b_exit = c.b_exit.max(*u);
            }
        }
    }
    out
}
