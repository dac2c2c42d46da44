//! Emission and insertion, as SUMO does them: a lane emits a vehicle with probability
//! p·dt in each step, at most one per step; a blocked insertion waits in the lane's queue and is
//! never dropped; an insertion needs a gap of at least min_gap + v·τ to the vehicle ahead.
//!
//! Emissions are observed from outside the world: in a step, a lane's emission count is the
//! change of its pending queue plus the vehicles that appeared on it (new ids at the lane start).
//! The statistical bounds are ±4σ of the exact binomial / geometric laws, with fixed seeds.

use junction::scenario::Scenario;
use junction::study::play::world_for;
use junction::world::World;
use std::collections::HashSet;

fn scenario(density: f64, dt: f64) -> Scenario {
    let mut o = toml::Table::new();
    o.insert("traffic.density".into(), toml::Value::Float(density));
    o.insert("time.dt".into(), toml::Value::Float(dt));
    Scenario::load("t-junction-left").unwrap().with_overrides(o).unwrap()
}

/// What happened on each lane in each step.
#[derive(Default)]
struct LaneLog {
    /// Steps (1-based: the step count after the step) at which the lane emitted a vehicle.
    emissions: Vec<u64>,
    /// Steps at which a vehicle was inserted.
    insertions: Vec<u64>,
    max_pending: u32,
}

/// Steps `world` `steps` times and logs emissions and insertions, checking on the way that each
/// step emits and inserts at most one vehicle per lane, that new vehicles appear at the lane start
/// and that every insertion respects the gap rule.
fn observe(world: &mut World, steps: u64) -> Vec<LaneLog> {
    let sc = world.scenario.clone();
    let (len, min_gap, tau) = (sc.traffic.length, sc.traffic.idm.min_gap, sc.traffic.idm.tau);
    let mut seen: HashSet<u32> = HashSet::new();
    let mut logs: Vec<LaneLog> = world.lanes.iter().map(|_| LaneLog::default()).collect();
    let mut pending: Vec<u32> = world.lanes.iter().map(|l| l.pending).collect();
    for l in &world.lanes {
        seen.extend(l.vehicles.iter().map(|v| v.id.0));
    }
    for _ in 0..steps {
        world.step();
        for (i, lane) in world.lanes.iter().enumerate() {
            let mut new = 0u32;
            for (k, v) in lane.vehicles.iter().enumerate() {
                if seen.insert(v.id.0) {
                    new += 1;
                    assert_eq!(k, lane.vehicles.len() - 1, "a new vehicle enters behind all others");
                    assert_eq!(v.pos, len, "a new vehicle enters with its rear at the lane start");
                    assert!(v.speed >= 0.0 && v.speed <= v.v0);
                    if k > 0 {
                        let ahead = &lane.vehicles[k - 1];
                        let gap = ahead.pos - len - v.pos;
                        assert!(
                            gap >= min_gap + v.speed * tau - 1e-9,
                            "step {}: inserted at {} m/s with gap {gap} < {}",
                            world.step,
                            v.speed,
                            min_gap + v.speed * tau
                        );
                    }
                }
            }
            assert!(new <= 1, "step {}: {new} insertions on lane {i}", world.step);
            let emitted = lane.pending as i64 - pending[i] as i64 + new as i64;
            assert!(
                emitted == 0 || emitted == 1,
                "step {}: lane {i} emitted {emitted} (pending {} -> {}, {new} inserted)",
                world.step,
                pending[i],
                lane.pending
            );
            if emitted == 1 {
                logs[i].emissions.push(world.step);
            }
            if new == 1 {
                logs[i].insertions.push(world.step);
            }
            pending[i] = lane.pending;
            logs[i].max_pending = logs[i].max_pending.max(lane.pending);
        }
    }
    logs
}

/// `|count − n·q| ≤ 4·√(n·q·(1−q))`: a Binomial(n, q) count within 4σ.
fn assert_binomial(what: &str, count: usize, n: u64, q: f64) {
    let (n, c) = (n as f64, count as f64);
    let sd = (n * q * (1.0 - q)).sqrt();
    assert!(
        (c - n * q).abs() <= 4.0 * sd,
        "{what}: {c} in {n} steps, expected {:.1} ± {:.1} (4σ)",
        n * q,
        4.0 * sd
    );
}

const STEPS: u64 = 200_000; // 40,000 s at dt 0.2

#[test]
fn emission_and_insertion_rates_match_p_per_second_per_lane() {
    for (density, seed) in [(0.1, 11), (0.3, 12)] {
        let sc = scenario(density, 0.2);
        let q = density * 0.2;
        let mut w = world_for(sc, seed);
        let logs = observe(&mut w, STEPS);
        assert_eq!(logs.len(), 2);
        for (i, log) in logs.iter().enumerate() {
            assert_binomial(&format!("density {density} lane {i} emissions"), log.emissions.len(), STEPS, q);
            // Nothing is dropped: every emitted vehicle is either on the road already or queued.
            assert_eq!(log.emissions.len(), log.insertions.len() + w.lanes[i].pending as usize);
            // Below the lane's capacity (~0.43 vehicles/s, see the 4/s test) the queue stays
            // short (over 16 seeds its maximum in 40,000 s was 3–4 at 0.1/s and 8–12 at 0.3/s),
            // so insertions run at the emission rate.
            let cap = if density < 0.2 { 8 } else { 25 };
            assert!(log.max_pending <= cap, "density {density} lane {i}: queue reached {}", log.max_pending);
            assert_binomial(
                &format!("density {density} lane {i} insertions"),
                log.insertions.len(),
                STEPS,
                q,
            );
            let per_second = log.insertions.len() as f64 / (STEPS as f64 * 0.2);
            assert!((per_second - density).abs() < 0.1 * density, "{per_second} vehicles/s");
        }
    }
}

