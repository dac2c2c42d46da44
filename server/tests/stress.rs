//! The stress knobs (issue 29; docs/scenarios.md, docs/safety.md "When the assumptions break"):
//! a hand-built scene per knob in which it must act, and every knob at its off value leaving the
//! default scenario's episodes bit-identical.

use junction::env::{Env, Moment};
use junction::scenario::Scenario;
use junction::study::play::{play_episode_with, world_for, Policy, PolicyKind};
use junction::world::road::LaneId;
use junction::world::traffic::{Vehicle, VehicleId};
use junction::world::World;

/// The paper's scenario with dotted-key overrides given as TOML text (`key = value` lines).
fn scenario(overrides: &str) -> Scenario {
    let o: toml::Table = overrides.parse().unwrap();
    let mut flat = toml::Table::new();
    for (k, v) in o {
        flat.insert(k, v);
    }
    Scenario::load("t-junction-left").unwrap().with_overrides(flat).unwrap()
}

/// Buildings on the stem's two corners, 1.5 m back from the kerbs (the main road's edge is at
/// y = −3.5 m, the stem's at x = ±3.5 m): the layout of docs/safety.md's grid.
const CORNERS: &str =
    "[[[-100, -5], [-5, -5], [-5, -100], [-100, -100]], [[5, -5], [100, -5], [100, -100], [5, -100]]]";

/// An env whose road holds only `vehicles` (lane, centre's distance from the junction centre
/// along the lane: negative before it, speed), at world step `step`.
fn scene(env: &mut Env, vehicles: &[(u16, f64, f64)], step: u64) {
    let len = env.world.scenario.traffic.length;
    for lane in &mut env.world.lanes {
        lane.vehicles.clear();
        lane.pending = 0;
    }
    for (i, &(lane, along, speed)) in vehicles.iter().enumerate() {
        let centre_s = env.world.road.lanes[lane as usize].centre_s;
        env.world.lanes[lane as usize].vehicles.push(Vehicle {
            id: VehicleId(i as u32),
            pos: centre_s + along + len / 2.0,
            speed,
            v0: speed,
            braking: false,
        });
    }
    env.world.step = step;
}

fn tracked(env: &Env, lane: u16, vehicle: u32) -> bool {
    env.sensors[0].tracks.iter().any(|t| t.lane == LaneId(lane) && t.vehicle == VehicleId(vehicle))
}

#[test]
fn a_vehicle_behind_an_occluder_is_not_observed_and_its_track_is_dropped() {
    let mut open = Env::new(scenario("")).unwrap();
    let mut walled = Env::new(scenario(&format!("\"sensing.occluders\" = {CORNERS}"))).unwrap();
    for env in [&mut open, &mut walled] {
        env.sensors[0].reset();
        // From the ego's front at its stop line (y = −6.5 m, between the buildings), vehicle 0,
        // 60 m west on the near lane, is behind the south-west building; vehicle 1, 10 m west,
        // and vehicle 2, 15 m east on the far lane, are in sight past the corners; vehicle 3,
        // 60 m east on the far lane, is behind the south-east one.
        scene(env, &[(0, -60.0, 13.4), (0, -10.0, 13.4), (1, 15.0, 13.4), (1, 60.0, 13.4)], 100);
        env.sensors[0].observe(&env.world);
    }
    assert!((0..4).all(|v| tracked(&open, [0, 0, 1, 1][v as usize], v)));
    assert!(!tracked(&walled, 0, 0) && !tracked(&walled, 1, 3), "a vehicle behind a building was observed");
    assert!(tracked(&walled, 0, 1) && tracked(&walled, 1, 2), "vehicles in sight were not observed");

    // A tracked vehicle that moves behind the building loses its track, as one leaving the range
    // does today (point 3 of the issue, keeping it, is not done).
    scene(&mut walled, &[(0, -15.0, 13.4)], 101);
    walled.sensors[0].observe(&walled.world);
    assert!(tracked(&walled, 0, 0));
    scene(&mut walled, &[(0, -40.0, 13.4)], 102);
    walled.sensors[0].observe(&walled.world);
    assert!(!tracked(&walled, 0, 0), "the track of a vehicle gone behind the building was kept");
}

