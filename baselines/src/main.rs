//! `junction-baselines`: train and evaluate the DQN and the rule-based baselines.

use anyhow::{bail, Result};
use clap::{Parser, Subcommand, ValueEnum};
use junction::scenario::RewardKind;
use junction_baselines::config::DqnConfig;
use junction_baselines::eval::{eval, EvalOptions, PolicySpec};
use junction_baselines::poptrain::{train_population_in, NetSpec, PopulationOptions};
use junction_baselines::scenario::{self, Overrides};
use junction_baselines::source::{InProcess, Source};
use junction_baselines::sweep::driver::{self, RunOptions};
use junction_baselines::sweep::serve;
use junction_baselines::sweep::{cell, report, Layout, SweepSpec};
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
        /// Train one net per seed as one population (one batched learner) into OUT/seed-N/;
        /// each net's run is the one `--seed N` alone gives.
        #[arg(long, value_delimiter = ',', conflicts_with = "seed")]
        seeds: Option<Vec<u64>>,
        /// Where a population's nets learn: cpu, or cuda (needs libtorch's CUDA build and a GPU).
        #[arg(long, default_value = "cpu")]
        device: String,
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
        /// Set any scenario field (repeatable), applied last: --set sensing.p_detect=0.95,
        /// --set shield.mode=off (a net trained in one scenario, evaluated in another).
        #[arg(long = "set", value_name = "KEY=VALUE", value_parser = junction_baselines::eval::parse_set)]
        set: Vec<(String, toml::Value)>,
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
        /// Play through a running `junction serve` at this endpoint instead of in-process.
        #[arg(long, value_name = "ENDPOINT")]
        via: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Train and evaluate every net, and the baselines, over densities × z (docs/sweeps.md):
    /// per-cell results, summary.csv, the figures (PNG) and report.md in --out.
    Sweep(Box<SweepArgs>),
    /// Rebuild a sweep's summary.csv, summary.json, figures and report.md from its files alone
    /// (its sweep.toml and cells/: e.g. the artefacts committed under bench/results/).
    Report {
        /// A sweep's output folder, or a copy of its sweep.toml and cells/.
        #[arg(long)]
        from: PathBuf,
        /// Where to write them [default: --from].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print what was written as one JSON object.
        #[arg(long)]
        json: bool,
    },
}

