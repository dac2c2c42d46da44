//! Range checks: every violation names its key, its value and the allowed range.

use super::{ActionKind, CostTerm, InvalidAction, Layout, Route, Scenario, ScenarioError, ShieldMode};

/// Most false detections per step `sensing.clutter` may ask for (its Poisson draw is also cut
/// at `sensing::MAX_CLUTTER` per step).
const MAX_CLUTTER_RATE: f64 = 10.0;
/// Most steps of `sensing.latency`: each sensor keeps this many steps of detections.
pub(crate) const MAX_LATENCY_STEPS: u64 = 50;
/// Most polygons in `sensing.occluders`, and corners per polygon: every detection is tested
/// against every edge.
const MAX_OCCLUDERS: usize = 16;
const MAX_OCCLUDER_CORNERS: usize = 16;
/// Most steps `sensing.coast_steps` may keep a track without a detection: the shield widens a
/// coasting track's margin to `traffic_quadratic` at the horizon plus the coasted time, fitted
/// only up to the slowest go's horizon, so a long coast extrapolates the fit.
pub(crate) const MAX_COAST_STEPS: u32 = 50;

struct Check(Vec<String>);

impl Check {
    fn range(&mut self, key: &str, v: f64, lo: f64, hi: f64, unit: &str) {
        if !(v.is_finite() && v >= lo && v <= hi) {
            self.0.push(format!("{key} = {v}: must be in [{lo}, {hi}]{unit}"));
        }
    }
    fn positive(&mut self, key: &str, v: f64, hi: f64, unit: &str) {
        if !(v.is_finite() && v > 0.0 && v <= hi) {
            self.0.push(format!("{key} = {v}: must be in (0, {hi}]{unit}"));
        }
    }
    fn fail(&mut self, msg: String) {
        self.0.push(msg);
    }
}

