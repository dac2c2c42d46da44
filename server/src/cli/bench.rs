//! `junction bench`: in-process steps per second on one core, per pipeline stage.

use anyhow::Result;
use junction::env::Env;
use junction::scenario::Scenario;
use junction::sim::{Policy, PolicyKind};
use junction::world::rng::Stream;
use junction::world::road::EgoId;
use std::time::{Duration, Instant};

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    /// World only: traffic, egos, emission, truth (collisions, gaps, brake lights).
    World,
    /// World + every ego's sensor and trackers + the shield's check for the waiting ego.
    Shield,
    /// Full env steps: a random offered action, one world step, sensing, shield, observation
    /// and reward (fast_forward off, so each env step is one world step); episodes restart.
    Env,
}

#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "t-junction-left")]
    scenario: String,
    /// Densities to measure (comma separated); default the paper's sweep.
    #[arg(long, value_delimiter = ',', default_value = "0.05,0.1,0.2,0.3")]
    densities: Vec<f64>,
    /// Seconds of measurement per density (after up to one second of warm-up).
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Same as --stage world.
    #[arg(long)]
    sim_only: bool,
    #[arg(long, value_enum, default_value = "env")]
    stage: Stage,
    /// Independent envs stepped round-robin (as a server handle would).
    #[arg(long, default_value_t = 1)]
    envs: usize,
    /// Override any scenario field: --set env.traffic=continue (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = super::parse_override)]
    set: Vec<(String, toml::Value)>,
    #[arg(long)]
    json: bool,
}

#[derive(serde::Serialize)]
struct Row {
    density: f64,
    steps: u64,
    seconds: f64,
    /// Steps per second, episode restarts (warm-up) included.
    steps_per_second: f64,
    /// Steps per second counting only the time spent in steps (env stage; else equal).
    steps_per_second_excluding_resets: f64,
    episodes: u64,
    mean_vehicles: f64,
}

fn measure(stage: Stage, envs: &mut [Env], secs: f64, seed: &mut u64) -> Row {
    let policy = Policy { kind: PolicyKind::Random, go_action: 1 };
    let mut rng = Stream::Policy { agent: 0 }.rng(7);
    let (mut steps, mut vehicles, mut episodes) = (0u64, 0u64, 0u64);
    let mut reset_time = Duration::ZERO;
    let mut actions = vec![0i64; envs[0].n_agents()];
    let episode_steps = {
        let t = &envs[0].scenario().time;
        ((t.warmup / t.dt) as u64 + t.decision_steps as u64).max(1)
    };
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < secs {
        for _ in 0..64 {
            for env in envs.iter_mut() {
                match stage {
                    Stage::World | Stage::Shield => {
                        if env.world.step >= episode_steps {
                            let t = Instant::now();
                            env.world.reset(*seed);
                            env.sensors.iter_mut().for_each(|s| s.reset());
                            reset_time += t.elapsed();
                            *seed += 1;
                            episodes += 1;
                        }
                        if stage == Stage::World {
                            env.world.step();
                        } else {
                            env.advance();
                            std::hint::black_box(env.decide(EgoId(0)));
                        }
                    }
                    Stage::Env => {
                        if env.done() || env.world.step == 0 {
                            let t = Instant::now();
                            // A valid scenario and no options: reset cannot fail here.
                            let _ = env.next_episode(*seed);
                            reset_time += t.elapsed();
                            *seed += 1;
                            episodes += 1;
                        }
                        for (i, a) in actions.iter_mut().enumerate() {
                            *a = policy.act(env.decision(i), &mut rng) as i64;
                        }
                        let _ = env.step(&actions);
                        std::hint::black_box(env.observations());
                    }
                }
                vehicles += env.world.vehicle_count() as u64;
                steps += 1;
            }
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    let stepping = (seconds - reset_time.as_secs_f64()).max(1e-9);
    Row {
        density: envs[0].scenario().traffic.density,
        steps,
        seconds,
        steps_per_second: steps as f64 / seconds,
        steps_per_second_excluding_resets: steps as f64 / stepping,
        episodes,
        mean_vehicles: vehicles as f64 / steps.max(1) as f64,
    }
}

pub fn run(a: BenchArgs) -> Result<()> {
    let stage = if a.sim_only { Stage::World } else { a.stage };
    let base = Scenario::load(&a.scenario)?;
    let mut rows = Vec::new();
    for &density in &a.densities {
        let mut o = toml::Table::new();
        o.insert("traffic.density".into(), toml::Value::Float(density));
        o.insert("env.fast_forward".into(), toml::Value::Boolean(false));
        for (k, v) in &a.set {
            o.insert(k.clone(), v.clone());
        }
        let sc = base.with_overrides(o)?;
        let mut envs: Vec<Env> =
            (0..a.envs.max(1)).map(|_| Env::new(sc.clone())).collect::<Result<_, _>>()?;
        let mut seed = 0;
        measure(stage, &mut envs, 1.0_f64.min(a.seconds), &mut seed);
        let row = measure(stage, &mut envs, a.seconds, &mut seed);
        if !a.json {
            println!(
                "density {:>5}: {:>10.0} {} steps/s on one core ({:>10.0} excluding episode restarts; {} steps, {} episodes, {:.1} vehicles on the road)",
                row.density,
                row.steps_per_second,
                match stage {
                    Stage::World => "world",
                    Stage::Shield => "world+sensing+shield",
                    Stage::Env => "env",
                },
                row.steps_per_second_excluding_resets,
                row.steps,
                row.episodes,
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
                "stage": stage,
                "sim_only": stage == Stage::World,
                "envs": a.envs,
                "env_steps_per_second": at_01.map(|r| r.steps_per_second),
                "rows": rows,
            })
        );
    }
    Ok(())
}
