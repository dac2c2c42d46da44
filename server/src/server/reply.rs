//! A batch reply written in place: the fields up to the per-env blocks, the blocks filled in
//! by the threads that stepped each env (the unsafe part: disjoint byte ranges of one buffer),
//! then the infos; and the same reply as a value, the reference it is tested against.

use super::wire::{put_array_len, put_bin_header, put_bool, put_map_len, put_opt_uint, put_str, put_uint};
use crate::env::Env;
use bytes::{BufMut, BytesMut};
#[cfg(test)]
use junction_protocol::BatchReply;
use junction_protocol::EnvInfo;
#[cfg(test)]
use serde_bytes::ByteBuf;

pub(super) fn f32_bytes(values: impl Iterator<Item = f32>, out: &mut Vec<u8>) {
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
pub(super) struct Blocks {
    obs: usize,
    mask: usize,
    reward: usize,
    terminated: usize,
    truncated: usize,
    active: usize,
    cost: usize,
    costs: usize,
    na: usize,
    obs_len: usize,
    n_actions: usize,
    n_terms: usize,
}

/// A batch reply's buffer while its blocks are filled in, one env at a time and possibly from
/// several threads at once: each env writes only its own parts of the blocks.
pub(super) struct ReplyBlocks {
    base: *mut u8,
    len: usize,
    at: Blocks,
}

// SAFETY: threads write through `fill` only, each for distinct envs, whose byte ranges are
// disjoint.
unsafe impl Sync for ReplyBlocks {}

impl ReplyBlocks {
    pub(super) fn new(out: &mut BytesMut, at: Blocks) -> Self {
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
    pub(super) unsafe fn fill(&self, e: usize, env: &Env, kept: Option<&Kept>) {
        let Blocks { na, obs_len, n_actions, n_terms, .. } = self.at;
        let (reward, cost, costs, terminated, truncated) = match kept {
            Some(k) => (&k.reward[..], &k.cost[..], &k.costs[..], &k.terminated[..], &k.truncated[..]),
            None => (env.rewards(), env.costs(), env.cost_terms(), env.terminated(), env.truncated()),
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
            put_f32s(self.part(self.at.cost, na * 4, e), cost.iter().map(|&x| x as f32));
            put_f32s(self.part(self.at.costs, na * n_terms * 4, e), costs.iter().map(|&x| x as f32));
        }
    }
}

/// The finishing step's rewards, costs and flags of an env reset in the same step.
pub(crate) struct Kept {
    pub(super) reward: Vec<f64>,
    pub(super) cost: Vec<f64>,
    pub(super) costs: Vec<f64>,
    pub(super) terminated: Vec<bool>,
    pub(super) truncated: Vec<bool>,
}

/// What one env adds to a batch reply beyond its arrays.
#[derive(Default)]
pub(crate) struct SlotReport {
    pub(crate) info: Option<EnvInfo>,
    pub(crate) kept: Option<Kept>,
}

/// The sizes a batch reply is laid out by: envs, agents per env, and each agent's
/// observation, mask and cost-term lengths.
#[derive(Clone, Copy)]
pub(super) struct Shape {
    pub(crate) n: usize,
    pub(crate) na: usize,
    pub(crate) obs_len: usize,
    pub(crate) n_actions: usize,
    pub(crate) n_terms: usize,
}

/// Writes a batch reply (the kept infos in `reports`) to `out`: the bytes `encode(&value(..))`
/// gives, written in place without the intermediate arrays.
pub(super) fn write<'a>(
    shape: Shape,
    envs: impl Iterator<Item = &'a Env>,
    reports: &[SlotReport],
    id: Option<u64>,
    handle: u64,
    out: &mut BytesMut,
) -> Result<(), rmp_serde::encode::Error> {
    let at = begin(shape, id, handle, out);
    let blocks = ReplyBlocks::new(out, at);
    for (e, env) in envs.enumerate() {
        // SAFETY: one thread, each env once.
        unsafe { blocks.fill(e, env, reports.get(e).and_then(|r| r.kept.as_ref())) };
    }
    finish(reports, shape.n, out)
}

/// Writes a batch reply's fields up to its infos, with the per-env blocks zeroed, for
/// [`ReplyBlocks::fill`] to fill in.
pub(super) fn begin(shape: Shape, id: Option<u64>, handle: u64, out: &mut BytesMut) -> Blocks {
    let Shape { n, na, obs_len, n_actions, n_terms } = shape;
    let flat = n * na;
    out.reserve(320 + flat * (obs_len * 4 + n_actions + 11 + n_terms * 4));
    put_map_len(out, 17);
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
    put_str(out, "cost");
    let cost = bin_space(out, flat * 4);
    put_str(out, "costs");
    let costs = bin_space(out, flat * n_terms * 4);
    put_str(out, "costs_shape");
    shape(out, n_terms);
    Blocks { obs, mask, reward, terminated, truncated, active, cost, costs, na, obs_len, n_actions, n_terms }
}

/// Appends the infos of the first `n` reports, the last field of a batch reply.
pub(super) fn finish(
    reports: &[SlotReport],
    n: usize,
    out: &mut BytesMut,
) -> Result<(), rmp_serde::encode::Error> {
    put_str(out, "infos");
    let infos = || reports.iter().take(n).filter_map(|r| r.info.as_ref());
    put_array_len(out, infos().count());
    let mut w = out.writer();
    for info in infos() {
        rmp_serde::encode::write_named(&mut w, info)?;
    }
    Ok(())
}

/// The whole batch as one reply value (what [`write`] encodes).
#[cfg(test)]
pub(super) fn value<'a>(
    shape: Shape,
    envs: impl Iterator<Item = &'a Env>,
    reports: &[SlotReport],
    id: Option<u64>,
    handle: u64,
) -> BatchReply {
    let Shape { n, na, obs_len, n_actions, n_terms } = shape;
    let mut cost = Vec::with_capacity(n * na * 4);
    let mut costs = Vec::with_capacity(n * na * n_terms * 4);
    let mut obs = Vec::with_capacity(n * na * obs_len * 4);
    let mut mask = Vec::with_capacity(n * na * n_actions);
    let mut reward = Vec::with_capacity(n * na * 4);
    let mut terminated = Vec::with_capacity(n * na);
    let mut truncated = Vec::with_capacity(n * na);
    let mut active = Vec::with_capacity(n * na);
    let mut infos = Vec::new();
    let mut reports = reports.iter();
    for env in envs {
        f32_bytes(env.observations().iter().copied(), &mut obs);
        mask.extend_from_slice(env.masks());
        let rep = reports.next();
        let (r, c, cs, t, u) = match rep.and_then(|r| r.kept.as_ref()) {
            Some(k) => (&k.reward[..], &k.cost[..], &k.costs[..], &k.terminated[..], &k.truncated[..]),
            None => (env.rewards(), env.costs(), env.cost_terms(), env.terminated(), env.truncated()),
        };
        f32_bytes(r.iter().map(|&x| x as f32), &mut reward);
        f32_bytes(c.iter().map(|&x| x as f32), &mut cost);
        f32_bytes(cs.iter().map(|&x| x as f32), &mut costs);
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
        cost: ByteBuf::from(cost),
        costs: ByteBuf::from(costs),
        costs_shape: [n as u32, na as u32, n_terms as u32],
        infos,
    }
}
