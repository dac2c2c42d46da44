//! The scenario a run uses: a built-in name or TOML path, with the reward, z, density and margin
//! options applied as the scenario's own dotted-key overrides.

use anyhow::Result;
use junction::scenario::{RewardKind, Scenario};
use serde::{Deserialize, Serialize};

/// Command-line changes to a scenario (None = keep the scenario's value).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Overrides {
    pub reward: Option<RewardKind>,
    /// The timeout reward z of reward M.
    pub z: Option<f64>,
    pub density: Option<f64>,
    /// The shield's extra traffic margin, m.
    pub margin: Option<f64>,
}

impl Overrides {
    pub fn apply(&self, sc: Scenario) -> Result<Scenario> {
        let mut t = toml::Table::new();
        if let Some(r) = self.reward {
            let name = match r {
                RewardKind::Braking => "braking",
                RewardKind::Margin => "margin",
            };
            t.insert("reward.kind".into(), name.into());
        }
        let mut float = |key: &str, v: Option<f64>| {
            if let Some(v) = v {
                t.insert(key.into(), toml::Value::Float(v));
            }
        };
        float("reward.margin.timeout", self.z);
        float("traffic.density", self.density);
        float("shield.extra_margin", self.margin);
        Ok(if t.is_empty() { sc } else { sc.with_overrides(t)? })
    }
}

/// Loads `name_or_path` and applies `o`.
pub fn load(name_or_path: &str, o: &Overrides) -> Result<Scenario> {
    o.apply(Scenario::load(name_or_path)?)
}
