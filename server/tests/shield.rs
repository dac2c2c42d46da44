//! Evidence that the shield works: fixed seeds, thousands of episodes.

use junction::env::Env;
use junction::scenario::Scenario;
use junction::shield::certificate::{kappa_n, union_delta};
use junction::study::play::{simulate, Policy, PolicyKind};
use junction::world::road::EgoId;
use junction::world::traffic::{Vehicle, VehicleId};

fn scenario(overrides: &[(&str, toml::Value)]) -> Scenario {
    let sc = Scenario::load("t-junction-left").unwrap();
    let mut t = toml::Table::new();
    for (k, v) in overrides {
        t.insert(k.to_string(), v.clone());
    }
    sc.with_overrides(t).unwrap()
}

const RANDOM: Policy = Policy { kind: PolicyKind::Random, go_action: 1 };

#[test]
fn random_inside_the_shield_never_collides_at_any_density() {
    for (density, seed) in [(0.05, 1000), (0.1, 2000), (0.2, 3000), (0.3, 4000)] {
        let sc = scenario(&[("traffic.density", toml::Value::Float(density))]);
        let s = simulate(sc, &RANDOM, 2000, seed, || {}).unwrap();
        assert_eq!(s.collisions, 0, "density {density}: {s:?}");
        assert!(s.successes > 1500, "density {density}: the shield must still let the ego go: {s:?}");
    }
}

#[test]
fn random_without_the_shield_collides() {
    let sc = scenario(&[("shield.enabled", toml::Value::Boolean(false))]);
    let s = simulate(sc, &RANDOM, 1000, 7, || {}).unwrap();
    assert!(s.collisions > 50, "{s:?}");
}

#[test]
fn a_wider_margin_waits_longer_and_keeps_more_distance() {
    let go = Policy { kind: PolicyKind::GoWhenSafe, go_action: 3 };
    let run = |m: f64| {
        let sc = scenario(&[
            ("traffic.density", toml::Value::Float(0.2)),
            ("shield.extra_margin", toml::Value::Float(m)),
        ]);
        simulate(sc, &go, 1500, 99, || {}).unwrap()
    };
    let (narrow, wide) = (run(0.0), run(10.0));
    assert_eq!(narrow.collisions + wide.collisions, 0);
    // It waits longer, on the same clock: the trial's clock starts at the first go the
    // scenario's own shield offers, so the extra wait is counted as decision steps.
    assert!(wide.mean_decision_steps > narrow.mean_decision_steps * 1.1 + 1.0, "{narrow:?}\n{wide:?}");
    assert!(wide.timeouts >= narrow.timeouts, "{narrow:?}\n{wide:?}");
    assert!(wide.mean_min_distance > narrow.mean_min_distance + 0.5, "{narrow:?}\n{wide:?}");
}

/// A runner with an empty road and the ego at its stop line.
fn empty_road() -> Env {
    // Hand-built scenes: only the cars a test places, no phantom traffic beyond the range.
    let mut r = Env::new(scenario(&[
        ("traffic.density", toml::Value::Float(0.0)),
        ("shield.unseen_speed_factor", toml::Value::Float(0.0)),
    ]))
    .unwrap();
    r.world.reset(1);
    r.sensors[0].reset();
    r
}

fn place(r: &mut Env, lane: usize, front: f64, speed: f64) {
    let id = VehicleId(1000 + r.world.lanes.iter().map(|l| l.vehicles.len()).sum::<usize>() as u32);
    let v0 = r.world.road.lanes[lane].speed_limit;
    r.world.lanes[lane].vehicles.push(Vehicle { id, pos: front, speed, v0, braking: false });
}

#[test]
fn empty_road_offers_every_go_and_wait() {
    let mut r = empty_road();
    r.sensors[0].observe(&r.world);
    let d = r.decide(EgoId(0));
    assert_eq!(d.n_actions, 4);
    assert!(d.mask[..4].iter().all(|m| *m), "{d:?}");
    assert_eq!(d.agents_checked, 0);
    assert!(d.delta[..3].iter().all(|x| *x == 0.0));
}

