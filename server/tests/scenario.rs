//! Scenarios: loaded by name or path, `extends` and dotted-key overrides, and
//! every unknown key, wrong type and out-of-range value rejected with a message that names the
//! key (and the allowed range); every number of the world stage comes from the scenario.

use junction::scenario::{Route, Scenario, ScenarioError};
use junction::study::play::world_for;
use junction::world::road::Road;
use std::collections::hash_map::DefaultHasher;
use std::collections::BTreeSet;
use std::hash::{Hash, Hasher};
use std::path::PathBuf;

const SHIPPED: &str = include_str!("../../scenarios/t-junction-left.toml");

fn paper() -> Scenario {
    Scenario::load("t-junction-left").unwrap()
}

fn error(text: &str) -> String {
    match Scenario::from_toml(text) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e.to_string(),
    }
}

/// `extends = "t-junction-left"` plus `body`.
fn extending(body: &str) -> String {
    format!("extends = \"t-junction-left\"\n{body}\n")
}

fn override_one(key: &str, value: toml::Value) -> Result<Scenario, ScenarioError> {
    let mut o = toml::Table::new();
    o.insert(key.into(), value);
    paper().with_overrides(o)
}

/// A file in the system temp directory, removed when dropped.
struct TempFile(PathBuf);

impl TempFile {
    fn new(name: &str, text: &str) -> Self {
        let path = std::env::temp_dir().join(format!("junction-test-{}-{name}", std::process::id()));
        std::fs::write(&path, text).unwrap();
        Self(path)
    }
    fn path(&self) -> &str {
        self.0.to_str().unwrap()
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

#[test]
fn the_built_in_scenario_is_the_shipped_file_with_the_papers_numbers() {
    let sc = paper();
    assert_eq!(sc, Scenario::from_toml(SHIPPED).unwrap());
    assert_eq!(sc.name, "t-junction-left");
    // The paper's numbers (docs/scenarios.md).
    assert_eq!(sc.time.dt, 0.2);
    assert_eq!(sc.time.decision_steps, 100);
    assert_eq!(sc.road.speed_limit, 13.4);
    assert_eq!(sc.road.lane_width, 3.5);
    assert_eq!(sc.traffic.density, 0.1);
    assert_eq!((sc.traffic.length, sc.traffic.width), (5.0, 1.8));
    let i = sc.traffic.idm;
    assert_eq!(
        (i.accel, i.decel, i.emergency_decel, i.tau, i.min_gap, i.delta),
        (2.6, 4.5, 9.0, 1.0, 2.5, 4.0)
    );
    let f = sc.traffic.speed_factor;
    assert_eq!((f.mean, f.dev, f.min, f.max), (1.0, 0.1, 0.2, 2.0));
    let b = sc.traffic.brake_light;
    assert_eq!((b.base, b.per_speed, b.when_stopped), (0.05, 0.005, true));
    assert_eq!(sc.ego.len(), 1);
    assert_eq!(sc.ego[0].route, Route::SouthLeft);
    assert_eq!(sc.ego[0].target_speed, 8.0);
    assert_eq!(sc.ego[0].go_accels, vec![0.5, 1.0, 1.5]);
    assert_eq!(sc.metrics.distance_cap, 50.0);
    assert!(junction::scenario::builtin_names().any(|n| n == "t-junction-left"));
}

#[test]
fn every_built_in_loads_under_its_own_name() {
    let names: Vec<_> = junction::scenario::builtin_names().collect();
    assert!(names.contains(&"t-junction-left"));
    for name in names {
        let sc = Scenario::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(sc.name, name);
        assert!(!sc.description.is_empty());
        // Each builds a road with one path per ego.
        assert_eq!(Road::build(&sc).paths.len(), sc.ego.len());
    }
}

#[test]
fn a_scenario_loads_from_a_path() {
    let copy = TempFile::new("copy.toml", &SHIPPED.replace("name = \"t-junction-left\"", "name = \"copy\""));
    let sc = Scenario::load(copy.path()).unwrap();
    assert_eq!(sc.name, "copy");
    assert_eq!(sc.traffic, paper().traffic);

    let small = TempFile::new("small.toml", &extending("name = \"denser\"\n[traffic]\ndensity = 0.25"));
    let sc = Scenario::load(small.path()).unwrap();
    assert_eq!((sc.name.as_str(), sc.traffic.density), ("denser", 0.25));
    // Everything else comes from the base, nested tables merged key by key.
    assert_eq!(sc.traffic.idm, paper().traffic.idm);
    assert_eq!(sc.road, paper().road);
}

/// Issue 30, finding 11: `extends = "four-way-two-egos"` failed with "missing field
/// `invalid_action`", as a built-in that itself extends another was read without its base.
#[test]
fn every_built_in_can_be_extended() {
    use junction::scenario::builtin_names;
    let mut extending_ones = 0;
    for name in builtin_names() {
        let text = junction::scenario::builtin(name).unwrap();
        extending_ones += usize::from(text.contains("\nextends = "));
        let plain = Scenario::from_toml(&format!("extends = \"{name}\"\n"))
            .unwrap_or_else(|e| panic!("extends = \"{name}\": {e}"));
        assert_eq!(plain, Scenario::load(name).unwrap(), "extends = \"{name}\" is {name} itself");
        let denser = Scenario::from_toml(&format!(
            "extends = \"{name}\"\nname = \"mine\"\n[traffic]\ndensity = 0.3\n"
        ))
        .unwrap();
        assert_eq!((denser.name.as_str(), denser.traffic.density), ("mine", 0.3), "{name}");
        assert_eq!(denser.ego, plain.ego, "{name}: the rest comes from the base chain");
    }
    assert!(extending_ones >= 2, "the built-ins that extend others are among those checked");
}

#[test]
fn an_unknown_name_is_named_with_the_built_ins() {
    let msg = Scenario::load("t-junction-rigth").unwrap_err().to_string();
    assert!(msg.contains("'t-junction-rigth'") && msg.contains("t-junction-left"), "{msg}");
    let msg = Scenario::load("/nonexistent/dir/scenario.toml").unwrap_err().to_string();
    assert!(msg.contains("/nonexistent/dir/scenario.toml"), "{msg}");
    let msg = error("extends = \"no-such-base\"\n");
    assert!(msg.contains("extends") && msg.contains("no-such-base"), "{msg}");
    assert!(error("extends = 3\n").contains("extends"));
}

#[test]
fn unknown_keys_are_rejected_by_name() {
    let msg = error(&extending("[traffic]\ndensty = 0.1"));
    assert!(msg.contains("traffic.densty"), "{msg}");
    // The message lists what the section does accept.
    assert!(msg.contains("density"), "{msg}");
    let msg = error(&extending("[traffic.idm]\ntau = 1.0\nheadway = 1.0"));
    assert!(msg.contains("traffic.idm.headway"), "{msg}");
    let msg = error(&extending("colour = \"red\""));
    assert!(msg.contains("colour"), "{msg}");
    let msg = error(&extending("[weather]\nrain = true"));
    assert!(msg.contains("weather"), "{msg}");
}

#[test]
fn wrong_types_are_rejected_by_key() {
    let msg = error(&extending("[traffic]\ndensity = \"high\""));
    assert!(msg.contains("traffic.density") && msg.contains("string"), "{msg}");
    let msg = error(&extending("[time]\ndecision_steps = 10.5"));
    assert!(msg.contains("time.decision_steps"), "{msg}");
    let msg = error(&extending("[traffic.brake_light]\nwhen_stopped = 1"));
    assert!(msg.contains("traffic.brake_light.when_stopped"), "{msg}");
    let msg = error(&extending("[road]\nlayout = \"roundabout\""));
    assert!(msg.contains("road.layout") && msg.contains("roundabout"), "{msg}");
    // Integers are fine where a float is expected.
    assert_eq!(Scenario::from_toml(&extending("[traffic]\ndensity = 0")).unwrap().traffic.density, 0.0);
}

#[test]
fn out_of_range_values_name_the_key_and_the_range() {
    let cases = [
        ("[traffic]\ndensity = -1", "traffic.density = -1", "[0, 5]"),
        // At most one vehicle per step: 1/dt.
        ("[traffic]\ndensity = 6", "traffic.density = 6", "[0, 5]"),
        ("[time]\ndt = 0", "time.dt = 0", "[0.01, 1]"),
        ("[time]\ndt = -0.2", "time.dt = -0.2", "[0.01, 1]"),
        ("[traffic.idm]\nemergency_decel = 3.0", "traffic.idm.emergency_decel = 3", "[4.5, 50]"),
        ("[traffic.idm]\ntau = 0", "traffic.idm.tau = 0", "(0, 10]"),
        ("[traffic]\nimperfection = 1.5", "traffic.imperfection = 1.5", "[0, 1]"),
        ("[traffic]\nwidth = 4.0", "traffic.width = 4", "(0, 3.5]"),
        ("[road]\nspeed_limit = nan", "road.speed_limit = NaN", "(0, 70]"),
        ("[traffic.speed_factor]\nmean = 2.5", "traffic.speed_factor.mean = 2.5", "[0.2, 2]"),
        ("[metrics]\ndistance_cap = 0", "metrics.distance_cap = 0", "(0, 1000]"),
    ];
    for (body, key, range) in cases {
        let msg = error(&extending(body));
        assert!(msg.contains(key) && msg.contains(range), "{body}: {msg}");
    }
    // The density's upper bound follows dt.
    let msg = error(&extending("[time]\ndt = 0.5\n[traffic]\ndensity = 2.5"));
    assert!(msg.contains("traffic.density = 2.5") && msg.contains("[0, 2]"), "{msg}");
    // Every violation is reported, not just the first.
    let msg = error(&extending("[time]\ndt = 0\n[traffic]\nimperfection = 2"));
    assert!(msg.contains("time.dt") && msg.contains("traffic.imperfection"), "{msg}");
}

#[test]
fn ego_values_are_checked_per_ego() {
    let ego = |extra: &str| {
        extending(&format!(
            "[[ego]]\nname = \"a\"\nroute = \"south-left\"\nlength = 5.0\nwidth = 1.8\nstop_gap = 1.0\n\
             target_speed = 8.0\ngo_accels = [1.0]\n{extra}"
        ))
    };
    assert!(Scenario::from_toml(&ego("")).is_ok());
    let msg = error(&ego("[[ego]]\nname = \"a\"\nroute = \"south-right\"\nlength = 5.0\nwidth = 1.8\nstop_gap = 1.0\ntarget_speed = 20.0\ngo_accels = []"));
    assert!(msg.contains("ego[1].name"), "{msg}");
    assert!(msg.contains("ego[1].target_speed = 20") && msg.contains("(0, 13.4]"), "{msg}");
    assert!(msg.contains("ego[1].go_accels"), "{msg}");
    let msg = error(&ego("").replace("route = \"south-left\"", "route = \"north-left\""));
    assert!(msg.contains("ego[0].route") && msg.contains("four-way"), "{msg}");
    let msg = error(&ego("").replace("stop_gap = 1.0", "stop_gap = 16.0"));
    assert!(msg.contains("ego[0].stop_gap = 16") && msg.contains("[0, 15]"), "{msg}");
    let msg = error(&ego("").replace("route = \"south-left\"\n", ""));
    assert!(msg.contains("ego[0]") && msg.contains("route"), "{msg}");
}

#[test]
fn bad_toml_is_a_syntax_error_with_its_position() {
    let msg = error(&extending("[traffic\ndensity = 0.1"));
    assert!(msg.contains("not valid TOML") && msg.contains("line 2"), "{msg}");
    assert!(matches!(Scenario::from_toml("density = = 1"), Err(ScenarioError::Syntax(_))));
}

#[test]
fn overrides_round_trip() {
    let sc = paper();
    assert_eq!(sc.with_overrides(toml::Table::new()).unwrap(), sc);
    assert_eq!(Scenario::from_toml(&sc.to_toml()).unwrap(), sc);
    let d = override_one("traffic.density", toml::Value::Float(0.25)).unwrap();
    assert_eq!(d.traffic.density, 0.25);
    let mut back = d.clone();
    back.traffic.density = sc.traffic.density;
    assert_eq!(back, sc, "an override changes only its key");
    let deep = override_one("traffic.idm.tau", toml::Value::Float(1.5)).unwrap();
    assert_eq!(deep.traffic.idm.tau, 1.5);
    assert_eq!(deep.traffic.idm.accel, sc.traffic.idm.accel);
    // Several at once, then back again.
    let mut o = toml::Table::new();
    o.insert("time.dt".into(), toml::Value::Float(0.1));
    o.insert("road.lane_width".into(), toml::Value::Float(3.2));
    let two = sc.with_overrides(o).unwrap();
    assert_eq!((two.time.dt, two.road.lane_width), (0.1, 3.2));
    let mut o = toml::Table::new();
    o.insert("time.dt".into(), toml::Value::Float(0.2));
    o.insert("road.lane_width".into(), toml::Value::Float(3.5));
    assert_eq!(two.with_overrides(o).unwrap(), sc);
}

#[test]
fn overrides_are_validated_like_files() {
    let msg = override_one("traffic.densty", toml::Value::Float(0.1)).unwrap_err().to_string();
    assert!(msg.contains("traffic.densty"), "{msg}");
    let msg = override_one("time.dt", toml::Value::Float(0.0)).unwrap_err().to_string();
    assert!(msg.contains("time.dt = 0") && msg.contains("[0.01, 1]"), "{msg}");
    let msg = override_one("traffic.density", toml::Value::String("high".into())).unwrap_err().to_string();
    assert!(msg.contains("traffic.density"), "{msg}");
}

// ---- every number is used --------------------------------------------------------------------

/// Numeric and boolean leaves of a TOML table as dotted keys (`ego[0].length` in arrays of tables).
fn leaves(prefix: &str, v: &toml::Value, out: &mut BTreeSet<String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                leaves(&key, v, out);
            }
        }
        toml::Value::Array(a) if a.iter().all(|x| x.is_table()) && !a.is_empty() => {
            for (i, x) in a.iter().enumerate() {
                leaves(&format!("{prefix}[{i}]"), x, out);
            }
        }
        toml::Value::Float(_) | toml::Value::Integer(_) | toml::Value::Boolean(_) | toml::Value::Array(_) => {
            out.insert(prefix.to_string());
        }
        _ => {}
    }
}

