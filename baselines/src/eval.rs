//! `eval`: greedy trials of a checkpoint, or of a built-in policy, summarised with the keys of
//! docs/environment.md "Metrics". Episode i uses seed `seed + i` in both cases (as `junction simulate` does), so
//! policies are compared on the same traffic.

use crate::agent::Agent;
use crate::checkpoint;
use crate::layout::ObsLayout;
use crate::scenario::Overrides;
use crate::source::{InProcess, Source};
use anyhow::{bail, Result};
use clap::ValueEnum;
use junction::env::EpisodeMetrics;
use junction::scenario::Scenario;
use junction::study::play::{Policy, PolicyKind, Summary};
use junction::world::rng::Stream;
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// What plays the trials.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicySpec {
    /// `random` (inside the shield), `go-when-safe` or `wait`.
    Builtin(PolicyKind),
    /// A training run's directory.
    Checkpoint(PathBuf),
}

impl PolicySpec {
    /// A built-in policy's name, else a checkpoint directory.
    pub fn parse(s: &str) -> Self {
        match PolicyKind::from_str(s, false) {
            Ok(k) => Self::Builtin(k),
            Err(_) => Self::Checkpoint(PathBuf::from(s)),
        }
    }
}

pub struct EvalOptions {
    pub policy: PolicySpec,
    /// Default: the checkpoint's training scenario, or `t-junction-left` for a built-in policy.
    pub scenario: Option<String>,
    pub overrides: Overrides,
    /// Any scenario fields as dotted keys (`sensing.p_detect = 0.95`, `shield.mode = "off"`),
    /// applied last: e.g. a net trained in the default scenario, evaluated under a stress knob.
    pub set: toml::Table,
    /// go-when-safe's go acceleration, m/s².
    pub go_accel: f64,
    pub episodes: u64,
    pub seed: u64,
    /// Also write one CSV row per trial here.
    pub trials: Option<PathBuf>,
    pub each: Option<Box<dyn FnMut()>>,
    /// Play through a running `junction serve` at this endpoint instead of in-process.
    pub via: Option<String>,
}

/// The scenario's env, in-process or through the server at `via`.
pub fn open(scenario: Scenario, via: Option<&str>) -> Result<Box<dyn Source>> {
    Ok(match via {
        None => Box::new(InProcess::new(scenario)?),
        Some(endpoint) => crate::remote::connect(endpoint, &scenario)?,
    })
}

/// `episodes` trials of a built-in policy, each agent drawing from its own policy stream of the
/// episode's seed, as `junction::study::play::play_episode` does, so the numbers are those of
/// `junction simulate` (in-process and through the server alike).
pub fn play_policy(
    policy: &Policy,
    source: &mut dyn Source,
    episodes: u64,
    seed: u64,
    trials: Option<&PathBuf>,
    each: &mut dyn FnMut(),
) -> Result<Summary> {
    let na = ObsLayout::from_spec(source.spec())?.n_actions;
    play(
        source,
        episodes,
        seed,
        trials,
        each,
        |episode_seed, n| -> Vec<ChaCha8Rng> {
            (0..n).map(|i| Stream::Policy { agent: i as u16 }.rng(episode_seed)).collect()
        },
        |rngs, i, _, mask| policy.act_on(|j| mask[j] != 0, na, &mut rngs[i]),
    )
}

/// Plays `episodes` trials, trial k from seed `seed + k`: `start(seed, agents)` at each reset
/// gives the trial's policy state, then `act(state, agent, obs, mask)` for every agent with something offered (a finished agent has
/// nothing offered, acts 0 and draws nothing); with `trials`, one CSV row per trial there.
fn play<S>(
    source: &mut dyn Source,
    episodes: u64,
    seed: u64,
    trials: Option<&PathBuf>,
    each: &mut dyn FnMut(),
    mut start: impl FnMut(u64, usize) -> S,
    mut act: impl FnMut(&mut S, usize, &[f32], &[u8]) -> usize,
) -> Result<Summary> {
    let layout = ObsLayout::from_spec(source.spec())?;
    let (len, na, n) = (layout.obs_len, layout.n_actions, source.n_agents());
    let mut out = Trials::new(trials)?;
    let (t0, mut steps) = (Instant::now(), 0);
    let mut actions = vec![0i64; n];
    for k in 0..episodes {
        let episode_seed = seed.wrapping_add(k);
        source.reset(episode_seed)?;
        let mut state = start(episode_seed, n);
        while !source.done() {
            for (i, a) in actions.iter_mut().enumerate() {
                let mask = &source.masks()[i * na..(i + 1) * na];
                *a = if mask.iter().any(|&m| m != 0) {
                    act(&mut state, i, &source.observations()[i * len..(i + 1) * len], mask) as i64
                } else {
                    0
                };
                // Wait is offered exactly while the agent waits: a decision step of its trial.
                if mask[0] != 0 {
                    out.summary.count_decision(|j| mask[j] != 0, na, *a as usize);
                }
            }
            source.step(&actions)?;
            for (i, m) in source.finished() {
                out.add(k, episode_seed, *i, m)?;
            }
        }
        steps += source.env_steps();
        each();
    }
    out.finish(steps, t0)
}

