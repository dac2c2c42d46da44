//! Seeding: one seed per episode gives bit-identical trajectories, and the named
//! random streams (emission, speed factor, imperfection) are independent: changing what one
//! of them drives does not shift the others.

use junction::scenario::Scenario;
use junction::study::play::world_for;
use junction::world::World;
use std::collections::HashSet;

fn scenario(overrides: &[(&str, f64)]) -> Scenario {
    let mut o = toml::Table::new();
    for (k, v) in overrides {
        o.insert((*k).into(), toml::Value::Float(*v));
    }
    Scenario::load("t-junction-left").unwrap().with_overrides(o).unwrap()
}

/// Every bit of the observable state after one step.
fn snapshot(w: &World) -> Vec<u64> {
    let mut s = vec![w.step, w.braking as u64];
    for lane in &w.lanes {
        s.push(lane.pending as u64);
        s.push(lane.vehicles.len() as u64);
        for v in &lane.vehicles {
            s.extend([v.id.0 as u64, v.pos.to_bits(), v.speed.to_bits(), v.v0.to_bits(), v.braking as u64]);
        }
    }
    for (e, t) in w.egos.iter().zip(&w.truth) {
        s.extend([e.s.to_bits(), e.speed.to_bits(), t.min_gap.to_bits(), t.collided as u64]);
    }
    s
}

/// The whole trajectory: a go at `commit_at` (so the ego interacts with traffic), `steps` steps.
fn trajectory(w: &mut World, steps: u64, commit_at: u64) -> Vec<Vec<u64>> {
    (0..steps)
        .map(|k| {
            if k == commit_at {
                w.egos[0].commit(1.0);
            }
            w.step();
            snapshot(w)
        })
        .collect()
}

#[test]
fn same_seed_gives_bit_identical_trajectories() {
    let sc = scenario(&[("traffic.density", 0.3)]);
    let a = trajectory(&mut world_for(sc.clone(), 42), 2_000, 700);
    let b = trajectory(&mut world_for(sc, 42), 2_000, 700);
    assert_eq!(a.len(), b.len());
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(x == y, "trajectories differ at step {}", k + 1);
    }
    // Not vacuous: the road carried traffic.
    let vehicles: usize = a.iter().map(|s| (s.len() - 10) / 5).max().unwrap();
    assert!(vehicles > 10, "{vehicles}");
}

#[test]
fn reset_reproduces_a_fresh_world() {
    // A world reused for another episode (storage kept) must match a fresh one exactly.
    let sc = scenario(&[("traffic.density", 0.3)]);
    let fresh = trajectory(&mut world_for(sc.clone(), 5), 2_000, 900);
    let mut reused = world_for(sc, 99);
    trajectory(&mut reused, 3_000, 100);
    reused.reset(5);
    assert_eq!(trajectory(&mut reused, 2_000, 900), fresh);
}

#[test]
fn different_seeds_give_different_trajectories() {
    let sc = scenario(&[("traffic.density", 0.1)]);
    let a = trajectory(&mut world_for(sc.clone(), 1), 2_000, 700);
    let b = trajectory(&mut world_for(sc.clone(), 2), 2_000, 700);
    let same = a.iter().zip(&b).filter(|(x, y)| x == y).count();
    // Only the first steps before anything is emitted on either lane can agree.
    assert!(same < 200, "{same} of 2000 steps identical across seeds");
    assert_ne!(emissions(&mut world_for(sc.clone(), 1), 10_000), emissions(&mut world_for(sc, 2), 10_000));
}

/// Per lane: the steps at which the lane emitted (its queue grew or a vehicle appeared), and the
/// desired speed v0 (its speed factor) of each vehicle in the order it entered.
#[derive(Debug, PartialEq)]
struct Draws {
    emission_steps: Vec<Vec<u64>>,
    factors: Vec<Vec<u64>>,
}

fn draws(w: &mut World, steps: u64) -> Draws {
    let n = w.lanes.len();
    let mut d = Draws { emission_steps: vec![vec![]; n], factors: vec![vec![]; n] };
    let mut seen: HashSet<u32> = HashSet::new();
    let mut pending: Vec<u32> = w.lanes.iter().map(|l| l.pending).collect();
    for _ in 0..steps {
        w.step();
        for (i, lane) in w.lanes.iter().enumerate() {
            let mut new = 0;
            for v in &lane.vehicles {
                if seen.insert(v.id.0) {
                    new += 1;
                    d.factors[i].push(v.v0.to_bits());
                }
            }
            if lane.pending as i64 - pending[i] as i64 + new > 0 {
                d.emission_steps[i].push(w.step);
            }
            pending[i] = lane.pending;
        }
    }
    d
}

fn emissions(w: &mut World, steps: u64) -> Vec<Vec<u64>> {
    draws(w, steps).emission_steps
}