#[test]
fn a_car_about_to_reach_the_junction_masks_every_go_but_not_wait() {
    let mut r = empty_road();
    // Eastbound car 40 m before the junction centre at the speed limit: it reaches the ego's
    // crossing while any go profile would be in it. (At 20 m it would already be past when
    // even the quickest go arrives, and the shield rightly allows that.)
    let lane = r.world.road.lanes[0].clone();
    place(&mut r, 0, lane.centre_s - 40.0, 13.4);
    r.sensors[0].observe(&r.world);
    let d = r.decide(EgoId(0));
    assert!(d.mask[0]);
    assert!(!d.any_go(), "{d:?}");
    assert_eq!(d.agents_checked, 1);
    // Once it has passed well beyond the junction, going is safe again.
    r.world.lanes[0].vehicles[0].pos = lane.centre_s + 40.0;
    r.sensors[0].reset();
    r.sensors[0].observe(&r.world);
    assert!(r.decide(EgoId(0)).mask[3], "{:?} tracks {:?}", r.decide(EgoId(0)), r.sensors[0].tracks);
}

#[test]
fn a_car_far_away_allows_the_fast_go_before_the_slow_one() {
    // Distance at which a car at the speed limit leaves room only for the quicker profiles.
    let mut found_split = false;
    for d in (40..=100).step_by(2) {
        let mut r = empty_road();
        let lane = r.world.road.lanes[0].clone();
        place(&mut r, 0, lane.centre_s - d as f64, 13.4);
        r.sensors[0].observe(&r.world);
        let m = r.decide(EgoId(0)).mask;
        // A faster profile is never less safe than a slower one against an approaching car.
        assert!(!m[1] || m[3], "distance {d}: {m:?}");
        found_split |= m[3] && !m[1];
    }
    assert!(found_split, "some distance should allow 1.5 m/s² but not 0.5 m/s²");
}

#[test]
fn once_committed_only_the_committed_action_is_offered() {
    let mut r = empty_road();
    r.sensors[0].observe(&r.world);
    r.world.egos[0].commit(1.0);
    r.advance();
    let d = r.decide(EgoId(0));
    assert_eq!(&d.mask[..4], &[false, false, true, false]);
}

#[test]
fn no_shield_offers_everything_even_in_danger() {
    let mut r = Env::new(scenario(&[
        ("traffic.density", toml::Value::Float(0.0)),
        ("shield.enabled", toml::Value::Boolean(false)),
    ]))
    .unwrap();
    let c = r.world.road.lanes[0].centre_s;
    place(&mut r, 0, c - 10.0, 13.4);
    r.sensors[0].observe(&r.world);
    assert!(r.decide(EgoId(0)).mask[..4].iter().all(|m| *m));
}

#[test]
fn delta_follows_the_union_bound_over_the_agents_checked() {
    let mut r = empty_road();
    let c = r.world.road.lanes[0].centre_s;
    for k in 0..3 {
        place(&mut r, 0, c - 50.0 - 20.0 * k as f64, 13.4);
    }
    r.sensors[0].observe(&r.world);
    let d = r.decide(EgoId(0));
    assert_eq!(d.agents_checked, 3);
    let spec = r.shield.spec;
    for (j, plan) in r.shield.plans[0].iter().enumerate() {
        let want = union_delta(3, kappa_n(plan.k_min, spec.alpha_c, spec.kappa_c));
        assert!((d.delta[j] - want).abs() < 1e-15);
        assert!(d.delta[j] > 0.0 && d.delta[j] < 1.0);
    }
    // A wider margin means more standard deviations and a smaller δ.
    let mut wide = Env::new(scenario(&[
        ("traffic.density", toml::Value::Float(0.0)),
        ("shield.extra_margin", toml::Value::Float(5.0)),
    ]))
    .unwrap();
    for k in 0..3 {
        place(&mut wide, 0, c - 50.0 - 20.0 * k as f64, 13.4);
    }
    wide.sensors[0].observe(&wide.world);
    let dw = wide.decide(EgoId(0));
    assert!(dw.delta[2] < d.delta[2], "{} vs {}", dw.delta[2], d.delta[2]);
}

