//! Main-road traffic under SUMO's IDM: no overlaps, speed bounds,
//! removal past the lane end, σ = 0 is the deterministic IDM step for step, SUMO's brake-light
//! rule, and traffic braking for an ego that is on its lane.

use junction::scenario::{BrakeLightSpec, Scenario};
use junction::study::play::world_for;
use junction::world::idm::{Idm, Leader};
use junction::world::road::EgoId;
use junction::world::traffic::{brakes, Vehicle, VehicleId};
use junction::world::World;
use std::collections::HashMap;

fn scenario(overrides: &[(&str, f64)]) -> Scenario {
    let mut o = toml::Table::new();
    for (k, v) in overrides {
        o.insert((*k).into(), toml::Value::Float(*v));
    }
    Scenario::load("t-junction-left").unwrap().with_overrides(o).unwrap()
}

/// Smallest net gap (leader rear − follower front) between consecutive vehicles on any lane.
fn min_lane_gap(w: &World) -> f64 {
    let len = w.scenario.traffic.length;
    let mut g = f64::INFINITY;
    for lane in &w.lanes {
        for p in lane.vehicles.windows(2) {
            g = g.min(p[0].pos - len - p[1].pos);
        }
    }
    g
}

fn check_speeds(w: &World) {
    let limit = w.scenario.road.speed_limit;
    let f = w.scenario.traffic.speed_factor;
    for lane in &w.lanes {
        for v in &lane.vehicles {
            assert!(v.speed >= 0.0, "step {}: vehicle {:?} at {} m/s", w.step, v.id, v.speed);
            assert!(v.speed <= v.v0, "step {}: vehicle {:?} at {} m/s > v0 {}", w.step, v.id, v.speed, v.v0);
            assert!(v.v0 >= limit * f.min && v.v0 <= limit * f.max, "v0 {} outside the factor range", v.v0);
        }
    }
}

#[test]
fn no_overlap_between_vehicles_in_free_flow() {
    // Egos wait at their stop lines (off the lanes), so this is traffic alone. Insertions keep
    // min_gap + v·τ and the IDM keeps at least its standstill gap min_gap (2.5 m): no vehicle
    // ever comes closer than that to the one ahead (measured minimum over these runs: ~8 m).
    for (density, imperfection) in [(0.05, 0.5), (0.1, 0.5), (0.2, 0.5), (0.3, 0.5), (0.3, 0.0), (0.3, 1.0)] {
        let sc = scenario(&[("traffic.density", density), ("traffic.imperfection", imperfection)]);
        let min_gap = sc.traffic.idm.min_gap;
        let mut w = world_for(sc, 7);
        let mut lowest = f64::INFINITY;
        let mut pairs = 0u64;
        for _ in 0..100_000 {
            w.step();
            lowest = lowest.min(min_lane_gap(&w));
            pairs += w.lanes.iter().map(|l| l.vehicles.len().saturating_sub(1) as u64).sum::<u64>();
            check_speeds(&w);
        }
        assert!(pairs > 100_000, "density {density}: the road should carry traffic ({pairs} pairs)");
        assert!(
            lowest >= min_gap,
            "density {density}, σ {imperfection}: a gap of {lowest} m < min_gap {min_gap} m"
        );
    }
}

#[test]
fn no_overlap_in_jams_behind_a_crawling_ego() {
    // An ego that crawls across both lanes at 0.1 m/s stops the traffic behind it into standing
    // queues of ~65 vehicles (a full 500 m lane). Queued vehicles stop at about min_gap: SUMO's
    // own reference run stops its follower 2.489 m behind a 2.5 m min gap, so 2.4 m is the bound.
    for density in [0.05, 0.3] {
        let mut sc = scenario(&[("traffic.density", density)]);
        sc.ego[0].target_speed = 0.1;
        let mut w = world_for(sc, 9);
        let mut lowest = f64::INFINITY;
        let mut stopped = 0u64;
        for k in 0..20_000 {
            if k == 1000 {
                w.egos[0].commit(0.5);
            }
            w.step();
            lowest = lowest.min(min_lane_gap(&w));
            stopped += w.lanes.iter().flat_map(|l| &l.vehicles).filter(|v| v.speed == 0.0).count() as u64;
            check_speeds(&w);
        }
        assert!(
            stopped > 500,
            "density {density}: expected standing queues, {stopped} stopped vehicle-steps"
        );
        assert!(lowest >= 2.4, "density {density}: a gap of {lowest} m in a queue");
    }
}

