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
use std::sync::atomic::{AtomicUsize, Ordering};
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
        ego_braking_steps: m.ego_braking_steps,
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

/// Appends a `bin` of `len` zero bytes to `out`; returns where its bytes start.
fn bin_space(out: &mut BytesMut, len: usize) -> usize {
    put_bin_header(out, len);
    let start = out.len();
    out.resize(start + len, 0);
    start
}

/// Where the per-env blocks of a batch reply start in its buffer: env `e`'s part of each is
/// the `e`-th of equal parts.
#[derive(Clone, Copy)]
struct Blocks {
    obs: usize,
    mask: usize,
    reward: usize,
    terminated: usize,
    truncated: usize,
    active: usize,
    na: usize,
    obs_len: usize,
    n_actions: usize,
}

/// A batch reply's buffer while its blocks are filled in, one env at a time and possibly from
/// several threads at once: each env writes only its own parts of the blocks.
struct ReplyBlocks {
    base: *mut u8,
    len: usize,
    at: Blocks,
}

// SAFETY: threads write through `fill` only, each for distinct envs, whose byte ranges are
// disjoint.
unsafe impl Sync for ReplyBlocks {}

impl ReplyBlocks {
    fn new(out: &mut BytesMut, at: Blocks) -> Self {
        Self { base: out.as_mut_ptr(), len: out.len(), at }
    }

    /// Env `e`'s `width` bytes of the block starting at `start`.
    ///
    /// # Safety
    /// No other reference to those bytes is alive (each env is filled by one thread).
    #[allow(clippy::mut_from_ref)]
    unsafe fn part(&self, start: usize, width: usize, e: usize) -> &mut [u8] {
        let from = start + e * width;
        assert!(from + width <= self.len, "a block part inside the reply");
        // SAFETY: in bounds (checked), and exclusive by this function's contract.
        unsafe { std::slice::from_raw_parts_mut(self.base.add(from), width) }
    }

    /// Writes env `e`'s observations, masks, outputs and active flags (the finishing step's
    /// outputs where a same-step autoreset replaced the env's own).
    ///
    /// # Safety
    /// Called at most once at a time for each `e` (the envs' parts are disjoint).
    unsafe fn fill(&self, e: usize, env: &Env, kept: Option<&Kept>) {
        let Blocks { na, obs_len, n_actions, .. } = self.at;
        let (reward, terminated, truncated) = match kept {
            Some(k) => (&k.reward[..], &k.terminated[..], &k.truncated[..]),
            None => (env.rewards(), env.terminated(), env.truncated()),
        };
        // SAFETY: each part is env `e`'s own, and `e` is filled by this call alone.
        unsafe {
            put_f32s(self.part(self.at.obs, na * obs_len * 4, e), env.observations().iter().copied());
            self.part(self.at.mask, na * n_actions, e).copy_from_slice(env.masks());
            put_f32s(self.part(self.at.reward, na * 4, e), reward.iter().map(|&x| x as f32));
            let flags = |start: usize, values: &mut dyn Iterator<Item = bool>| {
                for (d, v) in self.part(start, na, e).iter_mut().zip(values) {
                    *d = v as u8;
                }
            };
            flags(self.at.terminated, &mut terminated.iter().copied());
            flags(self.at.truncated, &mut truncated.iter().copied());
            flags(self.at.active, &mut (0..na).map(|a| env.active(a)));
        }
    }
}

pub struct Batch {
    pub slots: Vec<Slot>,
    pub spec: Arc<EnvSpec>,
    pub autoreset: Autoreset,
    /// What each env adds to the next reply (reused from request to request).
    reports: Vec<SlotReport>,
    /// The order the workers take the envs in (reused from request to request).
    order: Vec<u32>,
}

