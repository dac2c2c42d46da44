//! junction: an intersection traffic simulator with a prediction shield, for safe RL.
//!
//! The crate follows the data flow of DESIGN.md §4: [`scenario`] → [`world`] → (sensing →
//! shield → env → server, in later modules).

pub mod scenario;
pub mod sim;
pub mod validation;
pub mod world;