#[test]
fn emission_headways_are_geometric() {
    for (density, seed) in [(0.1, 21), (0.3, 22)] {
        let dt = 0.2;
        let q: f64 = density * dt;
        let mut w = world_for(scenario(density, dt), seed);
        let logs = observe(&mut w, STEPS);
        for (i, log) in logs.iter().enumerate() {
            let headways: Vec<u64> = log.emissions.windows(2).map(|e| e[1] - e[0]).collect();
            let n = headways.len() as f64;
            assert!(n > 1000.0);
            // Headway K in steps ~ Geometric(q) on {1, 2, …}: E K = 1/q, Var K = (1−q)/q².
            let mean = headways.iter().sum::<u64>() as f64 / n;
            let sd_mean = ((1.0 - q) / (q * q) / n).sqrt();
            assert!(
                (mean - 1.0 / q).abs() <= 4.0 * sd_mean,
                "density {density} lane {i}: mean headway {mean} steps, expected {} ± {}",
                1.0 / q,
                4.0 * sd_mean
            );
            assert!(headways.iter().all(|&k| k >= 1));
            // P(headway > h) = (1 − q)^(h/dt), at h = 1, 5, 10, 20 and 40 s.
            for h in [1.0, 5.0, 10.0, 20.0, 40.0] {
                let k = (h / dt).round() as u64;
                let expect = (1.0 - q).powf(h / dt);
                let got = headways.iter().filter(|&&x| x > k).count() as f64 / n;
                let sd = (expect * (1.0 - expect) / n).sqrt();
                assert!(
                    (got - expect).abs() <= 4.0 * sd,
                    "density {density} lane {i}: P(headway > {h} s) = {got}, expected {expect} ± {}",
                    4.0 * sd
                );
            }
        }
    }
}

#[test]
fn emission_probability_scales_with_dt() {
    // Same p, a different step: p·dt per step, so the per-second rate is unchanged.
    let (density, dt, steps) = (0.2, 0.1, 200_000u64);
    let mut w = world_for(scenario(density, dt), 31);
    let logs = observe(&mut w, steps);
    for (i, log) in logs.iter().enumerate() {
        assert_binomial(&format!("dt 0.1 lane {i}"), log.emissions.len(), steps, density * dt);
    }
}

#[test]
fn zero_density_emits_nothing() {
    let mut w = world_for(scenario(0.0, 0.2), 5);
    let logs = observe(&mut w, 20_000);
    assert!(logs.iter().all(|l| l.emissions.is_empty()));
    assert_eq!(w.vehicle_count(), 0);
}

#[test]
fn blocked_insertions_are_queued_not_dropped() {
    // 4 vehicles/s per lane at dt 0.2 (0.8 per step; the maximum is 1/dt = 5/s) is far above what
    // a lane can take: a vehicle at ~13.4 m/s needs min_gap + v·τ + length ≈ 21 m, ≥ 1.6 s, before
    // the next one fits, and the IDM then spreads the platoon further (measured: ~0.43/s). So
    // the queue must grow at more than 3 vehicles/s while every emission is still counted.
    let (density, dt, steps) = (4.0, 0.2, 5_000u64);
    let mut w = world_for(scenario(density, dt), 41);
    let logs = observe(&mut w, steps);
    for (i, log) in logs.iter().enumerate() {
        assert_binomial(&format!("lane {i} emissions at 4/s"), log.emissions.len(), steps, density * dt);
        let inserted = log.insertions.len();
        let pending = w.lanes[i].pending as usize;
        assert_eq!(log.emissions.len(), inserted + pending, "lane {i}: a vehicle was dropped");
        // Capacity: at most one insertion per (length + min_gap)/v_max of lane start, i.e. at
        // least 7.5 m / (13.4·2 m/s) = 0.28 s = 2 steps apart even for the fastest speed factor.
        assert!(log.insertions.windows(2).all(|x| x[1] - x[0] >= 2));
        let rate = inserted as f64 / (steps as f64 * dt);
        assert!(rate > 0.3 && rate < 0.625, "lane {i}: {rate} insertions/s, expected the lane's capacity");
        assert!(pending as f64 > 0.7 * (steps as f64 * dt) * (density - 1.0), "lane {i}: queue {pending}");
    }
}

#[test]
fn a_queue_drains_when_emission_stops() {
    // Fill the queue at 4/s, then switch emission off by resetting the emission probability:
    // the queued vehicles still enter, one by one, and none is lost.
    let mut w = world_for(scenario(4.0, 0.2), 51);
    let first = observe(&mut w, 500);
    let queued: Vec<u32> = w.lanes.iter().map(|l| l.pending).collect();
    assert!(queued.iter().all(|&q| q > 100), "queues {queued:?}");
    w.params.emit_per_step = 0.0;
    let second = observe(&mut w, 20_000);
    for i in 0..2 {
        assert!(second[i].emissions.is_empty());
        assert_eq!(w.lanes[i].pending, 0, "lane {i} did not drain");
        assert_eq!(
            first[i].insertions.len() + second[i].insertions.len(),
            first[i].emissions.len(),
            "lane {i}: inserted vehicles = emitted vehicles"
        );
    }
}
