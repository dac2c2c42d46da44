//! `train` for a population: P nets, each with its own env, scenario (reward, z, density), seed,
//! rng stream, ε schedule, replay buffer, log and checkpoint folder, learning in one
//! [`Population`]. Per population step every net's Q values come from one forward and every
//! net due a gradient step takes it in one batched step.
//!
//! A net's run is the run [`crate::train::train`]'s loop defines, step for step: the same rng
//! draws in the same order (its acting draws, then its batch draws), the same transitions and
//! the same schedule of gradient steps counted in its own transitions. So it does not depend on
//! which nets share its population, how many, or where it sits (`baselines/tests/population.rs`).
//! Nets finish their trials at their own pace: a net that is done stops stepping while the
//! others go on.

use crate::agent::{explore_or_greedy, masked_argmax};
use crate::checkpoint::{self, RunState, LOG_FILE, REPLAY_FILE, SUMMARY_FILE};
use crate::config::DqnConfig;
use crate::layout::ObsLayout;
use crate::log::{Row, TrialLog};
use crate::population::Population;
use crate::progress::{Bar, Rates};
use crate::replay::{BatchBuf, Replay, Transition};
use crate::scenario::Overrides;
use crate::source::{InProcess, PopEnvs, Source};
use crate::train::{training_seed, TrainReport};
use anyhow::{bail, Context, Result};
use junction::env::Outcome;
use junction::scenario::Scenario;
use junction::study::play::Summary;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;
use std::time::Instant;
use tch::{Device, Tensor};

/// One net of a population.
pub struct NetSpec {
    /// Its training scenario, reward and z applied.
    pub scenario: Scenario,
    /// What `scenario` was made from.
    pub source: (String, Overrides),
    pub seed: u64,
    /// Its run's folder (checkpoint, train.csv, summary.json), as `train --out`.
    pub out: PathBuf,
    /// Continue the run in `out` (which must hold its checkpoint) up to the population's trials.
    pub resume: bool,
}

pub struct PopulationOptions {
    pub nets: Vec<NetSpec>,
    /// One configuration for every net (the batched step needs one architecture and batch size).
    pub config: DqnConfig,
    /// Trials per net (a resumed run goes on up to this many).
    pub episodes: u64,
    pub quiet: bool,
    pub device: Device,
    /// Called with the trials finished over the whole population after each one.
    pub on_episode: Option<Box<dyn Fn(u64)>>,
}

/// A decision whose transition is not yet complete.
struct Pending {
    obs: Vec<f32>,
    action: usize,
    reward: f32,
}

/// A net's side of the run: everything [`crate::train::train`] keeps in its locals.
struct Member {
    state: RunState,
    rng: ChaCha8Rng,
    replay: Replay,
    log: TrialLog,
    pending: Vec<Option<Pending>>,
    actions: Vec<i64>,
    /// Per agent: the action when chosen without Q, `None` while Q decides.
    chosen: Vec<Option<usize>>,
    summary: Summary,
    env_steps: u64,
    first: u64,
    /// The trial under way: (index, seed, ε, loss sum, gradient steps).
    trial: Option<(u64, u64, f64, f64, u32)>,
    /// Batches sampled this population step and not yet learnt from.
    due: usize,
    out: PathBuf,
}

/// Trains (or resumes) every net of `opts` in envs of its own: in-process, or through the server
/// at `via` as one handle of P envs of `base` (the nets' scenario before their overrides: one
/// step request per population step).
pub fn train_population_in(
    opts: &PopulationOptions,
    via: Option<&str>,
    base: &str,
) -> Result<Vec<TrainReport>> {
    match via {
        None => {
            let mut envs = opts
                .nets
                .iter()
                .map(|n| Ok(Box::new(InProcess::new(n.scenario.clone())?) as Box<dyn Source>))
                .collect::<Result<Vec<_>>>()?;
            train_population(&mut envs, opts)
        }
        Some(endpoint) => {
            let base = crate::scenario::load(base, &Overrides::default())?;
            let o: Vec<Overrides> = opts.nets.iter().map(|n| n.source.1).collect();
            let mut envs = crate::remote::RemotePopulation::connect(endpoint, &base, &o)?;
            train_population(&mut envs, opts)
        }
    }
}

