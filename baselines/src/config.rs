//! Hyper-parameters of the DQN, read from TOML (`baselines/dqn.toml` is the reference set) with
//! unknown keys refused and every value checked.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// The reference configuration, built into the binary.
pub const REFERENCE_TOML: &str = include_str!("../dqn.toml");

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("config is not valid TOML: {0}")]
    Syntax(String),
    #[error("config key '{key}': {message}")]
    Field { key: String, message: String },
    #[error("config is invalid:\n  {}", .0.join("\n  "))]
    Invalid(Vec<String>),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DqnConfig {
    pub net: NetConfig,
    pub optim: OptimConfig,
    pub dqn: LearnConfig,
    pub replay: ReplayConfig,
    pub explore: ExploreConfig,
    pub train: TrainConfig,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NetKind {
    /// Convolutions over the lane grid, the ego vector joining before the head.
    Conv,
    /// Fully connected layers over the whole observation.
    Mlp,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    pub kind: NetKind,
    /// Widths of the fully connected layers before the Q head.
    pub hidden: Vec<i64>,
    /// Convolution layers (used by `conv` only).
    #[serde(default)]
    pub conv: Vec<ConvLayer>,
}

/// One convolution over the [channels, lanes, bins] grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvLayer {
    pub channels: i64,
    /// Kernel extent across lanes.
    pub height: i64,
    /// Kernel extent along the bins.
    pub width: i64,
    /// Stride along the bins (1 across lanes).
    pub stride: i64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    pub lr: f64,
    pub alpha: f64,
    pub eps: f64,
    pub momentum: f64,
    pub centered: bool,
    /// Largest L2 norm of the whole gradient; 0 = unclipped.
    pub grad_clip_norm: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnConfig {
    /// Discount per decision.
    pub gamma: f64,
    /// Double DQN target (online net chooses, target net evaluates).
    pub double: bool,
    pub huber_delta: f64,
    pub batch_size: usize,
    /// Transitions stored before the first gradient step.
    pub learning_starts: usize,
    /// Transitions per gradient step.
    pub train_every: u64,
    /// Gradient steps between hard target updates.
    pub target_update: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayConfig {
    pub capacity: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExploreConfig {
    pub epsilon_start: f64,
    pub epsilon_end: f64,
    /// Trials over which ε falls linearly from start to end.
    pub decay_episodes: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Trials between checkpoints.
    pub checkpoint_every: u64,
    /// Torch intra-op threads.
    pub threads: i32,
}

impl ExploreConfig {
    /// ε for the trial with index `episode` (0-based).
    pub fn epsilon(&self, episode: u64) -> f64 {
        let f = if self.decay_episodes == 0 {
            1.0
        } else {
            (episode as f64 / self.decay_episodes as f64).min(1.0)
        };
        self.epsilon_start + (self.epsilon_end - self.epsilon_start) * f
    }
}

impl DqnConfig {
    /// The built-in reference configuration.
    pub fn reference() -> Self {
        Self::from_toml(REFERENCE_TOML).expect("baselines/dqn.toml is valid")
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Io { path: path.display().to_string(), source })?;
        Self::from_toml(&text)
    }

    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let de = toml::Deserializer::new(text);
        let cfg: Self = serde_path_to_error::deserialize(de).map_err(|e| {
            let inner = e.inner();
            if e.path().to_string() == "." {
                ConfigError::Syntax(inner.to_string().trim_end().to_string())
            } else {
                ConfigError::Field { key: e.path().to_string(), message: inner.message().to_string() }
            }
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    /// Every value in range; all problems at once.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut bad = Vec::new();
        let mut need = |ok: bool, what: &str| {
            if !ok {
                bad.push(what.to_string());
            }
        };
        let n = &self.net;
        need(n.hidden.iter().all(|&h| h > 0), "net.hidden: every width must be > 0");
        need(n.kind != NetKind::Conv || !n.conv.is_empty(), "net.conv: a conv net needs at least one layer");
        for (i, c) in n.conv.iter().enumerate() {
            need(
                c.channels > 0 && c.height > 0 && c.width > 0 && c.stride > 0,
                &format!("net.conv[{i}]: channels, height, width and stride must be > 0"),
            );
        }
        let o = &self.optim;
        need(o.lr > 0.0 && o.lr.is_finite(), "optim.lr must be > 0");
        need((0.0..1.0).contains(&o.alpha), "optim.alpha must be in [0, 1)");
        need(o.eps > 0.0, "optim.eps must be > 0");
        need(o.momentum >= 0.0, "optim.momentum must be >= 0");
        need(o.grad_clip_norm >= 0.0, "optim.grad_clip_norm must be >= 0 (0 = off)");
        let d = &self.dqn;
        need((0.0..=1.0).contains(&d.gamma), "dqn.gamma must be in [0, 1]");
        need(d.huber_delta > 0.0, "dqn.huber_delta must be > 0");
        need(d.batch_size > 0, "dqn.batch_size must be > 0");
        need(d.train_every > 0, "dqn.train_every must be > 0");
        need(d.target_update > 0, "dqn.target_update must be > 0");
        need(self.replay.capacity >= d.batch_size, "replay.capacity must be >= dqn.batch_size");
        need(
            d.learning_starts >= d.batch_size,
            "dqn.learning_starts must be >= dqn.batch_size (a batch needs that many transitions)",
        );
        let e = &self.explore;
        need((0.0..=1.0).contains(&e.epsilon_start), "explore.epsilon_start must be in [0, 1]");
        need((0.0..=1.0).contains(&e.epsilon_end), "explore.epsilon_end must be in [0, 1]");
        need(self.train.checkpoint_every > 0, "train.checkpoint_every must be > 0");
        need(self.train.threads > 0, "train.threads must be > 0");
        if bad.is_empty() {
            Ok(())
        } else {
            Err(ConfigError::Invalid(bad))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_is_valid() {
        let c = DqnConfig::reference();
        assert_eq!(c.net.kind, NetKind::Conv);
        assert_eq!(DqnConfig::from_toml(&c.to_toml()).unwrap(), c);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_refused() {
        let extra = format!("{REFERENCE_TOML}\n[extra]\nx = 1\n");
        assert!(matches!(DqnConfig::from_toml(&extra), Err(ConfigError::Field { .. })));
        let typo = REFERENCE_TOML.replace("gamma = 0.99", "gama = 0.99");
        let e = DqnConfig::from_toml(&typo).unwrap_err().to_string();
        assert!(e.contains("gama"), "{e}");
        let bad = REFERENCE_TOML.replace("batch_size = 32", "batch_size = 0");
        assert!(matches!(DqnConfig::from_toml(&bad), Err(ConfigError::Invalid(_))));
    }

    #[test]
    fn epsilon_is_linear_then_flat() {
        let e = ExploreConfig { epsilon_start: 1.0, epsilon_end: 0.1, decay_episodes: 10 };
        assert_eq!(e.epsilon(0), 1.0);
        assert!((e.epsilon(5) - 0.55).abs() < 1e-12);
        assert!((e.epsilon(10) - 0.1).abs() < 1e-12);
        assert!((e.epsilon(1000) - 0.1).abs() < 1e-12);
    }
}
