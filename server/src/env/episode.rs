//! How an agent's trial ends, and the moments of an episode at which an observer (a renderer, a
//! recorder, an audit) sees the env. Both belong to the env so that everything downstream of it
//! (the server, the studies, rendering, recording) shares one vocabulary without importing each
//! other.

use serde::{Deserialize, Serialize};

/// How an agent's trial ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Past every conflict zone at target speed.
    Success,
    /// The ego's footprint met another vehicle's.
    Collision,
    /// The agent's clock ran out while it waited, or its go ran `time.max_go_steps` world
    /// steps without clearing the junction.
    Timeout,
}

/// A moment of an episode at which an observer sees the env.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Moment<'a> {
    /// The episode's first decision (after the reset).
    Reset,
    /// A world step inside a decision step (a fast-forwarded go spans many).
    World,
    /// A decision step has ended, after these actions (one per agent).
    Decision {
        /// One per agent, as chosen (the env replaces an unoffered one itself); empty in the
        /// continuous variant.
        actions: &'a [i64],
        /// The continuous variant's actions, one per agent, as chosen; empty in the discrete
        /// variant.
        accels: &'a [f32],
    },
}