/// Why a step failed after its actions were accepted (a bug: an env or the reply's encoding).
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("encoding the reply: {0}")]
    Encode(#[from] rmp_serde::encode::Error),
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
/// taking one env at a time from a shared cursor, the costly ones (episode resets: a fresh
/// road's warm-up costs hundreds of steps) first: a step waits neither for a sleeping worker to
/// start (tens of µs on an idle VM) nor for one thread's late reset while another idles. Which
/// thread runs an env changes nothing: every env is independent, so the results are the same
/// for any thread count.
pub struct Workers {
    pool: rayon::ThreadPool,
    threads: usize,
}

impl Workers {
    pub fn new(threads: usize) -> Result<Self, rayon::ThreadPoolBuildError> {
        let threads = threads.max(1);
        let pool = rayon::ThreadPoolBuilder::new().num_threads((threads - 1).max(1)).build()?;
        Ok(Self { pool, threads })
    }

    /// Calls `f(index, slot, item)` exactly once for every slot, on `threads` threads when
    /// there are enough envs to share. The slots `costly` picks are handed out first, so that
    /// no thread is left with one at the end while the others idle; `order` is the reused
    /// buffer for that order. Returns the error of the lowest-indexed env that failed, if any
    /// (the other envs are still stepped).
    fn for_each<T: Send>(
        &self,
        slots: &mut [Slot],
        items: &mut [T],
        order: &mut Vec<u32>,
        costly: impl Fn(&Slot) -> bool,
        f: impl Fn(usize, &mut Slot, &mut T) -> Result<(), EnvError> + Sync,
    ) -> Result<(), EnvError> {
        assert_eq!(slots.len(), items.len());
        // Every index exactly once: the costly ones, then the others, each part in index order.
        order.clear();
        for pick in [true, false] {
            let part = slots.iter().enumerate().filter(|(_, s)| costly(s) == pick);
            order.extend(part.map(|(i, _)| i as u32));
        }
        let failed: Mutex<Option<(usize, EnvError)>> = Mutex::new(None);
        let run = |i: usize, slot: &mut Slot, item: &mut T| {
            if let Err(e) = f(i, slot, item) {
                let mut first = failed.lock().unwrap_or_else(PoisonError::into_inner);
                if first.as_ref().is_none_or(|(j, _)| i < *j) {
                    *first = Some((i, e));
                }
            }
        };
        if self.threads < 2 || slots.len() < PARALLEL_MIN_ENVS {
            for &i in order.iter() {
                let i = i as usize;
                run(i, &mut slots[i], &mut items[i]);
            }
        } else {
            let shared = Disjoint { slots: slots.as_mut_ptr(), items: items.as_mut_ptr() };
            let cursor = AtomicUsize::new(0);
            let order = &order[..];
            let drain = || loop {
                let Some(&i) = order.get(cursor.fetch_add(1, Ordering::Relaxed)) else { return };
                // SAFETY: `order` holds every index of `slots` (and `items`, as long) exactly
                // once, and each of its positions is taken by exactly one thread, so no two
                // threads ever hold the same slot or item; both outlive the scope.
                let (slot, item) = unsafe { shared.get(i as usize) };
                run(i as usize, slot, item);
            };
            self.pool.in_place_scope(|s| {
                for _ in 1..self.threads {
                    s.spawn(|_| drain());
                }
                drain();
            });
        }
        match failed.into_inner().unwrap_or_else(PoisonError::into_inner) {
            Some((_, e)) => Err(e),
            None => Ok(()),
        }
    }
}

/// The slots and items of one [`Workers::for_each`], shared by its threads, each of which takes
/// distinct indices.
struct Disjoint<T> {
    slots: *mut Slot,
    items: *mut T,
}

// SAFETY: the threads only reach the slots and items through `get`, with distinct indices.
unsafe impl<T: Send> Sync for Disjoint<T> {}

impl<T> Disjoint<T> {
    /// # Safety
    /// `i` is in bounds, and no other reference to slot or item `i` is alive.
    #[allow(clippy::mut_from_ref)]
    unsafe fn get(&self, i: usize) -> (&mut Slot, &mut T) {
        unsafe { (&mut *self.slots.add(i), &mut *self.items.add(i)) }
    }
}

impl Batch {
    pub fn new(slots: Vec<Slot>, spec: Arc<EnvSpec>, autoreset: Autoreset) -> Self {
        let reports = (0..slots.len()).map(|_| SlotReport::default()).collect();
        Self { slots, spec, autoreset, reports, order: Vec::new() }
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
        workers.for_each(&mut self.slots, &mut plan, &mut self.order, |_| false, run)?;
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

    /// Steps every env (actions already checked), applies the autoreset mode and writes the
    /// batch reply to `out`: each env's part of the reply's blocks is written by the thread that
    /// stepped it, while its data is in that core's cache. On an error `out` holds no reply.
    pub fn step(
        &mut self,
        workers: &Workers,
        actions: &[i64],
        id: Option<u64>,
        handle: u64,
        out: &mut BytesMut,
    ) -> Result<(), StepError> {
        let na = self.n_agents();
        let mode = self.autoreset;
        let obs_len = self.spec.obs_len;
        let n = self.slots.len();
        self.reports.resize_with(n, SlotReport::default);
        let at = self.begin_reply(id, handle, out);
        let blocks = ReplyBlocks::new(out, at);
        let advance = |e: usize, slot: &mut Slot, rep: &mut SlotReport| -> Result<(), EnvError> {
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
        let run = |e: usize, slot: &mut Slot, rep: &mut SlotReport| -> Result<(), EnvError> {
            advance(e, slot, rep)?;
            // SAFETY: `for_each` runs each env once.
            unsafe { blocks.fill(e, &slot.env, rep.kept.as_ref()) };
            Ok(())
        };
        // The envs this step resets (next-step autoreset) are the costly ones.
        let stepped = workers.for_each(&mut self.slots, &mut self.reports, &mut self.order, |s| s.done, run);
        if let Err(e) = stepped.map_err(StepError::from).and_then(|()| Ok(self.finish_reply(out)?)) {
            out.clear();
            return Err(e);
        }
        Ok(())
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
        let at = self.begin_reply(id, handle, out);
        let blocks = ReplyBlocks::new(out, at);
        for (e, slot) in self.slots.iter().enumerate() {
            // SAFETY: one thread, each env once.
            unsafe { blocks.fill(e, &slot.env, self.reports.get(e).and_then(|r| r.kept.as_ref())) };
        }
        self.finish_reply(out)
    }

    /// Writes a batch reply's fields up to its infos, with the per-env blocks zeroed, for
    /// [`ReplyBlocks::fill`] to fill in.
    fn begin_reply(&self, id: Option<u64>, handle: u64, out: &mut BytesMut) -> Blocks {
        let (n, na) = (self.slots.len(), self.n_agents());
        let (obs_len, n_actions) = (self.spec.obs_len, self.spec.n_actions);
        let flat = n * na;
        out.reserve(256 + flat * (obs_len * 4 + n_actions + 7));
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
        let shape = |out: &mut BytesMut, last: usize| {
            put_array_len(out, 3);
            for d in [n, na, last] {
                put_uint(out, d as u64);
            }
        };
        put_str(out, "obs");
        let obs = bin_space(out, flat * obs_len * 4);
        put_str(out, "obs_shape");
        shape(out, obs_len);
        put_str(out, "mask");
        let mask = bin_space(out, flat * n_actions);
        put_str(out, "mask_shape");
        shape(out, n_actions);
        put_str(out, "reward");
        let reward = bin_space(out, flat * 4);
        put_str(out, "terminated");
        let terminated = bin_space(out, flat);
        put_str(out, "truncated");
        let truncated = bin_space(out, flat);
        put_str(out, "active");
        let active = bin_space(out, flat);
        Blocks { obs, mask, reward, terminated, truncated, active, na, obs_len, n_actions }
    }

    /// Appends the infos, the last field of a batch reply.
    fn finish_reply(&self, out: &mut BytesMut) -> Result<(), rmp_serde::encode::Error> {
        put_str(out, "infos");
        let infos = || self.reports.iter().take(self.slots.len()).filter_map(|r| r.info.as_ref());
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
    /// resets, steps with replaced actions, finished episodes and every autoreset mode, on one
    /// thread (small batches) and on several.
    #[test]
    fn written_replies_are_the_serde_encoding() {
        let pool = Workers::new(2).unwrap();
        let cont = [("env.traffic", toml::Value::String("continue".into()))];
        let cases = [
            ("t-junction-left", 3, Autoreset::NextStep, &[][..]),
            ("t-junction-left", 24, Autoreset::NextStep, &[][..]),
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
                let id = (step % 2 == 0).then_some(step * 1000);
                // Filled in by the threads that stepped the envs, into a buffer still holding
                // the previous reply's bytes.
                let mut out = BytesMut::from(&written(&b, Some(1), 2)[..]);
                out.clear();
                b.step(&pool, &actions, id, 1 << 33, &mut out).unwrap();
                infos_seen += b.reports.iter().filter(|r| r.info.is_some()).count();
                let expected = encode(&b.reply(id, 1 << 33));
                assert_eq!(out.to_vec(), expected, "{name} step {step}");
                assert_eq!(written(&b, id, 1 << 33), expected, "{name} step {step}, written afterwards");
            }
        }
        assert!(infos_seen > 0, "the cases exercise infos");
    }
}
