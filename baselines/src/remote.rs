//! Episodes from a running `junction serve`, through the Rust client: one env, no autoreset,
//! each episode started by an explicit seeded reset (so the seeds match the in-process run).

use crate::source::{PopEnvs, Source};
use anyhow::{Context, Result};
use junction::env::{EnvSpec, EpisodeMetrics};
use junction::scenario::Scenario;
use junction_client::{Autoreset, Batch, Client, EnvSet, Episode, MakeOptions, ResetOptions};
use std::time::Duration;

/// How long connecting and the first `hello` may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// How long one request may take before the run fails.
const TIMEOUT: Duration = Duration::from_secs(30);

pub struct Remote {
    client: Client,
    envs: EnvSet,
    obs: Vec<f32>,
    mask: Vec<u8>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    active: Vec<bool>,
    finished: Vec<(usize, EpisodeMetrics)>,
    env_steps: u64,
    actions: Vec<i32>,
}

/// Connects to `endpoint` and makes one env of `scenario` (sent whole, as TOML).
pub fn connect(endpoint: &str, scenario: &Scenario) -> Result<Box<dyn Source>> {
    Ok(Box::new(Remote::connect(endpoint, scenario)?))
}

fn metrics(e: &Episode) -> Result<EpisodeMetrics> {
    let outcome = crate::log::parse_outcome(&e.outcome).context("in a reply from the server")?;
    Ok(EpisodeMetrics {
        outcome,
        min_distance: e.min_distance,
        braking_steps: e.braking_steps,
        ego_braking_steps: e.ego_braking_steps,
        decision_steps: e.decision_steps,
        time_to_go: e.time_to_go,
        delta_at_go: e.delta_at_go,
        episode_return: e.episode_return,
        env_steps: e.env_steps,
        cost: e.cost,
        // In term order; an older server sends none (zeros).
        costs: std::array::from_fn(|k| e.costs.get(k).copied().unwrap_or(0.0)),
    })
}

impl Remote {
    pub fn connect(endpoint: &str, scenario: &Scenario) -> Result<Self> {
        let mut client = Client::connect(endpoint, CONNECT_TIMEOUT)
            .with_context(|| format!("connecting to {endpoint}"))?;
        client.hello().with_context(|| format!("no answer from a junction server at {endpoint}"))?;
        client.set_timeout(TIMEOUT);
        let opts = MakeOptions::toml(scenario.to_toml()).num_envs(1).autoreset(Autoreset::Disabled);
        let envs = client.make(&opts).context("make")?;
        let n = envs.spec.agents.len();
        Ok(Self {
            client,
            envs,
            obs: Vec::new(),
            mask: Vec::new(),
            rewards: Vec::new(),
            terminated: Vec::new(),
            active: Vec::new(),
            finished: Vec::new(),
            env_steps: 0,
            actions: vec![0; n],
        })
    }

    fn take(&mut self, b: &Batch) -> Result<()> {
        self.obs.clear();
        self.obs.extend(b.observations().iter());
        self.mask.clear();
        self.mask.extend(b.masks().iter());
        self.rewards.clear();
        self.rewards.extend(b.rewards().iter());
        self.terminated.clear();
        self.terminated.extend(b.terminated().iter());
        self.active.clear();
        self.active.extend(b.active().iter());
        self.finished.clear();
        if let Some(info) = b.info(0) {
            for (i, a) in info.agents.iter().enumerate() {
                if let Some(e) = &a.episode {
                    let m = metrics(e)?;
                    self.env_steps = self.env_steps.max(m.env_steps);
                    self.finished.push((i, m));
                }
            }
        }
        Ok(())
    }
}

