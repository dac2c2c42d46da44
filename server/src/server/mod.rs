//! `junction serve`: a ZeroMQ ROUTER socket speaking the protocol of `docs/protocol.md`.
//!
//! One loop receives a request, answers it (batched env work runs on a worker pool) and queues
//! the reply. A peer that does not read its replies cannot stall the others: a reply that
//! cannot be queued within `send_timeout` is dropped and the peer's handles are freed, and its
//! later replies are dropped at once until its queue has room again.

pub mod batch;
pub mod echo;
pub mod handler;
pub mod wire;

use anyhow::{bail, Context, Result};
use bytes::Bytes;
use futures_util::{FutureExt, StreamExt};
use handler::{Config, State};
use std::collections::HashSet;
use std::time::Duration;
use zeromq::{Socket, SocketRecv, SocketSend, ZmqMessage};

pub struct ServeOptions {
    pub endpoint: String,
    pub config: Config,
    pub send_timeout: Duration,
    /// A shared secret every client must give in `hello` (docs/security.md).
    pub token: Option<String>,
    /// Free the handles of clients silent for this long.
    pub idle_timeout: Option<Duration>,
}

/// Whether a tcp endpoint binds only to the loopback interface (ipc is local by nature).
pub fn is_local_endpoint(endpoint: &str) -> bool {
    let Some(rest) = endpoint.strip_prefix("tcp://") else {
        return endpoint.starts_with("ipc://");
    };
    let host = rest.rsplit_once(':').map_or(rest, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Removes a stale ipc socket file (the crate does not), so a restarted server can bind.
fn clear_stale_ipc(endpoint: &str) -> Result<()> {
    if let Some(path) = endpoint.strip_prefix("ipc://") {
        let p = std::path::Path::new(path);
        if p.exists() {
            use std::os::unix::fs::FileTypeExt;
            let ft = std::fs::metadata(p)?.file_type();
            if !ft.is_socket() {
                bail!("{path} exists and is not a socket; refusing to remove it");
            }
            std::fs::remove_file(p).with_context(|| format!("removing stale ipc socket {path}"))?;
        }
    }
    Ok(())
}

/// Splits a ROUTER message into (peer, envelope delimiter present, payload).
fn split(msg: ZmqMessage) -> Option<(Bytes, bool, Bytes)> {
    let mut frames = msg.into_vecdeque();
    let peer = frames.pop_front()?;
    // A REQ peer puts an empty delimiter before the payload; a DEALER need not.
    let delimited = frames.front().is_some_and(|f| f.is_empty()) && frames.len() == 2;
    if delimited {
        frames.pop_front();
    }
    if frames.len() != 1 {
        return Some((peer, delimited, Bytes::new()));
    }
    Some((peer, delimited, frames.pop_front()?))
}

pub fn serve(opts: ServeOptions) -> Result<()> {
    // One thread: requests are answered one at a time anyway, and env work runs on the rayon
    // pool, so a multi-threaded runtime would only add hand-offs to every round trip.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(run(opts))
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(t) => t,
            Err(_) => {
                let _ = ctrl_c.await;
                return;
            }
        };
        tokio::select! {
            _ = ctrl_c => {},
            _ = term.recv() => {},
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

async fn run(opts: ServeOptions) -> Result<()> {
    clear_stale_ipc(&opts.endpoint)?;
    let mut socket = zeromq::RouterSocket::new();
    let bound = socket.bind(&opts.endpoint).await.with_context(|| format!("binding {}", opts.endpoint))?;
    let mut state = State::new(opts.config).context("starting the worker pool")?;
    if let Some(t) = opts.token.clone() {
        state = state.require_token(t);
    }
    if let Some(d) = opts.idle_timeout {
        state = state.with_idle_timeout(d);
    }
    let mut expiry = tokio::time::interval(Duration::from_secs(1));
    // A peer that disconnects can never reach its handles again: free them at once.
    let mut events = socket.monitor();
    // Peers whose send queue was found full (see below); at most one entry per connected peer.
    let mut deaf: HashSet<Bytes> = HashSet::new();
    tracing::info!(endpoint = %bound, threads = opts.config.threads, "junction serve: listening");
    let shutdown = shutdown_signal();
    tokio::pin!(shutdown);
    loop {
        let msg = tokio::select! {
            m = socket.recv() => m,
            _ = expiry.tick() => {
                let freed = state.expire_idle(std::time::Instant::now());
                if freed > 0 {
                    tracing::info!(freed, "idle clients' handles were freed");
                }
                continue;
            }
            Some(event) = events.next() => {
                if let zeromq::SocketEvent::Disconnected(peer) = event {
                    let peer: Bytes = peer.into();
                    deaf.remove(&peer);
                    let freed = state.forget_peer(&peer);
                    if freed > 0 {
                        tracing::info!(freed, "peer disconnected; its handles were freed");
                    }
                }
                continue;
            }
            _ = &mut shutdown => {
                tracing::info!("shutting down");
                break;
            }
        };
        let msg = match msg {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!(error = %e, "receive failed");
                continue;
            }
        };
        let Some((peer, delimited, payload)) = split(msg) else { continue };
        // Input never panics the handler (fuzzed); should a bug do so anyway, this request gets
        // an `internal` error and the server, and every other client's envs, live on.
        let reply = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| state.respond(&peer, &payload)))
            .unwrap_or_else(|_| {
                tracing::error!("a request panicked the handler; answered with an internal error");
                Bytes::from(junction_protocol::encode(&junction_protocol::ErrorReply::new(
                    None,
                    junction_protocol::ErrorCode::Internal,
                    "the server hit a bug answering this request; please report it",
                )))
            });
        let mut out = ZmqMessage::from(reply);
        if delimited {
            out.push_front(Bytes::new());
        }
        out.push_front(peer.clone());
        if deaf.contains(&peer) {
            // Its queue was full: a reply goes out only if there is room now, else it is
            // dropped at once, so that its backlog of requests costs the others no more waits.
            match socket.send(out).now_or_never() {
                Some(Ok(())) => {
                    deaf.remove(&peer);
                    tracing::info!("peer reads its replies again");
                }
                Some(Err(e)) => {
                    deaf.remove(&peer);
                    tracing::warn!(error = %e, "reply could not be sent");
                }
                None => tracing::debug!("peer is still not reading; reply dropped"),
            }
            continue;
        }
        match tokio::time::timeout(opts.send_timeout, socket.send(out)).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                let freed = state.forget_peer(&peer);
                tracing::warn!(error = %e, freed, "reply could not be sent; peer's handles freed");
            }
            Err(_) => {
                let freed = state.forget_peer(&peer);
                deaf.insert(peer);
                tracing::warn!(
                    freed,
                    "peer is not reading its replies; reply dropped, its handles freed, and its \
                     replies dropped until its queue has room"
                );
            }
        }
    }
    // Sends are only queued: give the I/O tasks a moment to flush the last replies.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let _ = socket.close().await;
    if let Some(path) = opts.endpoint.strip_prefix("ipc://") {
        let _ = std::fs::remove_file(path);
    }
    tracing::info!(handles = state.handle_count(), "stopped");
    Ok(())
}
