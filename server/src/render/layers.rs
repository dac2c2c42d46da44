//! What is drawn, layer by layer, bottom to top: the road, the predicted regions, traffic and
//! what the trackers believe, the egos, and the legend of the shield's mask.

use super::canvas::Canvas;
use super::palette::{self as colour, Rgba};
use super::Scene;
use crate::scenario::Layout;
use crate::shield::Decision;
use crate::world::ego::EgoMotion;
use crate::world::footprint::Footprint;
use crate::world::geometry::{Pose, Vec2};
use crate::world::road::EgoId;

/// Metres between the points a curve is drawn through.
const CURVE_STEP: f64 = 0.5;
/// Every how many prediction steps a go plan's footprint is outlined (5 = once a second at
/// the paper's 0.2 s step); the union of all of them is filled.
const PLAN_OUTLINE_EVERY: usize = 5;
/// Below this estimated speed, m/s, a track's heading is mostly noise: it is drawn along its
/// lane instead.
const TRACK_HEADING_MIN_SPEED: f64 = 3.0;

/// Asphalt, the junction box, edges, centre lines and stop lines.
pub(crate) fn road(c: &mut Canvas, s: &Scene) {
    let sc = &s.world.scenario;
    let (w, a) = (sc.road.lane_width, sc.road.arm_length);
    let bh = s.world.road.box_half;
    let north = sc.road.layout == Layout::FourWay;
    c.fill_box(Vec2::new(-a, -w), Vec2::new(a, w), colour::ASPHALT);
    c.fill_box(Vec2::new(-w, -a), Vec2::new(w, -bh), colour::ASPHALT);
    if north {
        c.fill_box(Vec2::new(-w, bh), Vec2::new(w, a), colour::ASPHALT);
    }
    c.fill_box(Vec2::new(-bh, -bh), Vec2::new(bh, bh), colour::JUNCTION_BOX);
    let px = 1.5;
    // Main-road edges, open where a stem joins.
    for (y, open) in [(-w, true), (w, north)] {
        if open {
            c.line(&[Vec2::new(-a, y), Vec2::new(-bh, y)], colour::EDGE, px, None);
            c.line(&[Vec2::new(bh, y), Vec2::new(a, y)], colour::EDGE, px, None);
        } else {
            c.line(&[Vec2::new(-a, y), Vec2::new(a, y)], colour::EDGE, px, None);
        }
    }
    let mut stems = vec![-1.0];
    if north {
        stems.push(1.0);
    }
    let dash = Some([8.0, 6.0]);
    for side in stems {
        for x in [-w, w] {
            c.line(&[Vec2::new(x, side * bh), Vec2::new(x, side * a)], colour::EDGE, px, None);
        }
        c.line(&[Vec2::new(0.0, side * bh), Vec2::new(0.0, side * a)], colour::CENTRE_LINE, 1.0, dash);
    }
    c.line(&[Vec2::new(-a, 0.0), Vec2::new(-bh, 0.0)], colour::CENTRE_LINE, 1.0, dash);
    c.line(&[Vec2::new(bh, 0.0), Vec2::new(a, 0.0)], colour::CENTRE_LINE, 1.0, dash);
    // Stop lines where each ego's approach meets the junction box.
    for path in &s.world.road.paths {
        let p = path.curve.pose(sc.road.approach_length);
        let half = Vec2::from_heading(p.heading).left().scale(w / 2.0);
        c.line(&[p.pos + half, p.pos - half], colour::STOP_LINE, 2.0, None);
    }
}

/// Each ego's path, through its centre line.
pub(crate) fn paths(c: &mut Canvas, s: &Scene) {
    for path in &s.world.road.paths {
        let n = (path.curve.length() / CURVE_STEP).ceil() as usize;
        let pts: Vec<Vec2> =
            (0..=n).map(|k| path.curve.pose(path.curve.length() * k as f64 / n as f64).pos).collect();
        c.line(&pts, colour::EGO_PATH.alpha(170), 1.5, None);
    }
}

/// For each waiting ego and each go action, the ego's inflated footprints along the go plan
/// the shield checked: green if the action is offered, red if masked. Every plan's union is
/// filled faintly; its footprints once a second are outlined, the masked plans' on top (the
/// plans share a path, and differ in where the ego is at each horizon).
pub(crate) fn go_regions(c: &mut Canvas, s: &Scene) {
    for (i, d) in s.decisions.iter().enumerate() {
        let Some(d) = d.filter(|_| s.world.egos[i].motion == EgoMotion::Waiting) else { continue };
        let plans = &s.shield.plans[i];
        let colour_of = |j: usize| if d.offered(j + 1) { colour::OFFERED } else { colour::MASKED };
        let offered = (0..plans.len()).filter(|&j| d.offered(j + 1));
        let order: Vec<usize> = offered.chain((0..plans.len()).filter(|&j| !d.offered(j + 1))).collect();
        for &j in &order {
            c.fill_union(plans[j].footprints().iter().copied(), colour_of(j).alpha(40));
        }
        for &j in &order {
            let fps = plans[j].footprints();
            for (k, f) in fps.iter().enumerate() {
                if (k + 1) % PLAN_OUTLINE_EVERY == 0 || k + 1 == fps.len() {
                    c.stroke_footprint(f, colour_of(j).alpha(220), 1.0);
                }
            }
        }
    }
}