impl Source for Remote {
    fn spec(&self) -> &EnvSpec {
        &self.envs.spec
    }
    fn reset(&mut self, seed: u64) -> Result<()> {
        let b = self.client.reset(&self.envs, &ResetOptions::seed(seed)).context("reset")?;
        self.env_steps = 0;
        self.take(&b)
    }
    fn step(&mut self, actions: &[i64]) -> Result<()> {
        for (dst, &a) in self.actions.iter_mut().zip(actions) {
            *dst = a as i32;
        }
        let b = self.client.step(&self.envs, &self.actions).context("step")?;
        self.take(&b)
    }
    fn observations(&self) -> &[f32] {
        &self.obs
    }
    fn masks(&self) -> &[u8] {
        &self.mask
    }
    fn rewards(&self) -> &[f32] {
        &self.rewards
    }
    fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    fn finished(&self) -> &[(usize, EpisodeMetrics)] {
        &self.finished
    }
    fn done(&self) -> bool {
        self.active.iter().all(|&a| !a)
    }
    fn env_steps(&self) -> u64 {
        self.env_steps
    }
}

/// A population's envs as one handle of P envs on a running server: every population step is
/// one `step` request; net k's trials are started by resets of env k alone, with the net's
/// reward, z, density and margin as the reset's overrides (the handle is made from the nets'
/// common base scenario).
pub struct RemotePopulation {
    client: Client,
    envs: EnvSet,
    nets: Vec<RemoteNet>,
    overrides: Vec<junction_client::protocol::Overrides>,
    actions: Vec<i32>,
    /// Whether env k's episode is under way (a step is refused while any env's is over).
    running: Vec<bool>,
    /// The whole handle's masks of the last reply: a finished net's env plays an offered action.
    masks: Vec<u8>,
}

/// The seed of the episodes that keep a finished net's env stepping (their trials are never
/// looked at: a handle without autoreset refuses a step while one of its envs is over).
const PARKING_SEED: u64 = u64::MAX;

/// One env of a [`RemotePopulation`] as a [`Source`] to read (it is stepped by its population).
pub struct RemoteNet {
    spec: EnvSpec,
    obs: Vec<f32>,
    mask: Vec<u8>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    active: Vec<bool>,
    finished: Vec<(usize, EpisodeMetrics)>,
    env_steps: u64,
}

fn wire_overrides(o: &crate::scenario::Overrides) -> junction_client::protocol::Overrides {
    use junction_client::Value;
    let mut w = junction_client::protocol::Overrides::new();
    if let Some(r) = o.reward {
        let name = match r {
            junction::scenario::RewardKind::Braking => "braking",
            junction::scenario::RewardKind::Margin => "margin",
        };
        w.insert("reward".into(), Value::Str(name.into()));
    }
    for (k, v) in [("z", o.z), ("density", o.density), ("margin", o.margin)] {
        if let Some(v) = v {
            w.insert(k.into(), Value::Float(v));
        }
    }
    w
}

impl RemotePopulation {
    /// Makes one handle of `overrides.len()` envs of `base` (the nets' scenario before their
    /// overrides) on the server at `endpoint`.
    pub fn connect(
        endpoint: &str,
        base: &Scenario,
        overrides: &[crate::scenario::Overrides],
    ) -> Result<Self> {
        let mut client = Client::connect(endpoint, CONNECT_TIMEOUT)
            .with_context(|| format!("connecting to {endpoint}"))?;
        client.hello().with_context(|| format!("no answer from a junction server at {endpoint}"))?;
        client.set_timeout(TIMEOUT);
        let p = overrides.len();
        let opts = MakeOptions::toml(base.to_toml()).num_envs(p as u32).autoreset(Autoreset::Disabled);
        let envs = client.make(&opts).context("make")?;
        let n = envs.spec.agents.len();
        let net = RemoteNet {
            spec: envs.spec.clone(),
            obs: Vec::new(),
            mask: Vec::new(),
            rewards: Vec::new(),
            terminated: Vec::new(),
            active: vec![false; n],
            finished: Vec::new(),
            env_steps: 0,
        };
        Ok(Self {
            client,
            nets: (0..p).map(|_| net.clone_empty()).collect(),
            overrides: overrides.iter().map(wire_overrides).collect(),
            actions: vec![0; p * n],
            running: vec![false; p],
            masks: Vec::new(),
            envs,
        })
    }

