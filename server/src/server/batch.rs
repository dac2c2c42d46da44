//! A handle's envs: batched reset and step over a worker pool, autoreset, and the reply's
//! contiguous little-endian blocks.

use super::reply::{self, f32_bytes, ReplyBlocks, Shape};
pub(crate) use super::reply::{Kept, SlotReport};
pub(crate) use super::workers::Workers;
use crate::env::Outcome;
use crate::env::{
    continuous_action_fault, AgentInfo as EnvAgentInfo, Env, EnvError, EpisodeMetrics, StepActions,
};
use crate::scenario::InvalidAction;
use bytes::BytesMut;
#[cfg(test)]
use junction_protocol::encode;
use junction_protocol::{AgentInfo, Autoreset, EnvInfo, EnvSpec, Episode};
use serde_bytes::ByteBuf;
use std::sync::Arc;

/// One env of a handle and its place in its seed sequence.
pub(crate) struct Slot {
    pub(crate) env: Env,
    /// The seed the current sequence started from.
    pub(crate) seed: u64,
    /// Episodes started since `seed` was set (the current one included).
    pub(crate) episode: u64,
    /// The current episode has ended (waiting for autoreset or reset).
    pub(crate) done: bool,
    /// The env has been reset at least once: until then `seed` and `episode` mean nothing, a
    /// `step` is refused, and the first reset starts episode 0 of its sequence.
    pub(crate) started: bool,
    /// A request's work on this env was cut by its budget (`max_request_work`): only a reset
    /// is accepted until it has been reset.
    pub(crate) cut: bool,
}

use junction_protocol::episode_seed;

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
        cost: m.cost,
        costs: m.costs.to_vec(),
    }
}

/// Env `e`'s info entry: its agents' reports, and the seed of the episode it was reset to in
/// this reply, if it was.
fn env_info(e: usize, agents: Vec<AgentInfo>, reset_to: Option<u64>) -> EnvInfo {
    EnvInfo {
        env: e as u32,
        agents,
        reset: reset_to.is_some(),
        seed: reset_to,
        final_obs: None,
        final_mask: None,
    }
}

fn agent_infos(infos: &[EnvAgentInfo]) -> Vec<AgentInfo> {
    infos
        .iter()
        .map(|i| AgentInfo { replaced: i.replaced, episode: i.episode.as_ref().map(episode_msg) })
        .collect()
}

/// Starts the next episode of an env whose episode ended in this step (same-step
/// autoreset); its info entry (with the final observation, already set) reports the reset.
fn restart(e: usize, slot: &mut Slot, rep: &mut SlotReport) -> Result<(), EnvError> {
    slot.episode += 1;
    let seed = episode_seed(slot.seed, slot.episode);
    slot.env.next_episode(seed)?;
    slot.done = false;
    let info = rep.info.get_or_insert_with(|| env_info(e, Vec::new(), None));
    info.reset = true;
    info.seed = Some(seed);
    Ok(())
}

pub(crate) struct Batch {
    pub(crate) slots: Vec<Slot>,
    pub(crate) spec: Arc<EnvSpec>,
    pub(crate) autoreset: Autoreset,
    /// What each env adds to the next reply (reused from request to request).
    pub(super) reports: Vec<SlotReport>,
    /// The order the workers take the envs in (reused from request to request).
    order: Vec<u32>,
}

/// Why a step failed after its actions were accepted (a bug: an env or the reply's encoding).
#[derive(Debug, thiserror::Error)]
pub(crate) enum StepError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("encoding the reply: {0}")]
    Encode(#[from] rmp_serde::encode::Error),
}

/// Why a batched request was refused (nothing was changed).
pub(crate) struct Refusal {
    pub(crate) code: junction_protocol::ErrorCode,
    pub(crate) message: String,
}

impl Refusal {
    fn new(code: junction_protocol::ErrorCode, message: impl Into<String>) -> Self {
        Self { code, message: message.into() }
    }
}

impl Batch {
    pub(crate) fn new(slots: Vec<Slot>, spec: Arc<EnvSpec>, autoreset: Autoreset) -> Self {
        let reports = (0..slots.len()).map(|_| SlotReport::default()).collect();
        Self { slots, spec, autoreset, reports, order: Vec::new() }
    }

    pub(crate) fn n_agents(&self) -> usize {
        self.spec.agents.len()
    }

