//! The shield audit, CI-sized (the million-episode run is in docs/safety.md):
//! the random policy inside the shield over 20,000 episodes across densities 0.05–0.3.
//! No collision, and traffic leaves its predicted envelope less often than the δ the shield
//! states.

use junction::scenario::Scenario;
use junction::study::audit::{audit, AuditReport};
use junction::study::play::{Policy, PolicyKind};

const DENSITIES: [f64; 4] = [0.05, 0.1, 0.2, 0.3];
const RANDOM: Policy = Policy { kind: PolicyKind::Random, go_action: 1 };

fn scenario(density: f64) -> Scenario {
    let mut o = toml::Table::new();
    o.insert("traffic.density".into(), toml::Value::Float(density));
    Scenario::load("t-junction-left").unwrap().with_overrides(o).unwrap()
}

fn run(density: f64, episodes: u64, seed: u64) -> AuditReport {
    audit(&scenario(density), &RANDOM, episodes, seed, &|| {}).unwrap()
}

#[test]
fn twenty_thousand_episodes_no_collision_and_exits_below_delta() {
    let reports: Vec<AuditReport> = DENSITIES.iter().map(|&d| run(d, 5_000, 0)).collect();
    for (d, r) in DENSITIES.iter().zip(&reports) {
        let t = &r.tally;
        assert_eq!(t.episodes, 5_000);
        assert_eq!(t.collisions, 0, "density {d}: collisions at seeds {:?}", t.collision_seeds);
        // Not vacuous: the shield offered gos, they were checked against traffic, steps compared.
        assert!(t.go_decisions > 4_000 && t.vehicle_decisions > t.go_decisions / 2, "density {d}: {t:?}");
        assert!(t.checked_steps > 10 * t.go_decisions, "density {d}: {t:?}");
        assert!(
            r.exit_rate_per_vehicle < r.mean_delta,
            "density {d}: envelope exits per vehicle-decision {:.3e} ≥ mean stated δ {:.3e}",
            r.exit_rate_per_vehicle,
            r.mean_delta
        );
    }
    let all = AuditReport::combine(&reports);
    assert!(all.exit_rate_per_vehicle < all.mean_delta, "{all:?}");
}

#[test]
fn the_audit_does_not_depend_on_the_thread_count() {
    let sc = scenario(0.2);
    let in_pool = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| audit(&sc, &RANDOM, 600, 11, &|| {}).unwrap()).tally
    };
    assert_eq!(in_pool(1), in_pool(2));
}

/// Finding: the shield checks only tracked vehicles, and traffic beyond the 100 m sensing
/// range reaches a slow go (0.5 m/s², 16 s to complete) before it is done. Density 0.05,
/// seed 47637: a vehicle at 17.4 m/s, 101 m out when the go was offered, hits the ego.
#[test]
fn traffic_beyond_the_sensing_range_is_accounted_for() {
    let r = run(0.05, 1, 47_637);
    assert_eq!(r.tally.collisions, 0, "{r:?}");
    let r = run(0.05, 2_000, 0);
    assert_eq!(r.tally.unseen_intrusions, 0, "{:?}", r.tally.unseen_by_profile);
}

/// `junction audit` on the command line: the table's numbers as JSON, exit status 0 without
/// collisions, and a bad argument refused.
#[test]
fn audit_command_prints_json() {
    let bin = env!("CARGO_BIN_EXE_junction");
    let args =
        ["audit", "--episodes", "40", "--densities", "0.05,0.2", "--seed", "3", "--threads", "1", "--json"];
    let out = std::process::Command::new(bin).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["rows"].as_array().unwrap().len(), 2);
    assert_eq!(v["rows"][1]["density"], 0.2);
    assert_eq!(v["total"]["episodes"], 80);
    assert_eq!(v["total"]["collisions"], 0);
    let direct = run(0.2, 40, 3);
    assert_eq!(v["rows"][1]["vehicle_exits"], direct.tally.vehicle_exits);
    assert_eq!(v["rows"][1]["go_decisions"], direct.tally.go_decisions);
    let bad = std::process::Command::new(bin).args(["audit", "--densities", "x"]).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
}
