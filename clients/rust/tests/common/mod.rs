//! A real server per test (spawned binary, free port) and small helpers.

use junction_client::local::{find_binary, LocalServer};
use junction_client::{Batch, Client};
use rand::Rng;
use std::time::Duration;

/// Every request's deadline in the tests: generous for a loaded 2-core machine.
pub const TIMEOUT: Duration = Duration::from_secs(30);

pub fn server() -> LocalServer {
    let bin = find_binary()
        .expect("no junction server binary: run `cargo build --release -p junction` or set JUNCTION_BIN");
    LocalServer::start(&bin, 2, Duration::from_secs(30)).expect("start junction serve")
}

pub fn client(server: &LocalServer) -> Client {
    Client::connect(server.endpoint(), TIMEOUT).expect("connect")
}

/// A uniformly random offered action per env and agent (wait for agents no longer active).
pub fn random_offered(batch: &Batch, rng: &mut impl Rng) -> Vec<i32> {
    let (masks, active) = (batch.masks(), batch.active());
    let mut actions = Vec::with_capacity(batch.num_envs() * batch.num_agents());
    for e in 0..batch.num_envs() {
        for a in 0..batch.num_agents() {
            let offered: Vec<i32> = masks
                .slice(ndarray::s![e, a, ..])
                .iter()
                .enumerate()
                .filter(|(_, &m)| m == 1)
                .map(|(i, _)| i as i32)
                .collect();
            let pick = if active[[e, a]] && !offered.is_empty() {
                offered[rng.random_range(0..offered.len())]
            } else {
                0
            };
            actions.push(pick);
        }
    }
    actions
}
