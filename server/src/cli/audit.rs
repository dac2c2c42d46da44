//! `junction audit`: the shield audit at scale (junction::study::audit) over a density sweep,
//! as a table or JSON. Exit status 1 if any trial collided: the shield promises none.

use anyhow::{bail, Context, Result};
use clap::Args;
use junction::scenario::{Scenario, ShieldMode, SpeedCover, STRESS_FIXES, STRESS_KNOBS};
use junction::study::audit::{audit, AuditReport};
use junction::study::play::{Policy, PolicyKind};
use serde::Serialize;
use std::process::ExitCode;

#[derive(Args)]
pub struct AuditArgs {
    /// Built-in scenario name or path to a TOML file.
    #[arg(long, default_value = "t-junction-left")]
    scenario: String,
    /// Episodes per density.
    #[arg(long, default_value_t = 1000)]
    episodes: u64,
    /// traffic.density values to sweep, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0.05,0.1,0.2,0.3")]
    densities: Vec<f64>,
    /// The policy played inside the shield (random-continuous plays the continuous variant,
    /// env.action = "continuous").
    #[arg(long, value_enum, default_value = "random")]
    policy: PolicyKind,
    /// Acceleration of go-when-safe's go, m/s² (one of the scenario's go_accels).
    #[arg(long, default_value_t = 1.5)]
    go_accel: f64,
    /// What the env does with the shield's verdict (shield.mode): mask, replace or off. Exit
    /// status 1 on a collision only where the shield acts (mask, replace).
    #[arg(long, value_enum)]
    shield_mode: Option<ShieldMode>,
    /// The shield off: the same as --shield-mode off.
    #[arg(long, conflicts_with = "shield_mode")]
    no_shield: bool,
    /// A stress knob, by its scenario field: --stress sensing.p_detect=0.9 (repeatable; all
    /// apply together). Knobs: sensing.occluders, sensing.p_detect, sensing.clutter,
    /// sensing.latency, traffic.speeders.share / .min / .max, traffic.non_yielding
    /// (docs/scenarios.md; docs/safety.md, "When the assumptions break"); and their fixes,
    /// sensing.coast_steps, sensing.compensate_latency, shield.occlusion_phantoms and
    /// shield.unseen_speed_factor (docs/safety.md §8.1, "Fixes").
    #[arg(long = "stress", value_name = "KNOB=VALUE", value_parser = parse_stress)]
    stress: Vec<(String, toml::Value)>,
    /// Override any scenario field: --set traffic.imperfection=0 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = junction::scenario::parse_override)]
    set: Vec<(String, toml::Value)>,
    /// First episode seed of each density; episode i uses seed + i.
    /// The same episodes as `reset(seed = seed + i)` through the server; an env that the server
    /// resets itself (autoreset) follows `episode_seed` instead (docs/architecture.md, Seeds).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads (default: all cores); the result does not depend on it.
    #[arg(long)]
    threads: Option<usize>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
}

/// `KNOB=VALUE` for one of [`STRESS_KNOBS`] or [`STRESS_FIXES`], its value as TOML (as
/// `--set`).
fn parse_stress(s: &str) -> Result<(String, toml::Value), String> {
    let (k, v) = junction::scenario::parse_override(s)?;
    if !STRESS_KNOBS.contains(&k.as_str()) && !STRESS_FIXES.contains(&k.as_str()) {
        return Err(format!(
            "'{k}' is not a stress knob (knobs: {}; fixes: {})",
            STRESS_KNOBS.join(", "),
            STRESS_FIXES.join(", ")
        ));
    }
    Ok((k, v))
}

#[derive(Serialize)]
struct Row {
    density: f64,
    #[serde(flatten)]
    report: AuditReport,
}

#[derive(Serialize)]
struct Output<'a> {
    scenario: &'a str,
    shield_mode: ShieldMode,
    policy: PolicyKind,
    /// The stress knobs given, as set (field → value).
    stress: serde_json::Map<String, serde_json::Value>,
    /// The share of drivers' speed factors at most the phantom's (it does not depend on the
    /// density): the drivers the guarantee covers from beyond the sensing range.
    #[serde(flatten)]
    cover: SpeedCover,
    /// Valid settings that break an assumption of the guarantee (`Scenario::warnings`).
    warnings: Vec<String>,
    seed: u64,
    episodes_per_density: u64,
    threads: usize,
    rows: Vec<Row>,
    total: AuditReport,
}