/// Keys the world stage does not read: the sections of the later stages (sensing, shield, env,
/// …: everything but time, road, traffic, ego and metrics), the episode-level time keys, and the
/// go accelerations (the episode runner maps actions to them).
fn not_the_worlds(key: &str) -> bool {
    let section = key.split(['.', '[']).next().unwrap_or("");
    !matches!(section, "time" | "road" | "traffic" | "ego" | "metrics")
        || matches!(
            key,
            "time.decision_steps"
                | "time.warmup"
                | "time.settle"
                | "time.max_start_wait"
                | "ego[0].go_accels"
        )
}

/// Every key the world stage reads, with a changed value that keeps the scenario valid.
fn perturbations() -> Vec<(&'static str, toml::Value)> {
    use toml::Value::{Boolean as B, Float as F};
    vec![
        ("time.dt", F(0.1)),
        ("road.lane_width", F(3.0)),
        ("road.arm_length", F(200.0)),
        ("road.speed_limit", F(12.0)),
        ("road.approach_length", F(25.0)),
        ("road.exit_length", F(20.0)),
        ("traffic.density", F(0.2)),
        ("traffic.length", F(4.5)),
        ("traffic.width", F(2.0)),
        ("traffic.depart_speed_factor", F(0.5)),
        ("traffic.imperfection", F(0.2)),
        ("traffic.idm.accel", F(2.0)),
        ("traffic.idm.decel", F(4.0)),
        ("traffic.idm.emergency_decel", F(7.0)),
        ("traffic.idm.tau", F(1.5)),
        ("traffic.idm.min_gap", F(2.0)),
        ("traffic.idm.delta", F(3.0)),
        ("traffic.idm.stepping", F(0.05)),
        // The clip bounds only matter where they cut the normal(1, 0.1): move them inside it.
        ("traffic.speed_factor.mean", F(1.05)),
        ("traffic.speed_factor.dev", F(0.2)),
        ("traffic.speed_factor.min", F(0.95)),
        ("traffic.speed_factor.max", F(1.05)),
        ("traffic.brake_light.base", F(0.1)),
        ("traffic.brake_light.per_speed", F(0.01)),
        ("traffic.brake_light.when_stopped", B(false)),
        ("metrics.distance_cap", F(40.0)),
        ("ego[0].length", F(4.5)),
        ("ego[0].width", F(1.6)),
        ("ego[0].stop_gap", F(2.0)),
        ("ego[0].target_speed", F(7.0)),
    ]
}

