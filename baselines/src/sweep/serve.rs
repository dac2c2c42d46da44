//! A `junction serve` child for the length of a sweep (`--serve`): the Rust client's
//! [`LocalServer`] (a free loopback port, waited for until it answers `hello`, stopped when
//! dropped), started with a sweep's error messages.

use anyhow::{Context, Result};
use junction_client::local::{find_binary, LocalServer};
use std::time::Duration;

/// How long the server may take to answer its first `hello`.
const START_TIMEOUT: Duration = Duration::from_secs(20);

/// Starts `junction serve --threads threads` and waits until it answers.
pub fn start(threads: usize) -> Result<LocalServer> {
    let bin = find_binary().context(
        "no `junction` binary found: build it (`cargo build --release -p junction`), put it on PATH, \
         or set JUNCTION_BIN",
    )?;
    LocalServer::start(&bin, threads, START_TIMEOUT)
        .with_context(|| format!("starting `{} serve`", bin.display()))
}
