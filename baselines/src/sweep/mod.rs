//! `sweep`: the paper's experiment over a grid of traffic densities × timeout penalties z
//! (and the braking net), cell by cell (docs/sweeps.md).
//!
//! A sweep is a [`SweepSpec`]; it expands into [`Cell`]s in a fixed order. Each cell is one
//! training run and its evaluation (or, per density, the rule-based baselines), self-contained
//! in `OUT/cells/<id>/` and finished when its `cell.json` is written. Cells can therefore run in
//! any order, in parallel, on other machines (`--cell I`), and be resumed; [`report`] merges
//! whatever finished cells the spec names into the summary, the figures and `report.md`.

pub mod cell;
pub mod driver;
pub mod plots;
pub mod report;
pub mod serve;
pub mod trials;

use crate::config::DqnConfig;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The spec file a sweep writes into its output folder (and that `--spec` reads).
pub const SPEC_FILE: &str = "sweep.toml";
pub const CELLS_DIR: &str = "cells";
pub const CELL_FILE: &str = "cell.json";

/// What a sweep runs. Every field has the paper's value as its default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSpec {
    /// Built-in scenario name or TOML path.
    pub scenario: String,
    /// `traffic.density` values, vehicles per second per lane.
    pub densities: Vec<f64>,
    /// Timeout rewards z of the margin reward (one Net M per value).
    pub z: Vec<f64>,
    /// Also train Net B (the braking reward) at every density.
    pub braking: bool,
    /// The shield's extra margins, m, over which go-when-safe is swept (the first is also the
    /// margin of the random baseline).
    pub margins: Vec<f64>,
    /// go-when-safe's go acceleration, m/s².
    pub go_accel: f64,
    /// Training trials per net.
    pub train_episodes: u64,
    /// Evaluation trials per policy (seeds `eval_seed ..`, the same traffic for every policy).
    pub eval_episodes: u64,
    /// Training seeds: every net is trained once per seed (a cell each), so the spread over
    /// seeds is known.
    pub seeds: Vec<u64>,
    pub eval_seed: u64,
    /// At most this many nets learn together as one population (one batched learner) — the nets
    /// of a density, split into populations of near-equal size. No number depends on it: a net
    /// trains bit-identically alone or in any population (`baselines/tests/population.rs`).
    pub population: usize,
    /// The DQN's hyper-parameters (the reference `baselines/dqn.toml` by default).
    pub dqn: DqnConfig,
}

impl Default for SweepSpec {
    fn default() -> Self {
        Self {
            scenario: "t-junction-left".into(),
            densities: vec![0.05, 0.1, 0.2],
            z: vec![-1.0, -5.0, -10.0],
            braking: true,
            margins: vec![0.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0],
            go_accel: 1.5,
            train_episodes: 20_000,
            eval_episodes: 1000,
            seeds: (1..=10).collect(),
            eval_seed: 0,
            population: 12,
            dqn: DqnConfig::reference(),
        }
    }
}

/// What a cell does.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum CellKind {
    /// Random inside the shield and go-when-safe over the margins: no training.
    Baselines,
    /// Net B: the braking reward.
    NetB,
    /// Net M: the margin reward with this timeout reward z.
    NetM { z: f64 },
}

/// One unit of work: a density and what to run there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub index: usize,
    pub density: f64,
    #[serde(flatten)]
    pub kind: CellKind,
    /// A net's training seed (none for the baselines).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// A unit of work: the baselines' cell, or a population of net cells trained together.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    pub index: usize,
    /// Indices into [`SweepSpec::cells`].
    pub cells: Vec<usize>,
}

impl Task {
    /// `d0.1-baselines`, or the population's first cell and its size: `d0.1-net-b-s1+9`.
    pub fn id(&self, cells: &[Cell]) -> String {
        let first = self.cells.first().and_then(|&i| cells.get(i)).map(Cell::id).unwrap_or_default();
        match self.cells.len() {
            0 | 1 => first,
            n => format!("{first}+{}", n - 1),
        }
    }
}

