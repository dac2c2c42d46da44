//! Episodes from a running `junction serve`, through the Rust client: one env, no autoreset,
//! each episode started by an explicit seeded reset (so the seeds match the in-process run).

use crate::source::Source;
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
