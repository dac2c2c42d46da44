//! One cell of a sweep: train a net and evaluate it greedily, or evaluate the baselines, at one
//! density; nets train in populations ([`run_nets`]). Everything goes into the cell's folder;
//! `cell.json`, written last, marks it done.

use super::{num, Cell, CellKind, Layout, SweepSpec, CELL_FILE};
use crate::checkpoint::{self, Totals, REPLAY_FILE};
use crate::eval::{open, play_greedy, play_policy};
use crate::poptrain::{train_population_in, NetSpec, PopulationOptions};
use crate::scenario::Overrides;
use anyhow::{bail, Context, Result};
use junction::scenario::{RewardKind, Scenario};
use junction::study::play::{Policy, PolicyKind, Summary};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::rc::Rc;
use std::time::Instant;

/// The training run's folder inside a net's cell.
pub const TRAIN_DIR: &str = "train";

/// One policy's evaluation in a cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyResult {
    /// `random`, `go-when-safe`, or the net's label (`net-b`, `net-m-5`).
    pub policy: String,
    /// The shield's extra margin it ran with, m.
    pub margin: f64,
    /// A net's training seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    pub summary: Summary,
    /// Its per-trial CSV, relative to the cell's folder.
    pub trials: String,
}

/// What a net's training did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainResult {
    pub totals: Totals,
    pub transitions: u64,
    pub gradient_steps: u64,
    /// Wall time of the invocation that finished the run (a resumed run counts only its part).
    pub seconds: f64,
    /// The per-trial log, relative to the cell's folder.
    pub log: String,
}

/// `cell.json`: a finished cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    pub id: String,
    pub cell: Cell,
    /// Everything the results depend on; a finished cell is reused only while it is unchanged.
    pub key: serde_json::Value,
    pub results: Vec<PolicyResult>,
    pub train: Option<TrainResult>,
    /// Wall time: the baselines' evaluations, or a net's population training (shared with the
    /// nets it trained with) and its own evaluation.
    pub seconds: f64,
    /// Where the episodes ran: `in-process` or the server's endpoint.
    pub ran: String,
    /// The other cells of the population the net trained in (empty: alone, or the baselines).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub trained_with: Vec<String>,
}

/// What a cell's results depend on (values that do not matter to the cell are left out).
pub fn key(spec: &SweepSpec, cell: &Cell) -> Result<serde_json::Value> {
    let sc = scenario(spec, cell, None)?;
    let mut k = serde_json::json!({
        "cell": cell.kind,
        "density": cell.density,
        "scenario_toml": sc.to_toml(),
        "eval_episodes": spec.eval_episodes,
        "eval_seed": spec.eval_seed,
    });
    match cell.kind {
        CellKind::Baselines => {
            k["margins"] = serde_json::json!(spec.margins);
            k["go_accel"] = serde_json::json!(spec.go_accel);
        }
        _ => {
            k["train_episodes"] = serde_json::json!(spec.train_episodes);
            k["seed"] = serde_json::json!(cell.seed);
            k["dqn"] = serde_json::to_value(&spec.dqn)?;
        }
    }
    Ok(k)
}

/// The cell's changes to the scenario: the density, the net's reward and z, a baseline's margin.
fn overrides(cell: &Cell, margin: Option<f64>) -> Overrides {
    let (reward, z) = match cell.kind {
        CellKind::Baselines => (None, None),
        CellKind::NetB => (Some(RewardKind::Braking), None),
        CellKind::NetM { z } => (Some(RewardKind::Margin), Some(z)),
    };
    Overrides { reward, z, density: Some(cell.density), margin }
}

fn scenario(spec: &SweepSpec, cell: &Cell, margin: Option<f64>) -> Result<Scenario> {
    crate::scenario::load(&spec.scenario, &overrides(cell, margin))
        .with_context(|| format!("scenario '{}'", spec.scenario))
}

/// The cell's work in units (training trials plus evaluation trials), for progress.
pub fn units(spec: &SweepSpec, cell: &Cell) -> u64 {
    match cell.kind {
        CellKind::Baselines => spec.eval_episodes * (1 + spec.margins.len() as u64),
        _ => spec.train_episodes + spec.eval_episodes,
    }
}

