//! junction: an intersection traffic simulator with a prediction shield, for safe RL.
//!
//! The modules are the stages of one data flow, and each uses only the stages before it:
//! [`scenario`] (every number, validated) → [`world`] (the truth) → [`sensing`] (what the ego
//! believes) → [`shield`] (the action mask and its δ) → [`env`](mod@env) (observations, rewards,
//! episodes) → [`render`] (frames) and [`recording`] (saved episodes, replays) → [`server`]
//! (ZeroMQ + MessagePack) and [`study`] (built-in policies, the shield audit, calibration, the
//! car-following replay). Modules of one stage do not use each other. `scripts/check_layers.py`
//! checks this in the test suite; `docs/architecture.md` describes the stages.

#![warn(missing_docs)]

pub mod scenario;

pub mod world;

pub mod sensing;

pub mod shield;

pub mod env;

pub mod recording;
pub mod render;

pub mod server;
pub mod study;
