//! A handle's envs: batched reset and step over a worker pool, autoreset, and the reply's
//! contiguous little-endian blocks.

use super::wire::{put_array_len, put_bin_header, put_bool, put_map_len, put_opt_uint, put_str, put_uint};
use crate::env::{AgentInfo as EnvAgentInfo, Env, EnvError, EpisodeMetrics};
use crate::scenario::InvalidAction;
use crate::sim::Outcome;
use bytes::{BufMut, BytesMut};
#[cfg(test)]
use junction_protocol::encode;
use junction_protocol::{AgentInfo, Autoreset, BatchReply, EnvInfo, EnvSpec, Episode};
use serde_bytes::ByteBuf;
use std::sync::{Arc, Mutex, PoisonError};

/// Batches smaller than this are stepped and reset on the server's own thread: handing a few
/// envs to the worker pool costs two thread wake-ups (tens of µs), more than their work.
pub const PARALLEL_MIN_ENVS: usize = 8;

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

/// Writes `values` as little-endian f32 into `dst` (exactly `4 · values.len()` bytes).
fn put_f32s(dst: &mut [u8], values: impl ExactSizeIterator<Item = f32>) {
    debug_assert_eq!(dst.len(), 4 * values.len());
    for (d, v) in dst.chunks_exact_mut(4).zip(values) {
        d.copy_from_slice(&v.to_le_bytes());
    }
}

/// Appends a `bin` of `len` bytes to `out` and returns those bytes to be filled in.
fn bin_block(out: &mut BytesMut, len: usize) -> &mut [u8] {
    put_bin_header(out, len);
    let start = out.len();
    out.resize(start + len, 0);
    &mut out[start..]
}

pub struct Batch {
    pub slots: Vec<Slot>,
    pub spec: Arc<EnvSpec>,
    pub autoreset: Autoreset,
    /// What each env adds to the next reply (reused from request to request).
    reports: Vec<SlotReport>,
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

/// The threads that step a handle's envs: the server's own thread and `threads − 1` pool
/// workers. The server's thread starts on the envs at once and the workers join as they wake,
/// taking small chunks from a shared cursor: a step waits neither for a sleeping worker to
/// start (tens of µs on an idle VM) nor for one thread's unlucky run of episode resets while
/// another idles. Which thread runs an env changes nothing: every env is independent, so the
/// results are the same for any thread count.
pub struct Workers {
    pool: rayon::ThreadPool,
    threads: usize,
}

/// Envs taken at a time from the shared cursor: one, because an episode reset (a fresh road's
/// warm-up) costs hundreds of steps, and a thread holding a chunk of several is what the others
/// wait for at the end of a step.
const CHUNK: usize = 1;

impl Workers {
    pub fn new(threads: usize) -> Result<Self, rayon::ThreadPoolBuildError> {
        let threads = threads.max(1);
        let pool = rayon::ThreadPoolBuilder::new().num_threads((threads - 1).max(1)).build()?;
        Ok(Self { pool, threads })
    }

    /// Runs `f(index, slot, item)` for every slot, on `threads` threads when there are enough
    /// envs to share; the error of the lowest-indexed env that failed, if any.
    fn for_each<T: Send>(
        &self,
        slots: &mut [Slot],
        items: &mut [T],
        f: impl Fn(usize, &mut Slot, &mut T) -> Result<(), EnvError> + Sync,
    ) -> Result<(), EnvError> {
        if self.threads < 2 || slots.len() < PARALLEL_MIN_ENVS {
            for (i, (slot, item)) in slots.iter_mut().zip(items.iter_mut()).enumerate() {
                f(i, slot, item)?;
            }
            return Ok(());
        }
        let cursor = Mutex::new(slots.chunks_mut(CHUNK).zip(items.chunks_mut(CHUNK)).enumerate());
        let failed: Mutex<Option<(usize, EnvError)>> = Mutex::new(None);
        let drain = || loop {
            let next = cursor.lock().unwrap_or_else(PoisonError::into_inner).next();
            let Some((c, (slots, items))) = next else { return };
            for (k, (slot, item)) in slots.iter_mut().zip(items.iter_mut()).enumerate() {
                let i = c * CHUNK + k;
                if let Err(e) = f(i, slot, item) {
                    let mut first = failed.lock().unwrap_or_else(PoisonError::into_inner);
                    if first.as_ref().is_none_or(|(j, _)| i < *j) {
                        *first = Some((i, e));
                    }
                    break;
                }
            }
        };
        self.pool.in_place_scope(|s| {
            for _ in 1..self.threads {
                s.spawn(|_| drain());
            }
            drain();
        });
        match failed.into_inner().unwrap_or_else(PoisonError::into_inner) {
            Some((_, e)) => Err(e),
            None => Ok(()),
        }
    }
}

impl Batch {
    pub fn new(slots: Vec<Slot>, spec: Arc<EnvSpec>, autoreset: Autoreset) -> Self {
        let reports = (0..slots.len()).map(|_| SlotReport::default()).collect();
        Self { slots, spec, autoreset, reports }
    }

