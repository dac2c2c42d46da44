//! One batch of envs over several servers: [`Spread`] makes a handle on each server for a
//! contiguous block of envs (env `i` is on the server whose block holds it), sends every
//! block's step before waiting for any reply (all servers step at once), and seeds the blocks
//! so that env `i` gets exactly the seeds, and so the trajectory, it would get on one server
//! holding all the envs. Built on [`Client`]'s public calls only.
//!
//! ```no_run
//! use junction_client::spread::Spread;
//! use junction_client::{MakeOptions, ResetOptions};
//! use std::time::Duration;
//!
//! let endpoints = ["tcp://10.0.0.2:5555", "tcp://10.0.0.3:5555"];
//! let mut spread = Spread::make(&endpoints, Duration::from_secs(5), &MakeOptions::builtin("t-junction-left").num_envs(512))?;
//! let mut step = spread.reset(&ResetOptions::seed(7))?;
//! let wait = vec![0; spread.action_count()];
//! for _ in 0..10 {
//!     step = spread.step(&wait)?;
//! }
//! println!("{} envs, env 300's reward {}", step.num_envs(), step.rewards()[[300, 0]]);
//! # Ok::<(), junction_client::Error>(())
//! ```

use crate::{Batch, Client, EnvSet, Error, ErrorCode, MakeOptions, ResetOptions, Result};
use ndarray::{concatenate, Array2, Array3, ArrayView2, Axis};
use std::time::Duration;

/// (first env, number of envs) of each of `servers` contiguous blocks of `num_envs` envs; the
/// first `num_envs % servers` blocks hold one env more.
pub fn blocks(num_envs: u32, servers: usize) -> Vec<(u32, u32)> {
    let s = servers.max(1) as u32;
    let (base, extra) = (num_envs / s, num_envs % s);
    let mut first = 0;
    (0..s)
        .map(|b| {
            let n = base + u32::from(b < extra);
            let block = (first, n);
            first += n;
            block
        })
        .collect()
}

/// A request the spread refuses before sending anything, with the code one server would give.
fn refused(code: ErrorCode, message: String) -> Error {
    Error::Server { code, message }
}

/// A client, its handle and where its block starts.
struct Part {
    client: Client,
    envs: EnvSet,
    first: u32,
}

/// Envs spread over several servers in contiguous blocks (see the module doc).
pub struct Spread {
    parts: Vec<Part>,
    num_envs: u32,
}

/// The replies of one reset or step, one [`Batch`] per server in block order, addressed by
/// the env's index in the whole spread.
#[derive(Debug, Clone)]
pub struct SpreadBatch {
    batches: Vec<Batch>,
    firsts: Vec<usize>,
    num_envs: usize,
}

impl Spread {
    /// Connects to every endpoint and makes `opts.num_envs` envs in contiguous blocks. Each
    /// block's handle starts its seed sequence where one server's would for its first env, so
    /// envs that continue their own sequence (reset without seeds) match one server too.
    pub fn make(endpoints: &[&str], timeout: Duration, opts: &MakeOptions) -> Result<Self> {
        if endpoints.is_empty() {
            return Err(refused(ErrorCode::Malformed, "a spread needs at least one endpoint".into()));
        }
        if (opts.num_envs as usize) < endpoints.len() {
            return Err(refused(
                ErrorCode::Malformed,
                format!("{} envs are fewer than the {} servers", opts.num_envs, endpoints.len()),
            ));
        }
        let mut parts: Vec<Part> = Vec::with_capacity(endpoints.len());
        for (ep, (first, n)) in endpoints.iter().zip(blocks(opts.num_envs, endpoints.len())) {
            let mut client = Client::connect(ep, timeout)?;
            let block = opts.clone().num_envs(n).seed(opts.seed.wrapping_add(first as u64));
            let envs = client.make(&block)?;
            if let Some(p) = parts.first() {
                if p.envs.spec != envs.spec {
                    return Err(refused(ErrorCode::Malformed, format!(
                        "{ep} declares another spec than {}: every server must run the same scenario and version",
                        endpoints[0]
                    )));
                }
            }
            parts.push(Part { client, envs, first });
        }
        Ok(Self { parts, num_envs: opts.num_envs })
    }

    /// Envs over all the servers.
    pub fn num_envs(&self) -> usize {
        self.num_envs as usize
    }

    /// Actions a step takes: one per env and agent, env-major.
    pub fn action_count(&self) -> usize {
        self.num_envs as usize * self.parts[0].envs.spec.agents.len()
    }

    /// The spec every server declared.
    pub fn spec(&self) -> &crate::EnvSpec {
        &self.parts[0].envs.spec
    }

    /// Resets the envs (all, or `opts.envs`, numbered over the whole spread) with the seeds one
    /// server would give them: `seed + i` for env `i`, or `opts.seeds`.
    pub fn reset(&mut self, opts: &ResetOptions) -> Result<SpreadBatch> {
        let n = self.num_envs;
        let mut batches = Vec::with_capacity(self.parts.len());
        // Explicit per-env seeds, split by block; without any, every env continues its own.
        let seeds: Option<Vec<u64>> = match (&opts.seeds, opts.seed) {
            (Some(s), _) => Some(s.clone()),
            (None, Some(base)) => Some(match &opts.envs {
                Some(envs) => envs.iter().map(|&e| base.wrapping_add(e as u64)).collect(),
                None => (0..n).map(|e| base.wrapping_add(e as u64)).collect(),
            }),
            (None, None) => None,
        };
        let chosen: Vec<u32> = opts.envs.clone().unwrap_or_else(|| (0..n).collect());
        if let Some(s) = &seeds {
            if s.len() != chosen.len() {
                return Err(refused(
                    ErrorCode::Malformed,
                    format!("{} seeds for {} envs", s.len(), chosen.len()),
                ));
            }
        }
        if let Some(bad) = chosen.iter().find(|&&e| e >= n) {
            return Err(refused(ErrorCode::Malformed, format!("env {bad} is outside the {n} envs")));
        }
        for part in &mut self.parts {
            let (first, m) = (part.first, part.envs.num_envs);
            let mine: Vec<usize> =
                (0..chosen.len()).filter(|&k| chosen[k] >= first && chosen[k] < first + m).collect();
            let mut o = ResetOptions { seed: None, seeds: None, options: opts.options.clone(), envs: None };
            if opts.envs.is_some() {
                if mine.is_empty() {
                    // Nothing to reset here: an empty `envs` reports the block unchanged.
                    o.envs = Some(Vec::new());
                } else {
                    o.envs = Some(mine.iter().map(|&k| chosen[k] - first).collect());
                }
            }
            if let Some(s) = &seeds {
                o.seeds = Some(mine.iter().map(|&k| s[k]).collect());
            }
            batches.push(part.client.reset(&part.envs, &o)?);
        }
        Ok(self.joined(batches))
    }