pub(super) fn validate(s: &Scenario) -> Result<(), ScenarioError> {
    let mut c = Check(Vec::new());
    let t = &s.time;
    c.range("time.dt", t.dt, 0.01, 1.0, " s");
    if !(1..=100_000).contains(&t.decision_steps) {
        c.fail(format!("time.decision_steps = {}: must be in [1, 100000]", t.decision_steps));
    }
    c.range("time.warmup", t.warmup, 0.0, 3600.0, " s");
    c.range("time.max_start_wait", t.max_start_wait, 0.0, 36_000.0, " s");
    c.range("time.settle", t.settle, 0.0, t.warmup.max(0.0), " s (at most time.warmup)");
    if !(1..=1_000_000).contains(&t.max_go_steps) {
        c.fail(format!("time.max_go_steps = {}: must be in [1, 1000000] world steps", t.max_go_steps));
    }

    let r = &s.road;
    c.positive("road.lane_width", r.lane_width, 10.0, " m");
    c.range("road.arm_length", r.arm_length, 20.0, 5000.0, " m");
    c.positive("road.speed_limit", r.speed_limit, 70.0, " m/s");
    c.range("road.approach_length", r.approach_length, 1.0, 500.0, " m");
    c.range("road.exit_length", r.exit_length, 1.0, 500.0, " m");

    let tr = &s.traffic;
    let max_density = if t.dt > 0.0 { 1.0 / t.dt } else { f64::INFINITY };
    c.range("traffic.density", tr.density, 0.0, max_density, " vehicles/s per lane (at most one per step)");
    c.range("traffic.length", tr.length, 1.0, 30.0, " m");
    c.positive("traffic.width", tr.width, r.lane_width.max(0.0), " m (at most road.lane_width)");
    c.range("traffic.depart_speed_factor", tr.depart_speed_factor, 0.0, 1.0, "");
    let i = &tr.idm;
    c.positive("traffic.idm.accel", i.accel, 20.0, " m/s²");
    c.positive("traffic.idm.decel", i.decel, 20.0, " m/s²");
    c.range(
        "traffic.idm.emergency_decel",
        i.emergency_decel,
        i.decel.max(0.0),
        50.0,
        " m/s² (at least traffic.idm.decel)",
    );
    c.positive("traffic.idm.tau", i.tau, 10.0, " s");
    c.range("traffic.idm.min_gap", i.min_gap, 0.0, 20.0, " m");
    c.positive("traffic.idm.delta", i.delta, 20.0, "");
    c.range("traffic.idm.stepping", i.stepping, 0.01, 10.0, " s");
    let f = &tr.speed_factor;
    c.positive("traffic.speed_factor.min", f.min, 5.0, "");
    c.range("traffic.speed_factor.max", f.max, f.min.max(0.0), 5.0, " (at least traffic.speed_factor.min)");
    c.range("traffic.speed_factor.mean", f.mean, f.min.max(0.0), f.max.max(0.0), " (between min and max)");
    c.range("traffic.speed_factor.dev", f.dev, 0.0, 2.0, "");
    c.range("traffic.imperfection", tr.imperfection, 0.0, 1.0, "");
    c.range("traffic.brake_light.base", tr.brake_light.base, 0.0, 10.0, "");
    c.range("traffic.brake_light.per_speed", tr.brake_light.per_speed, 0.0, 10.0, "");
    let sp = &tr.speeders;
    c.range("traffic.speeders.share", sp.share, 0.0, 1.0, " (share of drivers)");
    c.range("traffic.speeders.min", sp.min, 1.0, 5.0, " (a speed factor)");
    c.range("traffic.speeders.max", sp.max, sp.min.max(1.0), 5.0, " (at least traffic.speeders.min)");
    c.range("traffic.non_yielding", tr.non_yielding, 0.0, 1.0, " (share of drivers)");

    if s.ego.is_empty() {
        c.fail("ego: a scenario needs at least one [[ego]]".into());
    }
    if s.ego.len() > 16 {
        c.fail(format!("ego: {} egos, at most 16 are supported", s.ego.len()));
    }
    for (n, e) in s.ego.iter().enumerate() {
        let k = |f: &str| format!("ego[{n}].{f}");
        if e.name.is_empty() || s.ego[..n].iter().any(|o| o.name == e.name) {
            c.fail(format!("{} = '{}': must be non-empty and unique", k("name"), e.name));
        }
        // Egos that start on the same approach would start on top of each other and collide in
        // every episode.
        let approach = |r: Route| match r {
            Route::SouthLeft | Route::SouthRight => "the south stem",
            Route::NorthLeft | Route::NorthRight => "the north stem",
            Route::EastLeft => "the westbound main road",
            Route::WestLeft => "the eastbound main road",
        };
        if let Some(o) = s.ego[..n].iter().find(|o| approach(o.route) == approach(e.route)) {
            c.fail(format!(
                "{}: ego '{}' and ego '{}' both start on {}: at most one ego per approach",
                k("route"),
                o.name,
                e.name,
                approach(e.route)
            ));
        }
        let needs_north = matches!(e.route, Route::NorthLeft | Route::NorthRight | Route::WestLeft);
        if needs_north && s.road.layout != Layout::FourWay {
            c.fail(format!("{}: route {:?} needs road.layout = \"four-way\"", k("route"), e.route));
        }
        c.positive(&k("length"), e.length, 30.0, " m");
        c.positive(&k("width"), e.width, r.lane_width.max(0.0), " m (at most road.lane_width)");
        c.range(
            &k("stop_gap"),
            e.stop_gap,
            0.0,
            (r.approach_length - e.length).max(0.0),
            " m (the ego must fit on its approach)",
        );
        c.positive(
            &k("target_speed"),
            e.target_speed,
            r.speed_limit.max(0.0),
            " m/s (at most road.speed_limit)",
        );
        if !(1..=8).contains(&e.go_accels.len()) {
            c.fail(format!("{}: {} entries, must have 1 to 8", k("go_accels"), e.go_accels.len()));
        }
        for (j, a) in e.go_accels.iter().enumerate() {
            c.positive(&format!("{}[{j}]", k("go_accels")), *a, 10.0, " m/s²");
        }
        c.positive(&k("max_accel"), e.max_accel, 10.0, " m/s²");
        if s.env.action == ActionKind::Continuous && n > 0 && e.max_accel != s.ego[0].max_accel {
            c.fail(format!(
                "{} = {}: with env.action = \"continuous\" every ego must have ego[0]'s max_accel ({}): \
                 the agents share one action space",
                k("max_accel"),
                e.max_accel,
                s.ego[0].max_accel
            ));
        }
    }
    if s.env.action == ActionKind::Continuous && s.env.invalid_action == InvalidAction::Error {
        c.fail(
            "env.action = \"continuous\" needs env.invalid_action = \"wait\": a continuous request has no \
             mask to respect, so an unsafe one is carried out as wait (and counts an intervention)"
                .into(),
        );
    }
    let se = &s.sensing;
    c.range("sensing.range", se.range, 1.0, r.arm_length.max(1.0), " m (at most road.arm_length)");
    c.range("sensing.position_noise", se.position_noise, 0.0, 10.0, " m");
    c.positive("sensing.process_noise", se.process_noise, 20.0, " m/s²");
    c.positive("sensing.initial_speed_std", se.initial_speed_std, 50.0, " m/s");
    c.range("sensing.warmup", se.warmup, 0.0, t.warmup.max(0.0), " s (at most time.warmup)");
    c.range("sensing.p_detect", se.p_detect, 0.0, 1.0, " (probability per vehicle and step)");
    c.range("sensing.clutter", se.clutter, 0.0, MAX_CLUTTER_RATE, " false detections per step");
    c.range("sensing.latency", se.latency, 0.0, 5.0, " s");
    if se.latency.is_finite() && se.latency > 0.0 && t.dt > 0.0 {
        let steps = se.latency / t.dt;
        if (steps - steps.round()).abs() > 1e-6 {
            c.fail(format!(
                "sensing.latency = {}: must be a whole number of time.dt = {} s steps",
                se.latency, t.dt
            ));
        } else if steps.round() > MAX_LATENCY_STEPS as f64 {
            c.fail(format!(
                "sensing.latency = {}: {} steps of time.dt, at most {MAX_LATENCY_STEPS}",
                se.latency,
                steps.round()
            ));
        }
    }
    if se.coast_steps > MAX_COAST_STEPS {
        c.fail(format!(
            "sensing.coast_steps = {}: must be in [0, {MAX_COAST_STEPS}] steps of time.dt",
            se.coast_steps
        ));
    }
    if se.occluders.len() > MAX_OCCLUDERS {
        c.fail(format!("sensing.occluders: {} polygons, at most {MAX_OCCLUDERS}", se.occluders.len()));
    }
    for (n, poly) in se.occluders.iter().enumerate() {
        if !(3..=MAX_OCCLUDER_CORNERS).contains(&poly.len()) {
            c.fail(format!(
                "sensing.occluders[{n}]: {} corners, a polygon needs 3 to {MAX_OCCLUDER_CORNERS}",
                poly.len()
            ));
        }
        for (j, p) in poly.iter().enumerate() {
            for (axis, v) in ["x", "y"].iter().zip(p) {
                c.range(&format!("sensing.occluders[{n}][{j}].{axis}"), *v, -10_000.0, 10_000.0, " m");
            }
        }
    }
    let sh = &s.shield;
    c.range("shield.detection_margin", sh.detection_margin, 0.0, 50.0, " m");
    for (i, q) in sh.traffic_quadratic.iter().enumerate() {
        c.range(&format!("shield.traffic_quadratic[{i}]"), *q, 0.0, 100.0, "");
    }
    c.positive("shield.quadratic_sigmas", sh.quadratic_sigmas, 100.0, "");
    c.range("shield.lateral_margin", sh.lateral_margin, 0.0, 10.0, " m");
    c.range("shield.extra_margin", sh.extra_margin, 0.0, 100.0, " m");
    c.range("shield.acceleration_allowance", sh.acceleration_allowance, 0.0, 20.0, " m/s²");
    c.range("shield.unseen_speed_factor", sh.unseen_speed_factor, 0.0, 5.0, " (0 = no phantom traffic)");
    for (i, q) in sh.ego_quadratic.iter().enumerate() {
        c.range(&format!("shield.ego_quadratic[{i}]"), *q, 0.0, 100.0, "");
    }
    if !(1..=10_000).contains(&sh.horizon_steps) {
        c.fail(format!("shield.horizon_steps = {}: must be in [1, 10000]", sh.horizon_steps));
    }
    if !(sh.alpha_c.is_finite() && (0.0..1.0).contains(&sh.alpha_c)) {
        c.fail(format!("shield.alpha_c = {}: must be in [0, 1)", sh.alpha_c));
    }
    c.range("shield.kappa_c", sh.kappa_c, 0.0, 100.0, "");
    if let Some(r) = s.observation.range {
        c.range("observation.range", r, 1.0, se.range.max(1.0), " m (at most sensing.range)");
    }
    if !(1..=1000).contains(&s.observation.bins) {
        c.fail(format!("observation.bins = {}: must be in [1, 1000]", s.observation.bins));
    }
    let rw = &s.reward;
    for (k, v) in [
        ("reward.braking.success", rw.braking.success),
        ("reward.braking.per_braking_step", rw.braking.per_braking_step),
        ("reward.braking.timeout", rw.braking.timeout),
        ("reward.braking.collision", rw.braking.collision),
        ("reward.margin.scale", rw.margin.scale),
        ("reward.margin.offset", rw.margin.offset),
        ("reward.margin.timeout", rw.margin.timeout),
        ("reward.margin.collision", rw.margin.collision),
    ] {
        c.range(k, v, -1e6, 1e6, "");
    }
    c.positive("metrics.distance_cap", s.metrics.distance_cap, 1000.0, " m");
    if !sh.enabled && sh.mode == ShieldMode::Replace {
        c.fail(
            "shield.mode = \"replace\" needs shield.enabled = true (enabled = false is an older \"off\")"
                .into(),
        );
    }
    let co = &s.cost;
    c.positive(
        "cost.near_miss_gap",
        co.near_miss_gap,
        s.metrics.distance_cap.max(0.0),
        " m (at most metrics.distance_cap)",
    );
    for term in CostTerm::ALL {
        c.range(&format!("cost.weights.{}", term.name()), co.weights.of(term), 0.0, 1e6, "");
    }

    if c.0.is_empty() {
        Ok(())
    } else {
        Err(ScenarioError::Invalid(c.0))
    }
}

/// Valid settings under which the guarantee does not cover every driver (`Scenario::warnings`).
pub(super) fn warnings(s: &Scenario) -> Vec<String> {
    let mut w = Vec::new();
    let sp = &s.traffic.speeders;
    let u = s.shield.unseen_speed_factor;
    if sp.share > 0.0 && sp.max > u && s.shield.enabled && s.shield.mode != ShieldMode::Off {
        let cover = s.unseen_speed_cover();
        w.push(format!(
            "traffic.speeders.max = {} exceeds shield.unseen_speed_factor = {u}: {:.1} % of the speeders \
             (traffic.speeders.share = {}) can arrive from beyond the sensing range faster than the \
             shield's phantom, outside its guarantee (unseen speed cover {:.6}); set \
             shield.unseen_speed_factor to at least {} to cover them (docs/safety.md §8.1)",
            sp.max,
            100.0 * (1.0 - cover.speeders_cover),
            sp.share,
            cover.unseen_speed_cover,
            sp.max
        ));
    }
    w
}