#[test]
fn a_missed_detection_drops_the_vehicle_from_that_steps_detections() {
    let p = 0.8;
    let mut env = Env::new(scenario(&format!("\"sensing.p_detect\" = {p}"))).unwrap();
    env.sensors[0].reset();
    let vehicles: Vec<(u16, f64, f64)> =
        (0..20).map(|i| ((i % 2) as u16, -190.0 + 19.0 * i as f64, 0.0)).collect();
    let (mut seen, mut missed, mut restarted) = (0u32, 0u32, 0u32);
    let mut was_tracked = vec![false; vehicles.len()];
    for step in 0..500 {
        scene(&mut env, &vehicles, step);
        env.sensors[0].observe(&env.world);
        for (i, &(lane, _, _)) in vehicles.iter().enumerate() {
            let t = env.sensors[0].tracks.iter().find(|t| t.lane == LaneId(lane) && t.vehicle.0 == i as u32);
            match t {
                Some(t) => {
                    seen += 1;
                    // After a miss the vehicle is a new track: the old one did not survive it.
                    if !was_tracked[i] && step > 0 {
                        assert_eq!(t.age, 0, "a track survived a missed detection");
                        restarted += 1;
                    }
                }
                None => missed += 1,
            }
            was_tracked[i] = t.is_some();
        }
    }
    let rate = seen as f64 / (seen + missed) as f64;
    // 10,000 vehicle-steps: p ± 0.012 is more than three standard deviations.
    assert!((rate - p).abs() < 0.012, "detected {rate} of vehicle-steps, p_detect {p}");
    assert!(restarted > 1_000, "{restarted}");

    // At p_detect = 1 every vehicle in range is detected at every step.
    let mut all = Env::new(scenario("\"sensing.p_detect\" = 1.0")).unwrap();
    for step in 0..50 {
        scene(&mut all, &vehicles, step);
        all.sensors[0].observe(&all.world);
        assert_eq!(all.sensors[0].tracks.len(), vehicles.len());
    }
}

#[test]
fn false_detections_appear_at_the_stated_rate_within_range_and_never_continue_a_track() {
    let rate = 2.0;
    let mut env = Env::new(scenario(&format!("\"sensing.clutter\" = {rate}"))).unwrap();
    env.sensors[0].reset();
    let range = env.world.scenario.sensing.range;
    let mut total = 0usize;
    let steps = 2_000;
    for step in 0..steps {
        scene(&mut env, &[], step);
        env.sensors[0].observe(&env.world);
        for t in &env.sensors[0].tracks {
            assert_eq!(t.age, 0, "a false detection continued a track");
            let lane = &env.world.road.lanes[t.lane.0 as usize];
            let along = lane.dir.dot(t.position() - lane.start) - lane.centre_s;
            assert!(along.abs() <= range + 1e-9, "a false detection {along} m out");
        }
        total += env.sensors[0].tracks.len();
    }
    let mean = total as f64 / steps as f64;
    // Poisson(2) over 2,000 steps: the mean's standard deviation is 0.032.
    assert!((mean - rate).abs() < 0.13, "{mean} false detections per step, asked for {rate}");
}

#[test]
fn a_late_detection_is_late_by_exactly_the_latency() {
    let latency_steps = 3u64;
    let sc = scenario(&format!("\"sensing.latency\" = {}\n\"sensing.position_noise\" = 0.0", 0.2 * 3.0));
    assert_eq!(sc.sensing.latency_steps(sc.time.dt), latency_steps);
    let mut late = Env::new(sc).unwrap();
    let mut now = Env::new(scenario("\"sensing.position_noise\" = 0.0")).unwrap();
    let along = |k: u64| -100.0 + 13.4 * 0.2 * k as f64;
    let mut positions = Vec::new();
    for env in [&mut late, &mut now] {
        env.sensors[0].reset();
    }
    for k in 0..10u64 {
        for env in [&mut late, &mut now] {
            scene(env, &[(0, along(k), 13.4)], 500 + k);
            env.sensors[0].observe(&env.world);
        }
        assert!(tracked(&now, 0, 0));
        // Nothing is delivered before the first detection is `latency` steps old.
        assert_eq!(tracked(&late, 0, 0), k >= latency_steps, "step {k}");
        if k >= latency_steps {
            let t = late.sensors[0].tracks[0];
            // The track's first (and, without noise, exact) position is the vehicle's centre
            // `latency` steps before: the one the undelayed sensor measured then.
            if t.age == 0 {
                assert_eq!(t.position(), positions[(k - latency_steps) as usize]);
            }
            assert_eq!(t.age as u64, k - latency_steps);
        }
        positions.push(now.sensors[0].tracks.iter().find(|t| t.age == k as u32).unwrap().position());
    }
    // After a reset the delay line starts empty again.
    late.sensors[0].reset();
    scene(&mut late, &[(0, along(0), 13.4)], 600);
    late.sensors[0].observe(&late.world);
    assert!(!tracked(&late, 0, 0));
}

/// Every vehicle the world inserts or places in `steps` steps of `w`: (id, speed factor).
fn factors(w: &mut World, steps: u64) -> Vec<(u32, f64)> {
    let limit = w.scenario.road.speed_limit;
    let mut seen = std::collections::BTreeMap::new();
    for _ in 0..steps {
        w.step();
        for lane in &w.lanes {
            for v in &lane.vehicles {
                seen.insert(v.id.0, v.v0 / limit);
            }
        }
    }
    seen.into_iter().collect()
}

