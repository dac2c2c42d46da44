//! Where episodes come from: the simulator in-process, or a running server through the Rust
//! client. Both give the same arrays (f32 rewards, as on the wire), so a seed gives the same run.

use anyhow::Result;
use junction::env::{Env, EnvSpec, EpisodeMetrics};
use junction::scenario::Scenario;

/// An env with one or more agents, stepped one decision at a time.
pub trait Source {
    fn spec(&self) -> &EnvSpec;
    /// Starts the episode with this seed.
    fn reset(&mut self, seed: u64) -> Result<()>;
    /// One action per agent (ignored for agents that have finished).
    fn step(&mut self, actions: &[i64]) -> Result<()>;
    /// Agent-major observations, `n_agents · obs_len`.
    fn observations(&self) -> &[f32];
    /// Agent-major masks, `n_agents · n_actions` (all 0 once an agent has finished).
    fn masks(&self) -> &[u8];
    /// Each agent's reward of the last step.
    fn rewards(&self) -> &[f32];
    fn terminated(&self) -> &[bool];
    /// The trials that ended in the last step: (agent, metrics).
    fn finished(&self) -> &[(usize, EpisodeMetrics)];
    /// Every agent has finished.
    fn done(&self) -> bool;
    /// World steps since the last reset (warm-up included).
    fn env_steps(&self) -> u64;

    fn n_agents(&self) -> usize {
        self.spec().agents.len()
    }
}

/// A population's envs, one per net, stepped together: in-process a list of [`Source`]s, through
/// a server one handle of P envs ([`crate::remote::RemotePopulation`]), one request per step.
pub trait PopEnvs {
    /// Nets (envs).
    fn nets(&self) -> usize;
    /// Net `k`'s env as it stands (observations, masks, rewards, finished trials).
    fn net(&self, k: usize) -> &dyn Source;
    /// Starts net `k`'s next trial with this seed.
    fn reset(&mut self, k: usize, seed: u64) -> Result<()>;
    /// One step of every env with `active[k]`, with `actions[k]` (one per agent).
    fn step(&mut self, actions: &[&[i64]], active: &[bool]) -> Result<()>;
}

/// Separate envs, each stepped by its own call (in-process, or one connection each).
impl PopEnvs for Vec<Box<dyn Source>> {
    fn nets(&self) -> usize {
        self.len()
    }
    fn net(&self, k: usize) -> &dyn Source {
        &*self[k]
    }
    fn reset(&mut self, k: usize, seed: u64) -> Result<()> {
        self[k].reset(seed)
    }
    fn step(&mut self, actions: &[&[i64]], active: &[bool]) -> Result<()> {
        for ((s, a), &on) in self.iter_mut().zip(actions).zip(active) {
            if on {
                s.step(a)?;
            }
        }
        Ok(())
    }
}

/// The simulator in this process.
pub struct InProcess {
    env: Env,
    rewards: Vec<f32>,
    finished: Vec<(usize, EpisodeMetrics)>,
}

impl InProcess {
    pub fn new(scenario: Scenario) -> Result<Self> {
        let env = Env::new(scenario)?;
        let n = env.n_agents();
        Ok(Self { env, rewards: vec![0.0; n], finished: Vec::new() })
    }

    pub fn env(&self) -> &Env {
        &self.env
    }

    fn collect(&mut self) {
        self.rewards.clear();
        self.rewards.extend(self.env.rewards().iter().map(|&r| r as f32));
        self.finished.clear();
        for (i, info) in self.env.infos().iter().enumerate() {
            if let Some(m) = info.episode {
                self.finished.push((i, m));
            }
        }
    }
}

impl Source for InProcess {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }
    fn reset(&mut self, seed: u64) -> Result<()> {
        self.env.reset(seed, None)?;
        self.collect();
        Ok(())
    }
    fn step(&mut self, actions: &[i64]) -> Result<()> {
        self.env.step(actions)?;
        self.collect();
        Ok(())
    }
    fn observations(&self) -> &[f32] {
        self.env.observations()
    }
    fn masks(&self) -> &[u8] {
        self.env.masks()
    }
    fn rewards(&self) -> &[f32] {
        &self.rewards
    }
    fn terminated(&self) -> &[bool] {
        self.env.terminated()
    }
    fn finished(&self) -> &[(usize, EpisodeMetrics)] {
        &self.finished
    }
    fn done(&self) -> bool {
        self.env.done()
    }
    fn env_steps(&self) -> u64 {
        self.env.world.step
    }
}
