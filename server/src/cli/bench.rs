//! `junction bench`: in-process steps per second, per pipeline stage, on one core or on several
//! at once (`--threads`), optionally with the per-step cost binned by vehicles in sensing range.

use anyhow::{Context, Result};
use junction::env::Env;
use junction::scenario::Scenario;
use junction::study::play::{Policy, PolicyKind};
use junction::world::rng::Stream;
use junction::world::road::EgoId;
use junction::world::World;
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
    /// Measure exactly this many steps per density and thread instead of --seconds, without
    /// warm-up: a fixed amount of work (for instruction counts under callgrind).
    #[arg(long)]
    steps: Option<u64>,
    /// Same as --stage world.
    #[arg(long)]
    sim_only: bool,
    #[arg(long, value_enum, default_value = "env")]
    stage: Stage,
    /// Independent envs stepped round-robin (as a server handle would), per thread.
    #[arg(long, default_value_t = 1)]
    envs: usize,
    /// Threads stepping at once, each with its own envs (0: one per core). The figure is the
    /// sum over threads; the per-thread figures are in the JSON.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Also time every step alone and bin the cost by the number of traffic vehicles in sensing
    /// range (at the step's start). Adds a clock read per step (≈ 20–40 ns).
    #[arg(long)]
    by_vehicles: bool,
    /// Override any scenario field: --set env.traffic=continue (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = junction::scenario::parse_override)]
    set: Vec<(String, toml::Value)>,
    #[arg(long)]
    json: bool,
}

/// Steps and their total time with `vehicles` traffic vehicles in sensing range.
#[derive(serde::Serialize, Clone)]
struct Bin {
    vehicles_in_range: usize,
    steps: u64,
    mean_us: f64,
}

#[derive(serde::Serialize)]
struct Row {
    density: f64,
    threads: usize,
    steps: u64,
    seconds: f64,
    /// Steps per second (sum over threads), episode restarts (warm-up) included.
    steps_per_second: f64,
    /// Steps per second counting only the time spent in steps (env stage; else equal).
    steps_per_second_excluding_resets: f64,
    /// Each thread's `steps_per_second`.
    per_thread_steps_per_second: Vec<f64>,
    episodes: u64,
    mean_vehicles: f64,
    /// With --by-vehicles: mean traffic vehicles in sensing range, and the per-step cost by it.
    #[serde(skip_serializing_if = "Option::is_none")]
    mean_vehicles_in_range: Option<f64>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    by_vehicles_in_range: Vec<Bin>,
}

/// One thread's tally.
#[derive(Default)]
struct Tally {
    steps: u64,
    vehicles: u64,
    episodes: u64,
    seconds: f64,
    reset: Duration,
    /// Per vehicles-in-range count: (steps, nanoseconds).
    bins: Vec<(u64, u128)>,
}

/// Traffic vehicles the ego's sensor sees: within the sensing range of the junction along each
/// lane (the test of `Sensor::observe`).
fn in_range(world: &World) -> usize {
    let range = world.scenario.sensing.range;
    let half = world.scenario.traffic.length / 2.0;
    world
        .road
        .lanes
        .iter()
        .zip(&world.lanes)
        .map(|(lane, t)| t.vehicles.iter().filter(|v| (v.pos - half - lane.centre_s).abs() <= range).count())
        .sum()
}

fn step_once(
    stage: Stage,
    env: &mut Env,
    policy: &Policy,
    rng: &mut rand_chacha::ChaCha8Rng,
    actions: &mut [i64],
) {
    match stage {
        Stage::World => env.world.step(),
        Stage::Shield => {
            env.advance();
            std::hint::black_box(env.decide(EgoId(0)));
        }
        Stage::Env => {
            for (i, a) in actions.iter_mut().enumerate() {
                *a = policy.act(env.decision(i), rng) as i64;
            }
            let _ = env.step(actions);
            std::hint::black_box(env.observations());
        }
    }
}

/// How long to measure: a wall-clock time or a number of steps.
#[derive(Clone, Copy)]
enum Span {
    Seconds(f64),
    Steps(u64),
}

fn measure(stage: Stage, envs: &mut [Env], span: Span, seed: &mut u64, by_vehicles: bool) -> Tally {
    let policy = Policy { kind: PolicyKind::Random, go_action: 1 };
    let mut rng = Stream::Policy { agent: 0 }.rng(7 + *seed);
    let mut t = Tally::default();
    let mut actions = vec![0i64; envs[0].n_agents()];
    let episode_steps = {
        let t = &envs[0].scenario().time;
        ((t.warmup / t.dt) as u64 + t.decision_steps as u64).max(1)
    };
    let t0 = Instant::now();
    'outer: while match span {
        Span::Seconds(secs) => t0.elapsed().as_secs_f64() < secs,
        Span::Steps(n) => t.steps < n,
    } {
        for _ in 0..64 {
            for env in envs.iter_mut() {
                if matches!(span, Span::Steps(n) if t.steps >= n) {
                    break 'outer;
                }
                let restart = match stage {
                    Stage::World | Stage::Shield => env.world.step >= episode_steps,
                    Stage::Env => env.done() || env.world.step == 0,
                };
                if restart {
                    let r = Instant::now();
                    match stage {
                        Stage::World | Stage::Shield => {
                            env.world.reset(*seed);
                            env.sensors.iter_mut().for_each(|s| s.reset());
                        }
                        // A valid scenario and no options: reset cannot fail here.
                        Stage::Env => {
                            let _ = env.next_episode(*seed);
                        }
                    }
                    t.reset += r.elapsed();
                    *seed += 1;
                    t.episodes += 1;
                }
                if by_vehicles {
                    let k = in_range(&env.world);
                    let s = Instant::now();
                    step_once(stage, env, &policy, &mut rng, &mut actions);
                    let ns = s.elapsed().as_nanos();
                    if t.bins.len() <= k {
                        t.bins.resize(k + 1, (0, 0));
                    }
                    t.bins[k].0 += 1;
                    t.bins[k].1 += ns;
                } else {
                    step_once(stage, env, &policy, &mut rng, &mut actions);
                }
                t.vehicles += env.world.vehicle_count() as u64;
                t.steps += 1;
            }
        }
    }
    t.seconds = t0.elapsed().as_secs_f64();
    t
}