    /// Copies env `e`'s rows of `b` into net `e`'s view.
    fn take(&mut self, b: &Batch, e: usize) -> Result<()> {
        let net = &mut self.nets[e];
        let (obs, mask) = (b.observations(), b.masks());
        net.obs.clear();
        net.obs.extend(obs.index_axis(junction_client::ndarray::Axis(0), e).iter());
        net.mask.clear();
        net.mask.extend(mask.index_axis(junction_client::ndarray::Axis(0), e).iter());
        net.rewards.clear();
        net.rewards.extend(b.rewards().row(e).iter());
        net.terminated.clear();
        net.terminated.extend(b.terminated().row(e).iter());
        net.active.clear();
        net.active.extend(b.active().row(e).iter());
        net.finished.clear();
        if let Some(info) = b.info(e) {
            for (i, a) in info.agents.iter().enumerate() {
                if let Some(ep) = &a.episode {
                    let m = metrics(ep)?;
                    net.env_steps = net.env_steps.max(m.env_steps);
                    net.finished.push((i, m));
                }
            }
        }
        Ok(())
    }
}

impl RemoteNet {
    fn clone_empty(&self) -> Self {
        Self {
            spec: self.spec.clone(),
            obs: Vec::new(),
            mask: Vec::new(),
            rewards: Vec::new(),
            terminated: Vec::new(),
            active: self.active.clone(),
            finished: Vec::new(),
            env_steps: 0,
        }
    }
}

impl PopEnvs for RemotePopulation {
    fn nets(&self) -> usize {
        self.nets.len()
    }
    fn net(&self, k: usize) -> &dyn Source {
        &self.nets[k]
    }
    fn reset(&mut self, k: usize, seed: u64) -> Result<()> {
        let opts =
            ResetOptions::seeds(vec![seed]).only(vec![k as u32]).with_options(self.overrides[k].clone());
        let b = self.client.reset(&self.envs, &opts).context("reset")?;
        self.masks.clear();
        self.masks.extend(b.masks().iter());
        self.nets[k].env_steps = 0;
        self.running[k] = true;
        self.take(&b, k)
    }
    fn step(&mut self, actions: &[&[i64]], active: &[bool]) -> Result<()> {
        let n = self.envs.spec.agents.len();
        for (k, a) in actions.iter().enumerate() {
            for (dst, &x) in self.actions[k * n..(k + 1) * n].iter_mut().zip(a.iter()) {
                *dst = x as i32;
            }
        }
        let parked: Vec<u32> = (0..self.nets.len()).filter(|&k| !self.running[k]).map(|k| k as u32).collect();
        if !parked.is_empty() {
            let seeds = vec![PARKING_SEED; parked.len()];
            self.client
                .reset(&self.envs, &ResetOptions::seeds(seeds).only(parked.clone()))
                .context("reset")?;
            parked.iter().for_each(|&k| self.running[k as usize] = true);
        }
        let b = self.client.step(&self.envs, &self.actions).context("step")?;
        let live = b.active();
        for (k, &on) in active.iter().enumerate() {
            self.running[k] = live.row(k).iter().any(|&a| a);
            if on {
                self.take(&b, k)?;
            }
        }
        Ok(())
    }
}

impl Source for RemoteNet {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, _seed: u64) -> Result<()> {
        anyhow::bail!("a population's env is reset through its RemotePopulation")
    }
    fn step(&mut self, _actions: &[i64]) -> Result<()> {
        anyhow::bail!("a population's env is stepped through its RemotePopulation")
    }
    fn observations(&self) -> &[f32] {
        &self.obs
    }
    fn masks(&self) -> &[u8] {
        &self.mask
    }
    fn rewards(&self) -> &[f32] {
        &self.rewards
    }
    fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    fn finished(&self) -> &[(usize, EpisodeMetrics)] {
        &self.finished
    }
    fn done(&self) -> bool {
        self.active.iter().all(|&a| !a)
    }
    fn env_steps(&self) -> u64 {
        self.env_steps
    }
}
