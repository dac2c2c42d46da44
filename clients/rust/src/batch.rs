//! A `reset` or `step` reply as ndarray views.
//!
//! The protocol decodes each array into its own byte buffer (`serde_bytes::ByteBuf`, one copy
//! out of the ZeroMQ frame, made by serde). The f32 blocks are then *viewed in place*: on a
//! little-endian host whose buffer is 4-aligned (the system allocator always gives at least 8),
//! `bytemuck` reinterprets the bytes as `[f32]` without copying. Only on a big-endian host, or
//! should a buffer ever be misaligned, are they copied once into a `Vec<f32>`;
//! [`Batch::zero_copy`] tells which happened. Masks are `u8` and never copied; the small flag
//! arrays are checked (0 or 1) and turned into `bool`.

use crate::error::{Error, Result};
use junction_protocol::{BatchReply, EnvInfo};
use ndarray::{Array2, ArrayView2, ArrayView3};

/// Little-endian f32 values, viewed in place when the host allows it.
#[derive(Debug, Clone)]
enum F32Block {
    /// The reply's own bytes, reinterpreted (little-endian host, 4-aligned buffer).
    InPlace(Vec<u8>),
    /// Decoded once, element by element.
    Copied(Vec<f32>),
}

impl F32Block {
    fn new(bytes: Vec<u8>, what: &str, len: usize) -> Result<Self> {
        if bytes.len() != len * 4 {
            return Err(Error::Decode(format!("{what}: {} bytes for {len} f32 values", bytes.len())));
        }
        if cfg!(target_endian = "little") && bytemuck::try_cast_slice::<u8, f32>(&bytes).is_ok() {
            return Ok(F32Block::InPlace(bytes));
        }
        Ok(Self::copied(&bytes))
    }

    fn copied(bytes: &[u8]) -> Self {
        F32Block::Copied(
            bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        )
    }

    fn as_slice(&self) -> &[f32] {
        match self {
            // Only built on little-endian hosts after `try_cast_slice` succeeded.
            F32Block::InPlace(b) => bytemuck::cast_slice(b),
            F32Block::Copied(v) => v,
        }
    }
}

fn flags(bytes: Vec<u8>, what: &str, len: usize) -> Result<Vec<bool>> {
    if bytes.len() != len {
        return Err(Error::Decode(format!("{what}: {} bytes for {len} flags", bytes.len())));
    }
    bytes
        .into_iter()
        .map(|b| match b {
            0 => Ok(false),
            1 => Ok(true),
            other => Err(Error::Decode(format!("{what}: flag byte {other} is neither 0 nor 1"))),
        })
        .collect()
}

/// One reply to `reset` or `step`: every env of the handle, env-major.
#[derive(Debug, Clone)]
pub struct Batch {
    handle: u64,
    num_envs: usize,
    num_agents: usize,
    obs_len: usize,
    n_actions: usize,
    obs: F32Block,
    mask: Vec<u8>,
    reward: F32Block,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    active: Vec<bool>,
    n_terms: usize,
    cost: F32Block,
    costs: F32Block,
    costs_sent: bool,
    infos: Vec<EnvInfo>,
}

impl Batch {
    /// Checks every size against its shape, so the views below cannot fail.
    pub(crate) fn from_reply(r: BatchReply) -> Result<Self> {
        let (n, na) = (r.num_envs as usize, r.num_agents as usize);
        let [on, oa, obs_len] = r.obs_shape.map(|d| d as usize);
        let [mn, ma, n_actions] = r.mask_shape.map(|d| d as usize);
        if (on, oa) != (n, na) || (mn, ma) != (n, na) {
            return Err(Error::Decode(format!(
                "shapes disagree: {n} envs × {na} agents, obs_shape {:?}, mask_shape {:?}",
                r.obs_shape, r.mask_shape
            )));
        }
        if r.mask.len() != n * na * n_actions {
            return Err(Error::Decode(format!("mask: {} bytes for shape {:?}", r.mask.len(), r.mask_shape)));
        }
        // A server older than the cost channel sends no cost blocks: zeros, and `costs_sent` false.
        let costs_sent = !(r.cost.is_empty() && r.costs.is_empty() && r.costs_shape == [0, 0, 0]);
        let [cn, ca, n_terms] = r.costs_shape.map(|d| d as usize);
        if costs_sent && (cn, ca) != (n, na) {
            return Err(Error::Decode(format!(
                "shapes disagree: {n} envs × {na} agents, costs_shape {:?}",
                r.costs_shape
            )));
        }
        let (cost, costs) = if costs_sent {
            (
                F32Block::new(r.cost.into_vec(), "cost", n * na)?,
                F32Block::new(r.costs.into_vec(), "costs", n * na * n_terms)?,
            )
        } else {
            (F32Block::Copied(vec![0.0; n * na]), F32Block::Copied(Vec::new()))
        };
        if let Some(bad) = r.infos.iter().find(|i| i.env as usize >= n) {
            return Err(Error::Decode(format!("info for env {} of {n}", bad.env)));
        }
        Ok(Batch {
            handle: r.handle,
            num_envs: n,
            num_agents: na,
            obs_len,
            n_actions,
            obs: F32Block::new(r.obs.into_vec(), "obs", n * na * obs_len)?,
            mask: r.mask.into_vec(),
            reward: F32Block::new(r.reward.into_vec(), "reward", n * na)?,
            terminated: flags(r.terminated.into_vec(), "terminated", n * na)?,
            truncated: flags(r.truncated.into_vec(), "truncated", n * na)?,
            active: flags(r.active.into_vec(), "active", n * na)?,
            n_terms,
            cost,
            costs,
            costs_sent,
            infos: r.infos,
        })
    }