/// The finished result in the cell's folder, if there is one and it is still current.
pub fn finished(spec: &SweepSpec, layout: &Layout, cell: &Cell) -> Result<Option<CellResult>> {
    let path = layout.cell_dir(cell).join(CELL_FILE);
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(None) };
    let done: CellResult =
        serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))?;
    Ok((done.key == key(spec, cell)?).then_some(done))
}

/// Runs the cell (unless it is finished and current) and writes its `cell.json`. `progress`
/// gets the units done so far. `via`: a running server's endpoint (else in-process). A net's
/// cell trains as a population of one, which gives what any population gives ([`run_nets`]).
pub fn run(
    spec: &SweepSpec,
    layout: &Layout,
    cell: &Cell,
    via: Option<&str>,
    keep_replay: bool,
    progress: Rc<dyn Fn(u64)>,
) -> Result<CellResult> {
    if cell.kind != CellKind::Baselines {
        let mut r = run_nets(spec, layout, &[*cell], via, keep_replay, progress)?;
        return r.pop().context("a population of one gives one result");
    }
    if let Some(done) = finished(spec, layout, cell)? {
        progress(units(spec, cell));
        return Ok(done);
    }
    let t0 = Instant::now();
    let dir = layout.cell_dir(cell);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let _ = std::fs::remove_file(dir.join(CELL_FILE));
    let results = baselines(spec, cell, &dir, via, progress)?;
    let result = CellResult {
        id: cell.id(),
        cell: *cell,
        key: key(spec, cell)?,
        results,
        train: None,
        seconds: t0.elapsed().as_secs_f64(),
        ran: via.unwrap_or("in-process").to_string(),
        trained_with: Vec::new(),
    };
    checkpoint::write_atomic(&dir.join(CELL_FILE), &serde_json::to_string_pretty(&result)?)?;
    Ok(result)
}

/// A counter of evaluation trials that reports through `progress` after each.
fn ticker(progress: &Rc<dyn Fn(u64)>, start: u64) -> impl FnMut() {
    let (p, mut n) = (progress.clone(), start);
    move || {
        n += 1;
        p(n)
    }
}

fn baselines(
    spec: &SweepSpec,
    cell: &Cell,
    dir: &Path,
    via: Option<&str>,
    progress: Rc<dyn Fn(u64)>,
) -> Result<Vec<PolicyResult>> {
    let mut runs = vec![(PolicyKind::Random, spec.margins[0])];
    runs.extend(spec.margins.iter().map(|&m| (PolicyKind::GoWhenSafe, m)));
    let mut results = Vec::new();
    for (i, (kind, margin)) in runs.into_iter().enumerate() {
        let sc = scenario(spec, cell, Some(margin))?;
        let accels = &sc.ego[0].go_accels;
        let Some(j) = accels.iter().position(|a| (a - spec.go_accel).abs() < 1e-9) else {
            bail!("go_accel {} is not one of the scenario's go_accels {accels:?}", spec.go_accel);
        };
        let policy = Policy { kind, go_action: j + 1 };
        let name = match kind {
            PolicyKind::Random => "random",
            _ => "go-when-safe",
        };
        let file = format!("eval-{name}-m{}.csv", num(margin));
        let mut source = open(sc, via)?;
        let mut tick = ticker(&progress, i as u64 * spec.eval_episodes);
        let summary = play_policy(
            &policy,
            source.as_mut(),
            spec.eval_episodes,
            spec.eval_seed,
            Some(&dir.join(&file)),
            &mut tick,
        )?;
        results.push(PolicyResult { policy: name.into(), margin, seed: None, summary, trials: file });
    }
    Ok(results)
}

/// Whether the unfinished run in `run_dir` is this cell's, to resume; a stale one is removed.
fn resumable(spec: &SweepSpec, cell: &Cell, sc: &Scenario, run_dir: &Path) -> Result<bool> {
    if !checkpoint::exists(run_dir) {
        return Ok(false);
    }
    let current = checkpoint::read_state(run_dir).ok().is_some_and(|s| {
        s.config == spec.dqn
            && Some(s.seed) == cell.seed
            && s.episodes_done <= spec.train_episodes
            && s.scenario().ok().as_ref() == Some(sc)
    });
    if !current {
        std::fs::remove_dir_all(run_dir)
            .with_context(|| format!("removing the stale {}", run_dir.display()))?;
    }
    Ok(current)
}

