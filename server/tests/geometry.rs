//! Ego path geometry built from the scenario: the turn paths are a straight
//! approach, a quarter circle and a straight exit; their lengths, end poses and radii follow from
//! the lane width; the heading is continuous; the conflict zones with the main-road lanes are
//! derived from the footprints and agree with them.

use junction::scenario::{Route, Scenario};
use junction::world::geometry::Vec2;
use junction::world::road::{EgoPath, LaneConflict, LaneId, Road};
use std::f64::consts::{FRAC_PI_2, PI};

fn scenario(route: Route, lane_width: f64) -> Scenario {
    let mut o = toml::Table::new();
    o.insert("road.lane_width".into(), toml::Value::Float(lane_width));
    let mut sc = Scenario::load("t-junction-left").unwrap().with_overrides(o).unwrap();
    sc.ego[0].route = route;
    sc.validate().unwrap();
    sc
}

fn path(sc: &Scenario) -> (Road, EgoPath) {
    let road = Road::build(sc);
    let p = road.paths[0].clone();
    (road, p)
}

fn road_of(sc: &Scenario) -> Road {
    Road::build(sc)
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// Turn radius and end point of a route from the south stem, by hand: the junction box is a
/// square of half-side w (one lane each way); the ego keeps to the middle of its lane, so it
/// turns about the box corner on its side with radius w + w/2 (left) or w − w/2 (right).
fn expected(route: Route, w: f64, exit: f64) -> (f64, Vec2, f64) {
    match route {
        Route::SouthLeft => (1.5 * w, Vec2::new(-w - exit, w / 2.0), PI),
        Route::SouthRight => (0.5 * w, Vec2::new(w + exit, -w / 2.0), 0.0),
        _ => unreachable!(),
    }
}

#[test]
fn paper_turn_radii_are_5_25_and_1_75_m() {
    for (route, radius) in [(Route::SouthLeft, 5.25), (Route::SouthRight, 1.75)] {
        let sc = scenario(route, 3.5);
        let (_, p) = path(&sc);
        let r = &sc.road;
        let arc = radius * FRAC_PI_2;
        assert!(close(p.curve.length(), r.approach_length + arc + r.exit_length, 1e-9), "{route:?}");
        // The arc's midpoint is `radius` from the box corner it turns about.
        let corner = if route == Route::SouthLeft { Vec2::new(-3.5, -3.5) } else { Vec2::new(3.5, -3.5) };
        let mid = p.curve.pose(r.approach_length + arc / 2.0).pos;
        assert!(close((mid - corner).norm(), radius, 1e-9));
    }
}

#[test]
fn path_length_and_end_pose_follow_the_lane_width() {
    for w in [3.0, 3.5, 4.0] {
        for route in [Route::SouthLeft, Route::SouthRight] {
            let sc = scenario(route, w);
            let (road, p) = path(&sc);
            let r = &sc.road;
            let (radius, end, end_heading) = expected(route, w, r.exit_length);
            assert_eq!(road.box_half, w);
            let length = r.approach_length + radius * FRAC_PI_2 + r.exit_length;
            assert!(
                close(p.curve.length(), length, 1e-9),
                "w {w} {route:?}: {} vs {length}",
                p.curve.length()
            );
            // Start: the middle of the stem's northbound lane, approach + box half below the centre.
            let start = p.curve.pose(0.0);
            assert!(close(start.pos.x, w / 2.0, 1e-9) && close(start.pos.y, -w - r.approach_length, 1e-9));
            assert!(close(start.heading, FRAC_PI_2, 1e-12));
            // The turn starts at the box edge, heading north.
            let box_edge = p.curve.pose(r.approach_length);
            assert!(close(box_edge.pos.x, w / 2.0, 1e-9) && close(box_edge.pos.y, -w, 1e-9));
            // End: the middle of the lane it joins, heading along it.
            let e = p.curve.pose(p.curve.length());
            assert!(
                close(e.pos.x, end.x, 1e-9) && close(e.pos.y, end.y, 1e-9),
                "w {w} {route:?}: {:?}",
                e.pos
            );
            let dh = (e.heading - end_heading + PI).rem_euclid(2.0 * PI) - PI;
            assert!(dh.abs() < 1e-9, "w {w} {route:?}: end heading {}", e.heading);
            // The stop line is stop_gap before the box edge.
            assert!(close(p.stop_s, r.approach_length - sc.ego[0].stop_gap, 1e-12));
        }
    }
}

#[test]
fn heading_and_position_are_continuous_along_the_path() {
    for route in [Route::SouthLeft, Route::SouthRight] {
        let sc = scenario(route, 3.5);
        let (_, p) = path(&sc);
        let (radius, _, _) = expected(route, 3.5, sc.road.exit_length);
        let n = 20_000;
        let ds = p.curve.length() / n as f64;
        let mut prev = p.curve.pose(0.0);
        let mut turned = 0.0;
        for i in 1..=n {
            let q = p.curve.pose(i as f64 * ds);
            let dh = (q.heading - prev.heading + PI).rem_euclid(2.0 * PI) - PI;
            // A curvature of at most 1/radius: the heading turns by at most ds/radius per ds.
            assert!(dh.abs() <= ds / radius + 1e-9, "{route:?}: heading jumps {dh} at s {}", i as f64 * ds);
            let chord = (q.pos - prev.pos).norm();
            assert!(chord <= ds + 1e-9 && chord >= ds * (1.0 - 1e-6), "{route:?}: chord {chord} vs {ds}");
            turned += dh;
            prev = q;
        }
        let expect = if route == Route::SouthLeft { FRAC_PI_2 } else { -FRAC_PI_2 };
        assert!(close(turned, expect, 1e-9), "{route:?} turned {turned}");
    }
}

fn conflict(p: &EgoPath, lane: u16) -> Option<&LaneConflict> {
    p.conflicts.iter().find(|c| c.lane == LaneId(lane))
}

/// The ego's front-bumper arc length at which its footprint first touches the eastbound lane's
/// traffic band, by hand: the band's near edge is at y = −w/2 − traffic_width/2, and while the
/// ego's centre is still on the straight approach its front is at y = s − (w + approach).
fn eastbound_entry(sc: &Scenario) -> f64 {
    let w = sc.road.lane_width;
    w + sc.road.approach_length - w / 2.0 - sc.traffic.width / 2.0
}

#[test]
fn the_left_turn_crosses_eastbound_then_westbound_the_right_turn_only_eastbound() {
    let sc = scenario(Route::SouthLeft, 3.5);
    let (_, left) = path(&sc);
    assert_eq!(left.conflicts.len(), 2, "{:?}", left.conflicts);
    let (east, west) = (conflict(&left, 0).unwrap(), conflict(&left, 1).unwrap());
    assert!(east.ego_enter < west.ego_enter, "eastbound must come first: {east:?} {west:?}");
    assert!(east.ego_exit < west.ego_exit);
    let s0 = eastbound_entry(&sc); // 3.5 + 20 − 1.75 − 0.9 = 20.85 m
    assert!(close(s0, 20.85, 1e-12));
    assert!(east.ego_enter >= s0 - 1e-9 && east.ego_enter <= s0 + 0.02, "enters at {}", east.ego_enter);
    // While entering, the ego is still straight: it covers the lane at x = w/2 ± its half width,
    // i.e. arm_length + 1.75 ∓ 0.9 along the eastbound lane.
    let (lo, hi) = road_of(&sc).lanes[0].occupancy(&left.footprint(east.ego_enter)).unwrap();
    assert!(close(lo, 250.85, 1e-9) && close(hi, 252.65, 1e-9), "[{lo}, {hi}]");
    assert!(east.lane_lo <= lo && east.lane_hi >= hi);
    assert!(left.clear_s >= west.ego_exit && left.clear_s == east.ego_exit.max(west.ego_exit));

    let sc = scenario(Route::SouthRight, 3.5);
    let (_, right) = path(&sc);
    assert_eq!(right.conflicts.len(), 1, "{:?}", right.conflicts);
    let east = conflict(&right, 0).unwrap();
    assert!(east.ego_enter >= s0 - 1e-9 && east.ego_enter <= s0 + 0.02);
    assert!(conflict(&right, 1).is_none());
}

#[test]
fn the_waiting_ego_is_off_every_lane() {
    for route in [Route::SouthLeft, Route::SouthRight] {
        let sc = scenario(route, 3.5);
        let (road, p) = path(&sc);
        let fp = p.footprint(p.stop_s);
        for lane in &road.lanes {
            assert!(lane.occupancy(&fp).is_none(), "{route:?} waits on lane {}", lane.name);
            // Its front is stop_gap from the road edge, which is (w − traffic width)/2 from the band.
            let gap = fp.gap(&lane.band);
            let expect = sc.ego[0].stop_gap + (sc.road.lane_width - sc.traffic.width) / 2.0;
            if lane.id == LaneId(0) {
                assert!(
                    close(gap, expect, 1e-9),
                    "{route:?}: {gap} m to the eastbound band, expected {expect}"
                );
            }
        }
    }
}

#[test]
fn conflict_intervals_agree_with_the_footprints() {
    for w in [3.0, 3.5, 4.0] {
        for route in [Route::SouthLeft, Route::SouthRight] {
            let sc = scenario(route, w);
            let (road, p) = path(&sc);
            let (radius, _, _) = expected(route, w, sc.road.exit_length);
            let turn_end = sc.road.approach_length + radius * FRAC_PI_2;
            let joined = if route == Route::SouthLeft { LaneId(1) } else { LaneId(0) };
            let path_end = p.curve.length() + p.length;
            for c in &p.conflicts {
                let lane = &road.lanes[c.lane.0 as usize];
                let on = |s: f64| lane.occupancy(&p.footprint(s)).is_some();
                let what = format!("w {w} {route:?} lane {}", lane.name);
                assert!(c.ego_enter > p.stop_s && c.ego_enter < c.ego_exit, "{what}: {c:?}");
                // The search steps 0.02 m: just before ego_enter the ego is not on the lane, at it, it is.
                assert!(on(c.ego_enter), "{what}: not on the lane at ego_enter");
                assert!(!on(c.ego_enter - 0.02), "{what}: already on the lane before ego_enter");
                // On the whole interval it covers the lane, within [lane_lo, lane_hi] (up to the
                // search's resolution: between two 0.02 m samples the span can poke out by
                // O(0.02²) at an extremum).
                let n = 400;
                for k in 0..=n {
                    let s = c.ego_enter + (c.ego_exit - c.ego_enter) * k as f64 / n as f64;
                    let (lo, hi) =
                        lane.occupancy(&p.footprint(s)).unwrap_or_else(|| panic!("{what}: off at {s}"));
                    assert!(
                        lo >= c.lane_lo - 1e-3 && hi <= c.lane_hi + 1e-3,
                        "{what}: [{lo}, {hi}] at {s} vs {c:?}"
                    );
                }
                if c.lane == joined {
                    // The lane it turns into: the cover never ends; the conflict ends when the
                    // ego's rear has finished the turn (front at turn end + ego length).
                    assert!(close(c.ego_exit, turn_end + p.length, 1e-9), "{what}: exit {}", c.ego_exit);
                    assert!(on(path_end) && on(c.ego_exit + 0.02));
                } else {
                    assert!(!on(c.ego_exit + 0.02), "{what}: still on the lane after ego_exit");
                }
            }
            // The lanes the ego never touches are not in the list.
            for lane in &road.lanes {
                if p.conflicts.iter().all(|c| c.lane != lane.id) {
                    let n = 2_000;
                    for k in 0..=n {
                        let s = p.stop_s + (path_end - p.stop_s) * k as f64 / n as f64;
                        assert!(
                            lane.occupancy(&p.footprint(s)).is_none(),
                            "w {w} {route:?}: on {} at {s}",
                            lane.name
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn main_road_lanes_follow_the_scenario() {
    let sc = scenario(Route::SouthLeft, 3.5);
    let road = Road::build(&sc);
    let a = sc.road.arm_length;
    assert_eq!(road.lanes.len(), 2);
    let (east, west) = (&road.lanes[0], &road.lanes[1]);
    assert_eq!((east.name, west.name), ("eastbound", "westbound"));
    assert_eq!((east.start, east.dir), (Vec2::new(-a, -1.75), Vec2::new(1.0, 0.0)));
    assert!(close(west.start.x, a, 1e-12) && close(west.start.y, 1.75, 1e-12));
    assert!(close(west.dir.x, -1.0, 1e-12) && west.dir.y.abs() < 1e-12);
    for l in [east, west] {
        assert_eq!(l.length, 2.0 * a);
        assert_eq!(l.speed_limit, sc.road.speed_limit);
        assert!(close(l.centre_s, a, 1e-9));
        // A vehicle is centred half its length behind its front bumper, on the lane's centre line.
        let pose = l.vehicle_pose(100.0, 5.0);
        assert!(close(l.along(pose.pos), 97.5, 1e-9));
        assert!(close(l.dir.cross(pose.pos - l.start), 0.0, 1e-9));
    }
}
