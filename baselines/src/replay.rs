//! The replay buffer: a preallocated ring of transitions, sampled uniformly with a seeded rng.

use anyhow::{bail, Context, Result};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;
use tch::Tensor;

const MAGIC: &[u8; 8] = b"JBREPLAY";
const VERSION: u64 = 1;

/// One decision's transition: the next-state mask is kept so the bootstrap target can take
/// its maximum over the offered actions only.
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a> {
    pub obs: &'a [f32],
    pub action: usize,
    /// Reward summed from this decision to the next (or to the trial's end).
    pub reward: f32,
    pub next_obs: &'a [f32],
    /// 1 = offered in the next state (all 0 when terminal).
    pub next_mask: &'a [u8],
    pub terminal: bool,
}

/// A sampled minibatch as tensors ([B, …], or [k, B, …] for k nets of a population).
#[derive(Debug)]
pub struct Batch {
    /// [B, obs_len] f32
    pub obs: Tensor,
    /// [B] i64
    pub action: Tensor,
    /// [B] f32
    pub reward: Tensor,
    /// [B, obs_len] f32
    pub next_obs: Tensor,
    /// [B, n_actions] bool
    pub next_mask: Tensor,
    /// [B] bool
    pub terminal: Tensor,
}

pub struct Replay {
    capacity: usize,
    obs_len: usize,
    n_actions: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<i64>,
    reward: Vec<f32>,
    next_mask: Vec<bool>,
    terminal: Vec<bool>,
}