fn print_table(out: &Output<'_>) -> std::io::Result<()> {
    outln!(
        "shield audit: {} × {} episodes per density, shield {}, policy {:?}, seed {}, {} threads",
        out.scenario,
        out.episodes_per_density,
        out.shield_mode.name(),
        out.policy,
        out.seed,
        out.threads
    )?;
    if !out.stress.is_empty() {
        let knobs: Vec<String> = out.stress.iter().map(|(k, v)| format!("{k} = {v}")).collect();
        outln!("stress: {}", knobs.join(", "))?;
    }
    outln!("{}", out.cover.text())?;
    for w in &out.warnings {
        outln!("warning: {w}")?;
    }
    outln!(
        "{:>8} {:>9} {:>6} {:>19} {:>8} {:>9} {:>10} {:>6} {:>11} {:>11} {:>7} {:>11} {:>7} {:>10} {:>10} {:>11} {:>8}",
        "density",
        "episodes",
        "coll.",
        "coll./10⁶ gos [95%]",
        "timeouts",
        "gos",
        "veh-gos",
        "exits",
        "exit/veh",
        "exit/go",
        "toward",
        "toward/go",
        "unseen",
        "mean δ",
        "max δ",
        "1/(2κ²)",
        "seconds"
    )?;
    let line = |label: String, r: &AuditReport| -> std::io::Result<()> {
        let t = &r.tally;
        outln!(
            "{label:>8} {:>9} {:>6} {:>19} {:>8} {:>9} {:>10} {:>6} {:>11.3e} {:>11.3e} {:>7} {:>11.3e} {:>7} {:>10.3e} {:>10.3e} {:>11.3e} {:>8.1}",
            t.episodes,
            t.collisions,
            format!(
                "{:.0} [{:.0}, {:.0}]",
                r.collisions_per_million_gos,
                r.collisions_per_million_gos_ci95[0],
                r.collisions_per_million_gos_ci95[1]
            ),
            r.timeouts(),
            t.go_decisions,
            t.vehicle_decisions,
            t.vehicle_exits,
            r.exit_rate_per_vehicle,
            r.exit_rate_per_decision,
            t.vehicle_exits_toward,
            r.toward_rate_per_decision,
            t.unseen_intrusions,
            r.mean_delta,
            t.max_delta,
            r.mean_vehicle_bound,
            r.seconds
        )
    };
    for row in &out.rows {
        line(format!("{}", row.density), &row.report)?;
    }
    line("all".into(), &out.total)?;
    for row in &out.rows {
        let t = &row.report.tally;
        let terms: Vec<String> = t.costs.iter().map(|(k, c)| format!("{k} {c}")).collect();
        outln!("cost at density {}: {} ({})", row.density, t.cost, terms.join(", "))?;
    }
    for row in out.rows.iter().filter(|r| !r.report.tally.collision_seeds.is_empty()) {
        outln!("collision seeds at density {}: {:?}", row.density, row.report.tally.collision_seeds)?;
    }
    Ok(())
}

pub fn run(args: AuditArgs) -> Result<ExitCode> {
    if args.densities.is_empty() {
        bail!("--densities needs at least one value");
    }
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    if threads == 0 {
        bail!("--threads must be at least 1");
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().context("worker pool")?;
    let mut base = Scenario::load(&args.scenario)?;
    let mut set: toml::Table = args.set.iter().cloned().collect();
    if args.policy == PolicyKind::RandomContinuous {
        // The random continuous policy plays the continuous variant.
        set.entry("env.action").or_insert_with(|| toml::Value::String("continuous".into()));
    }
    if let Some((k, _)) = args.stress.iter().find(|(k, _)| set.contains_key(k)) {
        bail!("{k} is given by both --set and --stress");
    }
    set.extend(args.stress.iter().cloned());
    if let Some(m) = if args.no_shield { Some(ShieldMode::Off) } else { args.shield_mode } {
        set.insert("shield.mode".into(), toml::Value::String(m.name().into()));
    }
    if !set.is_empty() {
        base = base.with_overrides(set)?;
    }
    let mode = base.shield.mode;
    let warnings = base.warnings();
    if args.json {
        for w in &warnings {
            eprintln!("warning: {w}");
        }
    }
    let policy =
        Policy { kind: args.policy, go_action: super::go_action(&base, args.policy, args.go_accel)? };
    let bar = super::progress(args.episodes * args.densities.len() as u64, "episodes")?;
    let mut rows = Vec::new();
    for &density in &args.densities {
        let mut o = toml::Table::new();
        o.insert("traffic.density".into(), toml::Value::Float(density));
        let sc = base.with_overrides(o).with_context(|| format!("density {density}"))?;
        let inc = || bar.inc(1);
        let report = pool.install(|| audit(&sc, &policy, args.episodes, args.seed, &inc))?;
        rows.push(Row { density, report });
    }
    bar.finish_and_clear();
    let total = AuditReport::combine(rows.iter().map(|r| &r.report));
    // Without the shield collisions are what is measured, not a failure.
    let collided = total.tally.collisions > 0 && mode != ShieldMode::Off;
    let out = Output {
        scenario: &args.scenario,
        shield_mode: mode,
        policy: args.policy,
        stress: args.stress.iter().map(|(k, v)| (k.clone(), toml_to_json(v))).collect(),
        cover: base.unseen_speed_cover(),
        warnings,
        seed: args.seed,
        episodes_per_density: args.episodes,
        threads,
        rows,
        total,
    };
    if args.json {
        outln!("{}", serde_json::to_string(&out)?)?;
    } else {
        print_table(&out)?;
    }
    if collided {
        eprintln!(
            "audit: {} collisions with the shield on (shield.mode = {})",
            out.total.tally.collisions,
            mode.name()
        );
        return Ok(ExitCode::FAILURE);
    }
    Ok(ExitCode::SUCCESS)
}

/// A TOML value as JSON (the values a stress knob takes: numbers and arrays of them).
fn toml_to_json(v: &toml::Value) -> serde_json::Value {
    serde_json::to_value(v).unwrap_or(serde_json::Value::Null)
}