#[test]
fn speeders_above_the_phantoms_speed_exist_in_the_draw_at_their_share() {
    let share = 0.1;
    let sc = scenario(&format!("\"traffic.speeders.share\" = {share}\n\"traffic.density\" = 0.5"));
    let (lo, hi) = (sc.traffic.speeders.min, sc.traffic.speeders.max);
    assert!(lo > 1.4, "the default speeders are not faster than the phantom (1.4 × the limit)");
    let seed = 7;
    let mut w = world_for(sc, seed);
    let drawn = factors(&mut w, 20_000);
    let speeders: Vec<_> = drawn.iter().filter(|(_, f)| *f > 1.4).collect();
    let got = speeders.len() as f64 / drawn.len() as f64;
    // About 4,000 vehicles: the share's standard deviation is under 0.005.
    assert!(drawn.len() > 3_000, "{}", drawn.len());
    assert!((got - share).abs() < 0.02, "{got} of {} vehicles above 1.4, asked for {share}", drawn.len());
    for &(id, f) in &drawn {
        let is = w.params.drivers.is_speeder(seed, id);
        assert_eq!(is, (lo..=hi).contains(&f), "vehicle {id}: factor {f}, speeder {is}");
    }
    // Uniform on [min, max]: the mean is in the middle.
    let mean = speeders.iter().map(|(_, f)| f).sum::<f64>() / speeders.len() as f64;
    assert!((mean - (lo + hi) / 2.0).abs() < 0.02, "{mean}");

    // Off, the same seed's draw has none above 1.4 (the normal(1, 0.1) reaches it at 4σ).
    let mut off = world_for(scenario("\"traffic.density\" = 0.5"), seed);
    let none = factors(&mut off, 20_000);
    assert!(none.iter().filter(|(_, f)| *f > 1.4).count() <= 1);
}

/// A vehicle `gap0` m behind an ego that stands across the near lane, at 13.4 m/s; its speed
/// and gap over `steps` steps.
fn approach(non_yielding: f64, gap0: f64, steps: usize) -> Vec<(f64, f64)> {
    let sc = scenario(&format!(
        "\"traffic.non_yielding\" = {non_yielding}\n\"traffic.density\" = 0.0\n\"traffic.imperfection\" = 0.0"
    ));
    let mut w = world_for(sc, 3);
    // The ego's front 24 m along its path: its footprint covers the near (eastbound) lane.
    w.egos[0].s = 24.0;
    w.step();
    let lane = &w.road.lanes[0];
    let fp = w.road.paths[0].footprint(24.0);
    let (rear, _) = lane.occupancy(&fp).expect("the ego stands on the near lane");
    w.lanes[0].vehicles.push(Vehicle {
        id: VehicleId(0),
        pos: rear - gap0,
        speed: 13.4,
        v0: 13.4,
        braking: false,
    });
    (0..steps)
        .map(|_| {
            w.step();
            let v = w.lanes[0].vehicles[0];
            (v.speed, rear - v.pos)
        })
        .collect()
}

#[test]
fn a_non_yielding_driver_does_not_brake_for_the_ego_until_only_physics_could_stop_it() {
    let dt = 0.2;
    let b = scenario("").traffic.idm.emergency_decel;
    let yielding = approach(0.0, 60.0, 30);
    let ignoring = approach(1.0, 60.0, 30);
    // The yielding driver brakes for the standing ego from the first steps (IDM).
    assert!(yielding[2].0 < 13.3, "a yielding driver did not brake: {:?}", &yielding[..3]);
    // The non-yielding one keeps its speed while its gap exceeds its emergency stopping
    // distance plus a step of travel ...
    let stop = |v: f64| v * dt + v * v / (2.0 * b);
    let mut prev = (13.4, 60.0);
    let mut braked_at = None;
    for (k, &(v, gap)) in ignoring.iter().enumerate() {
        if prev.1 > stop(prev.0) {
            assert_eq!(v, prev.0, "braked at a gap of {} m, stopping distance {} m", prev.1, stop(prev.0));
        } else {
            // ... and brakes at once, hard, when it is within it (after which, outside it again,
            // it would speed up: it brakes only as physics demands).
            assert!(v < prev.0 - 0.5 * b * dt, "no hard braking at a gap of {} m", prev.1);
            braked_at = Some(k);
            break;
        }
        prev = (v, gap);
    }
    let k = braked_at.expect("the non-yielding driver never braked");
    // By then the yielding driver had slowed well down and kept far more room.
    assert!(
        yielding[k].0 < ignoring[k].0 - 2.0 && yielding[k].1 > ignoring[k].1 + 5.0,
        "{:?} vs {:?}",
        yielding[k],
        ignoring[k]
    );
    // The share: at 0.3 about that share of a stream of drivers ignore the ego.
    let sc = scenario("\"traffic.non_yielding\" = 0.3");
    let w = world_for(sc, 11);
    let n = (0..10_000).filter(|&id| !w.params.drivers.yields(11, id)).count();
    assert!((n as f64 / 1e4 - 0.3).abs() < 0.015, "{n} of 10,000");
}

