//! The DQN agent: online and target nets, RMSProp, masked ε-greedy acting and the masked
//! (Double) DQN target.

use crate::config::DqnConfig;
use crate::layout::ObsLayout;
use crate::net::QNet;
use crate::optim::RmsProp;
use crate::replay::Batch;
use anyhow::{Context, Result};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use tch::nn::{self, Module};
use tch::{Device, Kind, Reduction, Tensor};

/// The offered action with the largest Q (the lowest index among ties); 0 (wait) when nothing
/// is offered.
pub fn masked_argmax(q: &[f32], mask: &[u8]) -> usize {
    let mut best: Option<(usize, f32)> = None;
    for (a, (&v, &m)) in q.iter().zip(mask).enumerate() {
        if m != 0 && best.is_none_or(|(_, b)| v > b) {
            best = Some((a, v));
        }
    }
    best.map_or(0, |(a, _)| a)
}

/// ε-greedy over the offered actions only: with probability ε uniform among them, otherwise
/// the masked argmax of `q()` (called only then). Draws one uniform number per call, and one
/// more when exploring, so a run's rng stream does not depend on the Q values.
pub fn epsilon_greedy(
    q: impl FnOnce() -> Vec<f32>,
    mask: &[u8],
    epsilon: f64,
    rng: &mut ChaCha8Rng,
) -> usize {
    match explore_or_greedy(mask, epsilon, rng) {
        Some(a) => a,
        None => masked_argmax(&q(), mask),
    }
}

/// The rng half of [`epsilon_greedy`]: `Some(action)` when the choice is made without Q (an
/// exploring step, or nothing offered), `None` when the masked argmax of Q decides. A
/// population draws every net's half first and then computes all nets' Q in one forward.
pub fn explore_or_greedy(mask: &[u8], epsilon: f64, rng: &mut ChaCha8Rng) -> Option<usize> {
    let explore = rng.random::<f64>() < epsilon;
    let offered = mask.iter().filter(|&&m| m != 0).count();
    if offered == 0 {
        return Some(0);
    }
    if explore {
        let pick = rng.random_range(0..offered);
        return Some(mask.iter().enumerate().filter(|(_, &m)| m != 0).nth(pick).map_or(0, |(a, _)| a));
    }
    None
}

/// The bootstrap target r + γ·max_{a' offered} Q(s', a') for a batch ([B, A], or a population's
/// [P, B, A]: actions are always the last dimension).
///
/// Masked actions get −∞ before the maximum. With `next_online` (Double DQN) the online Q picks
/// a' and `next_target` values it; without, the target's own masked maximum is taken. A terminal
/// row, or one with nothing offered, bootstraps nothing.
pub fn td_target(
    next_target: &Tensor,
    next_online: Option<&Tensor>,
    next_mask: &Tensor,
    reward: &Tensor,
    terminal: &Tensor,
    gamma: f64,
) -> Tensor {
    let blocked = next_mask.logical_not();
    let chooser = next_online.unwrap_or(next_target).masked_fill(&blocked, f64::NEG_INFINITY);
    let value = match next_online {
        Some(_) => next_target.gather(-1, &chooser.argmax(-1, true), false).squeeze_dim(-1),
        None => chooser.max_dim(-1, false).0,
    };
    let nothing = next_mask.any_dim(-1, false).logical_not().logical_or(terminal);
    reward + value.masked_fill(&nothing, 0.0) * gamma
}

pub struct Agent {
    pub config: DqnConfig,
    pub layout: ObsLayout,
    vs: nn::VarStore,
    target_vs: nn::VarStore,
    q: QNet,
    target: QNet,
    opt: RmsProp,
    /// Gradient steps taken (the target is copied every `dqn.target_update` of them).
    pub gradient_steps: u64,
}

/// File names of a checkpoint's weights inside its directory.
pub const ONLINE_FILE: &str = "online.ot";
pub const TARGET_FILE: &str = "target.ot";
pub const OPTIM_FILE: &str = "optim.ot";

/// Torch's rng is global: seeding it and drawing from it happen under this process-wide lock, so
/// that two threads making nets at once never draw from each other's sequence.
fn torch_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
    TORCH_RNG.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A fresh net initialised from torch's global rng seeded with `seed`, as [`Agent::new`]
/// initialises its online net (under the same lock).
pub fn init_net(config: &DqnConfig, layout: ObsLayout, seed: u64) -> Result<(nn::VarStore, QNet)> {
    let _held = torch_rng_lock();
    seeded_net(config, layout, seed)
}

fn seeded_net(config: &DqnConfig, layout: ObsLayout, seed: u64) -> Result<(nn::VarStore, QNet)> {
    tch::manual_seed(seed as i64);
    let vs = nn::VarStore::new(Device::Cpu);
    let q = QNet::new(&vs.root(), &config.net, layout)?;
    Ok((vs, q))
}