/// Optional: where the shield predicted each tracked vehicle (constant velocity along its
/// lane, grown by the traffic margin of each horizon a go plan covers that lane at, a stale
/// track's at the horizon plus its staleness). The phantoms for unseen and hidden traffic are
/// not drawn.
pub(crate) fn traffic_regions(c: &mut Canvas, s: &Scene) {
    let t = &s.world.scenario.traffic;
    let lateral = s.world.scenario.shield.lateral_margin;
    for (i, d) in s.decisions.iter().enumerate() {
        if d.is_none() || s.world.egos[i].motion != EgoMotion::Waiting {
            continue;
        }
        let plans = &s.shield.plans[i];
        let mut regions = Vec::new();
        for track in &s.sensors[i].tracks {
            let lane = &s.world.road.lanes[track.lane.0 as usize];
            let front = lane.along(track.position()) + t.length / 2.0;
            let v = track.velocity().dot(lane.dir).max(0.0);
            // A stale track (coasting, or read ahead of a late detection) with its wider margin.
            let shift = track.staleness(s.world.scenario.time.dt);
            for plan in plans {
                for step in plan.lane_steps(track.lane) {
                    let x = front + v * step.t;
                    let margin = s.shield.traffic_margin(step, shift);
                    let len = t.length + 2.0 * margin;
                    regions.push(lane.vehicle_footprint(x + margin, len, t.width + 2.0 * lateral));
                }
            }
        }
        c.fill_union(regions, colour::TRAFFIC_REGION.alpha(60));
    }
}

/// Traffic at its true footprints, brake lights on the rear of braking vehicles.
pub(crate) fn traffic(c: &mut Canvas, s: &Scene) {
    let t = &s.world.scenario.traffic;
    let brake = (t.length * 0.15).min(0.8);
    for (lane, traffic) in s.world.road.lanes.iter().zip(&s.world.lanes) {
        for v in &traffic.vehicles {
            c.fill_footprint(&lane.vehicle_footprint(v.pos, t.length, t.width), colour::TRAFFIC);
            if v.braking {
                let rear = lane.vehicle_footprint(v.pos - t.length + brake, brake, t.width);
                c.fill_footprint(&rear, colour::BRAKE_LIGHT);
            }
        }
    }
}

/// Every ego's tracks, outlined at the estimated position and heading.
pub(crate) fn tracks(c: &mut Canvas, s: &Scene) {
    let t = &s.world.scenario.traffic;
    for sensor in s.sensors {
        for track in &sensor.tracks {
            let lane = &s.world.road.lanes[track.lane.0 as usize];
            let heading = if track.velocity().norm() >= TRACK_HEADING_MIN_SPEED {
                track.heading()
            } else {
                lane.dir.y.atan2(lane.dir.x)
            };
            let f = Footprint::new(Pose { pos: track.position(), heading }, t.length, t.width);
            c.stroke_footprint(&f, colour::TRACK, 1.0);
        }
    }
}

pub(crate) fn egos(c: &mut Canvas, s: &Scene) {
    for i in (0..s.world.egos.len()).map(|i| EgoId(i as u16)).filter(|&i| s.world.on_road(i)) {
        c.fill_footprint(&s.world.ego_footprint(i), colour::EGO);
    }
}

/// Legend square side and pitch, pixels, and the legend's top-left corner.
pub const LEGEND_SIDE: f32 = 10.0;
/// Legend square pitch, pixels (side plus gap).
pub const LEGEND_PITCH: f32 = 13.0;
/// The legend's top-left corner, pixels from each edge.
pub const LEGEND_ORIGIN: f32 = 6.0;

/// The colour of action `a`'s legend square for an ego with decision `d`.
pub(crate) fn legend_colour(d: Option<&Decision>, waiting: bool, a: usize) -> Rgba {
    match d {
        None => colour::INACTIVE,
        Some(d) if !waiting => {
            if d.offered(a) {
                colour::OFFERED
            } else {
                colour::INACTIVE
            }
        }
        Some(d) if a == 0 => {
            if d.offered(0) {
                colour::WAIT
            } else {
                colour::INACTIVE
            }
        }
        Some(d) => {
            if d.offered(a) {
                colour::OFFERED
            } else {
                colour::MASKED
            }
        }
    }
}

/// One row per ego, one square per action (wait, then each go): the mask at a glance.
pub(crate) fn legend(c: &mut Canvas, s: &Scene) {
    for (i, d) in s.decisions.iter().enumerate() {
        let waiting = s.world.egos[i].motion == EgoMotion::Waiting;
        let n = s.shield.plans[i].len() + 1;
        let y = LEGEND_ORIGIN + i as f32 * LEGEND_PITCH;
        for a in 0..n {
            let x = LEGEND_ORIGIN + a as f32 * LEGEND_PITCH;
            c.pixel_square(x, y, LEGEND_SIDE, legend_colour(d.as_ref(), waiting, a));
        }
    }
}
