//! The per-step hash a recording keeps: FNV-1a (64-bit) over the step's outputs exactly as the
//! protocol sends them, so a client in any language can compute it from a batch reply.

use crate::env::Env;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const PRIME: u64 = 0x0000_0100_0000_01b3;

/// FNV-1a, 64-bit: tiny, and trivially the same in Python.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Fnv1a(u64);

impl Default for Fnv1a {
    fn default() -> Self {
        Self(OFFSET)
    }
}

impl Fnv1a {
    pub(crate) fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(PRIME);
        }
    }
    pub(crate) fn finish(self) -> u64 {
        self.0
    }
}

/// A step's hash, written as 16 lowercase hex digits (JSON numbers lose bits above 2⁵³).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StateHash(pub u64);

impl std::fmt::Display for StateHash {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:016x}", self.0)
    }
}

impl Serialize for StateHash {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for StateHash {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        if text.len() != 16 {
            return Err(serde::de::Error::custom(format!("a hash is 16 hex digits, not '{text}'")));
        }
        u64::from_str_radix(&text, 16)
            .map(StateHash)
            .map_err(|_| serde::de::Error::custom(format!("'{text}' is not a hex hash")))
    }
}

/// The hash of what the agents get now: observations (float32 LE, agent-major), masks (u8),
/// rewards (float32 LE) and terminated flags (u8), in that order, for every agent.
pub fn state_hash(env: &Env) -> StateHash {
    let n = env.n_agents();
    let spec = env.spec();
    let mut h = Fnv1a::default();
    for v in &env.observations()[..n * spec.obs_len] {
        h.write(&v.to_le_bytes());
    }
    h.write(&env.masks()[..n * spec.n_actions]);
    for &r in &env.rewards()[..n] {
        h.write(&(r as f32).to_le_bytes());
    }
    for &t in &env.terminated()[..n] {
        h.write(&[t as u8]);
    }
    StateHash(h.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_the_reference_vectors() {
        let hash = |b: &[u8]| {
            let mut h = Fnv1a::default();
            h.write(b);
            h.finish()
        };
        assert_eq!(hash(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(hash(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(hash(b"foobar"), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn hashes_read_back_from_hex() {
        let h = StateHash(0x0123_4567_89ab_cdef);
        let json = serde_json::to_string(&h).unwrap();
        assert_eq!(json, "\"0123456789abcdef\"");
        assert_eq!(serde_json::from_str::<StateHash>(&json).unwrap(), h);
        assert!(serde_json::from_str::<StateHash>("\"12\"").is_err());
    }
}
