//! Merging a sweep's finished cells: `summary.csv` (one row per density and policy),
//! `summary.json`, the figures and `report.md`. Only finished, current cells count; the merge
//! of cells run anywhere, in any order, is the same as a single run's.

use super::trials::{self, Loaded};
use super::{num, plots, Layout, SweepSpec};
use crate::checkpoint::write_atomic;
use anyhow::{Context, Result};
use junction::study::play::Summary;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::PathBuf;

/// One row of `summary.csv`.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub density: f64,
    pub policy: String,
    pub margin: f64,
    /// A net's training seed (empty for the baselines).
    pub seed: Option<u64>,
    #[serde(flatten)]
    pub summary: Summary,
    /// Training of a net: its trials and their outcomes (empty for the baselines).
    pub train: Option<crate::checkpoint::Totals>,
}

/// What the merge wrote.
#[derive(Debug, Clone, Serialize)]
pub struct Written {
    pub report: PathBuf,
    pub summary_csv: PathBuf,
    pub summary_json: PathBuf,
    pub figures: Vec<PathBuf>,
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
                seed: r.seed,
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
        "density,policy,margin,seed,episodes,successes,collisions,timeouts,timeout_rate,mean_min_distance,\
         mean_min_distance_all,mean_braking_steps,mean_ego_braking_steps,mean_decision_steps,mean_time_to_go,\
         mean_return,max_delta_at_go,train_trials,train_collisions,train_timeouts\n",
    );
    for r in rows {
        let m = &r.summary;
        let t = r.train.map(|t| (t.trials.to_string(), t.collisions.to_string(), t.timeouts.to_string()));
        let (tt, tc, to) = t.unwrap_or_default();
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.3e},{tt},{tc},{to}",
            num(r.density),
            r.policy,
            num(r.margin),
            r.seed.map(|s| s.to_string()).unwrap_or_default(),
            m.episodes,
            m.successes,
            m.collisions,
            m.timeouts,
            m.timeouts as f64 / m.episodes.max(1) as f64,
            m.mean_min_distance,
            m.mean_min_distance_all,
            m.mean_braking_steps,
            m.mean_ego_braking_steps,
            m.mean_decision_steps,
            m.mean_time_to_go,
            m.mean_return,
            m.max_delta_at_go,
        );
    }
    s
}

/// Two-sided 95 % Student-t quantile for `df` degrees of freedom (1.96 beyond the table).
pub fn t95(df: usize) -> f64 {
    const T: [f64; 10] = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228];
    match df {
        0 => f64::NAN,
        1..=10 => T[df - 1],
        11..=20 => 2.1,
        21..=60 => 2.03,
        _ => 1.96,
    }
}

/// Mean and the half-width of its 95 % confidence interval (t over `v.len() − 1` degrees of
/// freedom; NaN for a single value).
pub fn mean_ci(v: &[f64]) -> (f64, f64) {
    let n = v.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return (m, f64::NAN);
    }
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64;
    (m, t95(n - 1) * (var / n as f64).sqrt())
}

fn pm(v: &[f64], digits: usize) -> String {
    let (m, h) = mean_ci(v);
    if h.is_nan() {
        format!("{m:.digits$}")
    } else {
        format!("{m:.digits$} ± {h:.digits$}")
    }
}

/// The policies of a density in order, each with its rows (one per training seed).
fn groups(rows: &[Row], density: f64) -> Vec<(String, f64, Vec<&Row>)> {
    let mut g: Vec<(String, f64, Vec<&Row>)> = Vec::new();
    for r in rows.iter().filter(|r| r.density == density) {
        match g.iter_mut().find(|(p, m, _)| *p == r.policy && *m == r.margin) {
            Some(e) => e.2.push(r),
            None => g.push((r.policy.clone(), r.margin, vec![r])),
        }
    }
    g
}

