//! The stress knobs (issue 29; docs/scenarios.md, docs/safety.md "When the assumptions break"):
//! a hand-built scene per knob in which it must act, and every knob at its off value leaving the
//! default scenario's episodes bit-identical. The same for their fixes (docs/safety.md §8.1,
//! "Fixes"): `sensing.coast_steps`, `sensing.compensate_latency` and `shield.occlusion_phantoms`.

use junction::env::{Env, Moment};
use junction::scenario::Scenario;
use junction::study::play::{play_episode_with, world_for, Policy, PolicyKind};
use junction::world::geometry::Vec2;
use junction::world::road::{EgoId, LaneId};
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
    // does (with `sensing.coast_steps` at its default, 0: the coasting tests below keep it).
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

/// The true centre of vehicle 0 when `scene` put it `along` m along lane `lane`.
fn centre(env: &Env, lane: u16, along: f64) -> Vec2 {
    let l = &env.world.road.lanes[lane as usize];
    l.start + l.dir.scale(l.centre_s + along)
}

#[test]
fn a_missed_vehicle_keeps_a_coasting_track_that_the_shield_still_masks_a_go_for() {
    // No noise and a vehicle at the speed limit, the tracks' prior: every estimate is exact, so
    // a coasting track's position can be compared with v·k·dt to rounding.
    let coast = 3u16;
    let knobs = "\"sensing.p_detect\" = 0.5\n\"sensing.position_noise\" = 0.0";
    let mut off = Env::new(scenario(knobs)).unwrap();
    let mut on = Env::new(scenario(&format!("{knobs}\n\"sensing.coast_steps\" = {coast}"))).unwrap();
    let (v, dt) = (13.4, 0.2);
    let along = |k: u64| -150.0 + v * dt * k as f64;
    // The shield masks every go for a vehicle this close on the near lane, and offers one on
    // an empty road (the phantom for unseen traffic, moved in by `coast` steps, still allows
    // one).
    let window = -42.0..-30.0;
    let (mut coasted, mut masked, mut dropped) = (0, 0, 0);
    for base in (0..40u64).map(|b| 1_000 * b) {
        for env in [&mut off, &mut on] {
            env.sensors[0].reset();
        }
        // The last step vehicle 0 was detected, and its track's position then.
        let mut last: Option<(u64, Vec2)> = None;
        for k in 0..60u64 {
            for env in [&mut off, &mut on] {
                scene(env, &[(0, along(k), v)], base + k);
                env.sensors[0].observe(&env.world);
            }
            let t_off = off.sensors[0].tracks.iter().find(|t| t.vehicle == VehicleId(0)).copied();
            let t_on = on.sensors[0].tracks.iter().find(|t| t.vehicle == VehicleId(0)).copied();
            // The same detections in both (the fix draws nothing): detected exactly where the
            // sensor without coasting has a track and the one with it has an updated one.
            let detected = t_off.is_some();
            assert_eq!(detected, t_on.is_some_and(|t| t.missed == 0), "base {base}, step {k}");
            if detected {
                last = Some((k, t_on.unwrap().position()));
                continue;
            }
            let Some((k0, p0)) = last else { continue };
            let missed = k - k0;
            match t_on {
                Some(t) => {
                    assert!(missed <= coast as u64, "a track coasted {missed} steps, at most {coast}");
                    assert_eq!(t.missed as u64, missed);
                    // Predicted forward, not updated: advanced by v·k·dt along the lane, where
                    // the vehicle is.
                    let expect = p0 + on.world.road.lanes[0].dir.scale(v * dt * missed as f64);
                    let now = centre(&on, 0, along(k));
                    assert!((t.position() - expect).norm() < 1e-6, "{:?} vs {:?}", t.position(), expect);
                    assert!((t.position() - now).norm() < 1e-6);
                    assert!((t.staleness(dt) - dt * missed as f64).abs() < 1e-12);
                    coasted += 1;
                    if window.contains(&along(k)) {
                        // Without the fix the vehicle has no track and the shield offers a go
                        // into its path; with it, the coasting track masks every go, and the
                        // same shield with no track would offer one.
                        assert!(off.decide(EgoId(0)).any_go(), "base {base}, step {k}");
                        assert!(!on.decide(EgoId(0)).any_go(), "base {base}, step {k}");
                        assert!(on.shield.decide(&on.world, EgoId(0), &[]).any_go());
                        masked += 1;
                    }
                }
                None => {
                    // Dropped after `coast` misses in a row.
                    assert!(missed > coast as u64, "dropped after {missed} misses");
                    dropped += 1;
                }
            }
        }
    }
    assert!(
        coasted > 100 && masked > 5 && dropped > 5,
        "{coasted} coasted, {masked} masked, {dropped} dropped"
    );
}