impl Agent {
    /// Fresh nets, initialised from torch's global rng seeded with `seed`, with the target
    /// equal to the online net. Seeding and initialising hold one process-wide lock: torch's
    /// rng is global, and two agents made at once on two threads (tests, embedding trainers)
    /// would otherwise draw from each other's sequence.
    pub fn new(config: DqnConfig, layout: ObsLayout, seed: u64) -> Result<Self> {
        // The target's initialisation draws from torch's rng too: all of it under the lock.
        let _held = torch_rng_lock();
        let (vs, q) = seeded_net(&config, layout, seed)?;
        let mut target_vs = nn::VarStore::new(Device::Cpu);
        let target = QNet::new(&target_vs.root(), &config.net, layout)?;
        target_vs.copy(&vs)?;
        target_vs.freeze();
        let opt = RmsProp::new(&vs, config.optim);
        Ok(Self { config, layout, vs, target_vs, q, target, opt, gradient_steps: 0 })
    }

    /// Q values of a batch of observations [B, obs_len] (no gradient).
    pub fn q_batch(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.q.forward(obs))
    }

    /// Q values of one observation.
    pub fn q_values(&self, obs: &[f32]) -> Vec<f32> {
        let x = Tensor::from_slice(obs).view([1, obs.len() as i64]);
        Vec::<f32>::try_from(self.q_batch(&x).view([-1])).unwrap_or_default()
    }

    /// The greedy offered action.
    pub fn greedy(&self, obs: &[f32], mask: &[u8]) -> usize {
        masked_argmax(&self.q_values(obs), mask)
    }

    /// ε-greedy over the offered actions.
    pub fn act(&self, obs: &[f32], mask: &[u8], epsilon: f64, rng: &mut ChaCha8Rng) -> usize {
        epsilon_greedy(|| self.q_values(obs), mask, epsilon, rng)
    }

    /// One gradient step on `batch`; returns the Huber loss. Copies the online net into the
    /// target every `dqn.target_update` steps.
    pub fn learn(&mut self, b: &Batch) -> f64 {
        let d = self.config.dqn;
        let target = tch::no_grad(|| {
            let next_t = self.target.forward(&b.next_obs);
            let next_o = d.double.then(|| self.q.forward(&b.next_obs));
            td_target(&next_t, next_o.as_ref(), &b.next_mask, &b.reward, &b.terminal, d.gamma)
        });
        let q_all = self.q.forward(&b.obs);
        let q = q_all.gather(1, &b.action.unsqueeze(1), false).squeeze_dim(1);
        let loss = q.huber_loss(&target.to_kind(Kind::Float), Reduction::Mean, d.huber_delta);
        self.opt.zero_grad();
        loss.backward();
        self.opt.step();
        self.gradient_steps += 1;
        if self.gradient_steps.is_multiple_of(d.target_update) {
            self.sync_target();
        }
        f64::try_from(&loss).unwrap_or(f64::NAN)
    }

    /// Hard update: target ← online.
    pub fn sync_target(&mut self) {
        self.target_vs.copy(&self.vs).expect("online and target nets have the same variables");
    }

    /// Writes both nets' weights and the optimiser's state into `dir`.
    pub fn save_weights(&self, dir: &Path) -> Result<()> {
        for (vs, name) in [(&self.vs, ONLINE_FILE), (&self.target_vs, TARGET_FILE)] {
            let tmp = dir.join(format!("{name}.tmp"));
            vs.save(&tmp).with_context(|| format!("saving {}", tmp.display()))?;
            std::fs::rename(&tmp, dir.join(name))?;
        }
        let tmp = dir.join(format!("{OPTIM_FILE}.tmp"));
        self.opt.save(&tmp)?;
        std::fs::rename(&tmp, dir.join(OPTIM_FILE))?;
        Ok(())
    }

    /// Reads the weights from `dir` (the target is the online net when its file is absent), and
    /// the optimiser's state when it is there.
    pub fn load_weights(&mut self, dir: &Path) -> Result<()> {
        let optim = dir.join(OPTIM_FILE);
        if optim.exists() {
            self.opt.load(&optim)?;
        }
        let online = dir.join(ONLINE_FILE);
        self.vs.load(&online).with_context(|| format!("loading {}", online.display()))?;
        let target = dir.join(TARGET_FILE);
        if target.exists() {
            self.target_vs.load(&target).with_context(|| format!("loading {}", target.display()))?;
        } else {
            self.sync_target();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn masked_argmax_ignores_masked_actions() {
        assert_eq!(masked_argmax(&[5.0, 9.0, 1.0, 2.0], &[1, 0, 1, 1]), 0);
        assert_eq!(masked_argmax(&[5.0, 9.0, 1.0, 7.0], &[0, 0, 1, 1]), 3);
        assert_eq!(masked_argmax(&[f32::NEG_INFINITY, 0.0, 0.0, 0.0], &[1, 0, 0, 0]), 0);
        assert_eq!(masked_argmax(&[1.0, 2.0], &[0, 0]), 0, "nothing offered: wait");
        assert_eq!(masked_argmax(&[3.0, 3.0, 3.0], &[0, 1, 1]), 1, "ties: the lowest index");
    }

    #[test]
    fn epsilon_greedy_never_picks_a_masked_action() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut picked = [0u32; 4];
        for trial in 0..20_000 {
            let mut mask = [0u8; 4];
            for m in &mut mask {
                *m = rng.random_bool(0.5) as u8;
            }
            if trial % 3 == 0 {
                mask[0] = 1; // as the env does: wait is offered while waiting
            }
            let q: Vec<f32> = (0..4).map(|_| rng.random_range(-10.0..10.0)).collect();
            let eps = [0.0, 0.3, 1.0][trial % 3];
            let a = epsilon_greedy(|| q.clone(), &mask, eps, &mut rng);
            if mask.iter().all(|&m| m == 0) {
                assert_eq!(a, 0, "nothing offered gives wait");
            } else {
                assert_eq!(mask[a], 1, "picked masked action {a} under mask {mask:?}");
                picked[a] += 1;
            }
        }
        assert!(picked.iter().all(|&c| c > 1000), "every action is explored: {picked:?}");
    }

    #[test]
    fn greedy_step_does_not_ask_for_q_when_exploring() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let a = epsilon_greedy(|| panic!("Q asked for at ε = 1"), &[0, 1, 0, 1], 1.0, &mut rng);
        assert!(a == 1 || a == 3);
    }

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).view(shape)
    }

    #[test]
    fn masked_target_ignores_masked_actions() {
        // Row 0: the masked action 3 has by far the largest Q; the best offered is 2.0.
        // Row 1: only wait offered. Row 2: terminal. Row 3: nothing offered (bootstraps 0).
        let next_target = t(
            &[1.0, 2.0, 0.5, 100.0, 3.0, 50.0, 50.0, 50.0, 9.0, 9.0, 9.0, 9.0, 7.0, 7.0, 7.0, 7.0],
            &[4, 4],
        );
        let mask = Tensor::from_slice(&[
            true, true, true, false, true, false, false, false, true, true, true, true, false, false, false,
            false,
        ])
        .view([4, 4]);
        let reward = Tensor::from_slice(&[0.0f32, 1.0, 0.5, -1.0]);
        let terminal = Tensor::from_slice(&[false, false, true, false]);
        let plain = td_target(&next_target, None, &mask, &reward, &terminal, 0.5);
        assert_eq!(Vec::<f32>::try_from(&plain).unwrap(), vec![1.0, 2.5, 0.5, -1.0]);
        // Double DQN: the online net prefers masked action 3 in row 0 and action 2 among the
        // offered ones; the target values action 2 (0.5).
        let online = t(
            &[0.0, 1.0, 5.0, 1000.0, 1.0, 99.0, 99.0, 99.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            &[4, 4],
        );
        let double = td_target(&next_target, Some(&online), &mask, &reward, &terminal, 0.5);
        assert_eq!(Vec::<f32>::try_from(&double).unwrap(), vec![0.25, 2.5, 0.5, -1.0]);
    }
}