fn apply(sc: &Scenario, key: &str, v: &toml::Value) -> Scenario {
    // Arrays of tables are replaced whole by dotted overrides, so ego keys are set directly.
    if let Some(field) = key.strip_prefix("ego[0].") {
        let mut sc = sc.clone();
        let x = v.as_float().unwrap();
        let e = &mut sc.ego[0];
        match field {
            "length" => e.length = x,
            "width" => e.width = x,
            "stop_gap" => e.stop_gap = x,
            "target_speed" => e.target_speed = x,
            _ => unreachable!("{key}"),
        }
        sc.validate().unwrap();
        return sc;
    }
    let mut o = toml::Table::new();
    o.insert(key.into(), v.clone());
    sc.with_overrides(o).unwrap_or_else(|e| panic!("{key}: {e}"))
}

/// A hash of the road geometry and of two whole world trajectories in dense traffic with an ego
/// that goes halfway through (so traffic brakes for it, and in the second run stands behind it).
fn fingerprint(sc: &Scenario) -> u64 {
    let mut h = DefaultHasher::new();
    let road = Road::build(sc);
    for l in &road.lanes {
        (l.length.to_bits(), l.start.x.to_bits(), l.start.y.to_bits(), l.band.half_width.to_bits())
            .hash(&mut h);
    }
    for p in &road.paths {
        (p.curve.length().to_bits(), p.stop_s.to_bits(), p.clear_s.to_bits()).hash(&mut h);
        for c in &p.conflicts {
            (c.ego_enter.to_bits(), c.ego_exit.to_bits(), c.lane_lo.to_bits(), c.lane_hi.to_bits())
                .hash(&mut h);
        }
    }
    let mut dense = sc.clone();
    dense.traffic.density = (sc.traffic.density * 3.0).min(0.9 / sc.time.dt);
    // Second run: an ego that crawls across at 0.3 m/s, so traffic queues and stands behind it.
    let mut crawl = dense.clone();
    crawl.ego[0].target_speed = 0.3;
    for sc in [dense, crawl] {
        let mut w = world_for(sc, 1);
        for k in 0..4_000 {
            if k == 2_000 {
                w.egos[0].commit(0.5);
            }
            w.step();
            (w.braking, w.truth[0].min_gap.to_bits(), w.truth[0].collided, w.egos[0].s.to_bits())
                .hash(&mut h);
            for lane in &w.lanes {
                lane.pending.hash(&mut h);
                for v in &lane.vehicles {
                    (v.id.0, v.pos.to_bits(), v.speed.to_bits(), v.v0.to_bits(), v.braking).hash(&mut h);
                }
            }
        }
    }
    h.finish()
}

