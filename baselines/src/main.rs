//! `junction-baselines`: train and evaluate the DQN and the rule-based baselines (DESIGN §6).

use anyhow::{bail, Result};
use clap::{Parser, Subcommand, ValueEnum};
use junction::scenario::RewardKind;
use junction_baselines::config::DqnConfig;
use junction_baselines::eval::{eval, EvalOptions, PolicySpec};
use junction_baselines::scenario::{self, Overrides};
use junction_baselines::source::{InProcess, Source};
use junction_baselines::train::{train, TrainOptions};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "junction-baselines",
    version,
    about = "The tch DQN reference agent and the paper's baselines"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// The paper's two rewards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Reward {
    /// Net B: +1 on success, −0.1 per braking traffic vehicle-step.
    Braking,
    /// Net M: 0.1·(d − 10) on success, z on timeout.
    Margin,
}

#[derive(Subcommand)]
enum Command {
    /// Train a DQN; writes checkpoints, train.csv and summary.json into --out.
    Train {
        /// Built-in scenario name or path to a TOML file.
        #[arg(long, default_value = "t-junction-left")]
        scenario: String,
        #[arg(long, value_enum)]
        reward: Reward,
        /// Timeout reward of the margin reward (the paper's z).
        #[arg(long, allow_hyphen_values = true)]
        z: Option<f64>,
        /// Override traffic.density (vehicles per second per lane).
        #[arg(long)]
        density: Option<f64>,
        #[arg(long, default_value_t = 20_000)]
        episodes: u64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Train through a running `junction serve` at this endpoint instead of in-process.
        #[arg(long, value_name = "ENDPOINT")]
        via: Option<String>,
        /// Hyper-parameters (default: the built-in baselines/dqn.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Continue the run in --out up to --episodes.
        #[arg(long)]
        resume: bool,
        /// No progress output.
        #[arg(long)]
        quiet: bool,
        /// Print the run's report as one JSON object on the last line.
        #[arg(long)]
        json: bool,
    },
    /// Evaluate a checkpoint directory or a built-in policy; prints the episode summary.
    Eval {
        /// A checkpoint directory, or random (inside the shield), go-when-safe or wait.
        #[arg(long)]
        policy: String,
        /// Default: the checkpoint's scenario, or t-junction-left.
        #[arg(long)]
        scenario: Option<String>,
        /// Extra traffic margin of the shield, m.
        #[arg(long)]
        margin: Option<f64>,
        #[arg(long)]
        density: Option<f64>,
        /// go-when-safe's go acceleration, m/s² (one of the scenario's go_accels).
        #[arg(long, default_value_t = 1.5)]
        go_accel: f64,
        #[arg(long, default_value_t = 1000)]
        episodes: u64,
        /// First episode seed; episode i uses seed + i.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also write one CSV row per trial to this file.
        #[arg(long, value_name = "CSV")]
        trials: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn print(value: &impl serde::Serialize, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(value)?);
    } else {
        println!("{}", serde_json::to_string_pretty(value)?);
    }
    Ok(())
}

fn run(cmd: Command) -> Result<()> {
    match cmd {
        Command::Train {
            scenario,
            reward,
            z,
            density,
            episodes,
            out,
            seed,
            via,
            config,
            resume,
            quiet,
            json,
        } => {
            if z.is_some() && reward != Reward::Margin {
                bail!("--z is the timeout reward of --reward margin");
            }
            let reward = match reward {
                Reward::Braking => RewardKind::Braking,
                Reward::Margin => RewardKind::Margin,
            };
            let o = Overrides { reward: Some(reward), z, density, margin: None };
            let sc = scenario::load(&scenario, &o)?;
            let config = match &config {
                Some(p) => DqnConfig::load(p)?,
                None => DqnConfig::reference(),
            };
            tch::set_num_threads(config.train.threads);
            tch::set_num_interop_threads(1);
            let mut source: Box<dyn Source> = match &via {
                None => Box::new(InProcess::new(sc.clone())?),
                Some(endpoint) => junction_baselines::remote::connect(endpoint, &sc)?,
            };
            let opts = TrainOptions {
                scenario: sc,
                source: (scenario, o),
                config,
                episodes,
                out,
                seed,
                resume,
                quiet,
            };
            let (report, _) = train(source.as_mut(), &opts)?;
            print(&report, json)
        }
        Command::Eval { policy, scenario, margin, density, go_accel, episodes, seed, trials, json } => {
            tch::set_num_threads(1);
            let bar = (!json).then(|| indicatif::ProgressBar::new(episodes));
            let tick = bar.clone();
            let summary = eval(EvalOptions {
                policy: PolicySpec::parse(&policy),
                scenario,
                overrides: Overrides { margin, density, ..Default::default() },
                go_accel,
                episodes,
                seed,
                trials,
                each: Some(Box::new(move || {
                    if let Some(b) = &tick {
                        b.inc(1)
                    }
                })),
            })?;
            if let Some(b) = bar {
                b.finish_and_clear();
            }
            print(&summary, json)
        }
    }
}
