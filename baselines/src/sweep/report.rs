//! Merging a sweep's finished cells: `summary.csv` (one row per density and policy),
//! `summary.json`, the figures and `report.md`. Only finished, current cells count; the merge
//! of cells run anywhere, in any order, is the same as a single run's.

use super::cell::{self, CellResult};
use super::{num, plots, Layout, SweepSpec};
use crate::checkpoint::write_atomic;
use anyhow::{bail, Context, Result};
use junction::study::play::Summary;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One row of `summary.csv`.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub density: f64,
    pub policy: String,
    pub margin: f64,
    #[serde(flatten)]
    pub summary: Summary,
    /// Training of a net: its trials and their outcomes (empty for the baselines).
    pub train: Option<crate::checkpoint::Totals>,
}

/// One evaluation or training trial, as the figures need it.
#[derive(Debug, Clone, Copy)]
pub struct Trial {
    pub outcome: junction::env::Outcome,
    pub min_gap: f64,
    pub braking_steps: f64,
}

/// A cell's results with its trials loaded.
pub struct Loaded {
    pub result: CellResult,
    /// Per policy result (same order), its evaluation trials.
    pub eval: Vec<Vec<Trial>>,
    /// A net's training trials in order.
    pub train: Vec<Trial>,
}

/// What the merge wrote.
#[derive(Debug, Clone, Serialize)]
pub struct Written {
    pub report: PathBuf,
    pub summary_csv: PathBuf,
    pub summary_json: PathBuf,
    pub figures: Vec<PathBuf>,
}

/// Reads the outcome, min gap and braking columns of a trial CSV (by header names).
fn read_trials(path: &Path, gap: &str) -> Result<Vec<Trial>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{}: no column '{name}'", path.display()))
    };
    let (o, g, b) = (col("outcome")?, col(gap)?, col("braking_steps")?);
    let mut v = Vec::new();
    for (n, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let field = |i: usize| {
            f.get(i).copied().with_context(|| format!("{}: line {} is short", path.display(), n + 2))
        };
        v.push(Trial {
            outcome: crate::log::parse_outcome(field(o)?)?,
            min_gap: field(g)?.parse().with_context(|| format!("{}: line {}", path.display(), n + 2))?,
            braking_steps: field(b)?
                .parse()
                .with_context(|| format!("{}: line {}", path.display(), n + 2))?,
        });
    }
    Ok(v)
}

/// Every cell of the spec, finished; else an error naming the missing ones.
pub fn load(spec: &SweepSpec, layout: &Layout) -> Result<Vec<Loaded>> {
    let cells = spec.cells();
    let mut out = Vec::new();
    let mut missing = Vec::new();
    for c in &cells {
        match cell::finished(spec, layout, c)? {
            None => missing.push(format!("{} ({})", c.index, c.id())),
            Some(result) => {
                let dir = layout.cell_dir(c);
                let eval = result
                    .results
                    .iter()
                    .map(|r| read_trials(&dir.join(&r.trials), "min_distance"))
                    .collect::<Result<_>>()?;
                let train = match &result.train {
                    Some(t) => read_trials(&dir.join(&t.log), "min_gap")?,
                    None => Vec::new(),
                };
                out.push(Loaded { result, eval, train });
            }
        }
    }
    if !missing.is_empty() {
        bail!(
            "{} of {} cells are not finished: {} (run them with --cell I, or run the sweep without --cell)",
            missing.len(),
            cells.len(),
            missing.join(", ")
        );
    }
    Ok(out)
}

/// The summary rows: per density, the baselines, then the nets.
pub fn rows(cells: &[Loaded]) -> Vec<Row> {
    let mut rows = Vec::new();
    for l in cells {
        for r in &l.result.results {
            rows.push(Row {
                density: l.result.cell.density,
                policy: r.policy.clone(),
                margin: r.margin,
                summary: r.summary.clone(),
                train: l.result.train.as_ref().map(|t| t.totals),
            });
        }
    }
    rows
}

/// `summary.csv`: results only (no timings), so that it depends on the spec alone.
pub fn summary_csv(rows: &[Row]) -> String {
    let mut s = String::from(
        "density,policy,margin,episodes,successes,collisions,timeouts,timeout_rate,mean_min_distance,\
         mean_braking_steps,mean_decision_steps,mean_time_to_go,mean_return,max_delta_at_go,\
         train_trials,train_collisions,train_timeouts\n",
    );
    for r in rows {
        let m = &r.summary;
        let t = r.train.map(|t| (t.trials.to_string(), t.collisions.to_string(), t.timeouts.to_string()));
        let (tt, tc, to) = t.unwrap_or_default();
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.3e},{tt},{tc},{to}",
            num(r.density),
            r.policy,
            num(r.margin),
            m.episodes,
            m.successes,
            m.collisions,
            m.timeouts,
            m.timeouts as f64 / m.episodes.max(1) as f64,
            m.mean_min_distance,
            m.mean_braking_steps,
            m.mean_decision_steps,
            m.mean_time_to_go,
            m.mean_return,
            m.max_delta_at_go,
        );
    }
    s
}