#[test]
fn vehicles_leave_past_the_lane_end_and_only_then() {
    let sc = scenario(&[("traffic.density", 0.3)]);
    let (len, dt) = (sc.traffic.length, sc.time.dt);
    let mut w = world_for(sc, 3);
    let lane_len: Vec<f64> = w.road.lanes.iter().map(|l| l.length).collect();
    assert_eq!(lane_len, vec![500.0, 500.0], "two lanes of 2 × arm_length");
    // id -> (lane, last seen position, v0)
    let mut last: HashMap<VehicleId, (usize, f64, f64)> = HashMap::new();
    let mut removed = 0;
    for _ in 0..50_000 {
        w.step();
        let mut now: HashMap<VehicleId, (usize, f64, f64)> = HashMap::new();
        for (i, lane) in w.lanes.iter().enumerate() {
            for v in &lane.vehicles {
                assert!(v.pos - len <= lane_len[i], "vehicle {:?} kept with its rear past the end", v.id);
                now.insert(v.id, (i, v.pos, v.v0));
            }
        }
        for (id, (lane, pos, v0)) in &last {
            if !now.contains_key(id) {
                // It went at this step: its rear was still on the lane before, and one step at
                // most v0 took it past the end.
                assert!(pos - len <= lane_len[*lane]);
                assert!(pos + v0 * dt - len > lane_len[*lane], "vehicle {id:?} vanished at {pos}");
                removed += 1;
            }
        }
        last = now;
    }
    assert!(removed > 5_000, "only {removed} vehicles reached the end");
}

/// Checks one step of the whole world against the model: every vehicle that was on the road
/// before the step has the speed `Idm::step` gives from the previous state (its leader being the
/// vehicle ahead of it then), moved by `v·dt`, with the brake light SUMO's rule gives. Returns
/// the number of vehicles checked and how many of them differed from the plain σ = 0 step.
fn check_step_against_idm(before: &World, after: &World, dawdle_max: f64) -> (usize, usize) {
    let idm = Idm::new(before.scenario.traffic.idm, before.scenario.time.dt);
    let (len, dt) = (before.scenario.traffic.length, before.scenario.time.dt);
    let rule = before.scenario.traffic.brake_light;
    let mut checked = 0;
    let mut differed = 0;
    for (lb, la) in before.lanes.iter().zip(&after.lanes) {
        for (i, v) in lb.vehicles.iter().enumerate() {
            let leader = (i > 0).then(|| {
                let l = &lb.vehicles[i - 1];
                Leader { gap: l.pos - len - v.pos, speed: l.speed }
            });
            let plain = idm.step(v.speed, v.v0, leader, 0.0);
            let Some(now) = la.vehicles.iter().find(|x| x.id == v.id) else { continue };
            checked += 1;
            if dawdle_max == 0.0 {
                assert_eq!(now.speed.to_bits(), plain.to_bits(), "vehicle {:?} at step {}", v.id, after.step);
            } else {
                // Dawdling lowers the model speed by up to dt·σ·min(v, a); the bounds are
                // monotone, so the step lands between the full dawdle and none.
                let lowest = idm.step(v.speed, v.v0, leader, dawdle_max);
                assert!(
                    now.speed <= plain && now.speed >= lowest,
                    "{} not in [{lowest}, {plain}]",
                    now.speed
                );
            }
            differed += (now.speed != plain) as usize;
            assert_eq!(now.pos, v.pos + now.speed * dt);
            assert_eq!(now.braking, brakes(&rule, dt, v.speed, now.speed));
            assert_eq!(now.v0, v.v0);
        }
    }
    (checked, differed)
}

#[test]
fn without_imperfection_every_vehicle_follows_the_deterministic_idm() {
    let sc = scenario(&[("traffic.density", 0.3), ("traffic.imperfection", 0.0)]);
    let mut w = world_for(sc, 17);
    let mut checked = 0;
    let mut braking_seen = 0;
    for _ in 0..20_000 {
        let before = w.clone();
        w.step();
        let (c, d) = check_step_against_idm(&before, &w, 0.0);
        assert_eq!(d, 0);
        checked += c;
        let lit = w.lanes.iter().flat_map(|l| &l.vehicles).filter(|v| v.braking).count();
        // No vehicle leaves the road braking in free flow, so the world's count is the lanes'.
        assert_eq!(w.braking as usize, lit);
        braking_seen += lit;
    }
    assert!(checked > 100_000, "{checked} vehicle-steps checked");
    assert!(braking_seen > 0, "platoons should make some followers brake");
}