/// A number as a short, file-name-safe label: 0.1 → "0.1", −5 → "-5".
pub fn num(x: f64) -> String {
    format!("{x}")
}

impl Cell {
    /// The policy label of a net (`net-b`, `net-m-5`); `None` for the baselines.
    pub fn net(&self) -> Option<String> {
        match self.kind {
            CellKind::Baselines => None,
            CellKind::NetB => Some("net-b".into()),
            CellKind::NetM { z } => Some(format!("net-m{}", num(z))),
        }
    }

    /// Stable name, also the cell's folder: `d0.1-net-m-5-s1`, `d0.1-baselines`.
    pub fn id(&self) -> String {
        let seed = self.seed.map(|s| format!("-s{s}")).unwrap_or_default();
        format!("d{}-{}{seed}", num(self.density), self.net().unwrap_or_else(|| "baselines".into()))
    }
}

impl SweepSpec {
    /// Loads a spec file; keys left out take the defaults.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_toml(&text).with_context(|| format!("in {}", path.display()))
    }

    pub fn from_toml(text: &str) -> Result<Self> {
        let mut table: toml::Table = text.parse().context("not valid TOML")?;
        // The DQN config is all-or-nothing (every key required): absent means the reference.
        let dqn = match table.remove("dqn") {
            Some(v) => DqnConfig::from_toml(&toml::to_string(&v)?)?,
            None => DqnConfig::reference(),
        };
        let mut full = toml::Table::try_from(Self { dqn: dqn.clone(), ..Self::default() })?;
        for (k, v) in table {
            if !full.contains_key(&k) {
                bail!("unknown key '{k}' (known: {})", full.keys().cloned().collect::<Vec<_>>().join(", "));
            }
            full.insert(k, v);
        }
        let text = toml::to_string(&full)?;
        let de = toml::Deserializer::new(&text);
        let spec: Self = serde_path_to_error::deserialize(de)
            .map_err(|e| anyhow::anyhow!("{}: {}", e.path(), e.inner().message()))?;
        spec.validate()?;
        Ok(spec)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    /// Every value in range, all problems at once.
    pub fn validate(&self) -> Result<()> {
        let mut bad = Vec::new();
        if self.densities.is_empty() {
            bad.push("densities: give at least one".to_string());
        }
        if let Some(d) = self.densities.iter().find(|d| !(d.is_finite() && **d > 0.0 && **d <= 1.0)) {
            bad.push(format!("densities: {d} is outside (0, 1] vehicles/s per lane"));
        }
        if let Some(z) = self.z.iter().find(|z| !(z.is_finite() && **z <= 0.0)) {
            bad.push(format!("z: {z} is not a timeout penalty (a finite number ≤ 0)"));
        }
        if self.margins.is_empty() {
            bad.push("margins: give at least one".to_string());
        }
        if let Some(m) = self.margins.iter().find(|m| !(m.is_finite() && **m >= 0.0)) {
            bad.push(format!("margins: {m} is not a margin in metres (≥ 0)"));
        }
        for (what, v) in [("densities", &self.densities), ("z", &self.z), ("margins", &self.margins)] {
            let mut s: Vec<String> = v.iter().map(|x| num(*x)).collect();
            s.sort();
            if s.windows(2).any(|w| w[0] == w[1]) {
                bad.push(format!("{what}: a value is given twice"));
            }
        }
        if !(self.go_accel.is_finite() && self.go_accel > 0.0) {
            bad.push(format!("go_accel: {} must be > 0", self.go_accel));
        }
        if self.train_episodes == 0 && (self.braking || !self.z.is_empty()) {
            bad.push("train_episodes: must be ≥ 1 when there are nets to train".to_string());
        }
        if self.seeds.is_empty() && (self.braking || !self.z.is_empty()) {
            bad.push("seeds: give at least one training seed".to_string());
        }
        let mut seeds = self.seeds.clone();
        seeds.sort();
        if seeds.windows(2).any(|w| w[0] == w[1]) {
            bad.push("seeds: a value is given twice".to_string());
        }
        if self.eval_episodes == 0 {
            bad.push("eval_episodes: must be ≥ 1".to_string());
        }
        if self.population == 0 {
            bad.push("population: must be ≥ 1 (nets per population)".to_string());
        }
        if bad.is_empty() {
            Ok(())
        } else {
            bail!("invalid sweep:\n  {}", bad.join("\n  "))
        }
    }

    /// The cells in their fixed order: per density, the baselines, then per training seed
    /// Net B and Net M per z.
    pub fn cells(&self) -> Vec<Cell> {
        let mut cells = Vec::new();
        for &density in &self.densities {
            let mut push = |kind, seed| cells.push(Cell { index: cells.len(), density, kind, seed });
            push(CellKind::Baselines, None);
            for &seed in &self.seeds {
                if self.braking {
                    push(CellKind::NetB, Some(seed));
                }
                for &z in &self.z {
                    push(CellKind::NetM { z }, Some(seed));
                }
            }
        }
        cells
    }

    /// The units of work in their fixed order: per density, the baselines' cell alone, then the
    /// density's nets in populations of at most `population` nets. A density's n nets, ordered
    /// by net then seed, are cut into ⌈n / population⌉ consecutive runs of near-equal size, so
    /// the seeds of one net (whose runs last about as long) train together where they fit.
    pub fn tasks(&self) -> Vec<Task> {
        let cells = self.cells();
        let nets = self.nets();
        let mut tasks = Vec::new();
        for &density in &self.densities {
            let here: Vec<&Cell> = cells.iter().filter(|c| c.density == density).collect();
            for c in here.iter().filter(|c| c.kind == CellKind::Baselines) {
                tasks.push(Task { index: tasks.len(), cells: vec![c.index] });
            }
            let mut members: Vec<&Cell> =
                here.into_iter().filter(|c| c.kind != CellKind::Baselines).collect();
            let rank = |c: &Cell| {
                let net = nets.iter().position(|n| Some(n) == c.net().as_ref()).unwrap_or(usize::MAX);
                let seed = self.seeds.iter().position(|&s| Some(s) == c.seed).unwrap_or(usize::MAX);
                (net, seed)
            };
            members.sort_by_key(|c| rank(c));
            let n = members.len();
            if n == 0 {
                continue;
            }
            let k = n.div_ceil(self.population.max(1));
            let mut start = 0;
            for j in 0..k {
                let size = n / k + usize::from(j < n % k);
                let group = members[start..start + size].iter().map(|c| c.index).collect();
                tasks.push(Task { index: tasks.len(), cells: group });
                start += size;
            }
        }
        tasks
    }

    /// The task that runs cell `index`.
    pub fn task_of(&self, index: usize) -> Option<Task> {
        self.tasks().into_iter().find(|t| t.cells.contains(&index))
    }

    /// The nets' labels in order (`net-b`, `net-m-1`, …).
    pub fn nets(&self) -> Vec<String> {
        let mut v = Vec::new();
        if self.braking {
            v.push("net-b".to_string());
        }
        v.extend(self.z.iter().map(|z| format!("net-m{}", num(*z))));
        v
    }
}

/// Where a sweep's files go.
#[derive(Debug, Clone)]
pub struct Layout {
    pub out: PathBuf,
}

impl Layout {
    pub fn cell_dir(&self, cell: &Cell) -> PathBuf {
        self.out.join(CELLS_DIR).join(cell.id())
    }
    pub fn spec_file(&self) -> PathBuf {
        self.out.join(SPEC_FILE)
    }
    pub fn figures(&self) -> PathBuf {
        self.out.join("figures")
    }
    /// A task process's stderr.
    pub fn task_log(&self, task: &Task, cells: &[Cell]) -> PathBuf {
        self.out.join("logs").join(format!("{}.txt", task.id(cells)))
    }
}