#[test]
fn every_number_of_the_world_stage_comes_from_the_scenario() {
    let table: toml::Table = SHIPPED.parse().unwrap();
    let mut keys = BTreeSet::new();
    leaves("", &toml::Value::Table(table), &mut keys);
    let tested: BTreeSet<String> = perturbations().iter().map(|(k, _)| k.to_string()).collect();
    let untested: Vec<_> = keys.iter().filter(|k| !tested.contains(*k) && !not_the_worlds(k)).collect();
    assert!(untested.is_empty(), "shipped keys without a usage check here: {untested:?}");

    let sc = paper();
    let base = fingerprint(&sc);
    assert_eq!(base, fingerprint(&sc), "the fingerprint is deterministic");
    let mut unused = vec![];
    for (key, v) in perturbations() {
        let changed = apply(&sc, key, &v);
        assert_ne!(changed, sc, "{key} did not change the scenario");
        if fingerprint(&changed) == base {
            unused.push(key);
        }
    }
    assert!(unused.is_empty(), "changing these had no effect on the road or the world: {unused:?}");
}

#[test]
fn lane_width_moves_the_paths_and_traffic_length_the_gaps() {
    // Two spot checks by hand. Lane width: the left turn's radius is 1.5·w, so its length grows
    // by 1.5·(π/2)·Δw.
    let sc = paper();
    let wider = apply(&sc, "road.lane_width", &toml::Value::Float(4.0));
    let (a, b) = (Road::build(&sc).paths[0].curve.length(), Road::build(&wider).paths[0].curve.length());
    assert!((b - a - 1.5 * std::f64::consts::FRAC_PI_2 * 0.5).abs() < 1e-9, "{a} → {b}");
    // Traffic length: vehicles enter with their rear at the lane start, so the first vehicle's
    // front is at `length`.
    for len in [4.0, 5.0, 7.0] {
        let mut o = toml::Table::new();
        o.insert("traffic.length".into(), toml::Value::Float(len));
        o.insert("traffic.density".into(), toml::Value::Float(1.0));
        let mut w = world_for(sc.with_overrides(o).unwrap(), 3);
        while w.lanes[0].vehicles.is_empty() {
            w.step();
        }
        assert_eq!(w.lanes[0].vehicles[0].pos, len);
    }
}
