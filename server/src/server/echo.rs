//! `junction echo`: the transport's floor. The same socket type and MessagePack codec as
//! `serve`, but no envs: each request `{cmd: "echo", size: N}` gets `{ok: true, payload: <N
//! bytes>}` back, so a benchmark can time a reply of exactly a step reply's size.

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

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

/// Serves `junction echo` on `endpoint` until SIGINT or SIGTERM.
pub fn echo(endpoint: &str) -> Result<()> {
    let stop = super::signals::Stop::install(endpoint.strip_prefix("ipc://").map(str::to_string))?;
    let ctx = zmq::Context::new();
    let sock = ctx.socket(zmq::ROUTER)?;
    sock.set_linger(0)?;
    super::prepare_ipc(endpoint)?;
    sock.bind(endpoint).with_context(|| format!("binding {endpoint}"))?;
    let zeros = vec![0u8; 64 << 20];
    while !stop.requested() {
        if sock.poll(zmq::POLLIN, 100).unwrap_or(0) == 0 {
            continue;
        }
        let Ok(mut frames) = sock.recv_multipart(zmq::DONTWAIT) else { continue };
        if frames.len() < 2 {
            continue;
        }
        let delimited = frames.len() == 3 && frames[1].is_empty();
        let payload = frames.pop().unwrap_or_default();
        let size = rmp_serde::from_slice::<EchoRequest>(&payload).map_or(0, |r| r.size).min(zeros.len());
        let reply = rmp_serde::to_vec_named(&EchoReply { ok: true, payload: &zeros[..size] })?;
        let peer = &frames[0];
        let _ = sock.send(&peer[..], zmq::SNDMORE);
        if delimited {
            let _ = sock.send(&[][..], zmq::SNDMORE);
        }
        let _ = sock.send(&reply[..], 0);
    }
    if let Some(path) = endpoint.strip_prefix("ipc://") {
        let _ = std::fs::remove_file(path);
    }
    stop.finished();
    Ok(())
}