#[test]
fn shipped_quadratic_is_what_calibrate_prints() {
    // docs/scenarios.md: `junction calibrate --scenario t-junction-left --episodes 1000` (seed 0,
    // 300 steps, horizon = the slowest go's steps) produced the shipped coefficients.
    for name in ["t-junction-left", "t-junction-left-paper"] {
        let sc = Scenario::load(name).unwrap();
        let road = junction::world::road::Road::build(&sc);
        let plan = junction::shield::ShieldPlan::new(&sc, &road);
        let horizon = plan.plans.iter().flatten().filter_map(|p| p.steps).max().unwrap();
        let cal = junction::study::calibrate::calibrate(&sc, 1000, 300, horizon, 0);
        for (fit, shipped) in cal.quadratic.iter().zip(sc.shield.traffic_quadratic) {
            assert!(
                (fit - shipped).abs() <= 5e-5,
                "fit {:?} vs shipped {:?}",
                cal.quadratic,
                sc.shield.traffic_quadratic
            );
        }
        // And the fit covers the target it was made for over most horizons.
        assert!(cal.worst_shortfall < 1.0, "{}", cal.worst_shortfall);
    }
}

#[test]
fn the_summary_counts_every_decision_step_and_d_over_all_trials() {
    let go = Policy { kind: PolicyKind::GoWhenSafe, go_action: 3 };
    for (policy, margin) in [(RANDOM, 0.0), (go, 16.0)] {
        let sc = scenario(&[
            ("traffic.density", toml::Value::Float(0.2)),
            ("shield.extra_margin", toml::Value::Float(margin)),
        ]);
        let s = simulate(sc, &policy, 300, 5, || {}).unwrap();
        let steps: u64 = s.chosen_steps.iter().sum();
        assert_eq!(s.offered_steps.len(), 4);
        assert_eq!(steps as f64, (s.mean_decision_steps * s.episodes as f64).round(), "{s:?}");
        assert_eq!(s.offered_steps[0], steps, "wait is offered at every decision step: {s:?}");
        for a in 1..4 {
            assert!(s.chosen_steps[a] <= s.offered_steps[a], "{s:?}");
        }
        assert_eq!(
            s.chosen_steps[1..].iter().sum::<u64>(),
            s.successes + s.collisions,
            "one go per trial that went"
        );
        let went = (s.successes + s.collisions) as f64;
        let all = (s.mean_min_distance * went + s.timeout_distance * s.timeouts as f64) / s.episodes as f64;
        assert!((s.mean_min_distance_all - all).abs() < 1e-9, "{s:?}");
        assert!(s.mean_ego_braking_steps <= s.mean_braking_steps);
        if margin > 0.0 {
            assert!(s.timeouts > 0 && s.mean_min_distance_all < s.mean_min_distance, "{s:?}");
        }
    }
}

fn density(d: f64) -> toml::Table {
    let mut t = toml::Table::new();
    t.insert("traffic.density".into(), toml::Value::Float(d));
    t
}

#[test]
fn the_default_t_junctions_offer_two_go_profiles_and_the_paper_variant_one() {
    // Random inside the shield at density 0.1 (the shield's 200 m sensor, the 100 m grid): the
    // 1.0 and 1.5 m/s² goes are each offered at ≥ 5 % of the decision steps, without a
    // collision; with the shield limited to the grid's 100 m only the fast go ever is. The
    // two-ego scenarios too (200 episodes: two trials each), over each agent's own decision
    // steps (its clock starts at its own first offered go): a standing ego is no growing
    // obstacle, and the main-road ego is not on its lane before its sensor starts, so no
    // warm-up queue discharges into the stem ego's lane.
    for (name, episodes) in [
        ("t-junction-left", 400),
        ("t-junction-right", 400),
        ("t-junction-two-egos", 200),
        ("four-way-two-egos", 200),
    ] {
        let sc = Scenario::load(name).unwrap().with_overrides(density(0.1)).unwrap();
        assert_eq!((sc.sensing.range, sc.observation.reach(sc.sensing.range)), (200.0, 100.0));
        let s = simulate(sc, &RANDOM, episodes, 11, || {}).unwrap();
        let n = s.offered_steps[0] as f64;
        let share: Vec<f64> = s.offered_steps.iter().map(|&k| k as f64 / n).collect();
        assert_eq!(s.collisions, 0, "{name}: {s:?}");
        assert!(share[2] >= 0.05 && share[3] >= 0.05, "{name}: offered shares {share:?}");
        assert!(s.chosen_steps[2] > 0 && s.chosen_steps[3] > 0, "{name}: both are taken: {s:?}");
    }
    let paper = Scenario::load("t-junction-left-paper").unwrap().with_overrides(density(0.1)).unwrap();
    let s = simulate(paper, &RANDOM, 200, 11, || {}).unwrap();
    assert_eq!((s.offered_steps[1], s.offered_steps[2]), (0, 0), "{s:?}");
    assert!(s.offered_steps[3] > 0);
}