/// Every world step of `episodes` episodes of `sc` with the random policy: the world's vehicles
/// and egos, and the first ego's tracks, as bits.
fn episodes(sc: Scenario, episodes: u64) -> Vec<u64> {
    let mut env = Env::new(sc).unwrap();
    let policy = Policy { kind: PolicyKind::Random, go_action: 1 };
    let mut out = Vec::new();
    for seed in 0..episodes {
        play_episode_with(
            &mut env,
            &policy,
            seed,
            |_| {},
            |e, m| {
                if matches!(m, Moment::World | Moment::Reset) {
                    out.push(e.world.step);
                    for lane in &e.world.lanes {
                        for v in &lane.vehicles {
                            out.extend([v.id.0 as u64, v.pos.to_bits(), v.speed.to_bits(), v.v0.to_bits()]);
                        }
                    }
                    for eg in &e.world.egos {
                        out.extend([eg.s.to_bits(), eg.speed.to_bits()]);
                    }
                    for s in &e.sensors {
                        for t in &s.tracks {
                            let (p, v) = (t.position(), t.velocity());
                            out.extend([
                                t.vehicle.0 as u64,
                                p.x.to_bits(),
                                p.y.to_bits(),
                                v.x.to_bits(),
                                v.y.to_bits(),
                            ]);
                        }
                    }
                    out.extend(e.observations().iter().map(|x| x.to_bits() as u64));
                }
            },
        )
        .unwrap();
    }
    out
}

#[test]
fn every_knob_off_leaves_the_default_episodes_bit_identical() {
    let base = episodes(scenario("\"traffic.density\" = 0.2"), 12);
    assert!(base.len() > 10_000, "vacuous: {}", base.len());
    // Each knob at its off value, where a knob has parameters of its own those changed (the
    // speeders' distribution, an occluder where it hides nothing: far north of the road).
    for off in [
        "\"sensing.p_detect\" = 1.0",
        "\"sensing.clutter\" = 0.0",
        "\"sensing.latency\" = 0.0",
        "\"sensing.occluders\" = [[[-50, 150], [50, 150], [50, 160], [-50, 160]]]",
        "\"traffic.speeders.share\" = 0.0\n\"traffic.speeders.min\" = 3.0\n\"traffic.speeders.max\" = 4.0",
        "\"traffic.non_yielding\" = 0.0",
    ] {
        let got = episodes(scenario(&format!("\"traffic.density\" = 0.2\n{off}")), 12);
        assert!(got == base, "{off} changed the default episodes");
    }
    // Not vacuous: each knob on changes them.
    let corners = format!("\"sensing.occluders\" = {CORNERS}");
    for on in [
        "\"sensing.p_detect\" = 0.9",
        "\"sensing.clutter\" = 0.5",
        "\"sensing.latency\" = 0.2",
        corners.as_str(),
        "\"traffic.speeders.share\" = 0.2",
        "\"traffic.non_yielding\" = 0.5",
    ] {
        let got = episodes(scenario(&format!("\"traffic.density\" = 0.2\n{on}")), 12);
        assert!(got != base, "{on} did not change the episodes");
    }
}

#[test]
fn bad_knob_values_are_refused_naming_the_field() {
    for (over, needle) in [
        ("\"sensing.p_detect\" = 1.5", "sensing.p_detect = 1.5: must be in [0, 1]"),
        ("\"sensing.clutter\" = -1", "sensing.clutter = -1"),
        ("\"sensing.latency\" = 0.3", "sensing.latency = 0.3: must be a whole number of time.dt"),
        ("\"sensing.latency\" = 20", "sensing.latency = 20: must be in [0, 5]"),
        ("\"sensing.occluders\" = [[[0, 0], [1, 1]]]", "sensing.occluders[0]: 2 corners"),
        ("\"sensing.occluders\" = [[[0, 0], [1, 1], [\"a\", 2]]]", "sensing.occluders"),
        ("\"traffic.speeders.share\" = 2", "traffic.speeders.share = 2"),
        ("\"traffic.speeders.min\" = 1.8\n\"traffic.speeders.max\" = 1.6", "traffic.speeders.max = 1.6"),
        ("\"traffic.non_yielding\" = -0.1", "traffic.non_yielding = -0.1"),
    ] {
        let o: toml::Table = over.parse().unwrap();
        let err = Scenario::load("t-junction-left").unwrap().with_overrides(o).unwrap_err().to_string();
        assert!(err.contains(needle), "{over}: {err}");
    }
}
