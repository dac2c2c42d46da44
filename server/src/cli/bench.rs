//! `junction bench`: in-process steps per second on one core.

use anyhow::Result;
use junction::env::Env;
use junction::scenario::Scenario;
use junction::world::road::EgoId;
use std::time::Instant;

#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "t-junction-left")]
    scenario: String,
    /// Densities to measure (comma separated); default the paper's sweep.
    #[arg(long, value_delimiter = ',', default_value = "0.05,0.1,0.2,0.3")]
    densities: Vec<f64>,
    /// Seconds of measurement per density (after one second of warm-up).
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Measure world steps only (traffic, egos, truth); without it, every step also runs the
    /// sensor, the trackers and the shield's check for the waiting ego.
    #[arg(long)]
    sim_only: bool,
    /// Independent worlds stepped round-robin (as a server handle would).
    #[arg(long, default_value_t = 1)]
    envs: usize,
    #[arg(long)]
    json: bool,
}

#[derive(serde::Serialize)]
struct Row {
    density: f64,
    steps: u64,
    seconds: f64,
    steps_per_second: f64,
    mean_vehicles: f64,
}

pub fn run(a: BenchArgs) -> Result<()> {
    let base = Scenario::load(&a.scenario)?;
    let mut rows = Vec::new();
    for &density in &a.densities {
        let mut o = toml::Table::new();
        o.insert("traffic.density".into(), toml::Value::Float(density));
        let sc = base.with_overrides(o)?;
        let mut worlds: Vec<_> =
            (0..a.envs.max(1)).map(|_| Env::new(sc.clone())).collect::<Result<_, _>>()?;
        let full = !a.sim_only;
        // Episodes of warm-up plus a trial's worth of steps, then a fresh seed (as training does).
        let episode_steps = ((sc.time.warmup / sc.time.dt) as u64 + sc.time.decision_steps as u64).max(1);
        let mut seed = worlds.len() as u64;
        let mut run_for = |secs: f64, count: bool| {
            let t0 = Instant::now();
            let (mut steps, mut vehicles) = (0u64, 0u64);
            while t0.elapsed().as_secs_f64() < secs {
                for _ in 0..256 {
                    for r in worlds.iter_mut() {
                        if r.world.step >= episode_steps {
                            r.world.reset(seed);
                            r.sensors[0].reset();
                            seed += 1;
                        }
                        r.world.step();
                        if full {
                            // The waiting ego's step: sensing, tracking and the shield's check.
                            r.sensors[0].observe(&r.world);
                            let d = r.decide(EgoId(0));
                            std::hint::black_box(d);
                        }
                        vehicles += r.world.vehicle_count() as u64;
                    }
                    steps += worlds.len() as u64;
                }
            }
            let dt = t0.elapsed().as_secs_f64();
            (steps, dt, if count { vehicles as f64 / steps.max(1) as f64 } else { 0.0 })
        };
        run_for(1.0_f64.min(a.seconds), false);
        let (steps, secs, mean_vehicles) = run_for(a.seconds, true);
        let row = Row { density, steps, seconds: secs, steps_per_second: steps as f64 / secs, mean_vehicles };
        if !a.json {
            println!(
                "density {:>5}: {:>12.0} {} steps/s on one core ({} steps in {:.2} s, {:.1} vehicles on the road on average)",
                row.density,
                row.steps_per_second,
                if full { "world+sensing+shield" } else { "world" },
                row.steps,
                row.seconds,
                row.mean_vehicles
            );
        }
        rows.push(row);
    }
    if a.json {
        let at_01 = rows.iter().find(|r| (r.density - 0.1).abs() < 1e-12).or(rows.first());
        println!(
            "{}",
            serde_json::json!({
                "scenario": a.scenario,
                "sim_only": a.sim_only,
                "envs": a.envs,
                "env_steps_per_second": at_01.map(|r| r.steps_per_second),
                "rows": rows,
            })
        );
    }
    Ok(())
}