fn md_table(rows: &[Row], density: f64) -> String {
    let mut s = String::from(
        "| policy | margin (m) | seeds | collisions | timeouts (%) | d, went (m) | d, all (m) | braking | ego braking | decision steps | steps before the go |\n\
         | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for (policy, margin, rs) in groups(rows, density) {
        let col = |f: &dyn Fn(&Summary) -> f64| rs.iter().map(|r| f(&r.summary)).collect::<Vec<f64>>();
        let _ = writeln!(
            s,
            "| {policy} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            num(margin),
            rs.len(),
            rs.iter().map(|r| r.summary.collisions).sum::<u64>(),
            pm(&col(&|m| 100.0 * m.timeouts as f64 / m.episodes.max(1) as f64), 1),
            pm(&col(&|m| m.mean_min_distance), 2),
            pm(&col(&|m| m.mean_min_distance_all), 2),
            pm(&col(&|m| m.mean_braking_steps), 2),
            pm(&col(&|m| m.mean_ego_braking_steps), 2),
            pm(&col(&|m| m.mean_decision_steps), 2),
            pm(&col(&|m| m.mean_time_to_go), 2),
        );
    }
    s
}

/// A policy's evaluation trials keyed by evaluation seed (and agent order within the seed),
/// averaged over its training seeds: what a paired comparison pairs.
fn per_seed(cells: &[Loaded], density: f64, policy: &str, margin: f64) -> Vec<(u64, [f64; 4])> {
    let mut acc: std::collections::BTreeMap<(u64, usize), ([f64; 4], f64)> = Default::default();
    for l in cells.iter().filter(|l| l.result.cell.density == density) {
        for (r, trials) in l.result.results.iter().zip(&l.eval) {
            if r.policy != policy || r.margin != margin {
                continue;
            }
            let mut k = 0usize;
            let mut last = None;
            for (i, t) in trials.iter().enumerate() {
                let seed = t.seed.unwrap_or(i as u64);
                k = if last == Some(seed) { k + 1 } else { 0 };
                last = Some(seed);
                let x = [
                    t.d_all(),
                    t.braking_steps,
                    t.ego_braking_steps,
                    100.0 * (t.outcome == junction::env::Outcome::Timeout) as u8 as f64,
                ];
                let e = acc.entry((seed, k)).or_insert(([0.0; 4], 0.0));
                for (sum, xj) in e.0.iter_mut().zip(x) {
                    *sum += xj;
                }
                e.1 += 1.0;
            }
        }
    }
    acc.into_iter().map(|((s, _), (sum, n))| (s, sum.map(|x| x / n))).collect()
}

/// Policy-vs-policy differences paired by evaluation seed, with 95 % confidence intervals.
fn paired_table(spec: &SweepSpec, cells: &[Loaded], rows: &[Row], density: f64) -> String {
    let mut s = String::from(
        "| policy − reference | pairs | Δ d, all (m) | Δ braking | Δ ego braking | Δ timeouts (pp) |\n\
         | --- | ---: | ---: | ---: | ---: | ---: |\n",
    );
    let refs = [("random", spec.margins[0]), ("go-when-safe", spec.margins[0])];
    let gs = groups(rows, density);
    for (policy, margin, _) in gs.iter().filter(|g| g.0.starts_with("net-")) {
        let mine = per_seed(cells, density, policy, *margin);
        for (rp, rm) in refs {
            let theirs = per_seed(cells, density, rp, rm);
            let map: std::collections::HashMap<u64, Vec<[f64; 4]>> =
                theirs.iter().fold(Default::default(), |mut m, (k, v)| {
                    m.entry(*k).or_default().push(*v);
                    m
                });
            let mut used: std::collections::HashMap<u64, usize> = Default::default();
            let mut diffs: [Vec<f64>; 4] = Default::default();
            for (k, v) in &mine {
                let j = used.entry(*k).or_insert(0);
                if let Some(w) = map.get(k).and_then(|w| w.get(*j)) {
                    for c in 0..4 {
                        diffs[c].push(v[c] - w[c]);
                    }
                }
                *j += 1;
            }
            if diffs[0].is_empty() {
                continue;
            }
            let ci = |v: &[f64]| {
                let (m, h) = mean_ci(v);
                format!("{m:+.2} [{:+.2}, {:+.2}]", m - h, m + h)
            };
            let _ = writeln!(
                s,
                "| {policy} − {rp} m={} | {} | {} | {} | {} | {} |",
                num(rm),
                diffs[0].len(),
                ci(&diffs[0]),
                ci(&diffs[1]),
                ci(&diffs[2]),
                ci(&diffs[3])
            );
        }
    }
    s
}

