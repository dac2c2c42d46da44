use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use junction::scenario::{builtin, builtin_names, Scenario};
use junction::sim::{run_episode, world_for, Policy, Summary};
use junction::validation::{read_trajectory, replay, ReplayParams};
use junction::world::idm::IdmParams;
use std::process::ExitCode;
use std::time::Instant;

mod bench;

#[derive(Parser)]
#[command(
    name = "junction",
    version,
    about = "Intersection traffic simulator with a prediction shield for safe RL"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the built-in scenarios, one a line (name, then description); --show prints one as TOML.
    Scenarios {
        #[arg(long, value_name = "NAME")]
        show: Option<String>,
    },
    /// Run whole episodes with a built-in policy and print the episode summary.
    Simulate {
        /// Built-in scenario name or path to a TOML file.
        #[arg(long, default_value = "t-junction-left")]
        scenario: String,
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        #[arg(long, value_enum, default_value = "random")]
        policy: Policy,
        /// Override traffic.density (vehicles per second per lane).
        #[arg(long)]
        density: Option<f64>,
        /// First episode seed; episode i uses seed + i.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print the summary as one JSON object on the last line.
        #[arg(long)]
        json: bool,
    },
    /// Replay a recorded leader and compare our IDM follower with the recorded follower.
    ValidateCarFollowing {
        /// CSV with columns t, leader_pos, leader_speed, follower_pos, follower_speed[, brakelight].
        #[arg(long)]
        trajectory: std::path::PathBuf,
        /// Largest allowed absolute error in position (m) and speed (m/s).
        #[arg(long, default_value_t = 1e-6)]
        tolerance: f64,
        #[arg(long, default_value_t = 13.4)]
        v0: f64,
        #[arg(long, default_value_t = 5.0)]
        leader_length: f64,
        #[arg(long, default_value_t = 2.6)]
        accel: f64,
        #[arg(long, default_value_t = 4.5)]
        decel: f64,
        #[arg(long, default_value_t = 9.0)]
        emergency_decel: f64,
        #[arg(long, default_value_t = 1.0)]
        tau: f64,
        #[arg(long, default_value_t = 2.5)]
        min_gap: f64,
        #[arg(long, default_value_t = 4.0)]
        delta: f64,
        #[arg(long, default_value_t = 0.25)]
        stepping: f64,
        #[arg(long)]
        json: bool,
    },
    /// Measure steps per second in-process.
    Bench(bench::BenchArgs),
}

pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    match run(cli.command) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn load(scenario: &str, density: Option<f64>) -> Result<Scenario> {
    let mut sc = Scenario::load(scenario)?;
    if let Some(d) = density {
        let mut o = toml::Table::new();
        o.insert("traffic.density".into(), toml::Value::Float(d));
        sc = sc.with_overrides(o)?;
    }
    Ok(sc)
}

fn run(cmd: Command) -> Result<ExitCode> {
    match cmd {
        Command::Scenarios { show } => {
            if let Some(name) = show {
                match builtin(&name) {
                    Some(text) => print!("{text}"),
                    None => bail!(
                        "unknown scenario '{name}' (built-in: {})",
                        builtin_names().collect::<Vec<_>>().join(", ")
                    ),
                }
            } else {
                for name in builtin_names() {
                    let sc = Scenario::load(name)?;
                    println!("{name}\t{}", sc.description);
                }
            }
        }
        Command::Simulate { scenario, episodes, policy, density, seed, json } => {
            let sc = load(&scenario, density)?;
            let mut world = world_for(sc, seed);
            let bar = indicatif::ProgressBar::new(episodes).with_style(
                indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} episodes {per_sec} eta {eta}")
                    .context("progress template")?,
            );
            let mut summary = Summary::default();
            let t0 = Instant::now();
            for i in 0..episodes {
                let r = run_episode(&mut world, policy, seed.wrapping_add(i));
                summary.add(&r);
                bar.inc(1);
            }
            bar.finish_and_clear();
            summary.finish(t0.elapsed().as_secs_f64());
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            }
        }
        Command::ValidateCarFollowing {
            trajectory,
            tolerance,
            v0,
            leader_length,
            accel,
            decel,
            emergency_decel,
            tau,
            min_gap,
            delta,
            stepping,
            json,
        } => {
            let text = std::fs::read_to_string(&trajectory)
                .with_context(|| format!("cannot read {}", trajectory.display()))?;
            let rows = read_trajectory(&text)?;
            let idm = IdmParams { accel, decel, emergency_decel, tau, min_gap, delta, stepping };
            let sc = Scenario::load("t-junction-left")?;
            let params = ReplayParams { idm, v0, leader_length, brake_light: sc.traffic.brake_light };
            let report = replay(&rows, &params)?;
            let ok = report.max_position_error <= tolerance
                && report.max_speed_error <= tolerance
                && report.brakelight_mismatches.unwrap_or(0) == 0;
            if json {
                println!(
                    "{}",
                    serde_json::to_string(
                        &serde_json::json!({ "report": report, "tolerance": tolerance, "pass": ok })
                    )?
                );
            } else {
                println!(
                    "{} steps at dt {} s: max |position error| {:.3e} m, max |speed error| {:.3e} m/s, brake-light mismatches {} (tolerance {:e}): {}",
                    report.steps,
                    report.dt,
                    report.max_position_error,
                    report.max_speed_error,
                    report.brakelight_mismatches.map_or("n/a".into(), |m| m.to_string()),
                    tolerance,
                    if ok { "PASS" } else { "FAIL" }
                );
            }
            return Ok(if ok { ExitCode::SUCCESS } else { ExitCode::FAILURE });
        }
        Command::Bench(args) => bench::run(args)?,
    }
    Ok(ExitCode::SUCCESS)
}
