//! `train`: DQN over whole trials from a [`Source`], with the CSV log, checkpoints and resume.
//!
//! A transition runs from one decision of an agent to its next one (or to the end of its trial),
//! with the rewards in between summed: after a go the single-agent env fast-forwards to the
//! outcome, and in a multi-agent env the steps while committed are folded into the go.

use crate::agent::Agent;
use crate::checkpoint::{self, RunState, LOG_FILE, REPLAY_FILE, SUMMARY_FILE};
use crate::config::DqnConfig;
use crate::layout::ObsLayout;
use crate::log::{Row, TrialLog};
use crate::progress::{Bar, Rates};
use crate::replay::{Replay, Transition};
use crate::scenario::Overrides;
use crate::source::Source;
use anyhow::{bail, Result};
use junction::env::Outcome;
use junction::scenario::Scenario;
use junction::server::episode_seed;
use junction::study::play::Summary;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

pub struct TrainOptions {
    /// The training scenario, reward and z applied (recorded in the checkpoint).
    pub scenario: Scenario,
    /// What `scenario` was made from (a built-in name or a path, and the overrides).
    pub source: (String, Overrides),
    pub config: DqnConfig,
    /// Total episodes (a resumed run goes on up to this many).
    pub episodes: u64,
    pub out: PathBuf,
    pub seed: u64,
    pub resume: bool,
    /// No progress bar or status lines.
    pub quiet: bool,
    /// Called with the number of finished episodes after each one (e.g. a sweep's progress).
    pub on_episode: Option<Box<dyn Fn(u64)>>,
}

/// What a finished run reports (also written to `summary.json`).
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    /// The trials of this invocation (a resumed run counts only its own).
    pub summary: Summary,
    /// Every trial of the run, resumed parts included.
    pub totals: checkpoint::Totals,
    pub episodes: u64,
    pub transitions: u64,
    pub gradient_steps: u64,
    pub epsilon: f64,
    pub seconds: f64,
    pub episodes_per_second: f64,
}

/// Seed of training episode `k` of a run with seed `seed` (the server's derivation, shifted by
/// one so that no training seed is a small integer like the evaluation seeds).
pub fn training_seed(seed: u64, k: u64) -> u64 {
    episode_seed(seed, k + 1)
}

/// An agent's decision whose transition is not yet complete.
struct Pending {
    obs: Vec<f32>,
    action: usize,
    reward: f32,
}