/// Gathers the trials: the summary and the optional CSV.
struct Trials {
    summary: Summary,
    csv: Option<std::io::BufWriter<std::fs::File>>,
}

impl Trials {
    fn new(path: Option<&PathBuf>) -> Result<Self> {
        let csv = match path {
            Some(p) => {
                let mut w = std::io::BufWriter::new(std::fs::File::create(p)?);
                writeln!(
                    w,
                    "trial,seed,agent,outcome,min_distance,braking_steps,ego_braking_steps,decision_steps,time_to_go,return"
                )?;
                Some(w)
            }
            None => None,
        };
        Ok(Self { summary: Summary::default(), csv })
    }

    fn add(&mut self, trial: u64, seed: u64, agent: usize, m: &EpisodeMetrics) -> Result<()> {
        self.summary.add(m);
        if let Some(w) = &mut self.csv {
            writeln!(
                w,
                "{trial},{seed},{agent},{},{:.4},{},{},{},{},{:.4}",
                crate::log::outcome_name(m.outcome),
                m.min_distance,
                m.braking_steps,
                m.ego_braking_steps,
                m.decision_steps,
                m.time_to_go.map(|t| t.to_string()).unwrap_or_default(),
                m.episode_return
            )?;
        }
        Ok(())
    }

    fn finish(mut self, env_steps: u64, t0: Instant) -> Result<Summary> {
        if let Some(w) = &mut self.csv {
            w.flush()?;
        }
        self.summary.finish(env_steps, t0.elapsed().as_secs_f64());
        Ok(self.summary)
    }
}

pub fn eval(mut opts: EvalOptions) -> Result<Summary> {
    let mut each = opts.each.take().unwrap_or_else(|| Box::new(|| {}));
    match &opts.policy {
        PolicySpec::Builtin(kind) => {
            let sc = opts
                .overrides
                .apply(Scenario::load(opts.scenario.as_deref().unwrap_or("t-junction-left"))?)?;
            let sc = with_set(sc, &opts.set)?;
            let accels = &sc.ego[0].go_accels;
            let go_action = match accels.iter().position(|a| (a - opts.go_accel).abs() < 1e-9) {
                Some(j) => j + 1,
                None if *kind == PolicyKind::GoWhenSafe => {
                    bail!("--go-accel {} is not one of the scenario's go_accels {accels:?}", opts.go_accel)
                }
                None => 1,
            };
            let policy = Policy { kind: *kind, go_action };
            let mut src = open(sc, opts.via.as_deref())?;
            play_policy(&policy, src.as_mut(), opts.episodes, opts.seed, opts.trials.as_ref(), &mut each)
        }
        PolicySpec::Checkpoint(dir) => {
            let (agent, state) = checkpoint::load(dir)?;
            let trained = state.scenario()?;
            let sc = match &opts.scenario {
                // Another scenario, still paid with the training reward.
                Some(name) => {
                    let mut sc = Scenario::load(name)?;
                    sc.reward = trained.reward;
                    sc
                }
                None => trained,
            };
            let mut source = open(with_set(opts.overrides.apply(sc)?, &opts.set)?, opts.via.as_deref())?;
            if ObsLayout::from_spec(source.spec())? != agent.layout {
                bail!("the scenario's observation layout differs from the one the net was trained on");
            }
            play_greedy(&agent, source.as_mut(), opts.episodes, opts.seed, opts.trials.as_ref(), &mut each)
        }
    }
}

fn with_set(sc: Scenario, set: &toml::Table) -> Result<Scenario> {
    if set.is_empty() {
        return Ok(sc);
    }
    Ok(sc.with_overrides(set.clone())?)
}

/// `--set KEY=VALUE`: the value as TOML (`0.95`, `true`, `"off"`, `[[1, 2]]`), or else as a string.
pub fn parse_set(s: &str) -> std::result::Result<(String, toml::Value), String> {
    let Some((k, v)) = s.split_once('=') else {
        return Err(format!("'{s}' is not KEY=VALUE (e.g. sensing.p_detect=0.95)"));
    };
    let (k, v) = (k.trim(), v.trim());
    if k.is_empty() {
        return Err(format!("'{s}': the key is empty"));
    }
    let value = match format!("v = {v}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(v.into())),
        Err(_) => toml::Value::String(v.into()),
    };
    Ok((k.to_string(), value))
}

/// `episodes` trials of the agent's greedy policy (every agent of a scenario shares the net);
/// with `trials`, one CSV row per trial there.
pub fn play_greedy(
    agent: &Agent,
    source: &mut dyn Source,
    episodes: u64,
    seed: u64,
    trials: Option<&PathBuf>,
    each: &mut dyn FnMut(),
) -> Result<Summary> {
    play(source, episodes, seed, trials, each, |_, _| (), |_, _, obs, mask| agent.greedy(obs, mask))
}