/// Trains the unfinished net cells of `cells` as one population (each net its own seed, reward,
/// z and density; through one server handle with `via`), then evaluates each net greedily
/// alone, and writes each cell's `cell.json`. Finished cells are returned as they are.
/// `progress` gets the units of all `cells` done so far.
pub fn run_nets(
    spec: &SweepSpec,
    layout: &Layout,
    cells: &[Cell],
    via: Option<&str>,
    keep_replay: bool,
    progress: Rc<dyn Fn(u64)>,
) -> Result<Vec<CellResult>> {
    let t0 = Instant::now();
    let mut done = Vec::new();
    let mut todo = Vec::new();
    for c in cells {
        if c.kind == CellKind::Baselines {
            bail!("cell {} ({}) is not a net's: it trains in no population", c.index, c.id());
        }
        match finished(spec, layout, c)? {
            Some(r) => done.push(r),
            None => todo.push(*c),
        }
    }
    let done_units: u64 = done.iter().map(|r| units(spec, &r.cell)).sum();
    progress(done_units);
    if todo.is_empty() {
        return Ok(done);
    }
    let mut nets = Vec::with_capacity(todo.len());
    for c in &todo {
        let dir = layout.cell_dir(c);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let _ = std::fs::remove_file(dir.join(CELL_FILE));
        let sc = scenario(spec, c, None)?;
        let run_dir = dir.join(TRAIN_DIR);
        let resume = resumable(spec, c, &sc, &run_dir)?;
        nets.push(NetSpec {
            scenario: sc,
            source: (spec.scenario.clone(), overrides(c, None)),
            seed: c.seed.context("a net's cell has a training seed")?,
            out: run_dir,
            resume,
        });
    }
    let p = progress.clone();
    let opts = PopulationOptions {
        nets,
        config: spec.dqn.clone(),
        episodes: spec.train_episodes,
        quiet: true,
        device: tch::Device::Cpu,
        on_episode: Some(Box::new(move |n| p(done_units + n))),
    };
    tch::set_num_threads(spec.dqn.train.threads);
    let labels: Vec<String> = todo.iter().map(Cell::id).collect();
    let reports = train_population_in(&opts, via, &spec.scenario)
        .with_context(|| format!("training the population {}", labels.join(", ")))?;
    let trained = t0.elapsed().as_secs_f64();
    let mut evaluated = done_units + todo.len() as u64 * spec.train_episodes;
    for ((c, net), report) in todo.iter().zip(&opts.nets).zip(reports) {
        let t1 = Instant::now();
        let dir = layout.cell_dir(c);
        if !keep_replay {
            // Only a resume needs it, and a finished run is not resumed (≈ 65 MB at full capacity).
            let _ = std::fs::remove_file(net.out.join(REPLAY_FILE));
        }
        let label = c.net().unwrap_or_default();
        let (agent, _) = checkpoint::load(&net.out).with_context(|| format!("loading {label}"))?;
        let file = format!("eval-{label}.csv");
        let mut tick = ticker(&progress, evaluated);
        let mut source = open(net.scenario.clone(), via)?;
        let summary = play_greedy(
            &agent,
            source.as_mut(),
            spec.eval_episodes,
            spec.eval_seed,
            Some(&dir.join(&file)),
            &mut tick,
        )?;
        evaluated += spec.eval_episodes;
        let train = TrainResult {
            totals: report.totals,
            transitions: report.transitions,
            gradient_steps: report.gradient_steps,
            seconds: report.seconds,
            log: format!("{TRAIN_DIR}/{}", checkpoint::LOG_FILE),
        };
        let result = CellResult {
            id: c.id(),
            cell: *c,
            key: key(spec, c)?,
            results: vec![PolicyResult { policy: label, margin: 0.0, seed: c.seed, summary, trials: file }],
            train: Some(train),
            seconds: trained + t1.elapsed().as_secs_f64(),
            ran: via.unwrap_or("in-process").to_string(),
            trained_with: labels.iter().filter(|l| **l != c.id()).cloned().collect(),
        };
        checkpoint::write_atomic(&dir.join(CELL_FILE), &serde_json::to_string_pretty(&result)?)?;
        done.push(result);
    }
    done.sort_by_key(|r| r.cell.index);
    Ok(done)
}