fn md_table(rows: &[Row], density: f64) -> String {
    let mut s = String::from(
        "| policy | margin (m) | successes | collisions | timeouts | mean d (m) | mean braking | mean decision steps | steps before the go |\n\
         | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows.iter().filter(|r| r.density == density) {
        let m = &r.summary;
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} |",
            r.policy,
            num(r.margin),
            m.successes,
            m.collisions,
            m.timeouts,
            m.mean_min_distance,
            m.mean_braking_steps,
            m.mean_decision_steps,
            m.mean_time_to_go
        );
    }
    s
}

/// Merges the finished cells; writes the summary, the figures and the report.
pub fn write(spec: &SweepSpec, layout: &Layout) -> Result<Written> {
    let cells = load(spec, layout)?;
    let rows = rows(&cells);
    let summary_csv_path = layout.out.join("summary.csv");
    write_atomic(&summary_csv_path, &summary_csv(&rows))?;
    let figures = plots::all(spec, &cells, &layout.figures())?;

    let timings: Vec<serde_json::Value> = cells
        .iter()
        .map(|l| {
            serde_json::json!({
                "id": l.result.id, "seconds": l.result.seconds, "ran": l.result.ran,
                "train_seconds": l.result.train.as_ref().map(|t| t.seconds),
                "transitions": l.result.train.as_ref().map(|t| t.transitions),
                "gradient_steps": l.result.train.as_ref().map(|t| t.gradient_steps),
            })
        })
        .collect();
    let summary_json_path = layout.out.join("summary.json");
    let json = serde_json::json!({ "spec": spec, "rows": rows, "cells": timings });
    write_atomic(&summary_json_path, &serde_json::to_string_pretty(&json)?)?;

    let mut md = String::new();
    let _ = writeln!(md, "# Sweep report\n");
    let _ = writeln!(
        md,
        "Scenario `{}`; densities {}; z {}; {}{} training trials per net (seed {}); {} evaluation trials per \
         policy (seeds {}–{}, the same traffic for every policy); go-when-safe at {} m/s² over margins {} m.\n",
        spec.scenario,
        list(&spec.densities),
        list(&spec.z),
        if spec.braking { "Net B and Net M; " } else { "Net M only; " },
        spec.train_episodes,
        spec.seed,
        spec.eval_episodes,
        spec.eval_seed,
        spec.eval_seed + spec.eval_episodes - 1,
        num(spec.go_accel),
        list(&spec.margins),
    );
    let train_collisions: u64 =
        cells.iter().filter_map(|l| l.result.train.as_ref()).map(|t| t.totals.collisions).sum();
    let train_trials: u64 =
        cells.iter().filter_map(|l| l.result.train.as_ref()).map(|t| t.totals.trials).sum();
    let eval_collisions: u64 = rows.iter().map(|r| r.summary.collisions).sum();
    let _ = writeln!(
        md,
        "**Collisions: {train_collisions} in {train_trials} training trials, {eval_collisions} in {} evaluation trials.**\n",
        rows.iter().map(|r| r.summary.episodes).sum::<u64>()
    );
    let _ = writeln!(
        md,
        "d is the trial's minimum footprint gap to any traffic vehicle (capped at 50 m), averaged over the \
         trials that went; braking counts traffic vehicle-steps with the brake light on; decision steps \
         count from the first offered go (cap 100). Every row is also in `summary.csv`.\n"
    );
    for &d in &spec.densities {
        let _ = writeln!(md, "## Density {} vehicles/s per lane\n\n{}", num(d), md_table(&rows, d));
    }
    let _ = writeln!(md, "## Training\n\n| cell | trials | successes | collisions | timeouts | transitions | gradient steps | seconds | ran |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |");
    for l in &cells {
        if let Some(t) = &l.result.train {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {:.0} | {} |",
                l.result.id,
                t.totals.trials,
                t.totals.successes,
                t.totals.collisions,
                t.totals.timeouts,
                t.transitions,
                t.gradient_steps,
                t.seconds,
                l.result.ran
            );
        }
    }
    let _ = writeln!(md, "\n## Figures\n");
    for f in &figures {
        let name = f.path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        let _ = writeln!(md, "### {}\n\n![{}](figures/{name})\n\n{}\n", f.title, f.title, f.caption);
    }
    let report = layout.out.join("report.md");
    write_atomic(&report, &md)?;
    Ok(Written {
        report,
        summary_csv: summary_csv_path,
        summary_json: summary_json_path,
        figures: figures.into_iter().map(|f| f.path).collect(),
    })
}

fn list(v: &[f64]) -> String {
    v.iter().map(|x| num(*x)).collect::<Vec<_>>().join(", ")
}