#[derive(clap::Args)]
struct SweepArgs {
    /// A sweep file (TOML, the keys of OUT/sweep.toml); the flags below override its values.
    #[arg(long)]
    spec: Option<PathBuf>,
    /// Built-in scenario name or path to a TOML file [default: t-junction-left].
    #[arg(long)]
    scenario: Option<String>,
    /// Traffic densities, vehicles/s per lane [default: 0.05,0.1,0.2].
    #[arg(long, value_delimiter = ',')]
    densities: Option<Vec<f64>>,
    /// Timeout rewards z of Net M, one net each [default: -1,-5,-10].
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    z: Option<Vec<f64>>,
    /// Leave out Net B (the braking reward).
    #[arg(long)]
    no_braking: bool,
    /// Shield margins (m) over which go-when-safe is swept [default: 0,2,4,8,16,32,64].
    #[arg(long, value_delimiter = ',')]
    margins: Option<Vec<f64>>,
    /// Training trials per net [default: 20000].
    #[arg(long)]
    episodes: Option<u64>,
    /// Evaluation trials per policy [default: 1000].
    #[arg(long)]
    eval_episodes: Option<u64>,
    /// Training seeds, one net per seed [default: 1,2,...,10].
    #[arg(long, value_delimiter = ',')]
    seeds: Option<Vec<u64>>,
    /// First evaluation seed [default: 0].
    #[arg(long)]
    eval_seed: Option<u64>,
    /// go-when-safe's go acceleration, m/s² [default: 1.5].
    #[arg(long)]
    go_accel: Option<f64>,
    /// DQN hyper-parameters [default: the built-in baselines/dqn.toml].
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output folder (a rerun resumes: finished cells are skipped).
    #[arg(long)]
    out: PathBuf,
    /// Cells run at once [default: the number of cores].
    #[arg(long)]
    jobs: Option<usize>,
    /// Play every episode through a running `junction serve` at this endpoint.
    #[arg(long, value_name = "ENDPOINT")]
    via: Option<String>,
    /// Start a `junction serve` for the sweep and play every episode through it.
    #[arg(long, conflicts_with = "via")]
    serve: bool,
    /// At most this many nets learn together in one population (one batched learner) [default: 12].
    /// No number depends on it: a net trains the same alone or in any population.
    #[arg(long)]
    population: Option<usize>,
    /// Print the cells (index, id, work units, the task that runs it) and exit.
    #[arg(long, conflicts_with_all = ["cell", "task", "merge"])]
    list_cells: bool,
    /// Run only this task (see --list-cells: a density's baselines, or a population of nets),
    /// e.g. one task of a job array.
    #[arg(long, conflicts_with_all = ["cell", "merge"])]
    task: Option<usize>,
    /// Run only this cell, a net alone (see --list-cells); it gives what its population gives.
    #[arg(long, conflicts_with = "merge")]
    cell: Option<usize>,
    /// Only merge the finished cells into summary.csv, the figures and report.md.
    #[arg(long)]
    merge: bool,
    /// Keep each net's replay buffer after training (only a resume needs it).
    #[arg(long)]
    keep_replay: bool,
    /// Machine-readable progress on stdout (used between a sweep and its cells).
    #[arg(long, hide = true)]
    progress_lines: bool,
    /// No progress output.
    #[arg(long)]
    quiet: bool,
    /// Print the result as one JSON object on the last line.
    #[arg(long)]
    json: bool,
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
            seeds,
            device,
            via,
            config,
            resume,
            quiet,
            json,
        } => {
            let device = junction_baselines::population::parse_device(&device)?;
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
            let open = |sc: &junction::scenario::Scenario| -> Result<Box<dyn Source>> {
                Ok(match &via {
                    None => Box::new(InProcess::new(sc.clone())?),
                    Some(endpoint) => junction_baselines::remote::connect(endpoint, sc)?,
                })
            };
            if let Some(seeds) = seeds {
                let nets: Vec<NetSpec> = seeds
                    .iter()
                    .map(|&seed| NetSpec {
                        scenario: sc.clone(),
                        source: (scenario.clone(), o),
                        seed,
                        out: out.join(format!("seed-{seed}")),
                        resume,
                    })
                    .collect();
                let opts = PopulationOptions { nets, config, episodes, quiet, device, on_episode: None };
                let reports = train_population_in(&opts, via.as_deref(), &scenario)?;
                return print(&reports, json);
            }
            if device != tch::Device::Cpu {
                bail!("--device: only a population (--seeds) learns on a GPU");
            }
            let mut source = open(&sc)?;
            let opts = TrainOptions {
                scenario: sc,
                source: (scenario, o),
                config,
                episodes,
                out,
                seed,
                resume,
                quiet,
                on_episode: None,
            };
            let (report, _) = train(source.as_mut(), &opts)?;
            print(&report, json)
        }
        Command::Eval {
            policy,
            scenario,
            margin,
            density,
            set,
            go_accel,
            episodes,
            seed,
            trials,
            via,
            json,
        } => {
            tch::set_num_threads(1);
            let bar = (!json).then(|| indicatif::ProgressBar::new(episodes));
            let tick = bar.clone();
            let summary = eval(EvalOptions {
                policy: PolicySpec::parse(&policy),
                scenario,
                overrides: Overrides { margin, density, ..Default::default() },
                set: set.into_iter().collect(),
                go_accel,
                episodes,
                seed,
                trials,
                via,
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
        Command::Sweep(args) => sweep(*args),
        Command::Report { from, out, json } => {
            let spec = SweepSpec::load(&from.join(junction_baselines::sweep::SPEC_FILE))?;
            let written =
                report::write_to(&spec, &Layout { out: from.clone() }, out.as_ref().unwrap_or(&from))?;
            if json {
                println!("{}", serde_json::to_string(&written)?);
            } else {
                println!("report: {}", written.report.display());
            }
            Ok(())
        }
    }
}

fn sweep_spec(a: &SweepArgs) -> Result<SweepSpec> {
    let mut s = match &a.spec {
        Some(p) => SweepSpec::load(p)?,
        None => SweepSpec::default(),
    };
    if let Some(v) = &a.scenario {
        s.scenario = v.clone();
    }
    if let Some(v) = &a.densities {
        s.densities = v.clone();
    }
    if let Some(v) = &a.z {
        s.z = v.clone();
    }
    if a.no_braking {
        s.braking = false;
    }
    if let Some(v) = &a.margins {
        s.margins = v.clone();
    }
    s.train_episodes = a.episodes.unwrap_or(s.train_episodes);
    s.eval_episodes = a.eval_episodes.unwrap_or(s.eval_episodes);
    if let Some(v) = &a.seeds {
        s.seeds = v.clone();
    }
    s.eval_seed = a.eval_seed.unwrap_or(s.eval_seed);
    s.go_accel = a.go_accel.unwrap_or(s.go_accel);
    s.population = a.population.unwrap_or(s.population);
    if let Some(p) = &a.config {
        s.dqn = DqnConfig::load(p)?;
    }
    s.validate()?;
    // The scenario must load (and take the densities) before any cell starts.
    for &d in &s.densities {
        scenario::load(&s.scenario, &Overrides { density: Some(d), ..Default::default() })?;
    }
    Ok(s)
}

fn sweep(a: SweepArgs) -> Result<()> {
    let spec = sweep_spec(&a)?;
    let layout = Layout { out: a.out.clone() };
    tch::set_num_threads(spec.dqn.train.threads);
    tch::set_num_interop_threads(1);
    if a.list_cells {
        // The spec file too, for the cells to be run elsewhere with --spec.
        driver::write_spec(&spec, &layout)?;
        let cells = spec.cells();
        let tasks = spec.tasks();
        let rows: Vec<_> = cells
            .iter()
            .map(|c| {
                let task = tasks.iter().find(|t| t.cells.contains(&c.index));
                serde_json::json!({
                    "index": c.index,
                    "id": c.id(),
                    "units": cell::units(&spec, c),
                    "task": task.map(|t| t.index),
                    "task_id": task.map(|t| t.id(&cells)),
                })
            })
            .collect();
        if a.json {
            println!("{}", serde_json::to_string(&rows)?);
        } else {
            for c in &rows {
                println!(
                    "{}\t{}\t{}\ttask {} ({})",
                    c["index"],
                    c["id"].as_str().unwrap_or_default(),
                    c["units"],
                    c["task"],
                    c["task_id"].as_str().unwrap_or_default()
                );
            }
        }
        return Ok(());
    }
    let only = match (a.task, a.cell) {
        (Some(t), _) => Some((format!("task {t}"), driver::task_cells(&spec, t)?)),
        (None, Some(i)) => Some((format!("cell {i}"), driver::cell_index(&spec, i)?)),
        (None, None) => None,
    };
    if let Some((what, which)) = only {
        let via = a.via.clone();
        let server = if a.serve { Some(serve::start(1)?) } else { None };
        let via = server.as_ref().map(|s| s.endpoint().to_string()).or(via);
        let results = driver::run_cells(
            &spec,
            &layout,
            &which,
            via.as_deref(),
            a.keep_replay,
            a.progress_lines,
            a.quiet,
        )?;
        if !a.progress_lines {
            if a.json {
                let one = if results.len() == 1 {
                    serde_json::to_value(&results[0])?
                } else {
                    serde_json::to_value(&results)?
                };
                println!("{}", serde_json::to_string(&one)?);
            } else if !a.quiet {
                for r in &results {
                    eprintln!("sweep: {what}: {} finished in {}", r.id, layout.cell_dir(&r.cell).display());
                }
            }
        }
        return Ok(());
    }
    if !a.merge {
        let jobs =
            a.jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
        driver::run_all(&RunOptions {
            spec: spec.clone(),
            layout: layout.clone(),
            jobs,
            via: a.via.clone(),
            serve: a.serve,
            keep_replay: a.keep_replay,
            quiet: a.quiet,
        })?;
    }
    let written = report::write(&spec, &layout)?;
    if a.json {
        println!("{}", serde_json::to_string(&written)?);
    } else {
        println!("sweep: report in {}", written.report.display());
    }
    Ok(())
}
