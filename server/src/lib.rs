//! junction: an intersection traffic simulator with a prediction shield, for safe RL.
//!
//! The modules follow the data flow of DESIGN.md §4: [`scenario`] → [`world`] (the truth) →
//! [`sensing`] (what the ego believes) → [`shield`] (the action mask and its δ) → [`env`] (observations, rewards,
//! episodes) → [`server`] (ZeroMQ + MessagePack). [`study`] plays built-in policies;
//! [`render`] draws frames and [`recording`] saves and replays episodes.

pub mod env;
pub mod recording;
pub mod render;
pub mod scenario;
pub mod sensing;
pub mod server;
pub mod shield;
pub mod study;
pub mod world;