/// Merges the finished cells; writes the summary, the figures and the report.
pub fn write(spec: &SweepSpec, layout: &Layout) -> Result<Written> {
    write_to(spec, layout, &layout.out)
}

/// Merges the finished cells of `from`; writes the summary, the figures and the report into
/// `out` (`report --from`: a sweep's results rebuilt from its files, e.g. the committed ones).
pub fn write_to(spec: &SweepSpec, from: &Layout, out: &std::path::Path) -> Result<Written> {
    let cells = trials::load(spec, from)?;
    let rows = rows(&cells);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let summary_csv_path = out.join("summary.csv");
    write_atomic(&summary_csv_path, &summary_csv(&rows))?;
    let figures = plots::all(spec, &cells, &out.join("figures"))?;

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
    let summary_json_path = out.join("summary.json");
    let json = serde_json::json!({ "spec": spec, "rows": rows, "cells": timings });
    write_atomic(&summary_json_path, &serde_json::to_string_pretty(&json)?)?;

    let mut md = String::new();
    let _ = writeln!(md, "# Sweep report\n");
    let seeds_text = format!(
        "over {} training seeds: {}",
        spec.seeds.len(),
        spec.seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")
    );
    let _ = writeln!(
        md,
        "Scenario `{}`; densities {}; z {}; {}{} training trials per net, each net trained {}; {} evaluation trials per \
         policy (seeds {}–{}, the same traffic for every policy); go-when-safe at {} m/s² over margins {} m.\n",
        spec.scenario,
        list(&spec.densities),
        list(&spec.z),
        if spec.braking { "Net B and Net M; " } else { "Net M only; " },
        spec.train_episodes,
        seeds_text,
        spec.eval_episodes,
        spec.eval_seed,
        spec.eval_seed + spec.eval_episodes - 1,
        num(spec.go_accel),
        list(&spec.margins),
    );
    let reference = SweepSpec::default();
    let _ = writeln!(
        md,
        "**Size:** {} training trials per net × {} training seed(s), {} evaluation trials per policy{}. \
         The full-size reference run ({} trials × {} seeds) and the claims of the paper checked against \
         it: docs/results.md.\n",
        spec.train_episodes,
        spec.seeds.len(),
        spec.eval_episodes,
        if spec.train_episodes < reference.train_episodes || spec.seeds.len() < reference.seeds.len() {
            " — a **small** sweep: it shows the pipeline and the direction of the effects, not the \
             paper's results"
        } else {
            ""
        },
        reference.train_episodes,
        reference.seeds.len()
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
        "Nets: mean ± the half-width of a 95 % confidence interval over the {} training seeds (Student t); \
         the baselines do not train and have one row. d is the trial's minimum footprint gap to the traffic \
         on the lanes the ego still has to clear (capped at 50 m; docs/environment.md): \"went\" averages the \
         trials that went, \"all\" every trial with a timeout counted at {} m. Braking counts all traffic's \
         vehicle-steps with the brake light on (the paper's measure); ego braking only those of vehicles \
         whose IDM leader was the ego. Decision steps count from the first go the scenario's own shield \
         offers (cap 100), whatever margin a policy adds. Every row, per seed, is also in `summary.csv`.\n",
        spec.seeds.len(),
        junction::study::play::TIMEOUT_DISTANCE
    );
    for &d in &spec.densities {
        let _ = writeln!(
            md,
            "## Density {} vehicles/s per lane\n\n{}\nPaired by evaluation seed (a net's trials averaged over \
             its training seeds first), mean difference [95 % CI over the pairs]:\n\n{}",
            num(d),
            md_table(&rows, d),
            paired_table(spec, &cells, &rows, d)
        );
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
    let report = out.join("report.md");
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