#[test]
fn a_coasting_track_predicted_past_the_sensed_stretch_is_dropped() {
    let mut env =
        Env::new(scenario("\"sensing.coast_steps\" = 10\n\"sensing.position_noise\" = 0.0")).unwrap();
    env.sensors[0].reset();
    let range = env.world.scenario.sensing.range;
    // Detected 1 m short of the range's far end, then gone (left the road): kept while its
    // prediction is within the range, then dropped.
    scene(&mut env, &[(0, range - 1.0, 13.4)], 10);
    env.sensors[0].observe(&env.world);
    assert!(tracked(&env, 0, 0));
    scene(&mut env, &[], 11);
    env.sensors[0].observe(&env.world);
    assert!(!tracked(&env, 0, 0), "a track predicted {} m past the range was kept", 13.4 * 0.2 - 1.0);
    // The same vehicle 100 m from the junction coasts.
    scene(&mut env, &[(0, 100.0, 13.4)], 12);
    env.sensors[0].observe(&env.world);
    scene(&mut env, &[], 13);
    env.sensors[0].observe(&env.world);
    assert!(tracked(&env, 0, 0));
}

#[test]
fn a_late_detection_compensated_lands_where_the_vehicle_is_now() {
    let (v, dt, latency_steps) = (13.4, 0.2, 3u64);
    let latency = dt * latency_steps as f64;
    let knobs = format!("\"sensing.latency\" = {latency}\n\"sensing.position_noise\" = 0.0");
    let mut late = Env::new(scenario(&knobs)).unwrap();
    let mut comp = Env::new(scenario(&format!("{knobs}\n\"sensing.compensate_latency\" = true"))).unwrap();
    let along = |k: u64| -150.0 + v * dt * k as f64;
    for env in [&mut late, &mut comp] {
        env.sensors[0].reset();
    }
    for k in 0..12u64 {
        for env in [&mut late, &mut comp] {
            scene(env, &[(0, along(k), v)], 500 + k);
            env.sensors[0].observe(&env.world);
        }
        // The same deliveries: nothing before the first detection is `latency` steps old.
        assert_eq!(tracked(&comp, 0, 0), k >= latency_steps, "step {k}");
        assert_eq!(tracked(&late, 0, 0), k >= latency_steps, "step {k}");
        if k < latency_steps {
            continue;
        }
        let now = centre(&comp, 0, along(k));
        let (t_late, t_comp) = (late.sensors[0].tracks[0], comp.sensors[0].tracks[0]);
        // Uncompensated, the track is where the vehicle was `latency` ago; compensated, where
        // it is now (the prior is the vehicle's speed and there is no noise: exact to rounding,
        // and to the f32 lead's 2.4e-8 s).
        assert!(((now - t_late.position()).norm() - v * latency).abs() < 1e-6, "step {k}");
        assert!((now - t_comp.position()).norm() < 1e-5, "step {k}: {:?} vs {:?}", t_comp.position(), now);
        // The filter itself is the late one in both; the shield reads the compensated track as
        // a prediction `latency` old.
        assert_eq!(t_comp.filter, t_late.filter);
        assert_eq!(t_late.staleness(dt), 0.0);
        assert!((t_comp.staleness(dt) - latency).abs() < 1e-6);
    }
}

