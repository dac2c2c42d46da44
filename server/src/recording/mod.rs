//! Episode recordings: the scenario, the seed and every agent's actions in a small JSON file,
//! with a hash of each step's outputs, so a replay proves itself bit-identical
//! (`docs/recording.md`). `junction render --record`, `junction simulate --record` and the
//! Python client's `junction_gym.RecordEpisode` write them; `junction replay` checks them.

pub(crate) mod hash;

use crate::env::{Env, EnvError};
use crate::env::{Moment, Outcome};
use crate::scenario::overrides_table;
use crate::scenario::{builtin, builtin_names, Scenario};
pub use hash::{state_hash, StateHash};
use junction_protocol::Overrides;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The `format` field of every recording.
pub const FORMAT: &str = "junction-recording";
/// Bumped on any change a reader could trip on.
pub const VERSION: u32 = 1;

/// One recorded episode. Exactly one of `scenario` and `toml` is set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recording {
    /// Always [`FORMAT`]: what tells a recording from other JSON.
    pub format: String,
    /// The recording format's [`VERSION`] it was written in.
    pub version: u32,
    /// Who wrote it ("junction 0.1.0", "junction-gym 0.1.0"); informational.
    #[serde(default)]
    pub producer: Option<String>,
    /// A built-in scenario name.
    #[serde(default)]
    pub scenario: Option<String>,
    /// A whole scenario in TOML (it may `extends` a built-in).
    #[serde(default)]
    pub toml: Option<String>,
    /// Overrides applied to the scenario, as `make`'s.
    #[serde(default)]
    pub overrides: Overrides,
    /// This episode's overrides, as `reset`'s `options`.
    #[serde(default)]
    pub options: Option<Overrides>,
    /// The episode seed (what the reset info reports).
    pub seed: u64,
    /// The agents' names, in agent order.
    pub agents: Vec<String>,
    /// Hash of the reset's outputs.
    pub reset_hash: StateHash,
    /// Every decision step of the episode, in order.
    pub steps: Vec<RecordedStep>,
    /// How each agent's trial ended, if it did; informational (the hashes are the check).
    #[serde(default)]
    pub outcomes: Vec<Option<Outcome>>,
}

/// One decision step: the actions as chosen (the env replaces unoffered ones itself), and the
/// hash of what came back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordedStep {
    /// One action per agent.
    pub actions: Vec<i64>,
    /// Hash of the outputs this step returned.
    pub hash: StateHash,
}

/// Why a recording could not be read, written or replayed.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// Reading or writing the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why reading or writing it failed.
        source: std::io::Error,
    },
    /// The file is not JSON of a recording.
    #[error("not a junction recording: {0}")]
    Json(#[from] serde_json::Error),
    /// Wrong `format` or `version`, or neither or both of `scenario` and `toml`.
    #[error("{0}")]
    Format(String),
    /// The recorded scenario does not load or its overrides do not apply.
    #[error("the recording's scenario: {0}")]
    Scenario(String),
    /// The env refused the reset or a recorded step.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// A replayed step's outputs differ from the recorded ones.
    #[error("{} differs: recorded {recorded}, replayed {replayed}", at(*.step))]
    Mismatch {
        /// The decision step (0 = the reset).
        step: usize,
        /// Hash in the recording.
        recorded: StateHash,
        /// Hash of the replay.
        replayed: StateHash,
    },
    /// The episode ended before every recorded step was replayed.
    #[error("the episode ended after {done} steps but {recorded} were recorded")]
    Ended {
        /// Decision steps replayed when the episode ended.
        done: usize,
        /// Decision steps in the recording.
        recorded: usize,
    },
}

fn at(step: usize) -> String {
    if step == 0 {
        "the reset".into()
    } else {
        format!("step {step}")
    }
}

impl Recording {
    /// An empty recording of an episode of `scenario` (stored whole, as TOML, so it replays
    /// even if the built-in it came from changes).
    pub(crate) fn new(scenario: &Scenario, seed: u64) -> Result<Self, RecordingError> {
        if scenario.env.action == crate::scenario::ActionKind::Continuous {
            return Err(RecordingError::Scenario(
                "env.action = \"continuous\": a recording holds discrete actions; continuous episodes are not recorded".into(),
            ));
        }
        let toml = toml::to_string(scenario).map_err(|e| RecordingError::Scenario(e.to_string()))?;
        Ok(Self {
            format: FORMAT.into(),
            version: VERSION,
            producer: Some(format!("junction {}", env!("CARGO_PKG_VERSION"))),
            scenario: None,
            toml: Some(toml),
            overrides: Overrides::new(),
            options: None,
            seed,
            agents: scenario.ego.iter().map(|e| e.name.clone()).collect(),
            reset_hash: StateHash::default(),
            steps: Vec::new(),
            outcomes: Vec::new(),
        })
    }

    /// Parses a recording and checks its `format` and `version`.
    pub fn from_json(text: &str) -> Result<Self, RecordingError> {
        let rec: Recording = serde_json::from_str(text)?;
        if rec.format != FORMAT {
            return Err(RecordingError::Format(format!("format is '{}', not '{FORMAT}'", rec.format)));
        }
        if rec.version != VERSION {
            return Err(RecordingError::Format(format!(
                "version {} is not supported (this junction reads version {VERSION})",
                rec.version
            )));
        }
        Ok(rec)
    }