#[test]
fn with_imperfection_speeds_dawdle_within_sigma() {
    let sigma = 0.5;
    let sc = scenario(&[("traffic.density", 0.3), ("traffic.imperfection", sigma)]);
    let mut w = world_for(sc, 17);
    let (mut checked, mut differed) = (0, 0);
    for _ in 0..5_000 {
        let before = w.clone();
        w.step();
        let (c, d) = check_step_against_idm(&before, &w, sigma);
        checked += c;
        differed += d;
    }
    // The dawdle draw r ~ U[0,1) is 0 with probability 0: almost every step differs from σ = 0.
    assert!(differed as f64 > 0.9 * checked as f64, "{differed} of {checked} differ from plain IDM");
}

#[test]
fn one_vehicle_on_an_empty_road_is_the_free_road_idm_step_by_step() {
    // Inserted standing (depart_speed_factor 0), the first vehicle on each lane has no leader:
    // its speeds must be the free-road IDM iterated by hand, bit for bit, until it leaves.
    let sc = scenario(&[
        ("traffic.density", 0.05),
        ("traffic.imperfection", 0.0),
        ("traffic.depart_speed_factor", 0.0),
    ]);
    let idm = Idm::new(sc.traffic.idm, sc.time.dt);
    let mut w = world_for(sc, 23);
    let mut hand: [Option<(VehicleId, f64, f64)>; 2] = [None, None];
    let mut done = [false, false];
    let mut steps = [0u32; 2];
    while !(done[0] && done[1]) {
        assert!(w.step < 100_000, "no vehicle came and went");
        w.step();
        for (i, lane) in w.lanes.iter().enumerate() {
            if done[i] {
                continue;
            }
            match hand[i] {
                None => {
                    if let Some(v) = lane.vehicles.first() {
                        assert_eq!(v.speed, 0.0, "inserted standing");
                        hand[i] = Some((v.id, v.speed, v.v0));
                    }
                }
                Some((id, speed, v0)) => match lane.vehicles.first().filter(|v| v.id == id) {
                    Some(v) => {
                        let expect = idm.step(speed, v0, None, 0.0);
                        assert_eq!(v.speed.to_bits(), expect.to_bits(), "lane {i} step {}", steps[i]);
                        hand[i] = Some((id, expect, v0));
                        steps[i] += 1;
                    }
                    None => done[i] = true,
                },
            }
        }
    }
    // 500 m from a standstill takes well over 100 steps at ≤ 2.6 m/s² and ≤ v0.
    assert!(steps.iter().all(|&n| n > 100), "{steps:?}");
}

fn sumo_rule() -> BrakeLightSpec {
    BrakeLightSpec { base: 0.05, per_speed: 0.005, when_stopped: true }
}

#[test]
fn brake_light_rule_on_hand_computed_cases() {
    let rule = sumo_rule();
    // v = 10 m/s, dt 0.2: threshold 0.2·(0.05 + 0.05)·10 = 0.2 m/s.
    assert!(brakes(&rule, 0.2, 10.0, 9.79));
    assert!(!brakes(&rule, 0.2, 10.0, 9.81));
    // v = 13.4 m/s: threshold 0.2·(0.05 + 0.067)·13.4 = 0.31356 m/s.
    assert!(brakes(&rule, 0.2, 13.4, 13.4 - 0.314));
    assert!(!brakes(&rule, 0.2, 13.4, 13.4 - 0.313));
    // v = 2 m/s: threshold 0.2·(0.05 + 0.01)·2 = 0.024 m/s.
    assert!(brakes(&rule, 0.2, 2.0, 1.975));
    assert!(!brakes(&rule, 0.2, 2.0, 1.977));
    // dt scales the threshold: at dt 0.1, v = 10: 0.1 m/s.
    assert!(brakes(&rule, 0.1, 10.0, 9.89));
    assert!(!brakes(&rule, 0.1, 10.0, 9.91));
    // Holding or gaining speed never lights up while moving.
    assert!(!brakes(&rule, 0.2, 10.0, 10.0));
    assert!(!brakes(&rule, 0.2, 10.0, 10.5));
    // Standing still counts as braking (SUMO keeps the lights on when stopped) …
    assert!(brakes(&rule, 0.2, 0.0, 0.0));
    assert!(brakes(&rule, 0.2, 0.05, 0.0));
    // … unless switched off; a real drop to 0 still counts.
    let off = BrakeLightSpec { when_stopped: false, ..rule };
    assert!(!brakes(&off, 0.2, 0.0, 0.0));
    assert!(brakes(&off, 0.2, 0.5, 0.0));
    // Pulling away from a standstill is not braking.
    assert!(!brakes(&rule, 0.2, 0.0, 0.52));
}