#[test]
fn occlusion_phantoms_mask_a_go_that_a_hidden_vehicle_could_meet() {
    let walled = format!("\"sensing.occluders\" = {CORNERS}");
    let mut blind = Env::new(scenario(&walled)).unwrap();
    let mut fixed = Env::new(scenario(&format!("{walled}\n\"shield.occlusion_phantoms\" = true"))).unwrap();
    for env in [&mut blind, &mut fixed] {
        env.sensors[0].reset();
        // 60 m west on the near lane, behind the south-west building, arriving in about 4 s.
        scene(env, &[(0, -60.0, 13.4)], 100);
        env.sensors[0].observe(&env.world);
        assert!(!tracked(env, 0, 0));
    }
    // Without the fix the shield sees an empty road and offers a go into the hidden car's path;
    // with it, the hidden stretch may hold a car, and no go is offered.
    assert!(blind.decide(EgoId(0)).any_go());
    assert!(!fixed.decide(EgoId(0)).any_go());
    // Not a blanket refusal: an occluder that hides no part of the road leaves the gos the
    // open road has.
    let far = "\"sensing.occluders\" = [[[-50, 150], [50, 150], [50, 160], [-50, 160]]]";
    let mut open = Env::new(scenario(&format!("{far}\n\"shield.occlusion_phantoms\" = true"))).unwrap();
    open.sensors[0].reset();
    scene(&mut open, &[], 100);
    open.sensors[0].observe(&open.world);
    assert!(open.decide(EgoId(0)).any_go());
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
        // The fixes off, and latency compensation with no latency to compensate, occlusion
        // phantoms with no occluder.
        "\"sensing.coast_steps\" = 0",
        "\"sensing.compensate_latency\" = false",
        "\"sensing.compensate_latency\" = true",
        "\"shield.occlusion_phantoms\" = false",
        "\"shield.occlusion_phantoms\" = true",
    ] {
        let got = episodes(scenario(&format!("\"traffic.density\" = 0.2\n{off}")), 12);
        assert!(got == base, "{off} changed the default episodes");
    }
    // Not vacuous: each fix on changes its knob's episodes.
    let corners = format!("\"sensing.occluders\" = {CORNERS}");
    for (knob, fix) in [
        ("\"sensing.p_detect\" = 0.9", "\"sensing.coast_steps\" = 3"),
        ("\"sensing.latency\" = 0.4", "\"sensing.compensate_latency\" = true"),
        (corners.as_str(), "\"shield.occlusion_phantoms\" = true"),
    ] {
        let plain = episodes(scenario(&format!("\"traffic.density\" = 0.2\n{knob}")), 12);
        let fixed = episodes(scenario(&format!("\"traffic.density\" = 0.2\n{knob}\n{fix}")), 12);
        assert!(plain != fixed, "{fix} did not change the episodes under {knob}");
    }
    // Not vacuous: each knob on changes them.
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
        ("\"sensing.coast_steps\" = 51", "sensing.coast_steps = 51: must be in [0, 50]"),
        ("\"sensing.coast_steps\" = -1", "sensing.coast_steps"),
        ("\"sensing.coast_steps\" = 2.5", "sensing.coast_steps"),
        ("\"sensing.compensate_latency\" = 1", "sensing.compensate_latency"),
        ("\"shield.occlusion_phantoms\" = \"yes\"", "shield.occlusion_phantoms"),
    ] {
        let o: toml::Table = over.parse().unwrap();
        let err = Scenario::load("t-junction-left").unwrap().with_overrides(o).unwrap_err().to_string();
        assert!(err.contains(needle), "{over}: {err}");
    }
}