    /// The recording as pretty-printed JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a recording always serialises")
    }

    /// Reads and parses a recording file.
    pub fn load(path: &Path) -> Result<Self, RecordingError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| RecordingError::Io { path: path.display().to_string(), source })?;
        Self::from_json(&text)
    }

    /// Writes the recording as JSON (with a final newline).
    pub fn save(&self, path: &Path) -> Result<(), RecordingError> {
        std::fs::write(path, self.to_json() + "\n")
            .map_err(|source| RecordingError::Io { path: path.display().to_string(), source })
    }

    /// The scenario the episode ran in, overrides applied.
    pub fn scenario(&self) -> Result<Scenario, RecordingError> {
        let bad = |e: crate::scenario::ScenarioError| RecordingError::Scenario(e.to_string());
        let base = match (&self.scenario, &self.toml) {
            (Some(name), None) => {
                let text = builtin(name).ok_or_else(|| {
                    let known = builtin_names().collect::<Vec<_>>().join(", ");
                    RecordingError::Scenario(format!("unknown built-in '{name}' (built-in: {known})"))
                })?;
                Scenario::from_toml(text).map_err(bad)?
            }
            (None, Some(text)) => Scenario::from_toml(text).map_err(bad)?,
            _ => return Err(RecordingError::Format("give exactly one of 'scenario' and 'toml'".into())),
        };
        if self.overrides.is_empty() {
            return Ok(base);
        }
        base.with_overrides(overrides_table(&self.overrides)).map_err(bad)
    }
}

/// Builds a recording from the moments of an episode (see [`crate::study::play::play_episode_with`]).
pub struct Recorder {
    rec: Recording,
}

impl Recorder {
    /// A recorder for an episode of `scenario` with episode seed `seed`.
    pub fn new(scenario: &Scenario, seed: u64) -> Result<Self, RecordingError> {
        Ok(Self { rec: Recording::new(scenario, seed)? })
    }

    /// Notes what the env shows at `moment`: the reset's hash, each decision step's actions and hash, the outcomes.
    pub fn observe(&mut self, env: &Env, moment: Moment<'_>) {
        match moment {
            Moment::Reset => {
                self.rec.reset_hash = state_hash(env);
                self.rec.steps.clear();
                self.rec.outcomes = vec![None; env.n_agents()];
            }
            Moment::World => {}
            Moment::Decision { actions, .. } => {
                self.rec.steps.push(RecordedStep { actions: actions.to_vec(), hash: state_hash(env) });
                note_outcomes(env, &mut self.rec.outcomes);
            }
        }
    }

    /// The recording of the episode observed so far.
    pub fn finish(self) -> Recording {
        self.rec
    }
}

fn note_outcomes(env: &Env, outcomes: &mut [Option<Outcome>]) {
    for (o, info) in outcomes.iter_mut().zip(env.infos()) {
        if let Some(m) = &info.episode {
            *o = Some(m.outcome);
        }
    }
}

/// What a replay found (it stops at the first difference, with an error).
#[derive(Debug, Clone, PartialEq)]
pub struct Replayed {
    /// Decision steps replayed, each matching its recorded hash.
    pub steps: usize,
    /// World steps since the reset, warm-up included.
    pub world_steps: u64,
    /// Every agent's trial had ended after the last step.
    pub done: bool,
    /// How each agent's trial ended in the replay, if it did.
    pub outcomes: Vec<Option<Outcome>>,
}

/// Re-runs a recording in a fresh env, showing every moment to `observe` (to draw it), and
/// checks each step's hash against the recorded one.
pub fn replay(
    rec: &Recording,
    mut observe: impl FnMut(&Env, Moment<'_>),
) -> Result<Replayed, RecordingError> {
    let mut env = Env::new(rec.scenario()?)?;
    if env.spec().agents != rec.agents {
        return Err(RecordingError::Format(format!(
            "the recording's agents {:?} are not the scenario's {:?}",
            rec.agents,
            env.spec().agents
        )));
    }
    let options = rec.options.as_ref().map(overrides_table);
    env.reset(rec.seed, options.as_ref())?;
    observe(&env, Moment::Reset);
    check(0, rec.reset_hash, state_hash(&env))?;
    let mut outcomes = vec![None; env.n_agents()];
    for (k, step) in rec.steps.iter().enumerate() {
        if env.done() {
            return Err(RecordingError::Ended { done: k, recorded: rec.steps.len() });
        }
        env.step_with(&step.actions, |e| observe(e, Moment::World))?;
        observe(&env, Moment::Decision { actions: &step.actions, accels: &[] });
        check(k + 1, step.hash, state_hash(&env))?;
        note_outcomes(&env, &mut outcomes);
    }
    Ok(Replayed { steps: rec.steps.len(), world_steps: env.world.step, done: env.done(), outcomes })
}

fn check(step: usize, recorded: StateHash, replayed: StateHash) -> Result<(), RecordingError> {
    if recorded == replayed {
        Ok(())
    } else {
        Err(RecordingError::Mismatch { step, recorded, replayed })
    }
}