/// Trains (or resumes) the run in `opts.out`; returns its report and the final agent.
pub fn train(source: &mut dyn Source, opts: &TrainOptions) -> Result<(TrainReport, Agent)> {
    let layout = ObsLayout::from_spec(source.spec())?;
    let (mut agent, mut state) = if opts.resume {
        if !checkpoint::exists(&opts.out) {
            bail!("--resume: {} holds no checkpoint", opts.out.display());
        }
        let (agent, state) = checkpoint::load(&opts.out)?;
        if state.layout != layout {
            bail!("--resume: the env's observation layout differs from the checkpoint's");
        }
        if state.scenario()? != opts.scenario {
            bail!("--resume: the scenario (or reward, z, density) differs from the checkpoint's");
        }
        if state.config != opts.config {
            bail!(
                "--resume: the config differs from the checkpoint's (pass --config {})",
                opts.out.join("config.toml").display()
            );
        }
        if state.seed != opts.seed {
            bail!("--resume: --seed {} differs from the checkpoint's {}", opts.seed, state.seed);
        }
        (agent, state)
    } else {
        if checkpoint::exists(&opts.out) {
            bail!("{} already holds a checkpoint: pass --resume, or another --out", opts.out.display());
        }
        std::fs::create_dir_all(&opts.out)?;
        let agent = Agent::new(opts.config.clone(), layout, opts.seed)?;
        (
            agent,
            RunState::new(
                opts.config.clone(),
                layout,
                &opts.scenario,
                (&opts.source.0, opts.source.1),
                opts.seed,
            ),
        )
    };
    let cfg = opts.config.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    rng.set_word_pos(state.rng_word_pos()?);
    let replay_path = opts.out.join(REPLAY_FILE);
    let mut replay = if opts.resume && replay_path.exists() {
        Replay::load(&replay_path, cfg.replay.capacity, layout.obs_len, layout.n_actions)?
    } else {
        Replay::new(cfg.replay.capacity, layout.obs_len, layout.n_actions)
    };
    let mut log = TrialLog::open(&opts.out.join(LOG_FILE), opts.resume.then_some(state.episodes_done))?;

    let n = source.n_agents();
    let (len, na) = (layout.obs_len, layout.n_actions);
    let mut pending: Vec<Option<Pending>> = (0..n).map(|_| None).collect();
    let mut actions = vec![0i64; n];
    let mut summary = Summary::default();
    let mut rates = Rates::new(200);
    let bar = Bar::new(opts.episodes, state.episodes_done, cfg.train.checkpoint_every, opts.quiet);
    let (t0, mut env_steps, first) = (Instant::now(), 0u64, state.episodes_done);
    let terminal_mask = vec![0u8; na];

    for episode in state.episodes_done..opts.episodes {
        let seed = training_seed(opts.seed, episode);
        let epsilon = cfg.explore.epsilon(episode);
        let (mut loss_sum, mut loss_n) = (0.0, 0u32);
        source.reset(seed)?;
        pending.iter_mut().for_each(|p| *p = None);
        while !source.done() {
            for i in 0..n {
                let (obs, mask) =
                    (&source.observations()[i * len..(i + 1) * len], &source.masks()[i * na..(i + 1) * na]);
                actions[i] = if !mask.iter().any(|&m| m != 0) {
                    0 // finished
                } else if layout.committed(obs) {
                    mask.iter().position(|&m| m != 0).unwrap_or(0) as i64 // the committed go
                } else {
                    let a = agent.act(obs, mask, epsilon, &mut rng);
                    pending[i] = Some(Pending { obs: obs.to_vec(), action: a, reward: 0.0 });
                    a as i64
                };
            }
            source.step(&actions)?;
            for (i, slot) in pending.iter_mut().enumerate() {
                let Some(p) = slot.as_mut() else { continue };
                p.reward += source.rewards()[i];
                let next_obs = &source.observations()[i * len..(i + 1) * len];
                let terminal = source.terminated()[i];
                if !terminal && layout.committed(next_obs) {
                    continue; // the go goes on: its reward keeps adding up
                }
                let next_mask =
                    if terminal { &terminal_mask[..] } else { &source.masks()[i * na..(i + 1) * na] };
                replay.push(&Transition {
                    obs: &p.obs,
                    action: p.action,
                    reward: p.reward,
                    next_obs,
                    next_mask,
                    terminal,
                });
                *slot = None;
                state.transitions += 1;
                if replay.len() >= cfg.dqn.learning_starts
                    && state.transitions.is_multiple_of(cfg.dqn.train_every)
                {
                    let batch = replay.sample(cfg.dqn.batch_size, &mut rng);
                    loss_sum += agent.learn(&batch);
                    loss_n += 1;
                }
            }
            for &(i, ref m) in source.finished() {
                summary.add(m);
                rates.push(m.outcome);
                state.totals.trials += 1;
                match m.outcome {
                    Outcome::Success => state.totals.successes += 1,
                    Outcome::Collision => state.totals.collisions += 1,
                    Outcome::Timeout => state.totals.timeouts += 1,
                }
                let loss = (loss_n > 0).then(|| loss_sum / loss_n as f64);
                log.write(&Row { episode, agent: i, seed, metrics: m, epsilon, loss })?;
            }
        }
        env_steps += source.env_steps();
        state.episodes_done = episode + 1;
        state.gradient_steps = agent.gradient_steps;
        state.epsilon = cfg.explore.epsilon(episode + 1);
        if let Some(f) = &opts.on_episode {
            f(state.episodes_done);
        }
        let (s, c, t) = rates.rates();
        bar.update(
            episode + 1,
            format!(
                "success {:5.1}% collision {:4.1}% timeout {:4.1}% (last 200; collisions in all {}) ε {:.3}",
                100.0 * s,
                100.0 * c,
                100.0 * t,
                state.totals.collisions,
                epsilon
            ),
        );
        if state.episodes_done.is_multiple_of(cfg.train.checkpoint_every)
            || state.episodes_done == opts.episodes
        {
            log.flush()?;
            state.rng_word_pos = rng.get_word_pos().to_string();
            replay.save(&replay_path)?;
            checkpoint::save(&opts.out, &agent, &state)?;
        }
    }
    bar.finish();
    log.flush()?;
    let seconds = t0.elapsed().as_secs_f64();
    summary.finish(env_steps, seconds);
    let report = TrainReport {
        episodes_per_second: if seconds > 0.0 { (state.episodes_done - first) as f64 / seconds } else { 0.0 },
        summary,
        totals: state.totals,
        episodes: state.episodes_done,
        transitions: state.transitions,
        gradient_steps: state.gradient_steps,
        epsilon: state.epsilon,
        seconds,
    };
    checkpoint::write_atomic(&opts.out.join(SUMMARY_FILE), &serde_json::to_string_pretty(&report)?)?;
    Ok((report, agent))
}