impl Replay {
    pub fn new(capacity: usize, obs_len: usize, n_actions: usize) -> Self {
        Self {
            capacity,
            obs_len,
            n_actions,
            len: 0,
            next: 0,
            obs: vec![0.0; capacity * obs_len],
            next_obs: vec![0.0; capacity * obs_len],
            action: vec![0; capacity],
            reward: vec![0.0; capacity],
            next_mask: vec![false; capacity * n_actions],
            terminal: vec![false; capacity],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Stores `t`, overwriting the oldest transition once full.
    pub fn push(&mut self, t: &Transition) {
        let (i, l, a) = (self.next, self.obs_len, self.n_actions);
        assert_eq!(t.obs.len(), l, "observation length");
        assert_eq!(t.next_obs.len(), l, "next observation length");
        assert_eq!(t.next_mask.len(), a, "mask length");
        self.obs[i * l..(i + 1) * l].copy_from_slice(t.obs);
        self.next_obs[i * l..(i + 1) * l].copy_from_slice(t.next_obs);
        self.action[i] = t.action as i64;
        self.reward[i] = t.reward;
        for (dst, &m) in self.next_mask[i * a..(i + 1) * a].iter_mut().zip(t.next_mask) {
            *dst = m != 0 && !t.terminal;
        }
        self.terminal[i] = t.terminal;
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// `n` transitions drawn uniformly with replacement.
    pub fn sample(&self, n: usize, rng: &mut ChaCha8Rng) -> Batch {
        let mut buf = BatchBuf::default();
        self.sample_into(n, rng, &mut buf);
        buf.tensors(1, n, self.obs_len, self.n_actions).squeeze_population()
    }

    /// Appends `n` transitions drawn uniformly with replacement to `buf` (the same draws as
    /// [`Replay::sample`]): a population appends every learning net's batch, then makes one
    /// set of tensors.
    pub fn sample_into(&self, n: usize, rng: &mut ChaCha8Rng, buf: &mut BatchBuf) {
        assert!(self.len > 0, "sampling an empty replay");
        let (l, a) = (self.obs_len, self.n_actions);
        for _ in 0..n {
            let i = rng.random_range(0..self.len);
            buf.obs.extend_from_slice(&self.obs[i * l..(i + 1) * l]);
            buf.next_obs.extend_from_slice(&self.next_obs[i * l..(i + 1) * l]);
            buf.action.push(self.action[i]);
            buf.reward.push(self.reward[i]);
            buf.next_mask.extend_from_slice(&self.next_mask[i * a..(i + 1) * a]);
            buf.terminal.push(self.terminal[i]);
        }
    }

    /// Bytes held by the buffer's arrays (its capacity, not its fill).
    pub fn bytes(&self) -> usize {
        let (c, l, a) = (self.capacity, self.obs_len, self.n_actions);
        c * (2 * l * 4 + 8 + 4 + a + 1)
    }
}

/// Sampled transitions gathered on the host, several nets' batches one after another.
#[derive(Debug, Default)]
pub struct BatchBuf {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<i64>,
    reward: Vec<f32>,
    next_mask: Vec<bool>,
    terminal: Vec<bool>,
}

impl BatchBuf {
    pub fn clear(&mut self) {
        self.obs.clear();
        self.next_obs.clear();
        self.action.clear();
        self.reward.clear();
        self.next_mask.clear();
        self.terminal.clear();
    }

    /// Appends another buffer's rows.
    pub fn extend(&mut self, other: &BatchBuf) {
        self.obs.extend_from_slice(&other.obs);
        self.next_obs.extend_from_slice(&other.next_obs);
        self.action.extend_from_slice(&other.action);
        self.reward.extend_from_slice(&other.reward);
        self.next_mask.extend_from_slice(&other.next_mask);
        self.terminal.extend_from_slice(&other.terminal);
    }

    /// The gathered rows as [k, n, …] tensors (k nets' batches of n).
    pub fn tensors(&self, k: usize, n: usize, obs_len: usize, n_actions: usize) -> Batch {
        let (k, n, l, a) = (k as i64, n as i64, obs_len as i64, n_actions as i64);
        Batch {
            obs: Tensor::from_slice(&self.obs).view([k, n, l]),
            action: Tensor::from_slice(&self.action).view([k, n]),
            reward: Tensor::from_slice(&self.reward).view([k, n]),
            next_obs: Tensor::from_slice(&self.next_obs).view([k, n, l]),
            next_mask: Tensor::from_slice(&self.next_mask).view([k, n, a]),
            terminal: Tensor::from_slice(&self.terminal).view([k, n]),
        }
    }
}

impl Batch {
    /// A one-net [1, n, …] batch as [n, …].
    fn squeeze_population(self) -> Batch {
        Batch {
            obs: self.obs.squeeze_dim(0),
            action: self.action.squeeze_dim(0),
            reward: self.reward.squeeze_dim(0),
            next_obs: self.next_obs.squeeze_dim(0),
            next_mask: self.next_mask.squeeze_dim(0),
            terminal: self.terminal.squeeze_dim(0),
        }
    }
}

/// Binary persistence (little-endian), so `train --resume` keeps the experience it had.
impl Replay {
    pub fn save(&self, path: &Path) -> Result<()> {
        let tmp = path.with_extension("tmp");
        let mut w = BufWriter::new(
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?,
        );
        w.write_all(MAGIC)?;
        for v in [
            VERSION,
            self.capacity as u64,
            self.obs_len as u64,
            self.n_actions as u64,
            self.len as u64,
            self.next as u64,
        ] {
            w.write_all(&v.to_le_bytes())?;
        }
        let n = self.len;
        let (l, a) = (self.obs_len, self.n_actions);
        for x in self.obs[..n * l].iter().chain(&self.next_obs[..n * l]).chain(&self.reward[..n]) {
            w.write_all(&x.to_le_bytes())?;
        }
        for x in &self.action[..n] {
            w.write_all(&x.to_le_bytes())?;
        }
        let flags: Vec<u8> =
            self.next_mask[..n * a].iter().chain(&self.terminal[..n]).map(|&b| b as u8).collect();
        w.write_all(&flags)?;
        w.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }

    /// Loads a buffer saved by [`Replay::save`]; its sizes must be these.
    pub fn load(path: &Path, capacity: usize, obs_len: usize, n_actions: usize) -> Result<Self> {
        let mut r =
            BufReader::new(std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?);
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic)?;
        let mut word = || -> Result<u64> {
            let mut b = [0u8; 8];
            r.read_exact(&mut b)?;
            Ok(u64::from_le_bytes(b))
        };
        let head = [word()?, word()?, word()?, word()?, word()?, word()?];
        if &magic != MAGIC || head[0] != VERSION {
            bail!("{} is not a replay file of this version", path.display());
        }
        if head[1..4] != [capacity as u64, obs_len as u64, n_actions as u64] {
            bail!("{}: replay sizes {:?} differ from the config's", path.display(), &head[1..4]);
        }
        let mut me = Self::new(capacity, obs_len, n_actions);
        let (n, next) = (head[4] as usize, head[5] as usize);
        if n > capacity || next >= capacity.max(1) {
            bail!("{}: corrupt replay header", path.display());
        }
        let (l, a) = (obs_len, n_actions);
        let mut buf4 = [0u8; 4];
        for x in me.obs[..n * l].iter_mut().chain(&mut me.next_obs[..n * l]).chain(&mut me.reward[..n]) {
            r.read_exact(&mut buf4)?;
            *x = f32::from_le_bytes(buf4);
        }
        let mut buf8 = [0u8; 8];
        for x in &mut me.action[..n] {
            r.read_exact(&mut buf8)?;
            *x = i64::from_le_bytes(buf8);
        }
        let mut flags = vec![0u8; n * a + n];
        r.read_exact(&mut flags)?;
        for (dst, &f) in me.next_mask[..n * a].iter_mut().chain(&mut me.terminal[..n]).zip(&flags) {
            *dst = f != 0;
        }
        (me.len, me.next) = (n, next);
        Ok(me)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ring_overwrites_the_oldest_and_samples_stored_ones() {
        let mut r = Replay::new(3, 2, 2);
        for k in 0..5 {
            let o = [k as f32, 0.0];
            r.push(&Transition {
                obs: &o,
                action: 1,
                reward: k as f32,
                next_obs: &o,
                next_mask: &[1, 1],
                terminal: k == 4,
            });
        }
        assert_eq!(r.len(), 3);
        let b = r.sample(64, &mut ChaCha8Rng::seed_from_u64(0));
        let rewards = Vec::<f32>::try_from(&b.reward).unwrap();
        assert!(rewards.iter().all(|&x| (2.0..=4.0).contains(&x)), "{rewards:?}");
        let path = std::env::temp_dir().join(format!("replay-test-{}.bin", std::process::id()));
        r.save(&path).unwrap();
        let back = Replay::load(&path, 3, 2, 2).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!((back.len, back.next, &back.obs, &back.reward), (r.len, r.next, &r.obs, &r.reward));
        assert_eq!((&back.action, &back.next_mask, &back.terminal), (&r.action, &r.next_mask, &r.terminal));
        assert!(Replay::load(&std::env::temp_dir().join("no-such-replay"), 3, 2, 2).is_err());
        let masks = Vec::<bool>::try_from(&b.next_mask.flatten(0, -1)).unwrap();
        let terms = Vec::<bool>::try_from(&b.terminal).unwrap();
        for (k, &t) in terms.iter().enumerate() {
            // A terminal transition offers nothing next.
            assert_eq!(masks[2 * k], !t);
            assert_eq!(rewards[k] == 4.0, t);
        }
    }
}