#[test]
fn brake_light_parameters_are_the_scenarios() {
    // base and per_speed enter the threshold as dt·(base + per_speed·v)·v.
    let wide = BrakeLightSpec { base: 0.5, per_speed: 0.0, when_stopped: true };
    assert!(!brakes(&wide, 0.2, 10.0, 9.1)); // threshold 1.0
    assert!(brakes(&wide, 0.2, 10.0, 8.9));
    let speedy = BrakeLightSpec { base: 0.0, per_speed: 0.1, when_stopped: true };
    assert!(!brakes(&speedy, 0.2, 10.0, 8.1)); // threshold 0.2·0.1·10·10 = 2.0
    assert!(brakes(&speedy, 0.2, 10.0, 7.9));
}

/// A world with no emission, σ = 0 and one vehicle placed by hand on `lane` at `pos`, 13.4 m/s.
fn one_car(lane: usize, pos: f64) -> World {
    let sc = scenario(&[("traffic.density", 0.0), ("traffic.imperfection", 0.0)]);
    let mut w = world_for(sc, 1);
    w.lanes[lane].vehicles.push(Vehicle { id: VehicleId(1000), pos, speed: 13.4, v0: 13.4, braking: false });
    w
}

/// Steps after a go at 1.5 m/s² until the ego's footprint is first on `lane`, and its rear
/// there (the ego is not affected by traffic, so an empty road tells).
fn ego_entry(lane: usize) -> (u64, f64) {
    let mut w = world_for(scenario(&[("traffic.density", 0.0)]), 1);
    w.egos[0].commit(1.5);
    loop {
        w.step();
        if let Some((rear, _)) = w.road.lanes[lane].occupancy(&w.ego_footprint(EgoId(0))) {
            return (w.step, rear);
        }
        assert!(w.step < 1000);
    }
}

fn w_target_speed() -> f64 {
    scenario(&[]).ego[0].target_speed
}

struct Trace {
    speed: Vec<f64>,
    braking: Vec<bool>,
    ego_on_lane: Vec<bool>,
    collided: bool,
    min_gap: f64,
}

fn trace(mut w: World, lane: usize, commit: bool, steps: usize) -> Trace {
    if commit {
        w.egos[0].commit(1.5);
    }
    let mut t = Trace {
        speed: vec![],
        braking: vec![],
        ego_on_lane: vec![],
        collided: false,
        min_gap: f64::INFINITY,
    };
    for _ in 0..steps {
        w.step();
        let v = w.lanes[lane].vehicles[0];
        assert_eq!(w.braking, v.braking as u32);
        t.speed.push(v.speed);
        t.braking.push(v.braking);
        t.ego_on_lane.push(w.road.lanes[lane].occupancy(&w.ego_footprint(EgoId(0))).is_some());
        t.collided |= w.truth[0].collided;
        t.min_gap = t.min_gap.min(w.truth[0].min_gap);
    }
    t
}

