//! Detections and Kalman tracks on real traffic.

use junction::env::Env;
use junction::scenario::Scenario;
use std::collections::HashSet;

#[test]
fn tracks_are_exactly_the_vehicles_in_range_and_are_dropped_when_they_leave() {
    let mut r = Env::new(Scenario::load("t-junction-left").unwrap()).unwrap();
    let range = r.world.scenario.sensing.range;
    let len = r.world.scenario.traffic.length;
    let mut created = 0;
    let mut seen: HashSet<u32> = HashSet::new();
    for _ in 0..5000 {
        r.advance();
        let mut in_range = Vec::new();
        for (lane, traffic) in r.world.road.lanes.iter().zip(&r.world.lanes) {
            for v in &traffic.vehicles {
                if (v.pos - len / 2.0 - lane.centre_s).abs() <= range {
                    in_range.push((lane.id, v.id));
                }
            }
        }
        let tracked: Vec<_> = r.sensors[0].tracks.iter().map(|t| (t.lane, t.vehicle)).collect();
        assert_eq!(tracked, in_range, "step {}", r.world.step);
        for t in &r.sensors[0].tracks {
            if seen.insert(t.vehicle.0) {
                assert_eq!(t.age, 0, "a new track starts at its first detection");
                created += 1;
            }
        }
    }
    assert!(created > 50, "only {created} tracks in 1000 s of traffic");
}

#[test]
fn mature_tracks_beat_the_raw_detection_noise() {
    let sc = Scenario::load("t-junction-left").unwrap();
    let noise = sc.sensing.position_noise;
    let mut r = Env::new(sc).unwrap();
    let len = r.world.scenario.traffic.length;
    let (mut pos_sq, mut vel_sq, mut head_sq, mut n) = (0.0, 0.0, 0.0, 0u64);
    for _ in 0..20_000 {
        r.advance();
        for t in &r.sensors[0].tracks {
            if t.age < 25 {
                continue;
            }
            let lane = &r.world.road.lanes[t.lane.0 as usize];
            let v = r.world.lanes[t.lane.0 as usize].vehicles.iter().find(|v| v.id == t.vehicle).unwrap();
            let truth = lane.start + lane.dir.scale(v.pos - len / 2.0);
            let e = t.position() - truth;
            pos_sq += e.dot(e);
            let ev = t.velocity() - lane.dir.scale(v.speed);
            vel_sq += ev.dot(ev);
            let lane_heading = lane.dir.y.atan2(lane.dir.x);
            let dh = (t.heading() - lane_heading + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            head_sq += dh * dh;
            n += 1;
        }
    }
    assert!(n > 10_000);
    let pos_rms = (pos_sq / n as f64).sqrt();
    let vel_rms = (vel_sq / n as f64).sqrt();
    let head_rms = (head_sq / n as f64).sqrt();
    // Raw detections have RMS error √2·σ in the plane.
    assert!(pos_rms < noise * 2f64.sqrt() * 0.8, "position RMS {pos_rms} vs raw {}", noise * 2f64.sqrt());
    assert!(vel_rms < 1.0, "velocity RMS {vel_rms}");
    assert!(head_rms < 0.1, "heading RMS {head_rms} rad");
}
