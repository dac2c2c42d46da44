//! `junction echo`: the transport's floor. The same socket, runtime and MessagePack codec as
//! `serve`, but no envs: each request `{cmd: "echo", size: N}` gets `{ok: true, payload: <N
//! bytes>}` back, so a benchmark can time a reply of exactly a step reply's size.

use anyhow::{Context, Result};
use bytes::Bytes;
use serde::{Deserialize, Serialize};
use zeromq::{Socket, SocketRecv, SocketSend, ZmqMessage};

#[derive(Deserialize)]
struct EchoRequest {
    #[serde(default)]
    size: usize,
}

#[derive(Serialize)]
struct EchoReply<'a> {
    ok: bool,
    #[serde(with = "serde_bytes")]
    payload: &'a [u8],
}

pub fn echo(endpoint: &str) -> Result<()> {
    // The runtime `serve` runs on (one thread): a second thread would add a hand-off to every
    // reply, and the floor would not be the floor.
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let mut socket = zeromq::RouterSocket::new();
        socket.bind(endpoint).await.with_context(|| format!("binding {endpoint}"))?;
        let zeros = vec![0u8; 64 << 20];
        // One signal listener for the whole loop (registering one per request costs more than
        // the rest of the echo).
        let ctrl_c = tokio::signal::ctrl_c();
        tokio::pin!(ctrl_c);
        loop {
            let msg = tokio::select! {
                m = socket.recv() => m,
                _ = &mut ctrl_c => break,
            };
            let Ok(msg) = msg else { continue };
            let mut frames = msg.into_vecdeque();
            let Some(peer) = frames.pop_front() else { continue };
            let delimited = frames.len() == 2 && frames.front().is_some_and(|f| f.is_empty());
            let payload = frames.pop_back().unwrap_or_default();
            let size = rmp_serde::from_slice::<EchoRequest>(&payload).map_or(0, |r| r.size).min(zeros.len());
            let reply = rmp_serde::to_vec_named(&EchoReply { ok: true, payload: &zeros[..size] })?;
            let mut out = ZmqMessage::from(reply);
            if delimited {
                out.push_front(Bytes::new());
            }
            out.push_front(peer);
            let _ = socket.send(out).await;
        }
        Ok(())
    })
}
