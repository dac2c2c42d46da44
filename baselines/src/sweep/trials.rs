//! A sweep's finished cells read back: each cell's result with its evaluation and training
//! trials. The merge (`report`) draws the figures (`plots`), and both read these, so the
//! figures need nothing of the merge (no two sweep modules use each other).

use super::cell::{self, CellResult};
use super::{Layout, SweepSpec};
use anyhow::{bail, Context, Result};
use std::path::Path;

/// One evaluation or training trial, as the figures need it.
#[derive(Debug, Clone, Copy)]
pub struct Trial {
    pub outcome: junction::env::Outcome,
    pub min_gap: f64,
    pub braking_steps: f64,
    /// Braking of vehicles whose leader was the ego (0 in files without the column).
    pub ego_braking_steps: f64,
    /// The trial's evaluation seed, where the file has one (pairs trials across policies).
    pub seed: Option<u64>,
}

impl Trial {
    /// d over all trials: a timeout counts `junction::study::play::TIMEOUT_DISTANCE`.
    pub fn d_all(&self) -> f64 {
        if self.outcome == junction::env::Outcome::Timeout {
            junction::study::play::TIMEOUT_DISTANCE
        } else {
            self.min_gap
        }
    }
}

/// A cell's results with its trials loaded.
pub struct Loaded {
    pub result: CellResult,
    /// Per policy result (same order), its evaluation trials.
    pub eval: Vec<Vec<Trial>>,
    /// A net's training trials in order.
    pub train: Vec<Trial>,
}

/// A trial CSV's text: `path`, or where it is absent `path.gz` (the committed sweep keeps its
/// logs gzipped).
fn read_csv(path: &Path) -> Result<String> {
    if path.exists() {
        return std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()));
    }
    let mut gz = path.as_os_str().to_owned();
    gz.push(".gz");
    let gz = Path::new(&gz);
    let file = std::fs::File::open(gz)
        .with_context(|| format!("reading {} (or {})", path.display(), gz.display()))?;
    let mut text = String::new();
    std::io::Read::read_to_string(&mut flate2::read::GzDecoder::new(file), &mut text)
        .with_context(|| format!("reading {}", gz.display()))?;
    Ok(text)
}

/// Reads the outcome, min gap and braking columns of a trial CSV (by header names).
fn read_trials(path: &Path, gap: &str) -> Result<Vec<Trial>> {
    let text = read_csv(path)?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{}: no column '{name}'", path.display()))
    };
    let (o, g, b) = (col("outcome")?, col(gap)?, col("braking_steps")?);
    let eb = header.iter().position(|h| *h == "ego_braking_steps");
    let sd = header.iter().position(|h| *h == "seed");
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
            ego_braking_steps: match eb {
                Some(i) => {
                    field(i)?.parse().with_context(|| format!("{}: line {}", path.display(), n + 2))?
                }
                None => 0.0,
            },
            seed: sd.and_then(|i| f.get(i)).and_then(|x| x.parse().ok()),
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
