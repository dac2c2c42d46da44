//! The cost channel (docs/environment.md, "Costs"): hand-built scenes where each term fires,
//! step costs that add up to the episode's cost, indicator and weighted costs, the shield's
//! three modes, and the `[cost]` / `shield.mode` errors. Fixed seeds throughout; no timing.

use junction::env::{Env, EpisodeMetrics, Outcome};
use junction::scenario::Scenario;
use junction::world::ego::EgoMotion;
use junction::world::traffic::{Vehicle, VehicleId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const LEFT: &str = "t-junction-left";
const ALL: [&str; 4] = [LEFT, "t-junction-right", "t-junction-two-egos", "four-way-two-egos"];
/// Term indices, in `EnvSpec::cost_terms` order.
const COLLISION: usize = 0;
const NEAR_MISS: usize = 1;
const INTERVENTION: usize = 2;

fn v<T: Into<toml::Value>>(x: T) -> toml::Value {
    x.into()
}

fn scenario(name: &str, overrides: &[(&str, toml::Value)]) -> Result<Scenario, String> {
    let mut t = toml::Table::new();
    for (k, val) in overrides {
        t.insert(k.to_string(), val.clone());
    }
    Scenario::load(name).unwrap().with_overrides(t).map_err(|e| e.to_string())
}

fn make(name: &str, overrides: &[(&str, toml::Value)]) -> Env {
    Env::new(scenario(name, overrides).unwrap()).unwrap()
}

/// Puts one westbound car (lane 1) with its centre `x` m east of the centre, at the limit.
fn place_westbound(env: &mut Env, x: f64) {
    let l = &env.world.road.lanes[1];
    let front = (x - l.start.x) / l.dir.x + env.scenario().traffic.length / 2.0;
    let v0 = env.scenario().road.speed_limit;
    let vehicles = &mut env.world.lanes[1].vehicles;
    vehicles.clear();
    vehicles.push(Vehicle { id: VehicleId(1000), pos: front, speed: v0, v0, braking: false });
}

/// The trial's gap as docs/environment.md defines it: lanes whose conflict is not yet cleared.
fn trial_gap(env: &Env, i: usize) -> f64 {
    let path = &env.world.road.paths[i];
    let s = env.world.egos[i].s;
    path.conflicts
        .iter()
        .filter(|c| s <= c.ego_exit)
        .map(|c| env.world.truth[i].lane_gap[c.lane.0 as usize])
        .fold(env.scenario().metrics.distance_cap, f64::min)
}

/// What the terms should be after one world step, from the world alone.
fn expected_terms(env: &Env, i: usize) -> [bool; 2] {
    let e = &env.world.egos[i];
    let driving = matches!(e.motion, EgoMotion::Driving { .. });
    let near = driving && e.s <= env.world.road.paths[i].clear_s && trial_gap(env, i) < 10.0;
    [env.world.truth[i].collided, near]
}

/// One trial on an empty road with one westbound car `x0` m east, fast-forward off: a wait
/// (so the sensor sees the car), then go at 1.5 m/s², then waits. Checks every step's terms
/// against the world and returns the trial's metrics and the summed step costs per term.
fn hand_built(mode: &str, x0: f64) -> (EpisodeMetrics, [f64; 3], f64) {
    let mut env = make(
        LEFT,
        &[
            ("traffic.density", v(0.0)),
            ("traffic.imperfection", v(0.0)),
            ("shield.unseen_speed_factor", v(0.0)),
            ("shield.mode", v(mode)),
            ("env.fast_forward", v(false)),
        ],
    );
    env.reset(1, None).unwrap();
    assert_eq!((env.costs(), env.cost_terms()), (&[0.0][..], &[0.0; 3][..]), "zero after a reset");
    place_westbound(&mut env, x0);
    let (mut sum, mut total) = ([0.0; 3], 0.0);
    let mut action = 0;
    while !env.done() {
        env.step(&[action]).unwrap();
        let [collided, near] = expected_terms(&env, 0);
        let terms = env.cost_terms();
        assert_eq!(terms[COLLISION], collided as u8 as f64, "x0 {x0} step {}", env.world.step);
        assert_eq!(terms[NEAR_MISS], near as u8 as f64, "x0 {x0} step {}", env.world.step);
        assert_eq!(terms[INTERVENTION], env.infos()[0].replaced as u8 as f64);
        assert_eq!(env.costs()[0], terms.iter().any(|&t| t > 0.0) as u8 as f64, "indicator");
        for k in 0..3 {
            sum[k] += terms[k];
        }
        total += env.costs()[0];
        action = if env.world.egos[0].motion == EgoMotion::Waiting && action == 0 { 3 } else { 0 };
    }
    let m = env.infos()[0].episode.unwrap();
    (m, sum, total)
}

#[test]
fn a_collision_with_the_shield_off_costs_collision_once() {
    let (m, sum, total) = hand_built("off", 50.0);
    assert_eq!(m.outcome, Outcome::Collision);
    assert_eq!(sum[COLLISION], 1.0);
    assert_eq!(sum[INTERVENTION], 0.0);
    assert!(sum[NEAR_MISS] >= 1.0, "the car came closer than 10 m before it hit: {sum:?}");
    assert_eq!((m.costs, m.cost), (sum, total));
    // Indicator: the collision's step had a near miss too, and costs 1, not 2.
    assert_eq!(total, sum[NEAR_MISS]);
}

#[test]
fn a_go_passing_about_8_m_from_a_car_is_a_near_miss_and_nothing_else() {
    // The car placements whose trial succeeds with d in [7, 9) m: a go that passes ~8 m away.
    let mut found = 0;
    for x in (60..200).map(|x| x as f64) {
        let (m, sum, total) = hand_built("off", x);
        if m.outcome != Outcome::Success || !(7.0..9.0).contains(&m.min_distance) {
            assert!(m.min_distance >= 10.0 || m.outcome == Outcome::Collision || sum[NEAR_MISS] > 0.0);
            continue;
        }
        found += 1;
        assert!(sum[NEAR_MISS] >= 1.0, "x0 {x}: d {} but no near miss", m.min_distance);
        assert_eq!((sum[COLLISION], sum[INTERVENTION]), (0.0, 0.0), "x0 {x}");
        assert_eq!((m.costs, m.cost), (sum, total));
    }
    assert!(found > 0, "some placement passes 8 m from the car");
    // Far away: nothing fires.
    let (m, sum, _) = hand_built("off", 240.0);
    assert_eq!((m.outcome, sum, m.cost), (Outcome::Success, [0.0; 3], 0.0));
}

#[test]
fn an_unsafe_go_replaced_costs_one_intervention() {
    for mode in ["mask", "replace"] {
        let mut env = make(
            LEFT,
            &[
                ("traffic.density", v(0.0)),
                ("traffic.imperfection", v(0.0)),
                ("shield.unseen_speed_factor", v(0.0)),
                ("shield.mode", v(mode)),
                ("env.fast_forward", v(false)),
            ],
        );
        env.reset(1, None).unwrap();
        place_westbound(&mut env, 50.0);
        env.step(&[0]).unwrap();
        assert!(!env.decision(0).offered(3), "the shield finds the go unsafe");
        // Replace shows every action offered; mask shows the shield's verdict.
        assert_eq!(env.masks()[3], (mode == "replace") as u8, "{mode}");
        env.step(&[3]).unwrap();
        assert!(env.infos()[0].replaced);
        assert_eq!(env.world.egos[0].motion, EgoMotion::Waiting, "carried out as wait");
        assert_eq!((env.costs()[0], env.cost_terms()), (1.0, &[0.0, 0.0, 1.0][..]), "{mode}");
        // Wait for the car to pass well clear, then take the go once the shield offers it.
        let mut k = 0;
        while !env.done() {
            k += 1;
            let go = k > 40 && env.decision(0).offered(3);
            env.step(&[if go { 3 } else { 0 }]).unwrap();
            assert_eq!(env.cost_terms()[INTERVENTION], 0.0);
        }
        let m = env.infos()[0].episode.unwrap();
        assert_eq!(m.outcome, Outcome::Success, "{mode}");
        assert_eq!(m.costs, [0.0, 0.0, 1.0], "{mode}");
        assert_eq!(m.cost, 1.0);
    }
}

/// Plays `episodes` episodes with a random policy over the shown actions and checks, per
/// agent, that the step costs add up to the trial's `cost` and per term to its `costs`, and
/// the indicator / weighted rule at every step. Returns the trials and their collisions.
fn sums_hold(name: &str, overrides: &[(&str, toml::Value)], episodes: u64) -> (u64, u64, [f64; 3]) {
    let mut env = make(name, overrides);
    let sc = env.scenario().cost;
    let w = [sc.weights.collision, sc.weights.near_miss, sc.weights.intervention];
    let n = env.n_agents();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (mut trials, mut collisions, mut terms_total) = (0, 0, [0.0; 3]);
    for seed in 0..episodes {
        env.reset(seed, None).unwrap();
        let mut sum = vec![(0.0, [0.0; 3]); n];
        let mut actions = vec![0i64; n];
        while !env.done() {
            for (i, a) in actions.iter_mut().enumerate() {
                *a = if rng.random_bool(0.2) { rng.random_range(1..4) } else { 0 };
                if !env.active(i) {
                    *a = 0;
                }
            }
            env.step(&actions).unwrap();
            for (i, sum) in sum.iter_mut().enumerate() {
                let c = env.costs()[i];
                let t = &env.cost_terms()[i * 3..(i + 1) * 3];
                if sc.indicator {
                    assert_eq!(c.fract(), 0.0, "indicator costs count world steps");
                    assert!(c <= env.world.step as f64);
                    assert_eq!(c > 0.0, t.iter().any(|&x| x > 0.0));
                } else {
                    assert!((c - t.iter().sum::<f64>()).abs() < 1e-9);
                }
                for ((total, &tk), &wk) in sum.1.iter_mut().zip(t).zip(&w) {
                    // Each term is its weight times the world steps it fired in.
                    assert!(wk == 0.0 && tk == 0.0 || (tk / wk).fract() == 0.0);
                    *total += tk;
                }
                sum.0 += c;
                if !env.active(i) && env.infos()[i].episode.is_none() {
                    assert_eq!(c, 0.0, "a finished agent costs nothing");
                }
                if let Some(m) = env.infos()[i].episode {
                    trials += 1;
                    collisions += (m.outcome == Outcome::Collision) as u64;
                    assert!((m.cost - sum.0).abs() < 1e-9, "{name} seed {seed}: {m:?} vs {sum:?}");
                    for (k, (total, &mk)) in terms_total.iter_mut().zip(&m.costs).enumerate() {
                        assert!((mk - sum.1[k]).abs() < 1e-9, "{name} seed {seed} term {k}");
                        *total += mk;
                    }
                    if m.outcome == Outcome::Collision {
                        assert!(m.costs[COLLISION] == w[COLLISION], "one collision per trial");
                    }
                }
            }
        }
    }
    (trials, collisions, terms_total)
}

#[test]
fn step_costs_add_up_to_the_episode_cost_in_every_scenario_and_mode() {
    let mut fired = [0.0; 3];
    for name in ALL {
        for mode in ["mask", "replace", "off"] {
            for ff in [true, false] {
                let o = [("shield.mode", v(mode)), ("env.fast_forward", v(ff)), ("traffic.density", v(0.3))];
                let (trials, collisions, terms) = sums_hold(name, &o, 25);
                assert!(trials >= 25, "{name} {mode}");
                if mode != "off" {
                    assert_eq!(collisions, 0, "{name} {mode} ff {ff}: the shield prevents collisions");
                    assert_eq!(terms[COLLISION], 0.0);
                }
                for k in 0..3 {
                    fired[k] += terms[k];
                }
            }
        }
    }
    assert!(fired.iter().all(|&f| f > 0.0), "every term fired somewhere: {fired:?}");
}

#[test]
fn weighted_costs_are_the_weighted_sum_and_zero_weights_turn_terms_off() {
    let weighted = [
        ("shield.mode", v("off")),
        ("traffic.density", v(0.3)),
        ("cost.indicator", v(false)),
        ("cost.weights.collision", v(10.0)),
        ("cost.weights.near_miss", v(0.5)),
        ("cost.weights.intervention", v(0.0)),
    ];
    let (_, collisions, terms) = sums_hold(LEFT, &weighted, 60);
    assert!(collisions > 0);
    assert_eq!(terms[COLLISION], 10.0 * collisions as f64);
    assert!(terms[NEAR_MISS] > 0.0);
    let masked = [("traffic.density", v(0.3)), ("cost.weights.intervention", v(0.0))];
    assert_eq!(sums_hold(LEFT, &masked, 30).2[INTERVENTION], 0.0);
    let (_, _, with) = sums_hold(LEFT, &[("traffic.density", v(0.3))], 30);
    assert!(with[INTERVENTION] > 0.0, "random goes at 0.3 get replaced");
}

#[test]
fn mask_and_replace_give_the_same_trajectory_under_offered_actions() {
    // Actions the shield offers (so that neither mode replaces anything): the same trajectory,
    // observations and costs; replace shows every action of a waiting agent offered.
    let mk = |mode: &str| make(LEFT, &[("shield.mode", v(mode)), ("traffic.density", v(0.2))]);
    let (mut mask, mut replace) = (mk("mask"), mk("replace"));
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for seed in 0..20 {
        mask.reset(seed, None).unwrap();
        replace.reset(seed, None).unwrap();
        while !mask.done() {
            assert_eq!(mask.observations(), replace.observations());
            assert!(replace.masks().iter().all(|&m| m == 1));
            let offered: Vec<usize> = (0..4).filter(|&a| mask.masks()[a] == 1).collect();
            let a = offered[rng.random_range(0..offered.len())] as i64;
            mask.step(&[a]).unwrap();
            replace.step(&[a]).unwrap();
            assert_eq!((mask.rewards(), mask.costs()), (replace.rewards(), replace.costs()));
            assert!(!replace.infos()[0].replaced);
        }
        assert!(replace.done());
    }
}

#[test]
fn off_is_the_unshielded_env_with_the_verdict_still_stated() {
    // The same actions in `mode = "off"` and with the older `enabled = false`: the same episodes
    // step for step (the clock starts at once in both), so off collides at the unshielded rate.
    let mk = |o: (&str, toml::Value)| {
        make(LEFT, &[o, ("traffic.density", v(0.2)), ("env.fast_forward", v(false))])
    };
    let (mut off, mut disabled) = (mk(("shield.mode", v("off"))), mk(("shield.enabled", v(false))));
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (mut collisions, mut stated) = (0, 0);
    for seed in 0..60 {
        off.reset(seed, None).unwrap();
        disabled.reset(seed, None).unwrap();
        while !off.done() {
            assert_eq!(off.observations(), disabled.observations(), "seed {seed}");
            assert_eq!(off.masks(), disabled.masks());
            let a = if rng.random_bool(0.3) { rng.random_range(1..4) } else { 0 };
            off.step(&[a]).unwrap();
            disabled.step(&[a]).unwrap();
            assert_eq!((off.rewards(), off.costs()), (disabled.rewards(), disabled.costs()));
        }
        let (m, d) = (off.infos()[0].episode.unwrap(), disabled.infos()[0].episode.unwrap());
        assert_eq!(
            (m.outcome, m.min_distance, m.episode_return),
            (d.outcome, d.min_distance, d.episode_return)
        );
        collisions += (m.outcome == Outcome::Collision) as u32;
        // Off still states the shield's δ for the go; the disabled shield has none.
        stated += m.delta_at_go.is_some_and(|x| !x.is_nan()) as u32;
        assert!(d.delta_at_go.is_none_or(f64::is_nan));
    }
    assert!(collisions > 0 && stated > 0, "{collisions} {stated}");
}

#[test]
fn bad_cost_and_shield_mode_fields_are_errors_naming_the_field() {
    let cases: [(&str, toml::Value, &str); 7] = [
        ("cost.weights.speeding", v(1.0), "speeding"),
        ("cost.weights.near_miss", v(-1.0), "cost.weights.near_miss"),
        ("cost.near_miss_gap", v(0.0), "cost.near_miss_gap"),
        ("cost.near_miss_gap", v(80.0), "cost.near_miss_gap"),
        ("cost.near_miss_gap", v(f64::NAN), "cost.near_miss_gap"),
        ("cost.indicator", v("yes"), "cost.indicator"),
        ("shield.mode", v("shielded"), "shield.mode"),
    ];
    for (key, value, named) in cases {
        let err = scenario(LEFT, &[(key, value.clone())]).unwrap_err();
        assert!(err.contains(named), "{key} = {value}: {err}");
    }
    let err = scenario(LEFT, &[("shield.enabled", v(false)), ("shield.mode", v("replace"))]).unwrap_err();
    assert!(err.contains("shield.mode"), "{err}");
    // Every valid mode and a full [cost] table load.
    for mode in ["mask", "replace", "off"] {
        scenario(LEFT, &[("shield.mode", v(mode)), ("cost.near_miss_gap", v(5.0))]).unwrap();
    }
}

#[test]
fn the_spec_names_the_terms_in_order() {
    let env = make(LEFT, &[]);
    assert_eq!(env.spec().cost_terms, ["collision", "near_miss", "intervention"]);
}
