//! The continuous-action variant (`env.action = "continuous"`, docs/environment.md "The
//! continuous variant"): a request between two discrete profiles is carried out exactly when
//! its own plan is safe (hand-built scenes on each side of the boundary), the observation's
//! verdict on the grid, costs that add up, bad actions refused without a change, determinism,
//! no allocation per step, and a small audit. Fixed seeds throughout; no timing.

use junction::env::{Env, EnvError, Outcome};
use junction::scenario::Scenario;
use junction::study::audit::audit;
use junction::study::play::{Policy, PolicyKind};
use junction::world::ego::EgoMotion;
use junction::world::traffic::{Vehicle, VehicleId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[path = "common/alloc.rs"]
mod alloc;
use alloc::count_allocs;

const LEFT: &str = "t-junction-left";
const ALL: [&str; 4] = [LEFT, "t-junction-right", "t-junction-two-egos", "four-way-two-egos"];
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

fn continuous(name: &str, overrides: &[(&str, toml::Value)]) -> Env {
    let mut o = vec![("env.action", v("continuous"))];
    o.extend_from_slice(overrides);
    make(name, &o)
}

/// An empty road, no phantom traffic, exact IDM: the scene is only what a test places.
const EMPTY: [(&str, f64); 3] =
    [("traffic.density", 0.0), ("traffic.imperfection", 0.0), ("shield.unseen_speed_factor", 0.0)];

fn empty(extra: &[(&'static str, toml::Value)]) -> Vec<(&'static str, toml::Value)> {
    let mut o: Vec<(&str, toml::Value)> = EMPTY.iter().map(|&(k, x)| (k, v(x))).collect();
    o.extend_from_slice(extra);
    o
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

/// The scene with the car `x` m east: reset, place it, one wait so the sensor tracks it.
fn scene(env: &mut Env, x: f64) {
    env.reset(3, None).unwrap();
    place_westbound(env, x);
    if env.spec().is_continuous() {
        env.step_continuous(&[0.0]).unwrap();
    } else {
        env.step(&[0]).unwrap();
    }
    assert!(!env.done() && env.world.egos[0].motion == EgoMotion::Waiting);
}

/// 1.125 m/s² = 0.75 × the default max_accel 1.5, exact in float32: between the paper's 1.0
/// and 1.5 m/s² profiles, and the discrete env's middle profile.
const BETWEEN: f64 = 1.125;
const BETWEEN_ACTION: f32 = 0.75;

/// What the discrete env with the profiles 1.0, 1.125, 1.5 offers in the scene at `x`, per
/// profile (its plans are precomputed per scenario, the continuous request's built at the step).
fn discrete_verdict(x: f64) -> [bool; 3] {
    let toml = format!(
        "extends = \"{LEFT}\"\n[[ego]]\nname = \"ego\"\nroute = \"south-left\"\nlength = 5.0\nwidth = 1.8\n\
         stop_gap = 3.0\ntarget_speed = 8.0\ngo_accels = [1.0, {BETWEEN:?}, 1.5]\n"
    );
    let mut t = toml::Table::new();
    for (k, x) in empty(&[]) {
        t.insert(k.into(), x);
    }
    let mut d = Env::new(Scenario::from_toml(&toml).unwrap().with_overrides(t).unwrap()).unwrap();
    scene(&mut d, x);
    let m = d.decision(0).mask;
    [m[1], m[2], m[3]]
}

/// The continuous env's step at `x` asking for 1.125 m/s²: whether it was carried out, and the
/// step's intervention cost.
fn continuous_go(x: f64, mode: &str) -> (bool, f64) {
    let mut c = continuous(LEFT, &empty(&[("shield.mode", v(mode))]));
    scene(&mut c, x);
    c.step_continuous(&[BETWEEN_ACTION]).unwrap();
    let went = c.world.egos[0].motion == EgoMotion::Driving { accel: BETWEEN };
    assert_eq!(went, !c.infos()[0].replaced || mode == "off", "x {x}");
    (went, c.cost_terms()[INTERVENTION])
}

#[test]
fn an_acceleration_between_two_profiles_goes_exactly_when_its_own_plan_is_safe() {
    // Scan the car's place: the request is carried out where the discrete env's 1.125 m/s²
    // profile is offered, and replaced (one intervention) where it is not.
    let xs: Vec<f64> = (20..=120).map(|k| k as f64 * 2.0).collect();
    let verdicts: Vec<[bool; 3]> = xs.iter().map(|&x| discrete_verdict(x)).collect();
    let mut own_differs_from_nearest = 0;
    for (&x, d) in xs.iter().zip(&verdicts) {
        let (went, intervention) = continuous_go(x, "mask");
        assert_eq!(went, d[1], "x {x}: the request follows its own plan's verdict {d:?}");
        assert_eq!(intervention, !went as u8 as f64, "x {x}");
        // The nearest discrete profile (1.0 m/s²) would have said otherwise here.
        own_differs_from_nearest += (d[1] != d[0]) as u32;
    }
    assert!(verdicts.iter().any(|d| d[1]) && verdicts.iter().any(|d| !d[1]), "the scan crosses the boundary");
    assert!(own_differs_from_nearest > 0, "somewhere the nearest profile's verdict is not the request's");

    // The boundary itself, to a millimetre: an unsafe scene and a safe scene on either side.
    let k = (1..xs.len()).find(|&k| verdicts[k - 1][1] != verdicts[k][1]).unwrap();
    let (mut unsafe_x, mut safe_x) = if verdicts[k][1] { (xs[k - 1], xs[k]) } else { (xs[k], xs[k - 1]) };
    while (safe_x - unsafe_x).abs() > 1e-3 {
        let mid = (safe_x + unsafe_x) / 2.0;
        if discrete_verdict(mid)[1] {
            safe_x = mid;
        } else {
            unsafe_x = mid;
        }
    }
    assert_eq!(continuous_go(safe_x, "mask"), (true, 0.0), "just on the safe side, {safe_x} m");
    assert_eq!(continuous_go(unsafe_x, "mask"), (false, 1.0), "just on the unsafe side, {unsafe_x} m");
    // Replace does the same; off carries the unsafe request out.
    assert_eq!(continuous_go(unsafe_x, "replace"), (false, 1.0));
    assert_eq!(continuous_go(safe_x, "replace"), (true, 0.0));
    assert_eq!(continuous_go(unsafe_x, "off"), (true, 0.0));
}

#[test]
fn the_observation_shows_the_verdict_on_the_grid_in_every_mode() {
    for mode in ["mask", "replace", "off"] {
        let mut c = continuous(LEFT, &[("shield.mode", v(mode)), ("env.fast_forward", v(false))]);
        let spec = c.spec().clone();
        let field = spec.obs_fields.iter().find(|f| f.name == "safe_accels").unwrap();
        let grid: Vec<f64> = (1..=15).map(|k| 1.5 * k as f64 / 15.0).collect();
        assert_eq!((field.offset, field.shape.clone()), (160, vec![15]));
        assert_eq!((spec.safe_accels.clone(), spec.go_accels.clone()), (grid.clone(), grid));
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut shown_safe, mut shown_unsafe) = (0, 0);
        for seed in 0..20 {
            c.reset(seed, None).unwrap();
            while !c.done() {
                let d = *c.decision(0);
                let waiting = c.world.egos[0].motion == EgoMotion::Waiting;
                let verdict = &c.observations()[160..175];
                for (k, &x) in verdict.iter().enumerate() {
                    assert_eq!(x, (waiting && d.mask[k + 1]) as u8 as f32, "{mode} seed {seed}");
                }
                shown_safe += verdict.iter().filter(|&&x| x == 1.0).count();
                shown_unsafe += (waiting as usize) * verdict.iter().filter(|&&x| x == 0.0).count();
                let a = if rng.random_bool(0.1) { rng.random_range(0.05f32..1.0) } else { 0.0 };
                c.step_continuous(&[a]).unwrap();
            }
        }
        assert!(shown_safe > 0 && shown_unsafe > 0, "{mode}: {shown_safe} {shown_unsafe}");
    }
}

#[test]
fn step_costs_add_up_to_the_episode_cost() {
    for name in ALL {
        for mode in ["mask", "replace", "off"] {
            let mut env = continuous(name, &[("shield.mode", v(mode)), ("traffic.density", v(0.2))]);
            let n = env.n_agents();
            let mut rng = ChaCha8Rng::seed_from_u64(11);
            let mut actions = vec![0f32; n];
            let (mut trials, mut interventions) = (0, 0.0);
            for seed in 0..60 {
                env.reset(seed, None).unwrap();
                let mut sum = vec![(0.0, [0.0; 3]); n];
                while !env.done() {
                    for a in actions.iter_mut() {
                        *a = rng.random::<f32>() * 2.0 - 1.0;
                    }
                    env.step_continuous(&actions).unwrap();
                    for (i, sum) in sum.iter_mut().enumerate() {
                        sum.0 += env.costs()[i];
                        for k in 0..3 {
                            sum.1[k] += env.cost_terms()[i * 3 + k];
                        }
                        assert_eq!(
                            env.cost_terms()[i * 3 + INTERVENTION],
                            env.infos()[i].replaced as u8 as f64
                        );
                        if let Some(m) = env.infos()[i].episode {
                            trials += 1;
                            interventions += m.costs[INTERVENTION];
                            assert!((m.cost - sum.0).abs() < 1e-9, "{name} {mode} seed {seed}");
                            for k in 0..3 {
                                assert!((m.costs[k] - sum.1[k]).abs() < 1e-9, "{name} {mode} term {k}");
                            }
                            if mode != "off" {
                                assert_ne!(m.outcome, Outcome::Collision, "{name} {mode} seed {seed}");
                            }
                        }
                    }
                }
            }
            assert_eq!(trials, 60 * n, "{name} {mode}");
            // Random requests are often unsafe: the shield replaces them, except when off.
            assert_eq!(interventions > 0.0, mode != "off", "{name} {mode}: {interventions}");
        }
    }
}

#[test]
fn bad_continuous_actions_are_refused_and_change_nothing() {
    let mut env = continuous(LEFT, &[("env.fast_forward", v(false))]);
    let mut twin = continuous(LEFT, &[("env.fast_forward", v(false))]);
    env.reset(8, None).unwrap();
    twin.reset(8, None).unwrap();
    let subnormal = f32::from_bits(3); // the int32 action 3 read as float32
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1.0001, -1.5, 7.0, subnormal] {
        let e = env.step_continuous(&[bad]).unwrap_err();
        assert!(matches!(e, EnvError::ContinuousRange { agent: 0, .. }), "{bad}: {e}");
        let msg = e.to_string();
        assert!(msg.contains("agent 0") && msg.contains("action"), "{msg}");
        if bad.is_subnormal() {
            assert!(msg.contains("subnormal") && msg.contains("int32"), "{msg}");
        } else {
            assert!(msg.contains("[-1, 1]"), "{msg}");
        }
    }
    let e = env.step(&[1]).unwrap_err();
    assert_eq!(e, EnvError::ActionKind { expected: "continuous (float32 in [-1, 1])", kind: "continuous" });
    assert!(env.step_continuous(&[0.0, 0.0]).is_err(), "one action per agent");
    // Nothing changed: the next steps are the twin's, bit for bit.
    for a in [0.0, -1.0, 0.0, 1.0, 0.3] {
        env.step_continuous(&[a]).unwrap();
        twin.step_continuous(&[a]).unwrap();
        assert_eq!(env.observations(), twin.observations());
        assert_eq!((env.rewards(), env.costs(), env.masks()), (twin.rewards(), twin.costs(), twin.masks()));
        if env.done() {
            break;
        }
    }
    // A discrete env refuses continuous actions.
    let mut d = make(LEFT, &[]);
    d.reset(8, None).unwrap();
    assert_eq!(
        d.step_continuous(&[0.5]).unwrap_err(),
        EnvError::ActionKind { expected: "discrete (integer)", kind: "discrete" }
    );
}

/// The continuous `t-junction-left` with `ego.max_accel` = `max_accel`, as TOML.
fn with_max_accel(max_accel: f64) -> String {
    format!(
        "extends = \"{LEFT}\"\n[env]\naction = \"continuous\"\n[[ego]]\nname = \"ego\"\nroute = \"south-left\"\n\
         length = 5.0\nwidth = 1.8\nstop_gap = 3.0\ntarget_speed = 8.0\ngo_accels = [1.0]\nmax_accel = {max_accel:?}\n"
    )
}

#[test]
fn bad_continuous_fields_are_errors_naming_the_field() {
    let err = scenario(LEFT, &[("env.action", v("gaussian"))]).unwrap_err();
    assert!(err.contains("env.action"), "{err}");
    let err =
        scenario(LEFT, &[("env.action", v("continuous")), ("env.invalid_action", v("error"))]).unwrap_err();
    assert!(err.contains("env.action") && err.contains("env.invalid_action"), "{err}");
    for bad in [0.0, -1.0, 11.0] {
        // `ego` is an array of tables: it is set in a TOML scenario, not by an override.
        let err = Scenario::from_toml(&with_max_accel(bad)).unwrap_err().to_string();
        assert!(err.contains("ego[0].max_accel"), "{err}");
    }
    // Per-episode options cannot switch the variant.
    let mut d = make(LEFT, &[]);
    let mut o = toml::Table::new();
    o.insert("env.action".into(), v("continuous"));
    assert!(matches!(d.reset(1, Some(&o)), Err(EnvError::Scenario(_))));
}

#[test]
fn the_discrete_spec_is_unchanged_and_the_continuous_spec_declares_the_variant() {
    let d = make(LEFT, &[]);
    let s = d.spec();
    assert_eq!((s.obs_len, s.n_actions, s.go_accels.clone()), (160, 4, vec![0.5, 1.0, 1.5]));
    assert_eq!(
        (s.action.as_str(), s.max_accel, s.safe_accels.len(), s.obs_fields.len()),
        ("discrete", None, 0, 2)
    );
    assert!(!Scenario::load(LEFT).unwrap().to_toml().contains("max_accel"), "the TOML is what it was");
    let c = continuous(LEFT, &[]);
    let s = c.spec();
    assert_eq!((s.obs_len, s.n_actions, s.action.as_str(), s.max_accel), (175, 16, "continuous", Some(1.5)));
    let c = Env::new(Scenario::from_toml(&with_max_accel(3.0)).unwrap()).unwrap();
    assert_eq!(c.spec().safe_accels[14], 3.0);
    assert!((c.spec().safe_accels[0] - 0.2).abs() < 1e-12);
}

#[test]
fn the_same_seed_and_actions_give_the_same_trajectory() {
    for name in ALL {
        let mk = || continuous(name, &[("traffic.density", v(0.2)), ("env.fast_forward", v(false))]);
        let (mut a, mut b) = (mk(), mk());
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let n = a.n_agents();
        for seed in 0..10 {
            a.reset(seed, None).unwrap();
            // b plays another episode first: what came before does not matter.
            b.reset(seed + 100, None).unwrap();
            b.step_continuous(&vec![0.9; n]).unwrap();
            b.reset(seed, None).unwrap();
            while !a.done() {
                let acts: Vec<f32> = (0..n).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
                a.step_continuous(&acts).unwrap();
                b.step_continuous(&acts).unwrap();
                assert_eq!(a.observations(), b.observations());
                assert_eq!((a.masks(), a.rewards(), a.costs()), (b.masks(), b.rewards(), b.costs()));
                assert_eq!(a.infos(), b.infos());
            }
        }
    }
}

#[test]
fn a_continuous_step_allocates_nothing() {
    for (name, ff) in
        [(LEFT, true), (LEFT, false), ("t-junction-two-egos", false), ("four-way-two-egos", false)]
    {
        let mut env = continuous(name, &[("traffic.density", v(0.2)), ("env.fast_forward", v(ff))]);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut actions = vec![0f32; env.n_agents()];
        let (mut steps, mut allocs, mut gos) = (0u64, 0u64, 0u64);
        for seed in 0..30 {
            env.reset(seed, None).unwrap();
            while !env.done() {
                for a in actions.iter_mut() {
                    *a = if rng.random_bool(0.3) { rng.random::<f32>() } else { 0.0 };
                }
                let (r, n) = count_allocs(|| env.step_continuous(&actions));
                r.unwrap();
                allocs += n;
                steps += 1;
            }
            gos += env.world.egos.iter().filter(|e| e.motion != EgoMotion::Waiting).count() as u64;
        }
        assert!(steps > 300 && gos > 10, "{name}: {steps} steps, {gos} gos");
        assert_eq!(allocs, 0, "{name} ff {ff}: allocations in {steps} steps");
    }
}

#[test]
fn a_small_audit_of_the_random_continuous_policy_has_no_collision_with_the_shield_on() {
    let policy = Policy { kind: PolicyKind::RandomContinuous, go_action: 1 };
    let (mut on, mut off) = (0, 0);
    for density in [0.05, 0.1, 0.2, 0.3] {
        for (mode, count) in [("mask", &mut on), ("off", &mut off)] {
            let sc = scenario(
                LEFT,
                &[("env.action", v("continuous")), ("traffic.density", v(density)), ("shield.mode", v(mode))],
            )
            .unwrap();
            let report = audit(&sc, &policy, 300, 0, &|| {}).unwrap();
            assert_eq!(report.tally.episodes, 300);
            *count += report.tally.collisions;
        }
    }
    assert_eq!(on, 0, "mask: collisions");
    assert!(off > 0, "off: the same policy collides");
}
