//! junction-baselines: the tch DQN reference agent (after Isele et al., ICRA 2018, as used in the
//! IROS 2018 paper) and the paper's baselines, trained and evaluated on the junction env
//! in-process or through a running server (docs/results.md, docs/sweeps.md).
//!
//! [`config`] (hyper-parameters) → [`net`] (Q nets) → [`replay`] → [`agent`] (masked ε-greedy,
//! masked Double-DQN target) → [`train`] / [`eval`], over a [`source::Source`] of episodes;
//! [`sweep`] runs them over densities × z and draws the paper's figures.

pub mod agent;
pub mod checkpoint;
pub mod config;
pub mod eval;
pub mod layout;
pub mod log;
pub mod net;
pub mod optim;
pub mod poptrain;
pub mod population;
pub mod progress;
pub mod remote;
pub mod replay;
pub mod scenario;
pub mod source;
pub mod sweep;
pub mod train;
