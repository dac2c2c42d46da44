//! Running a sweep's tasks (the baselines' cells, and the nets' populations): each in its own
//! child process (`sweep --task T`), up to `jobs` at once, with one progress bar over all of
//! them. A process per task keeps every task exactly what `--task T` gives on another machine
//! (torch's global state included), and a failing task takes no other down.

use super::cell::{self, CellResult};
use super::serve;
use super::{Cell, Layout, SweepSpec, Task};
use crate::checkpoint::write_atomic;
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::io::{BufRead, BufReader, IsTerminal};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::mpsc;

/// The prefix of a child's progress lines on its stdout: `@progress <units>`.
pub const PROGRESS: &str = "@progress";

pub struct RunOptions {
    pub spec: SweepSpec,
    pub layout: Layout,
    /// Cells run at once.
    pub jobs: usize,
    /// A running server to play through; with `serve`, the sweep starts its own.
    pub via: Option<String>,
    pub serve: bool,
    pub keep_replay: bool,
    pub quiet: bool,
}

/// Writes the spec file, or checks that the folder's spec is this one.
pub fn write_spec(spec: &SweepSpec, layout: &Layout) -> Result<PathBuf> {
    let path = layout.spec_file();
    std::fs::create_dir_all(&layout.out).with_context(|| format!("creating {}", layout.out.display()))?;
    let text = spec.to_toml();
    // Every cell of a running sweep checks the file; only a changed spec rewrites it.
    if std::fs::read_to_string(&path).ok().as_deref() != Some(text.as_str()) {
        write_atomic(&path, &text)?;
    }
    Ok(path)
}

enum Event {
    Progress(usize, u64),
    Exited(usize, std::io::Result<std::process::ExitStatus>),
}

/// The last lines of a failed cell's log, for the error message.
fn tail(path: &std::path::Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let v: Vec<&str> = text.lines().collect();
    v[v.len().saturating_sub(lines)..].join("\n    ")
}

/// The work units of a task's cells.
fn task_units(spec: &SweepSpec, cells: &[Cell], task: &Task) -> u64 {
    task.cells.iter().map(|&i| cell::units(spec, &cells[i])).sum()
}

/// Runs every task with an unfinished cell; returns the number of cells run (finished cells are
/// skipped; a population whose cells are partly finished trains the rest).
pub fn run_all(opts: &RunOptions) -> Result<usize> {
    let spec_path = write_spec(&opts.spec, &opts.layout)?;
    let cells = opts.spec.cells();
    let mut unfinished = vec![false; cells.len()];
    for c in &cells {
        unfinished[c.index] = cell::finished(&opts.spec, &opts.layout, c)?.is_none();
    }
    let mut todo: Vec<Task> =
        opts.spec.tasks().into_iter().filter(|t| t.cells.iter().any(|&i| unfinished[i])).collect();
    // Longest first, as far as it is known beforehand: denser traffic makes longer trials (more
    // waiting, so more decisions and gradient steps), so the densest populations start first and
    // the short baselines fill the end.
    let first = |t: &Task| cells[t.cells[0]];
    todo.sort_by(|a, b| {
        let (x, y) = (first(a), first(b));
        let baselines = |c: &Cell| c.kind == super::CellKind::Baselines;
        baselines(&x).cmp(&baselines(&y)).then(y.density.total_cmp(&x.density)).then(a.index.cmp(&b.index))
    });
    let to_run = unfinished.iter().filter(|&&u| u).count();
    let skipped = cells.len() - to_run;
    if !opts.quiet && skipped > 0 {
        eprintln!("sweep: {skipped} of {} cells already finished, skipped", cells.len());
    }
    if todo.is_empty() {
        return Ok(0);
    }
    let server = if opts.serve { Some(serve::start(1)?) } else { None };
    let via = server.as_ref().map(|s| s.endpoint().to_string()).or_else(|| opts.via.clone());
    if let (Some(s), false) = (&server, opts.quiet) {
        eprintln!("sweep: started `junction serve` on {}; every cell plays through it", s.endpoint());
    }

    let total: u64 = todo.iter().map(|t| task_units(&opts.spec, &cells, t)).sum();
    let bar = (!opts.quiet && std::io::stderr().is_terminal()).then(|| {
        let style = indicatif::ProgressStyle::with_template(
            "{bar:30} {percent:>3}% cells {msg} elapsed {elapsed_precise} eta {eta}",
        )
        .expect("valid template");
        indicatif::ProgressBar::new(total).with_style(style)
    });
    let exe = std::env::current_exe().context("locating this executable")?;
    let (tx, rx) = mpsc::channel::<Event>();
    let mut done_units: HashMap<usize, u64> = HashMap::new();
    let (mut next, mut running, mut finished, mut failed) = (0usize, 0usize, 0usize, Vec::new());
    let jobs = opts.jobs.max(1);
    let mut last_line = std::time::Instant::now();
    while finished < todo.len() {
        while running < jobs && next < todo.len() {
            let t = &todo[next];
            next += 1;
            let log_path = opts.layout.task_log(t, &cells);
            if let Some(dir) = log_path.parent() {
                std::fs::create_dir_all(dir)?;
            }
            let log = std::fs::File::create(&log_path)?;
            let mut cmd = Command::new(&exe);
            cmd.arg("sweep").arg("--spec").arg(&spec_path).arg("--out").arg(&opts.layout.out);
            cmd.args(["--task", &t.index.to_string(), "--progress-lines"]);
            if let Some(v) = &via {
                cmd.args(["--via", v]);
            }
            if opts.keep_replay {
                cmd.arg("--keep-replay");
            }
            let mut child = cmd
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(log)
                .spawn()
                .with_context(|| format!("starting {}", exe.display()))?;
            let stdout = child.stdout.take().context("the child's stdout")?;
            let (t1, t2, i) = (tx.clone(), tx.clone(), next - 1);
            std::thread::spawn(move || {
                for line in BufReader::new(stdout).lines().map_while(|l| l.ok()) {
                    if let Some(n) = line.strip_prefix(PROGRESS).and_then(|r| r.trim().parse().ok()) {
                        let _ = t1.send(Event::Progress(i, n));
                    }
                }
            });
            std::thread::spawn(move || {
                let _ = t2.send(Event::Exited(i, child.wait()));
            });
            running += 1;
        }
        let Ok(ev) = rx.recv() else { break };
        match ev {
            Event::Progress(i, n) => {
                done_units.insert(i, n);
            }
            Event::Exited(i, status) => {
                running -= 1;
                finished += 1;
                let t = &todo[i];
                let ok = matches!(&status, Ok(s) if s.success());
                if ok {
                    done_units.insert(i, task_units(&opts.spec, &cells, t));
                } else {
                    let log = opts.layout.task_log(t, &cells);
                    let why = match status {
                        Ok(s) => s.to_string(),
                        Err(e) => e.to_string(),
                    };
                    failed.push(format!(
                        "task {} ({}, {} cell{}) failed ({why}); {}:\n    {}",
                        t.index,
                        t.id(&cells),
                        t.cells.len(),
                        if t.cells.len() == 1 { "" } else { "s" },
                        log.display(),
                        tail(&log, 5)
                    ));
                }
                if !opts.quiet && bar.is_none() {
                    eprintln!(
                        "sweep: task {} ({}) {} — {finished}/{} done",
                        t.index,
                        t.id(&cells),
                        if ok { "finished" } else { "FAILED" },
                        todo.len()
                    );
                }
            }
        }
        let units: u64 = done_units.values().sum();
        if let Some(b) = &bar {
            b.set_position(units);
            b.set_message(format!("{finished}/{} ({running} running, {} failed)", todo.len(), failed.len()));
        } else if !opts.quiet && last_line.elapsed().as_secs() >= 30 {
            eprintln!("sweep: {:.0}% of the work done", 100.0 * units as f64 / total.max(1) as f64);
            last_line = std::time::Instant::now();
        }
    }
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    drop(server);
    if !failed.is_empty() {
        bail!(
            "{} of {} tasks failed (the others are kept; run the same command again to retry):\n  {}",
            failed.len(),
            todo.len(),
            failed.join("\n  ")
        );
    }
    Ok(to_run)
}

