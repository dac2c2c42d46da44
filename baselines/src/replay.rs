//! The replay buffer: a preallocated ring of transitions, sampled uniformly with a seeded rng.

use anyhow::{bail, Context, Result};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;
use tch::Tensor;

const MAGIC: &[u8; 8] = b"JBREPLAY";
const VERSION: u64 = 1;
/// The format of a buffer that shares next observations ([`Replay::new_shared`]).
const VERSION_SHARED: u64 = 2;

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
    /// Next observations are not stored per transition: a non-terminal transition's is the
    /// observation of the transition pushed after it (held in `next_obs`, one frame, until then).
    shared_next: bool,
}

impl Replay {
    pub fn new(capacity: usize, obs_len: usize, n_actions: usize) -> Self {
        Self {
            shared_next: false,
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

    /// A buffer for one agent's consecutive transitions (a single-agent env), half the size of
    /// [`Replay::new`]'s: each observation is stored once, a non-terminal transition's next
    /// observation being the next transition's observation (checked on every push). A terminal
    /// transition's next observation is not kept and samples as zeros: the DQN target never
    /// reads it (nothing is offered after a terminal, so it bootstraps 0), and a net's rows do
    /// not touch each other, so learning is the same.
    pub fn new_shared(capacity: usize, obs_len: usize, n_actions: usize) -> Self {
        let mut r = Self::new(0, obs_len, n_actions);
        r.capacity = capacity;
        r.obs = vec![0.0; capacity * obs_len];
        r.next_obs = vec![0.0; obs_len];
        r.action = vec![0; capacity];
        r.reward = vec![0.0; capacity];
        r.next_mask = vec![false; capacity * n_actions];
        r.terminal = vec![false; capacity];
        r.shared_next = true;
        r
    }

    pub fn len(&self) -> usize {
        self.len
    }

    /// The newest transition's slot.
    fn newest(&self) -> usize {
        (self.next + self.capacity - 1) % self.capacity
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
        if self.shared_next {
            let open = self.len > 0 && !self.terminal[self.newest()];
            assert!(
                !open || self.next_obs == t.obs,
                "a shared-next replay takes one agent's consecutive transitions: this observation is \
                 not the last transition's next one"
            );
            self.obs[i * l..(i + 1) * l].copy_from_slice(t.obs);
            if !t.terminal {
                self.next_obs.copy_from_slice(t.next_obs);
            }
        } else {
            self.obs[i * l..(i + 1) * l].copy_from_slice(t.obs);
            self.next_obs[i * l..(i + 1) * l].copy_from_slice(t.next_obs);
        }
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
            if !self.shared_next {
                buf.next_obs.extend_from_slice(&self.next_obs[i * l..(i + 1) * l]);
            } else if self.terminal[i] {
                buf.next_obs.extend(std::iter::repeat_n(0.0, l));
            } else if i == self.newest() {
                buf.next_obs.extend_from_slice(&self.next_obs);
            } else {
                let j = (i + 1) % self.capacity;
                buf.next_obs.extend_from_slice(&self.obs[j * l..(j + 1) * l]);
            }
            buf.action.push(self.action[i]);
            buf.reward.push(self.reward[i]);
            buf.next_mask.extend_from_slice(&self.next_mask[i * a..(i + 1) * a]);
            buf.terminal.push(self.terminal[i]);
        }
    }

    /// Bytes held by the buffer's arrays (its capacity, not its fill).
    pub fn bytes(&self) -> usize {
        Self::footprint(self.capacity, self.obs_len, self.n_actions, self.shared_next)
    }

    /// Bytes a buffer of these sizes holds ([`Replay::new_shared`]'s when `shared`).
    pub fn footprint(capacity: usize, obs_len: usize, n_actions: usize, shared: bool) -> usize {
        let (c, l, a) = (capacity, obs_len, n_actions);
        let frames = if shared { c * l + l } else { 2 * c * l };
        frames * 4 + c * (8 + 4 + a + 1)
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
            if self.shared_next { VERSION_SHARED } else { VERSION },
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
        let next = if self.shared_next { &self.next_obs[..] } else { &self.next_obs[..n * l] };
        for x in self.obs[..n * l].iter().chain(next).chain(&self.reward[..n]) {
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
        if &magic != MAGIC || (head[0] != VERSION && head[0] != VERSION_SHARED) {
            bail!("{} is not a replay file of this version", path.display());
        }
        if head[1..4] != [capacity as u64, obs_len as u64, n_actions as u64] {
            bail!("{}: replay sizes {:?} differ from the config's", path.display(), &head[1..4]);
        }
        let mut me = if head[0] == VERSION_SHARED {
            Self::new_shared(capacity, obs_len, n_actions)
        } else {
            Self::new(capacity, obs_len, n_actions)
        };
        let (n, next) = (head[4] as usize, head[5] as usize);
        if n > capacity || next >= capacity.max(1) {
            bail!("{}: corrupt replay header", path.display());
        }
        let (l, a) = (obs_len, n_actions);
        let mut buf4 = [0u8; 4];
        let nn = if me.shared_next { l } else { n * l };
        for x in me.obs[..n * l].iter_mut().chain(&mut me.next_obs[..nn]).chain(&mut me.reward[..n]) {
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
    fn a_shared_next_replay_samples_what_a_full_one_does_in_half_the_memory() {
        let (l, a) = (3, 2);
        let mut full = Replay::new(5, l, a);
        let mut shared = Replay::new_shared(5, l, a);
        // Trials of 1–3 transitions, each observation the last one's next, through two wraps.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut obs = vec![0.0f32; l];
        for k in 0..23 {
            let next: Vec<f32> = (0..l).map(|j| (k * 10 + j) as f32).collect();
            let terminal = rng.random_bool(0.4);
            let t = Transition {
                obs: &obs,
                action: k % 2,
                reward: k as f32,
                next_obs: &next,
                next_mask: &[1, 1],
                terminal,
            };
            full.push(&t);
            shared.push(&t);
            obs = if terminal { vec![-(k as f32); l] } else { next };
            let (f, s) = (full.sample(16, &mut rng.clone()), shared.sample(16, &mut rng.clone()));
            let v = |t: &Tensor| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
            let terms = Vec::<bool>::try_from(&f.terminal).unwrap();
            assert_eq!((v(&f.obs), v(&f.reward)), (v(&s.obs), v(&s.reward)));
            for (row, &t) in terms.iter().enumerate() {
                let (fr, sr) = (&v(&f.next_obs)[row * l..][..l], &v(&s.next_obs)[row * l..][..l]);
                if t {
                    assert_eq!(sr, &[0.0; 3][..], "a terminal's next observation samples as zeros");
                } else {
                    assert_eq!(fr, sr, "push {k}, row {row}");
                }
            }
        }
        let path = std::env::temp_dir().join(format!("replay-shared-{}.bin", std::process::id()));
        shared.save(&path).unwrap();
        let back = Replay::load(&path, 5, l, a).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert!(back.shared_next);
        assert_eq!(
            (&back.obs, &back.next_obs, back.len, back.next),
            (&shared.obs, &shared.next_obs, shared.len, shared.next)
        );
        assert_eq!(back.bytes(), Replay::footprint(5, l, a, true));
        assert_eq!(back.bytes(), 5 * l * 4 + l * 4 + 5 * (8 + 4 + a + 1));
    }

    /// A population of 48 nets at the reference capacity fits 2 GB with shared next
    /// observations, and would not without.
    #[test]
    fn forty_eight_reference_buffers_fit_two_gigabytes_when_shared() {
        let env =
            junction::env::Env::new(junction::scenario::Scenario::load("t-junction-left").unwrap()).unwrap();
        let (l, a) = (env.spec().obs_len, env.spec().n_actions);
        let cap = crate::config::DqnConfig::reference().replay.capacity;
        let (shared, full) =
            (48 * Replay::footprint(cap, l, a, true), 48 * Replay::footprint(cap, l, a, false));
        assert!(shared <= 2_000_000_000, "{shared} bytes");
        assert!(full > 2_000_000_000, "{full} bytes");
        assert_eq!(
            Replay::new_shared(1_000, l, a).bytes() * 50,
            Replay::footprint(50_000, l, a, true) + 49 * l * 4
        );
    }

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