    /// The handle this reply is for.
    pub fn handle(&self) -> u64 {
        self.handle
    }

    /// Envs in the reply.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// Agents per env.
    pub fn num_agents(&self) -> usize {
        self.num_agents
    }

    /// `[envs, agents, obs_len]`: each agent's flat observation (layout in `EnvSpec::obs_fields`).
    pub fn observations(&self) -> ArrayView3<'_, f32> {
        let shape = (self.num_envs, self.num_agents, self.obs_len);
        ArrayView3::from_shape(shape, self.obs.as_slice()).expect("sizes checked on decode")
    }

    /// `[envs, agents, n_actions]`: 1 where the shield offers the action.
    pub fn masks(&self) -> ArrayView3<'_, u8> {
        let shape = (self.num_envs, self.num_agents, self.n_actions);
        ArrayView3::from_shape(shape, &self.mask).expect("sizes checked on decode")
    }

    /// `[envs, agents]`: the step's rewards (0 on a reset).
    pub fn rewards(&self) -> ArrayView2<'_, f32> {
        self.view2(self.reward.as_slice())
    }

    /// `[envs, agents]`: the step's safety cost (0 on a reset; docs/environment.md, "Costs").
    /// Same-step autoreset: the finishing step's cost. Zeros from a server that sends none
    /// ([`Batch::costs_sent`]).
    pub fn cost(&self) -> ArrayView2<'_, f32> {
        self.view2(self.cost.as_slice())
    }

    /// `[envs, agents, terms]`: the step's cost per term, in `EnvSpec::cost_terms` order
    /// (weighted). No terms from a server that sends none.
    pub fn costs(&self) -> ArrayView3<'_, f32> {
        let shape = (self.num_envs, self.num_agents, self.n_terms);
        ArrayView3::from_shape(shape, self.costs.as_slice()).expect("sizes checked on decode")
    }

    /// Whether the reply carried costs (a server older than the cost channel sends none).
    pub fn costs_sent(&self) -> bool {
        self.costs_sent
    }

    /// `[envs, agents]`: the agent's trial ended on this step (success, collision or timeout).
    pub fn terminated(&self) -> ArrayView2<'_, bool> {
        self.view2(&self.terminated)
    }

    /// `[envs, agents]`: the trial was cut short (not by its own outcome).
    pub fn truncated(&self) -> ArrayView2<'_, bool> {
        self.view2(&self.truncated)
    }

    /// `[envs, agents]`: the agent is still in its trial (its action counts).
    pub fn active(&self) -> ArrayView2<'_, bool> {
        self.view2(&self.active)
    }

    fn view2<'a, T>(&self, data: &'a [T]) -> ArrayView2<'a, T> {
        ArrayView2::from_shape((self.num_envs, self.num_agents), data).expect("sizes checked on decode")
    }

    /// Per-env information, only for envs that have something to say (a reset, a finished
    /// trial, a replaced action).
    pub fn infos(&self) -> &[EnvInfo] {
        &self.infos
    }

    /// The information of env `env`, if it has any in this reply.
    pub fn info(&self, env: usize) -> Option<&EnvInfo> {
        self.infos.iter().find(|i| i.env as usize == env)
    }

    /// Same-step autoreset: the observation `[agents, obs_len]` env `env` finished with (its
    /// row in [`Batch::observations`] is already the new episode's). Copied: it is rare.
    pub fn final_observation(&self, env: usize) -> Result<Option<Array2<f32>>> {
        let Some(bytes) = self.info(env).and_then(|i| i.final_obs.as_ref()) else { return Ok(None) };
        let block = F32Block::new(bytes.to_vec(), "final_obs", self.num_agents * self.obs_len)?;
        let shape = (self.num_agents, self.obs_len);
        Ok(Some(Array2::from_shape_vec(shape, block.as_slice().to_vec()).expect("size checked")))
    }

    /// True when the observations and rewards are views over the reply's bytes (no copy).
    pub fn zero_copy(&self) -> bool {
        matches!((&self.obs, &self.reward), (F32Block::InPlace(_), F32Block::InPlace(_)))
    }

    /// Whether every agent of env `env` has finished its trial (the episode is over).
    pub fn env_done(&self, env: usize) -> bool {
        self.active.chunks(self.num_agents.max(1)).nth(env).is_some_and(|a| a.iter().all(|&x| !x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_bytes::ByteBuf;

    fn reply(n: u32, na: u32, obs_len: u32, n_actions: u32) -> BatchReply {
        let cells = (n * na) as usize;
        let obs: Vec<u8> =
            (0..cells * obs_len as usize).flat_map(|i| (i as f32 * 0.5).to_le_bytes()).collect();
        BatchReply {
            ok: true,
            id: Some(1),
            handle: 7,
            num_envs: n,
            num_agents: na,
            obs: ByteBuf::from(obs),
            obs_shape: [n, na, obs_len],
            mask: ByteBuf::from(vec![1; cells * n_actions as usize]),
            mask_shape: [n, na, n_actions],
            reward: ByteBuf::from((0..cells).flat_map(|i| (-(i as f32)).to_le_bytes()).collect::<Vec<u8>>()),
            terminated: ByteBuf::from(vec![0; cells]),
            truncated: ByteBuf::from(vec![0; cells]),
            active: ByteBuf::from((0..cells).map(|i| (i % 2) as u8).collect::<Vec<u8>>()),
            cost: ByteBuf::from((0..cells).flat_map(|i| (i as f32).to_le_bytes()).collect::<Vec<u8>>()),
            costs: ByteBuf::from(
                (0..cells * 3).flat_map(|i| ((i % 3) as f32).to_le_bytes()).collect::<Vec<u8>>(),
            ),
            costs_shape: [n, na, 3],
            infos: Vec::new(),
        }
    }

    #[test]
    fn views_have_the_reply_shapes_and_values() {
        let b = Batch::from_reply(reply(3, 2, 5, 4)).unwrap();
        assert_eq!(b.observations().shape(), &[3, 2, 5]);
        // env 1, agent 0, element 3 is flat index (1·2 + 0)·5 + 3 = 13
        assert_eq!(b.observations()[[1, 0, 3]], 13.0 * 0.5);
        assert_eq!(b.masks().shape(), &[3, 2, 4]);
        assert_eq!(b.rewards()[[2, 1]], -5.0);
        assert!(b.active()[[0, 1]] && !b.active()[[0, 0]]);
        assert!(b.costs_sent());
        assert_eq!(b.cost()[[2, 1]], 5.0);
        assert_eq!(b.costs().shape(), &[3, 2, 3]);
        assert_eq!(b.costs()[[1, 1, 2]], 2.0);
        assert!(!b.env_done(0));
        assert!(b.zero_copy(), "a fresh Vec<u8> from the system allocator is 4-aligned");
    }

    #[test]
    fn the_copy_fallback_reads_the_same_values() {
        let r = reply(2, 1, 3, 4);
        let bytes = r.obs.to_vec();
        let in_place = F32Block::new(bytes.clone(), "obs", 6).unwrap();
        assert_eq!(in_place.as_slice(), F32Block::copied(&bytes).as_slice());
    }

    #[test]
    fn inconsistent_replies_are_decode_errors() {
        let mut r = reply(2, 1, 3, 4);
        r.obs_shape = [2, 1, 4];
        assert!(matches!(Batch::from_reply(r), Err(Error::Decode(_))));
        let mut r = reply(2, 1, 3, 4);
        r.terminated = ByteBuf::from(vec![0, 2]);
        assert!(matches!(Batch::from_reply(r), Err(Error::Decode(_))));
        let mut r = reply(2, 1, 3, 4);
        r.reward = ByteBuf::from(vec![0; 7]);
        assert!(matches!(Batch::from_reply(r), Err(Error::Decode(_))));
        let mut r = reply(2, 1, 3, 4);
        r.mask = ByteBuf::from(vec![1; 3]);
        assert!(matches!(Batch::from_reply(r), Err(Error::Decode(_))));
        let mut r = reply(2, 1, 3, 4);
        r.costs = ByteBuf::from(vec![0; 5]);
        assert!(matches!(Batch::from_reply(r), Err(Error::Decode(_))));
        let mut r = reply(2, 1, 3, 4);
        r.costs_shape = [1, 1, 3];
        assert!(matches!(Batch::from_reply(r), Err(Error::Decode(_))));
    }

    /// A reply from a server older than the cost channel decodes, with zero costs.
    #[test]
    fn replies_without_costs_decode_with_zero_costs() {
        let mut r = reply(2, 1, 3, 4);
        (r.cost, r.costs, r.costs_shape) = (ByteBuf::new(), ByteBuf::new(), [0, 0, 0]);
        let b = Batch::from_reply(r).unwrap();
        assert!(!b.costs_sent());
        assert_eq!(b.cost().shape(), &[2, 1]);
        assert!(b.cost().iter().all(|&c| c == 0.0));
        assert_eq!(b.costs().shape(), &[2, 1, 0]);
    }
}