/// One thread's warm-up and measurement over its own envs.
fn thread_run(stage: Stage, sc: &Scenario, a: &BenchArgs, thread: usize) -> Result<Tally> {
    let mut envs: Vec<Env> = (0..a.envs.max(1)).map(|_| Env::new(sc.clone())).collect::<Result<_, _>>()?;
    let mut seed = thread as u64 * 1_000_000_000;
    let span = match a.steps {
        Some(n) => Span::Steps(n),
        None => {
            measure(stage, &mut envs, Span::Seconds(1.0_f64.min(a.seconds)), &mut seed, false);
            Span::Seconds(a.seconds)
        }
    };
    Ok(measure(stage, &mut envs, span, &mut seed, a.by_vehicles))
}

fn row(density: f64, tallies: &[Tally]) -> Row {
    let steps: u64 = tallies.iter().map(|t| t.steps).sum();
    let seconds = tallies.iter().map(|t| t.seconds).fold(0.0, f64::max).max(1e-9);
    let per_thread: Vec<f64> = tallies.iter().map(|t| t.steps as f64 / t.seconds.max(1e-9)).collect();
    let excl: f64 =
        tallies.iter().map(|t| t.steps as f64 / (t.seconds - t.reset.as_secs_f64()).max(1e-9)).sum();
    let mut bins: Vec<(u64, u128)> = Vec::new();
    for t in tallies {
        if bins.len() < t.bins.len() {
            bins.resize(t.bins.len(), (0, 0));
        }
        for (b, &(n, ns)) in bins.iter_mut().zip(&t.bins) {
            b.0 += n;
            b.1 += ns;
        }
    }
    let binned: u64 = bins.iter().map(|b| b.0).sum();
    let mean_in_range = (binned > 0)
        .then(|| bins.iter().enumerate().map(|(k, b)| k as f64 * b.0 as f64).sum::<f64>() / binned as f64);
    Row {
        density,
        threads: tallies.len(),
        steps,
        seconds,
        steps_per_second: per_thread.iter().sum(),
        steps_per_second_excluding_resets: excl,
        per_thread_steps_per_second: per_thread,
        episodes: tallies.iter().map(|t| t.episodes).sum(),
        mean_vehicles: tallies.iter().map(|t| t.vehicles).sum::<u64>() as f64 / steps.max(1) as f64,
        mean_vehicles_in_range: mean_in_range,
        by_vehicles_in_range: bins
            .iter()
            .enumerate()
            .filter(|(_, b)| b.0 > 0)
            .map(|(k, b)| Bin { vehicles_in_range: k, steps: b.0, mean_us: b.1 as f64 / b.0 as f64 / 1e3 })
            .collect(),
    }
}

pub fn run(a: BenchArgs) -> Result<()> {
    let stage = if a.sim_only { Stage::World } else { a.stage };
    let threads =
        if a.threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { a.threads };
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
        let tallies: Vec<Tally> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads)
                .map(|i| {
                    s.spawn({
                        let (sc, a) = (&sc, &a);
                        move || thread_run(stage, sc, a, i)
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().map_err(|_| anyhow::anyhow!("a bench thread panicked"))?.context("bench thread")
                })
                .collect::<Result<_>>()
        })?;
        let row = row(density, &tallies);
        if !a.json {
            let cores =
                if threads == 1 { "on one core".to_string() } else { format!("on {threads} threads") };
            outln!(
                "density {:>5}: {:>10.0} {} steps/s {cores} ({:>10.0} excluding episode restarts; {} steps, {} episodes, {:.1} vehicles on the road{})",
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
                row.mean_vehicles,
                row.mean_vehicles_in_range.map_or(String::new(), |m| format!(", {m:.1} in sensing range")),
            )?;
            for b in &row.by_vehicles_in_range {
                outln!(
                    "    {:>3} vehicles in range: {:>8.3} µs per step ({} steps)",
                    b.vehicles_in_range,
                    b.mean_us,
                    b.steps
                )?;
            }
        }
        rows.push(row);
    }
    if a.json {
        let at_01 = rows.iter().find(|r| (r.density - 0.1).abs() < 1e-12).or(rows.first());
        outln!(
            "{}",
            serde_json::json!({
                "scenario": a.scenario,
                "stage": stage,
                "sim_only": stage == Stage::World,
                "envs": a.envs,
                "threads": threads,
                "env_steps_per_second": at_01.map(|r| r.steps_per_second),
                "rows": rows,
            })
        )?;
    }
    Ok(())
}