#[test]
fn imperfection_does_not_shift_emission_or_speed_factors() {
    // Dawdling changes every speed, so insertion times (and the global order of vehicle ids)
    // may change; the emission draws and each lane's sequence of speed factors must not.
    let base = draws(&mut world_for(scenario(&[("traffic.density", 0.3)]), 7), 50_000);
    assert!(base.emission_steps.iter().all(|e| e.len() > 2_000));
    for sigma in [0.0, 0.2, 1.0] {
        let sc = scenario(&[("traffic.density", 0.3), ("traffic.imperfection", sigma)]);
        let other = draws(&mut world_for(sc, 7), 50_000);
        assert_eq!(other.emission_steps, base.emission_steps, "σ {sigma} moved emissions");
        for (i, (a, b)) in base.factors.iter().zip(&other.factors).enumerate() {
            let k = a.len().min(b.len());
            assert!(k > 2_000);
            assert_eq!(a[..k], b[..k], "σ {sigma} changed lane {i}'s speed factors");
        }
    }
}

#[test]
fn the_trajectories_do_depend_on_imperfection() {
    // The counterpart of the test above: σ is used, so speeds differ.
    let a = trajectory(&mut world_for(scenario(&[("traffic.imperfection", 0.5)]), 7), 2_000, 10_000);
    let b = trajectory(&mut world_for(scenario(&[("traffic.imperfection", 0.0)]), 7), 2_000, 10_000);
    assert_ne!(a, b);
}

#[test]
fn density_does_not_shift_speed_factors() {
    // The k-th vehicle to enter a lane gets the same speed factor whatever the density.
    let lo = draws(&mut world_for(scenario(&[("traffic.density", 0.1)]), 3), 50_000);
    let hi = draws(&mut world_for(scenario(&[("traffic.density", 0.3)]), 3), 50_000);
    for (i, (a, b)) in lo.factors.iter().zip(&hi.factors).enumerate() {
        let k = a.len().min(b.len());
        assert!(k > 500, "lane {i}: only {k} vehicles");
        assert_eq!(a[..k], b[..k], "lane {i}: speed factors shifted with density");
        // Not vacuous: factors vary from vehicle to vehicle.
        let distinct: HashSet<_> = a.iter().collect();
        assert!(distinct.len() > k / 2);
    }
    // Emission itself does change with density.
    assert_ne!(lo.emission_steps, hi.emission_steps);
}

#[test]
fn the_ego_does_not_shift_emission_or_speed_factors() {
    // A go changes the traffic (it brakes for the ego) but not the random draws.
    let sc = scenario(&[("traffic.density", 0.3)]);
    let mut waiting = world_for(sc.clone(), 11);
    let mut going = world_for(sc, 11);
    going.egos[0].commit(0.5);
    let a = draws(&mut waiting, 20_000);
    let b = draws(&mut going, 20_000);
    assert_eq!(a.emission_steps, b.emission_steps);
    for (x, y) in a.factors.iter().zip(&b.factors) {
        let k = x.len().min(y.len());
        assert_eq!(x[..k], y[..k]);
    }
}

#[test]
fn lanes_draw_from_their_own_streams() {
    // Lane 0 and lane 1 emit at different steps (separate streams), with different factors.
    let d = draws(&mut world_for(scenario(&[("traffic.density", 0.3)]), 13), 20_000);
    assert_ne!(d.emission_steps[0], d.emission_steps[1]);
    assert_ne!(d.factors[0][..100], d.factors[1][..100]);
}

/// `World::run` (the warm-up's fast path) is exactly `step` repeated, in every scenario
/// (including an ego waiting on a main-road lane, which traffic queues behind) and also when
/// an ego drives (then it falls back to `step`).
#[test]
fn run_is_exactly_repeated_steps() {
    for name in ["t-junction-left", "t-junction-two-egos", "four-way-two-egos"] {
        for density in [0.1, 0.3] {
            let mut o = toml::Table::new();
            o.insert("traffic.density".into(), toml::Value::Float(density));
            let sc = Scenario::load(name).unwrap().with_overrides(o).unwrap();
            for seed in 0..5 {
                let mut a = world_for(sc.clone(), seed);
                let mut b = world_for(sc.clone(), seed);
                // A main-road ego pulls up first, so traffic queues behind it below.
                while !(a.arrive() & b.arrive()) {
                    a.step();
                    b.step();
                }
                for _ in 0..300 {
                    a.step();
                }
                b.run(300);
                assert!(snapshot(&a) == snapshot(&b), "{name} density {density} seed {seed}");
                assert!(a.truth == b.truth);
                a.egos[0].commit(1.0);
                b.egos[0].commit(1.0);
                for _ in 0..40 {
                    a.step();
                }
                b.run(40);
                assert!(snapshot(&a) == snapshot(&b), "{name} driving, seed {seed}");
            }
        }
    }
}
