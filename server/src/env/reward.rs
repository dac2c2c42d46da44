//! The paper's two rewards, paid in the step where each part happens; per trial they sum to
//! the paper's reward.

use crate::env::Outcome;
use crate::scenario::{RewardKind, RewardSpec};

/// Reward for one world step of a trial in which `braking` traffic vehicles were braking.
pub(crate) fn per_step(spec: &RewardSpec, braking: u32) -> f64 {
    match spec.kind {
        RewardKind::Braking => spec.braking.per_braking_step * braking as f64,
        RewardKind::Margin => 0.0,
    }
}

/// Reward at the end of a trial; `min_gap` is the trial's minimum gap, already capped.
pub(crate) fn terminal(spec: &RewardSpec, outcome: Outcome, min_gap: f64) -> f64 {
    match (spec.kind, outcome) {
        (RewardKind::Braking, Outcome::Success) => spec.braking.success,
        (RewardKind::Braking, Outcome::Timeout) => spec.braking.timeout,
        (RewardKind::Braking, Outcome::Collision) => spec.braking.collision,
        (RewardKind::Margin, Outcome::Success) => spec.margin.scale * (min_gap - spec.margin.offset),
        (RewardKind::Margin, Outcome::Timeout) => spec.margin.timeout,
        (RewardKind::Margin, Outcome::Collision) => spec.margin.collision,
    }
}