    fn shape(&self) -> Shape {
        Shape {
            n: self.slots.len(),
            na: self.n_agents(),
            obs_len: self.spec.obs_len,
            n_actions: self.spec.n_actions,
            n_terms: self.spec.cost_terms.len(),
        }
    }

    /// Writes the batch reply (the kept infos of the last [`Batch::step`] or
    /// [`Batch::set_reset_reports`]) to `out`: the bytes `encode(&self.reply(..))` gives,
    /// written in place without the intermediate arrays.
    pub(crate) fn write_reply(
        &self,
        id: Option<u64>,
        handle: u64,
        out: &mut BytesMut,
    ) -> Result<(), rmp_serde::encode::Error> {
        reply::write(self.shape(), self.slots.iter().map(|s| &s.env), &self.reports, id, handle, out)
    }

    /// The whole batch as one reply value (what [`Batch::write_reply`] encodes).
    #[cfg(test)]
    pub(crate) fn reply(&self, id: Option<u64>, handle: u64) -> junction_protocol::BatchReply {
        reply::value(self.shape(), self.slots.iter().map(|s| &s.env), &self.reports, id, handle)
    }

    /// Resets the envs `which` (all when None). Seeds: explicit per env, `seed + i`, or each
    /// env's next episode in its own sequence.
    /// `work` is the request's work budget, shared equally by the envs reset.
    pub(crate) fn reset(
        &mut self,
        workers: &Workers,
        which: Option<&[u32]>,
        seeds: Option<Vec<u64>>,
        options: Option<&toml::Table>,
        work: u64,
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
        self.share_work(work, chosen.len());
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
                slot.cut = false;
            }
            Ok(())
        };
        workers.for_each(&mut self.slots, &mut plan, &mut self.order, |_| false, run)?;
        Ok(chosen)
    }

    /// Gives every env an equal share of a request's `work` budget over the `envs` it works
    /// on (whichever thread runs an env, and whatever the others do, its share is the same,
    /// so whether it is cut does not depend on the thread count).
    fn share_work(&mut self, work: u64, envs: usize) {
        let share = if work == u64::MAX { work } else { work / envs.max(1) as u64 };
        for slot in &mut self.slots {
            slot.env.set_work_budget(share);
        }
    }

    /// The envs whose share of the last request's work budget ran out (each now needs a
    /// reset), marked as such.
    pub(crate) fn take_cut(&mut self) -> Vec<u32> {
        let mut cut = Vec::new();
        for (e, slot) in self.slots.iter_mut().enumerate() {
            if slot.env.work_cut() {
                slot.cut = true;
                slot.done = false;
                cut.push(e as u32);
            }
        }
        cut
    }

    /// Checks a step's actions against every env before any env moves.
    pub(crate) fn check_actions(&self, actions: StepActions<'_>) -> Result<(), Refusal> {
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
        match (actions, self.spec.is_continuous()) {
            (StepActions::Discrete(_), true) => {
                return Err(Refusal::new(
                    BadAction,
                    "actions: this handle's env is continuous (spec.action): send float32 actions in [-1, 1]",
                ))
            }
            (StepActions::Continuous(_), false) => {
                return Err(Refusal::new(
                    BadAction,
                    format!(
                    "actions: this handle's env is discrete (spec.action): send integer actions in 0 … {}",
                    self.spec.n_actions - 1
                ),
                ))
            }
            _ => {}
        }
        let n_actions = self.spec.n_actions;
        for (e, slot) in self.slots.iter().enumerate() {
            if !slot.started {
                return Err(Refusal::new(
                    EpisodeOver,
                    format!("env {e} has not been reset: call reset first"),
                ));
            }
            if slot.cut {
                return Err(Refusal::new(
                    EpisodeOver,
                    format!(
                        "env {e}'s work was cut by max_request_work in an earlier request: reset it (envs=[{e}])"
                    ),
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
                if !slot.env.active(a) {
                    continue;
                }
                let v = match actions {
                    StepActions::Continuous(actions) => {
                        let v = actions[e * na + a];
                        if let Some(why) = continuous_action_fault(v) {
                            return Err(Refusal::new(
                                BadAction,
                                format!("actions: env {e} agent {a}: action {v:e} {why}"),
                            ));
                        }
                        continue;
                    }
                    StepActions::Discrete(actions) => actions[e * na + a],
                };
                if v < 0 || v as usize >= n_actions {
                    return Err(Refusal::new(
                        BadAction,
                        format!("env {e} agent {a}: action {v} is outside Discrete({n_actions})"),
                    ));
                }
                if strict && !slot.env.offers(a, v as usize) {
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
    pub(crate) fn set_reset_reports(&mut self, chosen: &[usize]) {
        self.reports.clear();
        self.reports.resize_with(self.slots.len(), SlotReport::default);
        for &i in chosen {
            let s = &self.slots[i];
            self.reports[i].info = Some(env_info(i, Vec::new(), Some(episode_seed(s.seed, s.episode))));
        }
    }

    /// Steps every env (actions already checked), applies the autoreset mode and writes the
    /// batch reply to `out`: each env's part of the reply's blocks is written by the thread that
    /// stepped it, while its data is in that core's cache. On an error `out` holds no reply.
    /// `work` is the request's work budget, shared equally by the envs (their restarts in this
    /// request included).
    pub(crate) fn step(
        &mut self,
        workers: &Workers,
        actions: StepActions<'_>,
        id: Option<u64>,
        handle: u64,
        work: u64,
        out: &mut BytesMut,
    ) -> Result<(), StepError> {
        self.share_work(work, self.slots.len());
        let na = self.n_agents();
        let mode = self.autoreset;
        let obs_len = self.spec.obs_len;
        let n = self.slots.len();
        self.reports.resize_with(n, SlotReport::default);
        let at = reply::begin(self.shape(), id, handle, out);
        let blocks = ReplyBlocks::new(out, at);
        let advance = |e: usize, slot: &mut Slot, rep: &mut SlotReport| -> Result<(), EnvError> {
            *rep = SlotReport::default();
            if slot.done {
                // Next-step autoreset: this step only resets (Disabled never gets here).
                slot.episode += 1;
                slot.env.next_episode(episode_seed(slot.seed, slot.episode))?;
                slot.done = false;
                let seed = episode_seed(slot.seed, slot.episode);
                rep.info = Some(env_info(e, agent_infos(slot.env.infos()), Some(seed)));
                return Ok(());
            }
            slot.env.step_actions_with(actions.part(e * na..(e + 1) * na), |_| {})?;
            let infos = slot.env.infos();
            let notable = infos.iter().any(|i| i.replaced || i.episode.is_some());
            if notable {
                rep.info = Some(env_info(e, agent_infos(infos), None));
            }
            if slot.env.done() {
                slot.done = true;
                if mode == Autoreset::SameStep {
                    let mut obs = Vec::with_capacity(na * obs_len * 4);
                    f32_bytes(slot.env.observations().iter().copied(), &mut obs);
                    let mask = slot.env.masks().to_vec();
                    let info = rep.info.get_or_insert_with(|| env_info(e, agent_infos(infos), None));
                    info.final_obs = Some(ByteBuf::from(obs));
                    info.final_mask = Some(ByteBuf::from(mask));
                    // Rewards and flags of the finishing step are kept for the reply.
                    rep.kept = Some(Kept {
                        reward: slot.env.rewards().to_vec(),
                        cost: slot.env.costs().to_vec(),
                        costs: slot.env.cost_terms().to_vec(),
                        terminated: slot.env.terminated().to_vec(),
                        truncated: slot.env.truncated().to_vec(),
                    });
                    restart(e, slot, rep)?;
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
        if let Err(e) = stepped
            .map_err(StepError::from)
            .and_then(|()| Ok(reply::finish(&self.reports, self.slots.len(), out)?))
        {
            out.clear();
            return Err(e);
        }
        Ok(())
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
                cut: false,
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
            let chosen = b.reset(&pool, None, None, None, u64::MAX).unwrap();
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
                b.check_actions(StepActions::Discrete(&actions)).map_err(|r| r.message).unwrap();
                let id = (step % 2 == 0).then_some(step * 1000);
                // Filled in by the threads that stepped the envs, into a buffer still holding
                // the previous reply's bytes.
                let mut out = BytesMut::from(&written(&b, Some(1), 2)[..]);
                out.clear();
                b.step(&pool, StepActions::Discrete(&actions), id, 1 << 33, u64::MAX, &mut out).unwrap();
                infos_seen += b.reports.iter().filter(|r| r.info.is_some()).count();
                let expected = encode(&b.reply(id, 1 << 33));
                assert_eq!(out.to_vec(), expected, "{name} step {step}");
                assert_eq!(written(&b, id, 1 << 33), expected, "{name} step {step}, written afterwards");
            }
        }
        assert!(infos_seen > 0, "the cases exercise infos");
    }

    /// Over hundreds of autoresets in every mode, the costs a reply carries for each agent's
    /// steps add up to the `cost` (and per term the `costs`) of the episode it reports: the
    /// finishing step's costs come with the finishing step, even when same-step autoreset has
    /// already started the next episode, and a reset reports 0.
    #[test]
    fn reply_costs_add_up_to_each_episode_cost_across_autoresets() {
        let pool = Workers::new(2).unwrap();
        let f32s = |b: &[u8]| {
            b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect::<Vec<_>>()
        };
        for (name, mode, shield) in [
            ("t-junction-left", Autoreset::SameStep, "off"),
            ("t-junction-left", Autoreset::NextStep, "replace"),
            ("t-junction-two-egos", Autoreset::SameStep, "off"),
            ("t-junction-two-egos", Autoreset::NextStep, "mask"),
        ] {
            let o = [
                ("shield.mode", toml::Value::String(shield.into())),
                ("traffic.density", toml::Value::Float(0.3)),
                ("env.fast_forward", toml::Value::Boolean(false)),
            ];
            let n = 8;
            let mut b = batch(name, n, mode, &o);
            let na = b.n_agents();
            let terms = b.spec.cost_terms.len();
            let chosen = b.reset(&pool, None, None, None, u64::MAX).unwrap();
            b.set_reset_reports(&chosen);
            let r = b.reply(None, 1);
            assert!(f32s(&r.cost).iter().chain(&f32s(&r.costs)).all(|&c| c == 0.0), "zero after reset");
            assert_eq!(r.costs_shape, [n as u32, na as u32, terms as u32]);
            let mut sums = vec![(0.0f64, vec![0.0f64; terms]); n * na];
            let (mut episodes, mut costly) = (0, 0);
            let mut rng = 7u64;
            // At least 1,500 steps and 200 finished episodes (a scene's trials may run long).
            for step in 0..6000 {
                if step >= 1500 && episodes >= 200 {
                    break;
                }
                let actions: Vec<i64> = (0..n * na)
                    .map(|_| {
                        rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                        if (rng >> 33).is_multiple_of(5) {
                            ((rng >> 40) % 3 + 1) as i64
                        } else {
                            0
                        }
                    })
                    .collect();
                b.check_actions(StepActions::Discrete(&actions)).map_err(|r| r.message).unwrap();
                let mut out = BytesMut::new();
                b.step(&pool, StepActions::Discrete(&actions), None, 1, u64::MAX, &mut out).unwrap();
                let r = b.reply(None, 1);
                let (cost, costs) = (f32s(&r.cost), f32s(&r.costs));
                let reset_here: Vec<bool> = (0..n)
                    .map(|e| {
                        r.infos.iter().any(|i| i.env as usize == e && i.reset && mode == Autoreset::NextStep)
                    })
                    .collect();
                for k in 0..n * na {
                    if reset_here[k / na] {
                        assert_eq!(cost[k], 0.0, "a next-step reset reports no cost");
                        continue;
                    }
                    sums[k].0 += cost[k];
                    for t in 0..terms {
                        sums[k].1[t] += costs[k * terms + t];
                    }
                }
                for info in &r.infos {
                    for (a, ag) in info.agents.iter().enumerate() {
                        let Some(ep) = &ag.episode else { continue };
                        let k = info.env as usize * na + a;
                        assert!(
                            (ep.cost - sums[k].0).abs() < 1e-4,
                            "{name} {mode:?}: {} vs {}",
                            ep.cost,
                            sums[k].0
                        );
                        for t in 0..terms {
                            assert!((ep.costs[t] - sums[k].1[t]).abs() < 1e-4);
                        }
                        episodes += 1;
                        costly += (ep.cost > 0.0) as u32;
                        sums[k] = (0.0, vec![0.0; terms]);
                    }
                }
            }
            assert!(episodes >= 200, "{name} {mode:?}: {episodes} episodes");
            assert!(costly > 0, "{name} {mode:?}: some episodes cost something");
        }
    }
}