#[test]
fn the_measured_certificate_of_the_default_scenario() {
    let sc = Scenario::load("t-junction-left").unwrap();
    let m = junction::study::measure::measure(&sc, 20, 100, 0);
    let json = serde_json::to_value(&m).unwrap();
    for key in ["alpha_c", "kappa_c", "kappa_n", "delta", "delta_cantelli", "profiles"] {
        assert!(json.get(key).is_some(), "{key} missing");
    }
    assert!(m.alpha_c > 0.0 && m.alpha_c < 1.0 && m.kappa_n.is_finite() && m.delta > 0.0, "{m:?}");
    for p in &m.profiles {
        assert!(p.cantelli > p.chebyshev_half, "Cantelli is the weaker (distribution-free) bound");
        assert!((p.sigma_c.powi(2) + p.sigma_n.powi(2) - p.sigma_m.powi(2)).abs() < 1e-9);
    }
    // Why the slow go is never offered at 200 m: unseen traffic at 1.4 × the limit needs more.
    let slow = &m.profiles[0];
    assert_eq!(slow.accel, 0.5);
    assert!(slow.unseen_range_needed > sc.sensing.range, "{slow:?}");
    assert!(m.profiles[1].unseen_range_needed < sc.sensing.range, "{:?}", m.profiles[1]);
}

/// The wait for the first go asks `offers_go`; it must be exactly `decide(..).any_go()`, in
/// every scenario and shield variant, at every step of real episodes (waiting, driving, ended).
#[test]
fn offers_go_is_decide_any_go() {
    let variants: [&[(&str, toml::Value)]; 4] = [
        &[],
        &[("shield.acceleration_allowance", toml::Value::Float(1.0))],
        &[("shield.extra_margin", toml::Value::Float(3.0)), ("traffic.density", toml::Value::Float(0.3))],
        &[("shield.enabled", toml::Value::Boolean(false))],
    ];
    let (mut offered, mut masked) = (0, 0);
    for name in ["t-junction-left", "t-junction-right", "t-junction-two-egos", "four-way-two-egos"] {
        for overrides in variants {
            let mut t = toml::Table::new();
            t.insert("env.fast_forward".into(), toml::Value::Boolean(false));
            for (k, v) in overrides {
                t.insert(k.to_string(), v.clone());
            }
            let mut env = Env::new(Scenario::load(name).unwrap().with_overrides(t).unwrap()).unwrap();
            let mut rng = junction::world::rng::Stream::Policy { agent: 0 }.rng(5);
            for seed in 0..12 {
                env.reset(seed, None).unwrap();
                while !env.done() {
                    for i in 0..env.n_agents() {
                        let (ego, tracks) = (EgoId(i as u16), &env.sensors[i].tracks);
                        let any = env.shield.decide(&env.world, ego, tracks).any_go();
                        assert_eq!(env.shield.offers_go(&env.world, ego, tracks), any, "{name} seed {seed}");
                        if any {
                            offered += 1;
                        } else {
                            masked += 1;
                        }
                    }
                    let actions: Vec<i64> =
                        (0..env.n_agents()).map(|i| RANDOM.act(env.decision(i), &mut rng) as i64).collect();
                    env.step(&actions).unwrap();
                }
            }
        }
    }
    assert!(offered > 1000 && masked > 1000, "offered {offered}, masked {masked}");
}