/// Trains (or resumes) every net of `opts`; net i plays in `envs`' env i, all stepped at once.
/// Returns each net's report.
pub fn train_population(envs: &mut dyn PopEnvs, opts: &PopulationOptions) -> Result<Vec<TrainReport>> {
    let p = opts.nets.len();
    if envs.nets() != p || p == 0 {
        bail!("a population of {p} nets needs {p} envs, got {}", envs.nets());
    }
    let layout = ObsLayout::from_spec(envs.net(0).spec())?;
    let cfg = opts.config.clone();
    let seeds: Vec<u64> = opts.nets.iter().map(|n| n.seed).collect();
    let mut pop = Population::new(cfg.clone(), layout, &seeds, opts.device)?;
    let mut members = Vec::with_capacity(p);
    for (i, net) in opts.nets.iter().enumerate() {
        let source = envs.net(i);
        if ObsLayout::from_spec(source.spec())? != layout {
            bail!("net {i} ({}): its env's observation layout differs from net 0's", net.out.display());
        }
        let state = if net.resume {
            if !checkpoint::exists(&net.out) {
                bail!("--resume: {} holds no checkpoint", net.out.display());
            }
            let state = checkpoint::read_state(&net.out)?;
            if state.layout != layout
                || state.scenario()? != net.scenario
                || state.config != cfg
                || state.seed != net.seed
            {
                bail!("--resume: {} was trained with another scenario, config or seed", net.out.display());
            }
            pop.load_net(i, &net.out, state.gradient_steps)?;
            state
        } else {
            if checkpoint::exists(&net.out) {
                bail!("{} already holds a checkpoint: pass --resume, or another --out", net.out.display());
            }
            std::fs::create_dir_all(&net.out)?;
            RunState::new(cfg.clone(), layout, &net.scenario, (&net.source.0, net.source.1), net.seed)
        };
        let mut rng = ChaCha8Rng::seed_from_u64(net.seed);
        rng.set_word_pos(state.rng_word_pos()?);
        let replay_path = net.out.join(REPLAY_FILE);
        // One agent's transitions follow each other: each observation stored once.
        let shared = source.n_agents() == 1;
        let replay = if net.resume && replay_path.exists() {
            Replay::load(&replay_path, cfg.replay.capacity, layout.obs_len, layout.n_actions)?
        } else if shared {
            Replay::new_shared(cfg.replay.capacity, layout.obs_len, layout.n_actions)
        } else {
            Replay::new(cfg.replay.capacity, layout.obs_len, layout.n_actions)
        };
        let log = TrialLog::open(&net.out.join(LOG_FILE), net.resume.then_some(state.episodes_done))?;
        let n = source.n_agents();
        members.push(Member {
            first: state.episodes_done,
            state,
            rng,
            replay,
            log,
            pending: (0..n).map(|_| None).collect(),
            actions: vec![0; n],
            chosen: vec![None; n],
            summary: Summary::default(),
            env_steps: 0,
            trial: None,
            due: 0,
            out: net.out.clone(),
        });
    }
    let agents = (0..p).map(|k| envs.net(k).n_agents()).max().unwrap_or(1);
    let (len, na) = (layout.obs_len, layout.n_actions);
    let total = opts.episodes * p as u64;
    let done_sum = |ms: &[Member]| ms.iter().map(|m| m.state.episodes_done).sum::<u64>();
    let bar = Bar::new(total, done_sum(&members), cfg.train.checkpoint_every * p as u64, opts.quiet);
    let mut rates = Rates::new(200);
    let t0 = Instant::now();
    let terminal_mask = vec![0u8; na];
    let mut obs_host = vec![0f32; p * agents * len];
    let mut batches: Vec<Vec<BatchBuf>> = (0..p).map(|_| Vec::new()).collect();
    let mut buf = BatchBuf::default();
    let mut done = done_sum(&members);

    loop {
        // Start the next trial of every net between trials.
        for (k, m) in members.iter_mut().enumerate() {
            if m.trial.is_none() && m.state.episodes_done < opts.episodes {
                let episode = m.state.episodes_done;
                let seed = training_seed(m.state.seed, episode);
                envs.reset(k, seed)?;
                m.pending.iter_mut().for_each(|x| *x = None);
                m.trial = Some((episode, seed, cfg.explore.epsilon(episode), 0.0, 0));
            }
        }
        if members.iter().all(|m| m.trial.is_none()) {
            break;
        }
        // Acting: every net's rng half first; then, if any net is greedy, one forward of all.
        let mut need_q = false;
        for (k, m) in members.iter_mut().enumerate() {
            let Some((_, _, epsilon, _, _)) = m.trial else { continue };
            let src = envs.net(k);
            for i in 0..src.n_agents() {
                let (obs, mask) =
                    (&src.observations()[i * len..(i + 1) * len], &src.masks()[i * na..(i + 1) * na]);
                m.chosen[i] = None;
                m.actions[i] = if !mask.iter().any(|&x| x != 0) {
                    0
                } else if layout.committed(obs) {
                    mask.iter().position(|&x| x != 0).unwrap_or(0) as i64
                } else {
                    let c = explore_or_greedy(mask, epsilon, &mut m.rng);
                    need_q |= c.is_none();
                    m.chosen[i] = Some(c.unwrap_or(usize::MAX));
                    -1
                };
            }
        }
        let q = if need_q {
            for k in 0..p {
                let o = envs.net(k).observations();
                let dst = &mut obs_host[k * agents * len..][..o.len().min(agents * len)];
                dst.copy_from_slice(&o[..dst.len()]);
            }
            let x = Tensor::from_slice(&obs_host).view([p as i64, agents as i64, len as i64]);
            Vec::<f32>::try_from(pop.q_values(&x).to_device(Device::Cpu).flatten(0, -1))?
        } else {
            Vec::new()
        };
        for (k, m) in members.iter_mut().enumerate() {
            if m.trial.is_none() {
                continue;
            }
            let src = envs.net(k);
            for i in 0..src.n_agents() {
                let Some(c) = m.chosen[i] else { continue };
                let mask = &src.masks()[i * na..(i + 1) * na];
                let a =
                    if c == usize::MAX { masked_argmax(&q[(k * agents + i) * na..][..na], mask) } else { c };
                let obs = src.observations()[i * len..(i + 1) * len].to_vec();
                m.pending[i] = Some(Pending { obs, action: a, reward: 0.0 });
                m.actions[i] = a as i64;
            }
        }
        // One step of every net's env (one request through a server).
        let active: Vec<bool> = members.iter().map(|m| m.trial.is_some()).collect();
        let actions: Vec<&[i64]> = members.iter().map(|m| &m.actions[..]).collect();
        envs.step(&actions, &active)?;
        // Storing; a due gradient step samples its batch now, in the net's order.
        for (k, m) in members.iter_mut().enumerate() {
            if m.trial.is_none() {
                continue;
            }
            let src = envs.net(k);
            for (i, slot) in m.pending.iter_mut().enumerate() {
                let Some(pd) = slot.as_mut() else { continue };
                pd.reward += src.rewards()[i];
                let next_obs = &src.observations()[i * len..(i + 1) * len];
                let terminal = src.terminated()[i];
                if !terminal && layout.committed(next_obs) {
                    continue;
                }
                let next_mask =
                    if terminal { &terminal_mask[..] } else { &src.masks()[i * na..(i + 1) * na] };
                m.replay.push(&Transition {
                    obs: &pd.obs,
                    action: pd.action,
                    reward: pd.reward,
                    next_obs,
                    next_mask,
                    terminal,
                });
                *slot = None;
                m.state.transitions += 1;
                if m.replay.len() >= cfg.dqn.learning_starts
                    && m.state.transitions.is_multiple_of(cfg.dqn.train_every)
                {
                    if batches[k].len() <= m.due {
                        batches[k].push(BatchBuf::default());
                    }
                    let b = &mut batches[k][m.due];
                    b.clear();
                    m.replay.sample_into(cfg.dqn.batch_size, &mut m.rng, b);
                    m.due += 1;
                }
            }
        }
        // Learning: round r takes the r-th due step of every net that has one.
        let rounds = members.iter().map(|m| m.due).max().unwrap_or(0);
        for round in 0..rounds {
            let nets: Vec<usize> = (0..p).filter(|&k| members[k].due > round).collect();
            buf.clear();
            for b in nets.iter().filter_map(|&k| batches[k].get(round)) {
                buf.extend(b);
            }
            let losses = pop.learn(&nets, &buf.tensors(nets.len(), cfg.dqn.batch_size, len, na))?;
            for (&k, loss) in nets.iter().zip(losses) {
                if let Some(t) = members[k].trial.as_mut() {
                    t.3 += loss;
                    t.4 += 1;
                }
            }
        }
        // Logging, and the end of each net's trial.
        for (k, m) in members.iter_mut().enumerate() {
            m.due = 0;
            let Some((episode, seed, epsilon, loss_sum, loss_n)) = m.trial else { continue };
            for &(i, ref met) in envs.net(k).finished() {
                m.summary.add(met);
                rates.push(met.outcome);
                m.state.totals.trials += 1;
                match met.outcome {
                    Outcome::Success => m.state.totals.successes += 1,
                    Outcome::Collision => m.state.totals.collisions += 1,
                    Outcome::Timeout => m.state.totals.timeouts += 1,
                }
                let loss = (loss_n > 0).then(|| loss_sum / loss_n as f64);
                m.log.write(&Row { episode, agent: i, seed, metrics: met, epsilon, loss })?;
            }
            if !envs.net(k).done() {
                continue;
            }
            m.trial = None;
            m.env_steps += envs.net(k).env_steps();
            m.state.episodes_done = episode + 1;
            m.state.gradient_steps = pop.gradient_steps[k];
            m.state.epsilon = cfg.explore.epsilon(episode + 1);
            if m.state.episodes_done.is_multiple_of(cfg.train.checkpoint_every)
                || m.state.episodes_done == opts.episodes
            {
                m.log.flush()?;
                m.state.rng_word_pos = m.rng.get_word_pos().to_string();
                m.replay.save(&m.out.join(REPLAY_FILE))?;
                pop.save_net(k, &m.out)?;
                checkpoint::save_state(&m.out, &m.state)?;
            }
            done += 1;
            if let Some(f) = &opts.on_episode {
                f(done);
            }
            let (s, c, t) = rates.rates();
            bar.update(
                done,
                format!(
                    "{p} nets: success {:5.1}% collision {:4.1}% timeout {:4.1}% (last 200 of all nets)",
                    100.0 * s,
                    100.0 * c,
                    100.0 * t
                ),
            );
        }
    }
    bar.finish();
    let seconds = t0.elapsed().as_secs_f64();
    let mut reports = Vec::with_capacity(p);
    for m in members.iter_mut() {
        m.log.flush()?;
        m.summary.finish(m.env_steps, seconds);
        let report = TrainReport {
            episodes_per_second: if seconds > 0.0 {
                (m.state.episodes_done - m.first) as f64 / seconds
            } else {
                0.0
            },
            summary: m.summary.clone(),
            totals: m.state.totals,
            episodes: m.state.episodes_done,
            transitions: m.state.transitions,
            gradient_steps: m.state.gradient_steps,
            epsilon: m.state.epsilon,
            seconds,
        };
        checkpoint::write_atomic(&m.out.join(SUMMARY_FILE), &serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("net in {}", m.out.display()))?;
        reports.push(report);
    }
    Ok(reports)
}