#[test]
fn traffic_brakes_for_an_ego_on_its_lane() {
    // The ego goes at 1.5 m/s²; a car at 13.4 m/s is placed so that it is 30 m short of the ego's
    // rear when the ego's footprint first covers its lane. 30 m is inside the IDM's desired gap to
    // a standing obstacle (2.5 + 13.4·1 + 13.4²/(2·√(2.6·4.5)) ≈ 42 m), so it must brake, and well
    // beyond its emergency stopping distance (~9 m + one step of 2.68 m), so it can.
    for lane in [0, 1] {
        let (k, rear) = ego_entry(lane);
        let start = rear - 30.0 - k as f64 * 13.4 * 0.2;
        let t = trace(one_car(lane, start), lane, true, 100);
        let k = k as usize - 1; // index of the step after which the ego is first on the lane
        assert!(t.ego_on_lane[k] && !t.ego_on_lane[k - 1]);
        // Free flow up to and including that step (everyone moves from the previous state).
        assert!(t.speed[..=k].iter().all(|&v| v == 13.4), "lane {lane}: slowed before the ego came");
        assert!(t.braking[..=k].iter().all(|&b| !b));
        // The next step it reacts: brake light on, speed down by more than the rule's threshold.
        assert!(t.braking[k + 1], "lane {lane}: no brake light the step after the ego entered");
        assert!(13.4 - t.speed[k + 1] > 0.2 * (0.05 + 0.005 * 13.4) * 13.4);
        let lowest = t.speed.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(lowest < 10.0, "lane {lane}: lowest speed {lowest}");
        // Its brake light stays on for several steps while the ego is in its way.
        let lit_with_ego = (1..t.speed.len()).filter(|&i| t.braking[i] && t.ego_on_lane[i - 1]).count();
        assert!(lit_with_ego >= 3, "lane {lane}: braked in {lit_with_ego} steps with the ego on the lane");
        assert!(!t.collided, "lane {lane}: collision");
        assert!(t.min_gap > 0.0);
        let last = *t.speed.last().unwrap();
        if lane == 0 {
            // The ego crosses the eastbound lane and leaves it: the car drives on.
            assert!(last > 13.0, "lane {lane}: did not recover ({last} m/s)");
        } else {
            // The ego joins the westbound lane ahead of the car and drives on at its 8 m/s
            // target speed: the car follows it.
            let target = w_target_speed();
            assert!(last < 13.4 - 1.0 && last > target - 2.0, "lane {lane}: {last} m/s behind the ego");
        }

        // Without the go, the same car never brakes.
        let control = trace(one_car(lane, start), lane, false, 100);
        assert!(control.speed.iter().all(|&v| v == 13.4) && control.braking.iter().all(|&b| !b));
    }
}

#[test]
fn traffic_brakes_up_to_the_emergency_deceleration_without_touching_the_ego() {
    // 15 m short of the ego at its entry: beyond the comfortable decel (4.5 m/s² would need
    // ~20 m + 2.68 m) but inside the emergency one (9 m/s²: 13.4·(13.4/1.8)·0.2/2 ≈ 8.7 m after a
    // step of 2.68 m). The car must brake harder than b·dt per step, never harder than b_e·dt,
    // and not touch the ego.
    let (k, rear) = ego_entry(0);
    let start = rear - 15.0 - k as f64 * 13.4 * 0.2;
    let t = trace(one_car(0, start), 0, true, 100);
    let drops: Vec<f64> = std::iter::once(13.4)
        .chain(t.speed.iter().cloned())
        .collect::<Vec<_>>()
        .windows(2)
        .map(|w| w[0] - w[1])
        .collect();
    let hardest = drops.iter().cloned().fold(0.0, f64::max);
    assert!(hardest > 4.5 * 0.2 + 1e-9, "hardest drop {hardest} m/s per step: not an emergency");
    assert!(hardest <= 9.0 * 0.2 + 1e-9, "hardest drop {hardest} beyond the emergency decel");
    // It nearly stops (the ego clears the lane before it has to stand).
    let lowest = t.speed.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(lowest < 2.0, "lowest speed {lowest}");
    assert!(!t.collided && t.min_gap > 0.0, "collision (min gap {})", t.min_gap);
}

#[test]
fn a_car_that_has_passed_the_ego_does_not_brake_for_it() {
    // Placed so that its rear is already past the ego when the ego reaches the lane.
    let (k, rear) = ego_entry(0);
    let start = rear + 5.0 + 5.0 - k as f64 * 13.4 * 0.2;
    let t = trace(one_car(0, start), 0, true, 60);
    assert!(t.speed.iter().all(|&v| v == 13.4) && t.braking.iter().all(|&b| !b));
    assert!(!t.collided);
}

#[test]
fn an_ego_on_the_other_lane_is_not_an_obstacle() {
    // The right turn only enters the eastbound lane: a westbound car must not react to it.
    let mut sc = scenario(&[("traffic.density", 0.0), ("traffic.imperfection", 0.0)]);
    sc.ego[0].route = junction::scenario::Route::SouthRight;
    let mut w = world_for(sc, 1);
    w.lanes[1].vehicles.push(Vehicle { id: VehicleId(7), pos: 200.0, speed: 13.4, v0: 13.4, braking: false });
    let t = trace(w, 1, true, 80);
    assert!(t.ego_on_lane.iter().all(|&b| !b));
    assert!(t.speed.iter().all(|&v| v == 13.4));
}
