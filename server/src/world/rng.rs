//! Named random streams, so that changing one source of randomness never shifts another.
//!
//! Every stream is a ChaCha8 generator keyed by the episode seed and selected by its own
//! stream number; per-vehicle-step noise (imperfection) is counter-based: a hash of
//! (seed, vehicle, step), independent of how many other vehicles exist.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The named sources of randomness of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Whether a lane emits a vehicle this step.
    Emission {
        /// The lane (its id).
        lane: u16,
    },
    /// The speed factor of each vehicle inserted on a lane.
    SpeedFactor {
        /// The lane (its id).
        lane: u16,
    },
    /// Detection noise of the sensor model (one per lane).
    Sensor {
        /// The lane (its id).
        lane: u16,
    },
    /// Built-in policies (`random`) and anything else outside the world.
    Policy {
        /// The agent (index).
        agent: u16,
    },
    /// Emission history of a placed start (`env.start = "placed"`), per lane.
    StartEmission {
        /// The lane (its id).
        lane: u16,
    },
    /// Speed factors of the vehicles of a placed start, per lane.
    StartSpeedFactor {
        /// The lane (its id).
        lane: u16,
    },
}

impl Stream {
    fn id(self) -> u64 {
        let (kind, index) = match self {
            Stream::Emission { lane } => (1u64, lane as u64),
            Stream::SpeedFactor { lane } => (2, lane as u64),
            Stream::Sensor { lane } => (3, lane as u64),
            Stream::Policy { agent } => (4, agent as u64),
            Stream::StartEmission { lane } => (5, lane as u64),
            Stream::StartSpeedFactor { lane } => (6, lane as u64),
        };
        (kind << 32) | index
    }

    /// This stream's generator for episode seed `seed`: ChaCha8 seeded with it, on the
    /// stream's own id, so no two streams share draws.
    pub fn rng(self, seed: u64) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(self.id());
        rng
    }
}

/// SplitMix64's finaliser: a bijective mixer with full avalanche.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A uniform draw in [0, 1) that depends only on its arguments (counter-based).
pub(crate) fn unit_hash(seed: u64, salt: u64, a: u64, b: u64) -> f64 {
    UnitHash::new(seed, salt).at(a, b)
}

/// [`unit_hash`] with its (seed, salt) part mixed once, for many draws of one source.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct UnitHash(u64);

impl UnitHash {
    #[inline]
    pub(crate) fn new(seed: u64, salt: u64) -> Self {
        Self(mix(mix(seed ^ 0x9e37_79b9_7f4a_7c15) ^ salt))
    }

    /// `unit_hash(seed, salt, a, b)`.
    #[inline]
    pub(crate) fn at(self, a: u64, b: u64) -> f64 {
        let h = mix(self.0 ^ a).wrapping_add(b);
        let h = mix(h ^ (b << 17));
        (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_differ_and_repeat() {
        let a: u64 = Stream::Emission { lane: 0 }.rng(7).random();
        let b: u64 = Stream::Emission { lane: 1 }.rng(7).random();
        let c: u64 = Stream::SpeedFactor { lane: 0 }.rng(7).random();
        let a2: u64 = Stream::Emission { lane: 0 }.rng(7).random();
        assert_eq!(a, a2);
        assert_ne!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn unit_hash_is_uniform_enough() {
        let n = 200_000;
        let mut bins = [0u32; 10];
        let mut sum = 0.0;
        for i in 0..n {
            let u = unit_hash(3, 1, i / 100, i % 100);
            assert!((0.0..1.0).contains(&u));
            bins[(u * 10.0) as usize] += 1;
            sum += u;
        }
        let mean = sum / n as f64;
        assert!((mean - 0.5).abs() < 0.005, "mean {mean}");
        // Each bin expects 20,000 ± 134 (1σ); allow 5σ.
        for b in bins {
            assert!((b as f64 - 20_000.0).abs() < 670.0, "bins {bins:?}");
        }
    }
}