    pub fn n_agents(&self) -> usize {
        self.spec.agents.len()
    }

    /// Resets the envs `which` (all when None). Seeds: explicit per env, `seed + i`, or each
    /// env's next episode in its own sequence.
    pub fn reset(
        &mut self,
        workers: &Workers,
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
        let run = |_: usize, slot: &mut Slot, p: &mut Option<(u64, u64)>| -> Result<(), EnvError> {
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
        workers.for_each(&mut self.slots, &mut plan, run)?;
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

    /// The infos of a reset reply: `chosen` envs report their new episode's seed.
    pub fn set_reset_reports(&mut self, chosen: &[usize]) {
        self.reports.clear();
        self.reports.resize_with(self.slots.len(), SlotReport::default);
        for &i in chosen {
            let s = &self.slots[i];
            self.reports[i].info = Some(EnvInfo {
                env: i as u32,
                agents: Vec::new(),
                reset: true,
                seed: Some(episode_seed(s.seed, s.episode)),
                final_obs: None,
                final_mask: None,
            });
        }
    }

    /// Steps every env (actions already checked) and applies the autoreset mode; what the
    /// reply needs beyond the envs' arrays is kept for [`Batch::write_reply`].
    pub fn step(&mut self, workers: &Workers, actions: &[i64]) -> Result<(), EnvError> {
        let na = self.n_agents();
        let mode = self.autoreset;
        let obs_len = self.spec.obs_len;
        let n = self.slots.len();
        self.reports.resize_with(n, SlotReport::default);
        let run = |e: usize, slot: &mut Slot, rep: &mut SlotReport| -> Result<(), EnvError> {
            *rep = SlotReport::default();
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
                return Ok(());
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
                    let mut obs = Vec::with_capacity(na * obs_len * 4);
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
            Ok(())
        };
        workers.for_each(&mut self.slots, &mut self.reports, run)
    }

    /// Writes the batch reply (the kept infos of the last [`Batch::step`] or
    /// [`Batch::set_reset_reports`]) to `out`: the bytes `encode(&self.reply(..))` gives,
    /// written in place without the intermediate arrays.
    pub fn write_reply(
        &self,
        id: Option<u64>,
        handle: u64,
        out: &mut BytesMut,
    ) -> Result<(), rmp_serde::encode::Error> {
        let (n, na) = (self.slots.len(), self.n_agents());
        let (obs_len, n_actions) = (self.spec.obs_len, self.spec.n_actions);
        let flat = n * na;
        out.reserve(160 + flat * (obs_len * 4 + n_actions + 7));
        put_map_len(out, 14);
        put_str(out, "ok");
        put_bool(out, true);
        put_str(out, "id");
        put_opt_uint(out, id);
        put_str(out, "handle");
        put_uint(out, handle);
        put_str(out, "num_envs");
        put_uint(out, n as u64);
        put_str(out, "num_agents");
        put_uint(out, na as u64);
        put_str(out, "obs");
        let block = bin_block(out, flat * obs_len * 4);
        for (slot, dst) in self.slots.iter().zip(block.chunks_exact_mut(na * obs_len * 4)) {
            put_f32s(dst, slot.env.observations().iter().copied());
        }
        let shape = |out: &mut BytesMut, last: usize| {
            put_array_len(out, 3);
            for d in [n, na, last] {
                put_uint(out, d as u64);
            }
        };
        put_str(out, "obs_shape");
        shape(out, obs_len);
        put_str(out, "mask");
        put_bin_header(out, flat * n_actions);
        for slot in &self.slots {
            out.put_slice(slot.env.masks());
        }
        put_str(out, "mask_shape");
        shape(out, n_actions);
        // The finishing step's outputs where a same-step autoreset replaced the env's own.
        let outputs = |e: usize| -> (&[f64], &[bool], &[bool]) {
            let env = &self.slots[e].env;
            match self.reports.get(e).and_then(|r| r.kept.as_ref()) {
                Some(k) => (&k.reward[..], &k.terminated[..], &k.truncated[..]),
                None => (env.rewards(), env.terminated(), env.truncated()),
            }
        };
        put_str(out, "reward");
        let block = bin_block(out, flat * 4);
        for (e, dst) in block.chunks_exact_mut(na * 4).enumerate() {
            put_f32s(dst, outputs(e).0.iter().map(|&x| x as f32));
        }
        put_str(out, "terminated");
        put_bin_header(out, flat);
        for e in 0..n {
            out.extend(outputs(e).1.iter().map(|&x| x as u8));
        }
        put_str(out, "truncated");
        put_bin_header(out, flat);
        for e in 0..n {
            out.extend(outputs(e).2.iter().map(|&x| x as u8));
        }
        put_str(out, "active");
        put_bin_header(out, flat);
        for slot in &self.slots {
            out.extend((0..na).map(|a| slot.env.active(a) as u8));
        }
        put_str(out, "infos");
        let infos = || self.reports.iter().take(n).filter_map(|r| r.info.as_ref());
        put_array_len(out, infos().count());
        let mut w = out.writer();
        for info in infos() {
            rmp_serde::encode::write_named(&mut w, info)?;
        }
        Ok(())
    }

    /// The whole batch as one reply value (what [`Batch::write_reply`] encodes).
    pub fn reply(&self, id: Option<u64>, handle: u64) -> BatchReply {
        let (n, na) = (self.slots.len(), self.n_agents());
        let (obs_len, n_actions) = (self.spec.obs_len, self.spec.n_actions);
        let mut obs = Vec::with_capacity(n * na * obs_len * 4);
        let mut mask = Vec::with_capacity(n * na * n_actions);
        let mut reward = Vec::with_capacity(n * na * 4);
        let mut terminated = Vec::with_capacity(n * na);
        let mut truncated = Vec::with_capacity(n * na);
        let mut active = Vec::with_capacity(n * na);
        let mut infos = Vec::new();
        let mut reports = self.reports.iter();
        for slot in &self.slots {
            let env = &slot.env;
            f32_bytes(env.observations().iter().copied(), &mut obs);
            mask.extend_from_slice(env.masks());
            let rep = reports.next();
            let (r, t, u) = match rep.and_then(|r| r.kept.as_ref()) {
                Some(k) => (&k.reward[..], &k.terminated[..], &k.truncated[..]),
                None => (env.rewards(), env.terminated(), env.truncated()),
            };
            f32_bytes(r.iter().map(|&x| x as f32), &mut reward);
            terminated.extend(t.iter().map(|&x| x as u8));
            truncated.extend(u.iter().map(|&x| x as u8));
            active.extend((0..na).map(|a| env.active(a) as u8));
            infos.extend(rep.and_then(|r| r.info.clone()));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    fn batch(name: &str, n: usize, autoreset: Autoreset, overrides: &[(&str, toml::Value)]) -> Batch {
        let mut o = toml::Table::new();
        for (k, v) in overrides {
            o.insert(k.to_string(), v.clone());
        }
        let sc = Scenario::load(name).unwrap().with_overrides(o).unwrap();
        let slots: Vec<Slot> = (0..n)
            .map(|i| Slot {
                env: Env::new(sc.clone()).unwrap(),
                seed: 11 + i as u64,
                episode: 0,
                done: false,
                started: false,
            })
            .collect();
        let spec = slots[0].env.spec().clone();
        Batch::new(slots, spec, autoreset)
    }

    fn written(b: &Batch, id: Option<u64>, handle: u64) -> Vec<u8> {
        let mut out = BytesMut::new();
        b.write_reply(id, handle, &mut out).unwrap();
        out.to_vec()
    }

    /// The in-place reply is byte for byte the serde encoding of the reply value, through
    /// resets, steps with replaced actions, finished episodes and every autoreset mode.
    #[test]
    fn written_replies_are_the_serde_encoding() {
        let pool = Workers::new(2).unwrap();
        let cont = [("env.traffic", toml::Value::String("continue".into()))];
        let cases = [
            ("t-junction-left", 3, Autoreset::NextStep, &[][..]),
            ("t-junction-left", 9, Autoreset::SameStep, &cont[..]),
            ("t-junction-two-egos", 2, Autoreset::SameStep, &[][..]),
            ("t-junction-two-egos", 10, Autoreset::NextStep, &cont[..]),
            ("t-junction-right", 2, Autoreset::Disabled, &[][..]),
        ];
        let mut infos_seen = 0;
        for (name, n, mode, overrides) in cases {
            let mut b = batch(name, n, mode, overrides);
            let chosen = b.reset(&pool, None, None, None).unwrap();
            b.set_reset_reports(&chosen);
            assert_eq!(written(&b, Some(3), 1), encode(&b.reply(Some(3), 1)), "{name} reset");
            for step in 0..40u64 {
                if b.slots.iter().all(|s| s.done) {
                    break;
                }
                if mode == Autoreset::Disabled && b.slots.iter().any(|s| s.done) {
                    break;
                }
                // Every action in turn, offered or not (not offered ones are replaced by wait).
                let na = b.n_agents();
                let actions: Vec<i64> =
                    (0..n * na).map(|k| ((k as u64 + step) % b.spec.n_actions as u64) as i64).collect();
                b.check_actions(&actions).map_err(|r| r.message).unwrap();
                b.step(&pool, &actions).unwrap();
                infos_seen += b.reports.iter().filter(|r| r.info.is_some()).count();
                let id = (step % 2 == 0).then_some(step * 1000);
                assert_eq!(written(&b, id, 1 << 33), encode(&b.reply(id, 1 << 33)), "{name} step {step}");
            }
        }
        assert!(infos_seen > 0, "the cases exercise infos");
    }
}