    /// One step of every env on every server: all blocks are sent, then all are collected.
    /// A server's refusal is returned after every other reply has been collected.
    pub fn step(&mut self, actions: &[i32]) -> Result<SpreadBatch> {
        if actions.len() != self.action_count() {
            return Err(refused(
                ErrorCode::BadAction,
                format!(
                    "expected {} actions ({} envs × {} agents), got {}",
                    self.action_count(),
                    self.num_envs,
                    self.parts[0].envs.spec.agents.len(),
                    actions.len()
                ),
            ));
        }
        let na = self.parts[0].envs.spec.agents.len();
        let mut pending = Vec::with_capacity(self.parts.len());
        for part in &mut self.parts {
            let (a, b) = (part.first as usize * na, (part.first + part.envs.num_envs) as usize * na);
            pending.push(part.client.step_async(&part.envs, &actions[a..b]));
        }
        let mut batches = Vec::with_capacity(self.parts.len());
        let mut error = None;
        for (part, sent) in self.parts.iter_mut().zip(pending) {
            match sent.and_then(|p| part.client.step_wait(p)) {
                Ok(b) => batches.push(b),
                Err(e) => error = error.or(Some(e)),
            }
        }
        match error {
            Some(e) => Err(e),
            None => Ok(self.joined(batches)),
        }
    }

    /// A frame of env `env` (numbered over the whole spread).
    pub fn render(&mut self, env: u32, size: Option<(u32, u32)>) -> Result<crate::Frame> {
        let part = self
            .parts
            .iter_mut()
            .find(|p| env >= p.first && env < p.first + p.envs.num_envs)
            .ok_or_else(|| refused(ErrorCode::Malformed, format!("env {env} is outside the spread")))?;
        let local = env - part.first;
        part.client.render(&part.envs, local, size)
    }

    /// Frees every server's handle.
    pub fn close(self) -> Result<()> {
        let mut first_error = None;
        for mut part in self.parts {
            if let Err(e) = part.client.close(part.envs) {
                first_error = first_error.or(Some(e));
            }
        }
        first_error.map_or(Ok(()), Err)
    }

    fn joined(&self, batches: Vec<Batch>) -> SpreadBatch {
        SpreadBatch {
            firsts: self.parts.iter().map(|p| p.first as usize).collect(),
            num_envs: self.num_envs as usize,
            batches,
        }
    }
}

impl SpreadBatch {
    /// Envs over all the servers' batches.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// Each server's batch, in block order.
    pub fn batches(&self) -> &[Batch] {
        &self.batches
    }

    /// The batch holding env `env` and the env's index in it.
    pub fn locate(&self, env: usize) -> (&Batch, usize) {
        let b = self.firsts.partition_point(|&f| f <= env) - 1;
        (&self.batches[b], env - self.firsts[b])
    }

    /// `[num_envs, num_agents, obs_len]`, joined from the blocks (a copy).
    pub fn observations(&self) -> Array3<f32> {
        let views: Vec<_> = self.batches.iter().map(|b| b.observations()).collect();
        concatenate(Axis(0), &views).expect("blocks of one spec")
    }

    /// `[num_envs, num_agents, n_actions]` masks, joined (a copy).
    pub fn masks(&self) -> Array3<u8> {
        let views: Vec<_> = self.batches.iter().map(|b| b.masks()).collect();
        concatenate(Axis(0), &views).expect("blocks of one spec")
    }

    fn joined2<T: Clone>(&self, f: impl Fn(&Batch) -> ArrayView2<'_, T>) -> Array2<T> {
        let views: Vec<ArrayView2<'_, T>> = self.batches.iter().map(f).collect();
        concatenate(Axis(0), &views).expect("blocks of one spec")
    }

    /// `[num_envs, num_agents]` rewards, joined (a copy).
    pub fn rewards(&self) -> Array2<f32> {
        self.joined2(|b| b.rewards())
    }
    /// `[num_envs, num_agents]` terminated flags, joined (a copy).
    pub fn terminated(&self) -> Array2<bool> {
        self.joined2(|b| b.terminated())
    }
    /// `[num_envs, num_agents]` truncated flags, joined (a copy).
    pub fn truncated(&self) -> Array2<bool> {
        self.joined2(|b| b.truncated())
    }
    /// `[num_envs, num_agents]` flags of agents still in their trial, joined (a copy).
    pub fn active(&self) -> Array2<bool> {
        self.joined2(|b| b.active())
    }

    /// Env `env`'s info (its `env` field is its index on its own server), if it has one.
    pub fn info(&self, env: usize) -> Option<&crate::EnvInfo> {
        let (b, local) = self.locate(env);
        b.info(local)
    }
}
