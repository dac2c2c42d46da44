//! A training run's directory: weights, the run's state (counters, ε, rng position, config and
//! scenario) as JSON, and the per-trial CSV log.

use crate::agent::{Agent, ONLINE_FILE};
use crate::config::DqnConfig;
use crate::layout::ObsLayout;
use crate::scenario::Overrides;
use anyhow::{bail, Context, Result};
use junction::scenario::Scenario;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const STATE_FILE: &str = "checkpoint.json";
pub const LOG_FILE: &str = "train.csv";
pub const SUMMARY_FILE: &str = "summary.json";
/// The replay buffer at the checkpoint (for `--resume`).
pub const REPLAY_FILE: &str = "replay.bin";
const FORMAT: u32 = 1;

/// Outcome counts over every training trial so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Totals {
    pub trials: u64,
    pub successes: u64,
    pub collisions: u64,
    pub timeouts: u64,
}

/// Everything but the weights that `eval` and `train --resume` need.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunState {
    pub format: u32,
    pub config: DqnConfig,
    pub layout: ObsLayout,
    /// The training scenario, complete (reward and z included), as TOML.
    pub scenario_toml: String,
    /// What it was made from: a built-in name or a path, and the command line's overrides
    /// (used when `scenario_toml` no longer parses because the scenario format has grown).
    #[serde(default)]
    pub scenario_source: String,
    #[serde(default)]
    pub overrides: Overrides,
    pub seed: u64,
    /// Episodes finished (the next one has this index).
    pub episodes_done: u64,
    /// Transitions stored.
    pub transitions: u64,
    pub gradient_steps: u64,
    /// ε of the next episode.
    pub epsilon: f64,
    /// Position of the run's ChaCha stream (a u128, as a decimal string).
    pub rng_word_pos: String,
    pub totals: Totals,
}

impl RunState {
    pub fn new(
        config: DqnConfig,
        layout: ObsLayout,
        scenario: &Scenario,
        source: (&str, Overrides),
        seed: u64,
    ) -> Self {
        Self {
            scenario_source: source.0.to_string(),
            overrides: source.1,
            format: FORMAT,
            epsilon: config.explore.epsilon(0),
            config,
            layout,
            scenario_toml: scenario.to_toml(),
            seed,
            episodes_done: 0,
            transitions: 0,
            gradient_steps: 0,
            rng_word_pos: "0".into(),
            totals: Totals::default(),
        }
    }

    /// The training scenario: the saved TOML, or, when this build's scenario format no longer
    /// reads it, the scenario rebuilt from its source and overrides (with a warning).
    pub fn scenario(&self) -> Result<Scenario> {
        match Scenario::from_toml(&self.scenario_toml) {
            Ok(sc) => Ok(sc),
            Err(e) if !self.scenario_source.is_empty() => {
                eprintln!(
                    "warning: the checkpoint's scenario.toml does not read ({e}); rebuilding it from \
                     '{}' and the training overrides",
                    self.scenario_source
                );
                crate::scenario::load(&self.scenario_source, &self.overrides)
            }
            Err(e) => Err(e).context("the checkpoint's scenario"),
        }
    }

    pub fn rng_word_pos(&self) -> Result<u128> {
        self.rng_word_pos.parse().context("checkpoint rng_word_pos")
    }
}

/// Whether `dir` holds a checkpoint.
pub fn exists(dir: &Path) -> bool {
    dir.join(STATE_FILE).exists() && dir.join(ONLINE_FILE).exists()
}

/// Writes the weights, then the state (so a state file always names weights that exist).
pub fn save(dir: &Path, agent: &Agent, state: &RunState) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    agent.save_weights(dir)?;
    save_state(dir, state)
}

/// Writes the run's state, config and scenario beside weights already written into `dir`.
pub fn save_state(dir: &Path, state: &RunState) -> Result<()> {
    write_atomic(&dir.join(STATE_FILE), &serde_json::to_string_pretty(state)?)?;
    write_atomic(&dir.join("config.toml"), &state.config.to_toml())?;
    write_atomic(&dir.join("scenario.toml"), &state.scenario_toml)?;
    Ok(())
}

pub fn read_state(dir: &Path) -> Result<RunState> {
    let path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} is not a checkpoint directory (no {STATE_FILE})", dir.display()))?;
    let state: RunState =
        serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))?;
    if state.format != FORMAT {
        bail!("{}: checkpoint format {} (this build reads {FORMAT})", path.display(), state.format);
    }
    state.config.validate()?;
    Ok(state)
}

/// The agent and state saved in `dir`.
pub fn load(dir: &Path) -> Result<(Agent, RunState)> {
    let state = read_state(dir)?;
    // The weights are loaded over the fresh ones: the initialising seed does not matter.
    let mut agent = Agent::new(state.config.clone(), state.layout, state.seed)?;
    agent.load_weights(dir)?;
    agent.gradient_steps = state.gradient_steps;
    Ok((agent, state))
}

/// Writes `path` whole or not at all. The temporary name is unique to this process and call, so
/// that processes writing the same file at once (a sweep's cells all write its spec) never
/// rename each other's half-written file away.
pub fn write_atomic(path: &Path, text: &str) -> Result<()> {
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = PathBuf::from(format!("{}.{}-{n}.tmp", path.display(), std::process::id()));
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| {
        let _ = std::fs::remove_file(&tmp);
        format!("renaming {} to {}", tmp.display(), path.display())
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::write_atomic;

    #[test]
    fn writers_racing_on_one_file_all_succeed_and_leave_one_whole_file() {
        let dir = std::env::temp_dir().join(format!("junction-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("spec.toml");
        let texts: Vec<String> = (0..4).map(|i| format!("writer = {i}\n").repeat(2000)).collect();
        std::thread::scope(|s| {
            for t in &texts {
                let path = &path;
                s.spawn(move || {
                    for _ in 0..50 {
                        write_atomic(path, t).unwrap();
                    }
                });
            }
        });
        let left = std::fs::read_to_string(&path).unwrap();
        assert!(texts.contains(&left), "the file is one writer's whole text");
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["spec.toml"], "no temporary file is left behind");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
