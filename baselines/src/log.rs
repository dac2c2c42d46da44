//! The per-trial CSV log of a training run.

use anyhow::{Context, Result};
use junction::env::EpisodeMetrics;
use junction::env::Outcome;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::Path;

pub const HEADER: &str =
    "episode,outcome,min_gap,braking_steps,decision_steps,return,epsilon,loss,agent,seed";

pub fn outcome_name(o: Outcome) -> &'static str {
    match o {
        Outcome::Success => "success",
        Outcome::Collision => "collision",
        Outcome::Timeout => "timeout",
    }
}

/// The inverse of [`outcome_name`] (the server's outcome strings are the same).
pub fn parse_outcome(s: &str) -> anyhow::Result<Outcome> {
    Ok(match s {
        "success" => Outcome::Success,
        "collision" => Outcome::Collision,
        "timeout" => Outcome::Timeout,
        other => anyhow::bail!("unknown outcome '{other}'"),
    })
}

pub struct TrialLog {
    out: BufWriter<File>,
}

/// One row: a finished trial and the learner's state at the time.
pub struct Row<'a> {
    pub episode: u64,
    pub agent: usize,
    pub seed: u64,
    pub metrics: &'a EpisodeMetrics,
    pub epsilon: f64,
    /// Mean loss of the episode's gradient steps; None before learning starts.
    pub loss: Option<f64>,
}

impl TrialLog {
    /// A new log, or (resuming) the existing one cut back to the rows of episodes before `keep_before`.
    pub fn open(path: &Path, keep_before: Option<u64>) -> Result<Self> {
        let mut kept = Vec::new();
        if let (Some(n), Ok(f)) = (keep_before, File::open(path)) {
            for line in BufReader::new(f).lines().skip(1) {
                let line = line?;
                let episode = line.split(',').next().and_then(|e| e.parse::<u64>().ok());
                if episode.is_some_and(|e| e < n) {
                    kept.push(line);
                }
            }
        }
        let file = OpenOptions::new()
            .create(true)
            .write(true)
            .truncate(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        let mut out = BufWriter::new(file);
        writeln!(out, "{HEADER}")?;
        for line in kept {
            writeln!(out, "{line}")?;
        }
        Ok(Self { out })
    }

    pub fn write(&mut self, r: &Row) -> Result<()> {
        let m = r.metrics;
        let loss = r.loss.map(|l| format!("{l:.6}")).unwrap_or_default();
        writeln!(
            self.out,
            "{},{},{:.4},{},{},{:.4},{:.4},{},{},{}",
            r.episode,
            outcome_name(m.outcome),
            m.min_distance,
            m.braking_steps,
            m.decision_steps,
            m.episode_return,
            r.epsilon,
            loss,
            r.agent,
            r.seed
        )?;
        Ok(())
    }

    pub fn flush(&mut self) -> Result<()> {
        self.out.flush()?;
        Ok(())
    }
}
