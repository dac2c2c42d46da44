//! A handle's envs: batched reset and step over a worker pool, autoreset, and the reply's
//! contiguous little-endian blocks.

use crate::env::{AgentInfo as EnvAgentInfo, Env, EnvError, EpisodeMetrics};
use crate::scenario::InvalidAction;
use crate::sim::Outcome;
use junction_protocol::{AgentInfo, Autoreset, BatchReply, EnvInfo, EnvSpec, Episode};
use rayon::prelude::*;
use serde_bytes::ByteBuf;
use std::sync::Arc;

/// One env of a handle and its place in its seed sequence.
pub struct Slot {
    pub env: Env,
    /// The seed the current sequence started from.
    pub seed: u64,
    /// Episodes started since `seed` was set (the current one included).
    pub episode: u64,
    /// The current episode has ended (waiting for autoreset or reset).
    pub done: bool,
    pub started: bool,
}

/// Seed of episode `k` of a sequence started from `seed`: independent of batch size, thread
/// count and of every other env.
pub fn episode_seed(seed: u64, k: u64) -> u64 {
    if k == 0 {
        return seed;
    }
    let mut z = seed ^ k.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The finishing step's rewards and flags of an env reset in the same step.
pub struct Kept {
    reward: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

/// What one env adds to a batch reply beyond its arrays.
#[derive(Default)]
pub struct SlotReport {
    pub info: Option<EnvInfo>,
    pub kept: Option<Kept>,
}

fn episode_msg(m: &EpisodeMetrics) -> Episode {
    Episode {
        outcome: match m.outcome {
            Outcome::Success => "success",
            Outcome::Collision => "collision",
            Outcome::Timeout => "timeout",
        }
        .to_string(),
        min_distance: m.min_distance,
        braking_steps: m.braking_steps,
        decision_steps: m.decision_steps,
        time_to_go: m.time_to_go,
        delta_at_go: m.delta_at_go,
        episode_return: m.episode_return,
        env_steps: m.env_steps,
    }
}

fn agent_infos(infos: &[EnvAgentInfo]) -> Vec<AgentInfo> {
    infos
        .iter()
        .map(|i| AgentInfo { replaced: i.replaced, episode: i.episode.as_ref().map(episode_msg) })
        .collect()
}

fn f32_bytes(values: impl Iterator<Item = f32>, out: &mut Vec<u8>) {
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

pub struct Batch {
    pub slots: Vec<Slot>,
    pub spec: Arc<EnvSpec>,
    pub autoreset: Autoreset,
}

/// Why a batched request was refused (nothing was changed).
pub struct Refusal {
    pub code: junction_protocol::ErrorCode,
    pub message: String,
}

impl Refusal {
    fn new(code: junction_protocol::ErrorCode, message: impl Into<String>) -> Self {
        Self { code, message: message.into() }
    }
}

impl Batch {
    pub fn n_agents(&self) -> usize {
        self.spec.agents.len()
    }

    /// Resets the envs `which` (all when None). Seeds: explicit per env, `seed + i`, or each
    /// env's next episode in its own sequence.
    pub fn reset(
        &mut self,
        pool: &rayon::ThreadPool,
        which: Option<&[u32]>,
        seeds: Option<Vec<u64>>,
        options: Option<&toml::Table>,
    ) -> Result<Vec<usize>, EnvError> {
        let n = self.slots.len();
        let chosen: Vec<usize> = match which {
            Some(w) => w.iter().map(|&i| i as usize).collect(),
            None => (0..n).collect(),
        };
        // Validate the options once before touching any env.
        if let Some(o) = options {
            if !o.is_empty() {
                self.slots[0].env.base_scenario().with_overrides(o.clone())?;
            }
        }
        let mut plan: Vec<Option<(u64, u64)>> = vec![None; n];
        for (k, &i) in chosen.iter().enumerate() {
            let s = &self.slots[i];
            plan[i] = Some(match &seeds {
                Some(seeds) => (seeds[k], 0),
                None if s.started => (s.seed, s.episode + 1),
                None => (s.seed, 0),
            });
        }
        let run = |(slot, p): (&mut Slot, &Option<(u64, u64)>)| -> Result<(), EnvError> {
            if let Some((seed, k)) = *p {
                let continues = k > 0 && options.is_none_or(|o| o.is_empty());
                if continues {
                    slot.env.next_episode(episode_seed(seed, k))?;
                } else {
                    slot.env.reset(episode_seed(seed, k), options)?;
                }
                slot.seed = seed;
                slot.episode = k;
                slot.done = false;
                slot.started = true;
            }
            Ok(())
        };
        if n > 1 && pool.current_num_threads() > 1 {
            pool.install(|| self.slots.par_iter_mut().zip(plan.par_iter()).try_for_each(run))?;
        } else {
            self.slots.iter_mut().zip(plan.iter()).try_for_each(run)?;
        }
        Ok(chosen)
    }

    /// Checks a step's actions against every env before any env moves.
    pub fn check_actions(&self, actions: &[i64]) -> Result<(), Refusal> {
        use junction_protocol::ErrorCode::{BadAction, EpisodeOver};
        let na = self.n_agents();
        let want = self.slots.len() * na;
        if actions.len() != want {
            return Err(Refusal::new(
                BadAction,
                format!(
                    "expected {want} actions ({} envs × {na} agents), got {}",
                    self.slots.len(),
                    actions.len()
                ),
            ));
        }
        let n_actions = self.spec.n_actions;
        for (e, slot) in self.slots.iter().enumerate() {
            if !slot.started {
                return Err(Refusal::new(
                    EpisodeOver,
                    format!("env {e} has not been reset: call reset first"),
                ));
            }
            if slot.done {
                match self.autoreset {
                    Autoreset::Disabled => {
                        return Err(Refusal::new(
                            EpisodeOver,
                            format!(
                                "env {e}'s episode is over and autoreset is disabled: reset it (envs=[{e}])"
                            ),
                        ))
                    }
                    _ => continue, // reset by this step; its actions are ignored
                }
            }
            let strict = slot.env.scenario().env.invalid_action == InvalidAction::Error;
            for a in 0..na {
                let v = actions[e * na + a];
                if !slot.env.active(a) {
                    continue;
                }
                if v < 0 || v as usize >= n_actions {
                    return Err(Refusal::new(
                        BadAction,
                        format!("env {e} agent {a}: action {v} is outside Discrete({n_actions})"),
                    ));
                }
                if strict && !slot.env.decision(a).offered(v as usize) {
                    return Err(Refusal::new(
                        BadAction,
                        format!(
                            "env {e} agent {a}: action {v} is not offered by the shield (strict scenario)"
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Steps every env (actions already checked) and applies the autoreset mode.
    pub fn step(&mut self, pool: &rayon::ThreadPool, actions: &[i64]) -> Result<Vec<SlotReport>, EnvError> {
        let na = self.n_agents();
        let mode = self.autoreset;
        let spec = self.spec.clone();
        let run = |(e, slot): (usize, &mut Slot)| -> Result<SlotReport, EnvError> {
            let mut rep = SlotReport::default();
            if slot.done {
                // Next-step autoreset: this step only resets (Disabled never gets here).
                slot.episode += 1;
                slot.env.next_episode(episode_seed(slot.seed, slot.episode))?;
                slot.done = false;
                rep.info = Some(EnvInfo {
                    env: e as u32,
                    agents: agent_infos(slot.env.infos()),
                    reset: true,
                    seed: Some(episode_seed(slot.seed, slot.episode)),
                    final_obs: None,
                    final_mask: None,
                });
                return Ok(rep);
            }
            slot.env.step(&actions[e * na..(e + 1) * na])?;
            let infos = slot.env.infos();
            let notable = infos.iter().any(|i| i.replaced || i.episode.is_some());
            if notable {
                rep.info = Some(EnvInfo {
                    env: e as u32,
                    agents: agent_infos(infos),
                    reset: false,
                    seed: None,
                    final_obs: None,
                    final_mask: None,
                });
            }
            if slot.env.done() {
                slot.done = true;
                if mode == Autoreset::SameStep {
                    let mut obs = Vec::with_capacity(na * spec.obs_len * 4);
                    f32_bytes(slot.env.observations().iter().copied(), &mut obs);
                    let mask = slot.env.masks().to_vec();
                    let info = rep.info.get_or_insert_with(|| EnvInfo {
                        env: e as u32,
                        agents: agent_infos(infos),
                        reset: false,
                        seed: None,
                        final_obs: None,
                        final_mask: None,
                    });
                    info.final_obs = Some(ByteBuf::from(obs));
                    info.final_mask = Some(ByteBuf::from(mask));
                    // Rewards and flags of the finishing step are kept for the reply.
                    rep.kept = Some(Kept {
                        reward: slot.env.rewards().to_vec(),
                        terminated: slot.env.terminated().to_vec(),
                        truncated: slot.env.truncated().to_vec(),
                    });
                    slot.episode += 1;
                    let seed = episode_seed(slot.seed, slot.episode);
                    slot.env.next_episode(seed)?;
                    slot.done = false;
                    info.reset = true;
                    info.seed = Some(seed);
                }
            }
            Ok(rep)
        };
        if self.slots.len() > 1 && pool.current_num_threads() > 1 {
            pool.install(|| self.slots.par_iter_mut().enumerate().map(run).collect())
        } else {
            self.slots.iter_mut().enumerate().map(run).collect()
        }
    }

    /// The whole batch as one reply; `reports` (from `step`) carry infos and kept outputs.
    pub fn reply(&self, id: Option<u64>, handle: u64, reports: Vec<SlotReport>) -> BatchReply {
        let (n, na) = (self.slots.len(), self.n_agents());
        let (obs_len, n_actions) = (self.spec.obs_len, self.spec.n_actions);
        let mut obs = Vec::with_capacity(n * na * obs_len * 4);
        let mut mask = Vec::with_capacity(n * na * n_actions);
        let mut reward = Vec::with_capacity(n * na * 4);
        let mut terminated = Vec::with_capacity(n * na);
        let mut truncated = Vec::with_capacity(n * na);
        let mut active = Vec::with_capacity(n * na);
        let mut infos = Vec::new();
        let mut reports = reports.into_iter();
        for slot in &self.slots {
            let env = &slot.env;
            f32_bytes(env.observations().iter().copied(), &mut obs);
            mask.extend_from_slice(env.masks());
            let rep = reports.next().unwrap_or_default();
            let (r, t, u) = match &rep.kept {
                Some(k) => (&k.reward[..], &k.terminated[..], &k.truncated[..]),
                None => (env.rewards(), env.terminated(), env.truncated()),
            };
            f32_bytes(r.iter().map(|&x| x as f32), &mut reward);
            terminated.extend(t.iter().map(|&x| x as u8));
            truncated.extend(u.iter().map(|&x| x as u8));
            active.extend((0..na).map(|a| env.active(a) as u8));
            infos.extend(rep.info);
        }
        BatchReply {
            ok: true,
            id,
            handle,
            num_envs: n as u32,
            num_agents: na as u32,
            obs: ByteBuf::from(obs),
            obs_shape: [n as u32, na as u32, obs_len as u32],
            mask: ByteBuf::from(mask),
            mask_shape: [n as u32, na as u32, n_actions as u32],
            reward: ByteBuf::from(reward),
            terminated: ByteBuf::from(terminated),
            truncated: ByteBuf::from(truncated),
            active: ByteBuf::from(active),
            infos,
        }
    }
}