/// Runs the cells `which` in this process: a task (`--task T`: the baselines' cell, or a
/// population) or one cell (`--cell I`, a net alone). `what` names them in errors.
pub fn run_cells(
    spec: &SweepSpec,
    layout: &Layout,
    which: &[usize],
    via: Option<&str>,
    keep_replay: bool,
    progress_lines: bool,
    quiet: bool,
) -> Result<Vec<CellResult>> {
    let cells = spec.cells();
    let chosen: Vec<Cell> = which.iter().filter_map(|&i| cells.get(i).copied()).collect();
    write_spec(spec, layout)?;
    let total: u64 = chosen.iter().map(|c| cell::units(spec, c)).sum();
    let label = chosen.first().map(Cell::id).unwrap_or_default();
    let bar = (!quiet && !progress_lines && std::io::stderr().is_terminal()).then(|| {
        let style = indicatif::ProgressStyle::with_template(
            "{bar:30} {percent:>3}% {msg} {per_sec} elapsed {elapsed_precise} eta {eta}",
        )
        .expect("valid template");
        indicatif::ProgressBar::new(total).with_style(style).with_message(if chosen.len() > 1 {
            format!("{label} and {} more (trials)", chosen.len() - 1)
        } else {
            format!("{label} (trials)")
        })
    });
    let b = bar.clone();
    let progress: std::rc::Rc<dyn Fn(u64)> = std::rc::Rc::new(move |n| {
        if progress_lines {
            println!("{PROGRESS} {n}");
        }
        if let Some(b) = &b {
            b.set_position(n);
        }
    });
    let results = match chosen.as_slice() {
        [one] => vec![cell::run(spec, layout, one, via, keep_replay, progress)?],
        many => cell::run_nets(spec, layout, many, via, keep_replay, progress)?,
    };
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    Ok(results)
}

/// The cells of task `index` (`--task T`).
pub fn task_cells(spec: &SweepSpec, index: usize) -> Result<Vec<usize>> {
    let tasks = spec.tasks();
    match tasks.get(index) {
        Some(t) => Ok(t.cells.clone()),
        None => bail!(
            "--task {index}: this sweep has {} tasks (0 to {}); see --list-cells",
            tasks.len(),
            tasks.len().saturating_sub(1)
        ),
    }
}

/// Checks `--cell I` against the sweep.
pub fn cell_index(spec: &SweepSpec, index: usize) -> Result<Vec<usize>> {
    let n = spec.cells().len();
    if index >= n {
        bail!("--cell {index}: this sweep has {n} cells (0 to {}); see --list-cells", n.saturating_sub(1));
    }
    Ok(vec![index])
}
