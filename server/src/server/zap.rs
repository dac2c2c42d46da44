//! The ZAP handler (ZeroMQ RFC 27): libzmq asks it about every connection during its handshake,
//! before the connection can put a single message into the server's queues.
//!
//! Two credentials are checked here (docs/security.md):
//! - **the token**, as the password of the PLAIN mechanism (`junction serve --token`): the
//!   server's socket is a PLAIN server, a connection without the mechanism fails at the greeting
//!   and one with another password is refused here;
//! - **a CURVE key** (`--curve-secret`, `--curve-authorized`): a key that is not listed is
//!   refused here. With both, the socket is a CURVE server and the token is checked by `hello`
//!   (CURVE's handshake carries no password).
//!
//! A refusal is not logged here (a flood of them would flood the log): the server's socket
//! monitor sees each one, and `gate.rs` logs one warning per burst.

use anyhow::{Context, Result};
use std::collections::HashSet;
use std::sync::Arc;

/// The ZAP domain the server's socket asks in.
pub(crate) const ZAP_DOMAIN: &str = "junction";

/// The most bytes of a token: PLAIN's password field has a one-byte length.
pub(crate) const MAX_TOKEN_BYTES: usize = 255;

/// What the handler accepts.
#[derive(Clone)]
pub(crate) enum Credential {
    /// PLAIN with this password (any user name).
    Token(String),
    /// CURVE with one of these client public keys.
    Curve(Arc<HashSet<[u8; 32]>>),
}

/// The handler's thread; it ends with the context.
pub(crate) struct Zap {
    _thread: std::thread::JoinHandle<()>,
}

impl Zap {
    /// Binds the context's ZAP endpoint and answers on a thread of its own. Must run before the
    /// server's socket binds, so that no handshake finds the handler missing.
    pub(crate) fn start(ctx: &zmq::Context, credential: Credential) -> Result<Self> {
        let sock = ctx.socket(zmq::REP).context("creating the ZAP socket")?;
        sock.set_linger(0)?;
        sock.bind("inproc://zeromq.zap.01").context("binding the ZAP handler")?;
        let thread = std::thread::Builder::new().name("zap".into()).spawn(move || loop {
            let frames = match sock.recv_multipart(0) {
                Ok(f) => f,
                Err(zmq::Error::ETERM) => return,
                Err(_) => continue,
            };
            let reply = answer(&frames, &credential);
            if sock.send_multipart(reply, 0).is_err() {
                return;
            }
        })?;
        Ok(Self { _thread: thread })
    }
}

/// Compares in time that depends only on the lengths.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// One ZAP reply: version, request id, status code and text, user id and metadata. The user id
/// is the client's CURVE public key (Z85); a PLAIN connection has none (every holder of the
/// token is the same principal).
fn answer(frames: &[Vec<u8>], credential: &Credential) -> Vec<Vec<u8>> {
    let request_id = frames.get(1).cloned().unwrap_or_default();
    let reply = |code: &str, text: &str, user: Vec<u8>| {
        vec![b"1.0".to_vec(), request_id.clone(), code.into(), text.into(), user, Vec::new()]
    };
    // version, request id, domain, address, routing id, mechanism, credentials...
    if frames.len() < 6 || frames[0] != b"1.0" {
        return reply("500", "malformed ZAP request", Vec::new());
    }
    let mechanism = frames[5].as_slice();
    match credential {
        Credential::Token(token) => {
            // PLAIN: user name, password.
            if mechanism != b"PLAIN" || frames.len() != 8 {
                return reply("400", "the token is required (PLAIN mechanism)", Vec::new());
            }
            if !constant_time_eq(&frames[7], token.as_bytes()) {
                return reply("400", "wrong token", Vec::new());
            }
            reply("200", "OK", Vec::new())
        }
        Credential::Curve(authorized) => {
            if mechanism != b"CURVE" || frames.len() != 7 {
                return reply("400", "CURVE is required", Vec::new());
            }
            let Ok(key) = <[u8; 32]>::try_from(frames[6].as_slice()) else {
                return reply("400", "malformed CURVE key", Vec::new());
            };
            if !authorized.contains(&key) {
                return reply("400", "key not authorised", Vec::new());
            }
            let user = zmq::z85_encode(&key).unwrap_or_default();
            reply("200", "OK", user.into_bytes())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(mechanism: &str, creds: &[&[u8]]) -> Vec<Vec<u8>> {
        let mut f: Vec<Vec<u8>> =
            vec![b"1.0".to_vec(), b"7".to_vec(), b"junction".to_vec(), b"127.0.0.1".to_vec(), Vec::new()];
        f.push(mechanism.as_bytes().to_vec());
        f.extend(creds.iter().map(|c| c.to_vec()));
        f
    }

    #[test]
    fn the_token_is_the_plain_password() {
        let token = Credential::Token("s3cret".into());
        let status = |f: &[Vec<u8>]| String::from_utf8(answer(f, &token)[2].clone()).unwrap();
        assert_eq!(status(&request("PLAIN", &[b"anyone", b"s3cret"])), "200");
        assert_eq!(status(&request("PLAIN", &[b"anyone", b"s3cre"])), "400");
        assert_eq!(status(&request("PLAIN", &[b"anyone", b"s3cret!"])), "400");
        assert_eq!(status(&request("NULL", &[])), "400");
        assert_eq!(status(&request("CURVE", &[&[0u8; 32]])), "400");
        assert_eq!(status(&[b"1.0".to_vec()]), "500");
        // The request id comes back, so libzmq can match the reply.
        assert_eq!(answer(&request("PLAIN", &[b"u", b"p"]), &token)[1], b"7");
    }

    #[test]
    fn curve_keys_must_be_listed() {
        let key = [7u8; 32];
        let curve = Credential::Curve(Arc::new(HashSet::from([key])));
        let ok = answer(&request("CURVE", &[&key]), &curve);
        assert_eq!(ok[2], b"200");
        assert_eq!(ok[4], zmq::z85_encode(&key).unwrap().into_bytes());
        assert_eq!(answer(&request("CURVE", &[&[8u8; 32]]), &curve)[2], b"400");
        assert_eq!(answer(&request("PLAIN", &[b"u", b"p"]), &curve)[2], b"400");
    }
}