#[cfg(test)]
mod seeding {
    use super::*;
    use junction::env::Env;
    use junction::scenario::Scenario;

    /// Agents made at once on two threads get the weights of their own seed: torch's global
    /// rng is seeded and drawn from under one lock.
    #[test]
    fn agents_made_on_two_threads_get_their_own_seeds_weights() {
        tch::set_num_threads(1);
        let env = Env::new(Scenario::load("t-junction-left").unwrap()).unwrap();
        let layout = ObsLayout::from_spec(env.spec()).unwrap();
        let obs: Vec<f32> = (0..layout.obs_len).map(|i| (i % 7) as f32 * 0.1).collect();
        let config = DqnConfig::reference();
        let alone = |seed| Agent::new(config.clone(), layout, seed).unwrap().q_values(&obs);
        let want = [alone(1), alone(2)];
        assert_ne!(want[0], want[1]);
        std::thread::scope(|s| {
            for (seed, want) in [(1, &want[0]), (2, &want[1])] {
                let (config, obs) = (&config, &obs);
                s.spawn(move || {
                    for _ in 0..40 {
                        let got = Agent::new(config.clone(), layout, seed).unwrap().q_values(obs);
                        assert_eq!(&got, want, "seed {seed}");
                    }
                });
            }
        });
    }
}
